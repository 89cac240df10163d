"""How the demo reruns a training stage that stopped part-way (no subprocesses: the decision only)."""

import json

from clients.demo import DemoConfig, Pipeline

ARGS = ["clients.rl.train", "cartpole", "--total-steps", "100"]


def _pipeline(tmp_path) -> Pipeline:
    pipeline = Pipeline(DemoConfig.tiny(tmp_path / "demo"))
    pipeline.stages_dir.mkdir(parents=True)
    return pipeline


def test_a_run_stopped_after_a_checkpoint_resumes(tmp_path):
    pipeline = _pipeline(tmp_path)
    run = tmp_path / "demo" / "cartpole"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "model_64_steps.zip").write_bytes(b"zip")
    (run / "config.yaml").write_text("env: cartpole\n")
    assert pipeline.continue_training("rl-train", ARGS, run) == ("--resume",)
    assert (run / "checkpoints" / "model_64_steps.zip").exists()


def test_a_run_stopped_before_any_checkpoint_starts_afresh(tmp_path):
    pipeline = _pipeline(tmp_path)
    run = tmp_path / "demo" / "cartpole"
    run.mkdir(parents=True)
    (run / "config.yaml").write_text("env: cartpole\n")  # train would refuse this folder without --resume
    assert pipeline.continue_training("rl-train", ARGS, run) == ()
    assert not run.exists()


def test_a_finished_stage_is_left_alone(tmp_path):
    pipeline = _pipeline(tmp_path)
    run = tmp_path / "demo" / "cartpole"
    run.mkdir(parents=True)
    (run / "model.zip").write_bytes(b"zip")
    (pipeline.stages_dir / "rl-train.json").write_text(json.dumps({"command": ARGS}))
    assert pipeline.continue_training("rl-train", ARGS, run) == ()
    assert (run / "model.zip").exists()
    # The same folder with other arguments is a stage to redo: no checkpoint, so it starts afresh.
    assert pipeline.continue_training("rl-train", [*ARGS, "--seed", "1"], run) == ()
    assert not run.exists()
