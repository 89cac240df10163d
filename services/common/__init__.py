"""Code both services share: wire codec, errors, auth, settings, micro-batcher, metrics, CLI."""
