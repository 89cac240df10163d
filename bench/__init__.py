"""Benchmarks of the reward path (``python -m bench.reward_load``, ``bench.flow``, ``bench.env_steps``):
each prints a markdown report with the machine and configuration in its header. See bench/README.md."""
