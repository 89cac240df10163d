"""How the demo decides which stages to redo: a training stage that stopped part-way, and a stage
whose code changed (no subprocesses: the decision only)."""

import json

from clients.demo import DemoConfig, Pipeline, code_version

ARGS = ["clients.rl.train", "cartpole", "--total-steps", "100"]


def _pipeline(tmp_path) -> Pipeline:
    pipeline = Pipeline(DemoConfig.tiny(tmp_path / "demo"))
    pipeline.stages_dir.mkdir(parents=True)
    return pipeline


def _stopped_run(pipeline, run, started_args, code=None) -> None:
    """A training run stage() started with ``started_args`` (and ``code``: today's unless given) that stopped after a checkpoint."""
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "model_64_steps.zip").write_bytes(b"zip")
    (run / "config.yaml").write_text("env: cartpole\n")
    started = {"command": started_args, "code": code or code_version(started_args[0])}
    (pipeline.stages_dir / "rl-train.started.json").write_text(json.dumps(started))


def test_a_run_stopped_after_a_checkpoint_resumes(tmp_path):
    pipeline = _pipeline(tmp_path)
    run = tmp_path / "demo" / "cartpole"
    _stopped_run(pipeline, run, ARGS)
    assert pipeline.continue_training("rl-train", ARGS, run) == ("--resume",)
    assert (run / "checkpoints" / "model_64_steps.zip").exists()


def test_a_run_that_other_code_or_arguments_started_is_not_resumed(tmp_path):
    """Its checkpoints hold what other code trained (a run that even finished, with a policy
    today's code would not make): resuming would keep that policy."""
    pipeline = _pipeline(tmp_path)
    run = tmp_path / "demo" / "cartpole"
    for started_args, code in ((ARGS, "0" * 64), ([*ARGS, "--seed", "1"], None)):
        _stopped_run(pipeline, run, started_args, code)
        assert pipeline.continue_training("rl-train", ARGS, run) == ()
        assert not run.exists()
    # A stopped run from before the demo kept what it started: afresh too.
    _stopped_run(pipeline, run, ARGS)
    (pipeline.stages_dir / "rl-train.started.json").unlink()
    assert pipeline.continue_training("rl-train", ARGS, run) == ()
    assert not run.exists()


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
    (pipeline.stages_dir / "rl-train.json").write_text(json.dumps({"command": ARGS, "code": code_version(ARGS[0])}))
    assert pipeline.continue_training("rl-train", ARGS, run) == ()
    assert (run / "model.zip").exists()
    # The same folder with other arguments is a stage to redo: no checkpoint, so it starts afresh.
    assert pipeline.continue_training("rl-train", [*ARGS, "--seed", "1"], run) == ()
    assert not run.exists()


def _tree(root, files):
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)


def test_a_stage_is_redone_when_the_code_it_runs_changed(tmp_path):
    _tree(tmp_path, {"dance/a.py": "x = 1\n", "dance/sub/b.py": "", "clients/c.py": "", "flowdance_client/d.py": "",
                     "services/e.py": "", "dance/notes.txt": "not code"})
    dance, clients = code_version("dance.reward.train", tmp_path), code_version("clients.rl.train", tmp_path)
    (tmp_path / "clients" / "c.py").write_text("y = 2\n")  # a client change: the reward model stays
    assert code_version("dance.reward.train", tmp_path) == dance
    assert code_version("clients.rl.train", tmp_path) != clients
    (tmp_path / "dance" / "notes.txt").write_text("edited")  # not Python: nothing to redo
    assert code_version("dance.reward.train", tmp_path) == dance
    (tmp_path / "dance" / "sub" / "b.py").rename(tmp_path / "dance" / "b.py")  # a moved module is a change
    assert code_version("dance.reward.train", tmp_path) != dance

    pipeline = _pipeline(tmp_path)
    args, output = ["dance.reward.export", "--out", "m"], tmp_path / "m.onnx"
    output.write_bytes(b"onnx")
    marker = pipeline.stages_dir / "reward-export.json"
    marker.write_text(json.dumps({"command": args, "code": code_version(args[0])}))
    assert pipeline.done("reward-export", args, [output])
    marker.write_text(json.dumps({"command": args, "code": "0" * 64}))  # written by other code
    assert not pipeline.done("reward-export", args, [output])
    marker.write_text(json.dumps({"command": args}))  # a marker from before code versions were kept
    assert not pipeline.done("reward-export", args, [output])
