"""`python -m clients.demo`'s command line: what each size flag means, sizes that cannot run
refused before any stage starts, and flags that override --tiny's sizes one by one.

The pipeline itself runs end to end in tests/e2e/test_demo.py; here a recorder stands in for it,
since these tests are about which config the command line asks for, not about running it."""

import json
import shutil

import pytest

from clients import demo
from clients.demo import DemoConfig


class _Recorder:
    configs: list[DemoConfig] = []

    def __init__(self, config: DemoConfig) -> None:
        self.configs.append(config)

    def run(self) -> dict:
        return {}

    def stop_services(self) -> None:
        pass


def test_help_says_what_each_size_sizes_and_both_defaults(capsys):
    with pytest.raises(SystemExit) as done:
        demo.main(["--help"])
    assert done.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "training steps of the reward model (default: 2000; --tiny: 20)" in text
    assert "env steps the CartPole dancer trains for (default: 250000; --tiny: 256)" in text
    assert "(default: None)" not in text and "override the stage size" not in text


@pytest.mark.parametrize("args", [["--songs", "0"], ["--rl-steps", "-1"], ["--seconds", "0"]])
def test_sizes_that_cannot_run_are_refused_before_any_stage(args, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(demo, "Pipeline", _Recorder)
    _Recorder.configs = []
    with pytest.raises(SystemExit) as done:
        demo.main(["--out", str(tmp_path / "out"), *args])
    assert done.value.code == 2
    assert f"{args[0]} {args[1]}: sizes must be above 0" in capsys.readouterr().err
    assert _Recorder.configs == [] and not (tmp_path / "out").exists()


def test_a_flag_overrides_one_size_of_tiny_and_keeps_the_rest(tmp_path, monkeypatch):
    monkeypatch.setattr(demo, "Pipeline", _Recorder)
    _Recorder.configs = []
    assert demo.main(["--tiny", "--out", str(tmp_path), "--rl-steps", "512", "--seed", "-3"]) == 0
    (config,) = _Recorder.configs
    tiny = DemoConfig.tiny(tmp_path)
    assert (config.rl_steps, config.seed) == (512, -3)
    assert (config.songs, config.reward_steps, config.rl_envs, config.out) == (tiny.songs, tiny.reward_steps, tiny.rl_envs, tmp_path)


@pytest.mark.parametrize("flag", ["--rl-extend-to", "--rl-seed-retries"])
def test_rl_extend_to_and_seed_retries_may_be_zero_but_not_below(flag, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(demo, "Pipeline", _Recorder)
    _Recorder.configs = []
    assert demo.main(["--tiny", "--out", str(tmp_path), flag, "0"]) == 0
    assert getattr(_Recorder.configs[0], flag[2:].replace("-", "_")) == 0
    with pytest.raises(SystemExit) as done:
        demo.main(["--tiny", "--out", str(tmp_path), flag, "-5"])
    assert done.value.code == 2 and f"{flag} must be 0 or more" in capsys.readouterr().err


def test_a_stopped_training_stage_continues_when_it_has_a_checkpoint_or_tries_set_aside(tmp_path):
    pipeline = demo.Pipeline(DemoConfig.tiny(tmp_path / "out"))
    args, run = ["clients.rl.train", "cartpole", "--seed-retries", "1"], tmp_path / "out" / "cartpole"

    def stopped(*paths):
        if run.exists():
            shutil.rmtree(run)
        for path in paths:
            (run / path).parent.mkdir(parents=True, exist_ok=True)
            (run / path).write_text("")
        pipeline.stages_dir.mkdir(parents=True, exist_ok=True)
        pipeline._started_marker("rl-train").write_text(json.dumps({"command": args, "code": demo.code_version(args[0])}))
        return pipeline.continue_training("rl-train", args, run)

    assert stopped("checkpoints/model_128_steps.zip") == ("--resume",)
    # A retry stopped before its first checkpoint: the try set aside must not be thrown away.
    assert stopped("config.yaml", "below-chance/seed-0/model.zip") == ("--resume",) and run.exists()
    # Neither: nothing worth keeping, the run starts afresh.
    assert stopped("config.yaml") == () and not run.exists()
