import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from dance.music import FEATURE_VERSION
from dance.reward import evaluate as evaluation
from dance.reward import export, train
from dance.reward.checkpoint import load_checkpoint, save_checkpoint
from dance.reward.config import load_config
from dance.reward.dataset import PairSource, open_store
from dance.reward.evaluate import EvalConfig, TorchEncoders, evaluate
from dance.reward.train import Trainer, lr_factor

TINY_CONFIG = Path(__file__).parent / "tiny.yaml"  # a model that trains 400 steps in about a minute



@pytest.fixture(scope="module")
def trained_run(tiny_store, tmp_path_factory):
    """The tiny config trained for its 400 steps on the tiny store, through the CLI."""
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("run")
    assert train.main(["--data", str(tiny_store), "--config", str(TINY_CONFIG), "--out", str(out), "--log-every", "10"]) == 0
    return out


def test_training_lowers_the_loss_and_learns_timing_that_holds_on_new_songs(trained_run, tiny_store):
    events = EventAccumulator(str(trained_run / "tensorboard"))
    events.Reload()
    losses = [event.value for event in events.Scalars("train/loss")]
    assert len(losses) == 40
    # A batch of 64 starts at chance, log 64 = 4.16, and must end well below it.
    assert abs(np.mean(losses[:2]) - math.log(64)) < 0.25
    assert np.mean(losses[-5:]) < np.mean(losses[:2]) - 0.8
    checkpoint = load_checkpoint(trained_run / "last.pt")
    assert checkpoint.step == 400 and checkpoint.feature_version == FEATURE_VERSION
    held_out = PairSource(open_store(tiny_store, FEATURE_VERSION), "test")
    # 3000 anchors: at 800 the AUC of one model moved 0.549-0.578 with the anchor seed (a fresh
    # machine's run sat at 0.549 with seed 1), too noisy for a threshold this close to chance.
    results = evaluate(TorchEncoders(checkpoint.model, FEATURE_VERSION), held_out, EvalConfig(anchors=3000, seed=1))
    assert results["songs"] == 3  # none of them seen in training
    assert results["timing"]["auc"] > 0.55
    assert results["similarity"]["aligned"] > results["similarity"]["shifted"]


def test_exported_model_evaluates_like_its_checkpoint(trained_run, tiny_store, tmp_path):
    assert export.main(["--checkpoint", str(trained_run / "last.pt"), "--out", str(tmp_path / "model")]) == 0
    assert evaluation.main(["--data", str(tiny_store), "--model-dir", str(tmp_path / "model"), "--out", str(tmp_path / "a"), "--anchors", "200"]) == 0
    assert evaluation.main(["--data", str(tiny_store), "--checkpoint", str(trained_run / "last.pt"), "--out", str(tmp_path / "b"), "--anchors", "200"]) == 0
    a = (tmp_path / "a" / "metrics.json").read_text()
    b = (tmp_path / "b" / "metrics.json").read_text()
    onnx_run, torch_run = json.loads(a), json.loads(b)
    assert onnx_run["timing"]["auc"] == pytest.approx(torch_run["timing"]["auc"], abs=0.01)
    assert onnx_run["retrieval"]["top1"] == pytest.approx(torch_run["retrieval"]["top1"], abs=0.01)
    assert "| top-1 among 16 |" in (tmp_path / "a" / "metrics.md").read_text()


def _trainer(source, steps=6, prefetch=True):
    config = load_config(TINY_CONFIG).with_train(steps=steps, warmup_steps=2, batch_size=32)
    torch.manual_seed(config.train.seed)
    return Trainer(config, source, torch.device("cpu"), prefetch=prefetch)


def test_drawing_the_next_batch_ahead_trains_the_same_weights_as_drawing_each_in_turn(tiny_store):
    torch.set_num_threads(1)
    source = PairSource(open_store(tiny_store, FEATURE_VERSION), "train")
    ahead, in_turn = _trainer(source), _trainer(source, prefetch=False)
    losses = [(ahead.step(), in_turn.step()) for _ in range(6)]
    assert all(a == b for a, b in losses), losses
    for (name, a), b in zip(ahead.model.state_dict().items(), in_turn.model.state_dict().values()):
        assert torch.equal(a, b), name
    # After the last step nothing is drawn ahead: the generators stand at the same state.
    assert ahead.state()["numpy_rng"] == in_turn.state()["numpy_rng"] == ahead.rng.bit_generator.state
    ahead.close()


def test_resume_continues_at_the_same_step_with_the_same_optimizer_state(tiny_store, tmp_path):
    torch.set_num_threads(1)
    store = open_store(tiny_store, FEATURE_VERSION)
    source = PairSource(store, "train")
    straight = _trainer(source)
    for _ in range(6):
        straight.step()

    first = _trainer(source)
    for _ in range(3):
        first.step()
    save_checkpoint(tmp_path / "ckpt.pt", first.checkpoint(FEATURE_VERSION, store.manifest_hash))
    resumed_checkpoint = load_checkpoint(tmp_path / "ckpt.pt")
    resumed = Trainer(resumed_checkpoint.config, source, torch.device("cpu"), resumed_checkpoint.model)
    resumed.restore(resumed_checkpoint)
    assert resumed.step_count == 3
    saved, restored = first.optimizer.state_dict(), resumed.optimizer.state_dict()
    for key, state in saved["state"].items():
        for name, value in state.items():
            assert torch.equal(torch.as_tensor(value), torch.as_tensor(restored["state"][key][name]))
    assert resumed.scheduler.get_last_lr() == first.scheduler.get_last_lr()
    for _ in range(3):
        resumed.step()
    # Three steps after the resume land exactly where six uninterrupted steps do.
    for (name, a), b in zip(straight.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.equal(a, b), name


def test_cli_resume_continues_to_the_new_total(tiny_store, tmp_path):
    args = ["--data", str(tiny_store), "--config", str(TINY_CONFIG), "--out", str(tmp_path), "--batch-size", "32", "--eval-every", "0"]
    assert train.main([*args, "--steps", "2"]) == 0
    assert train.main([*args, "--steps", "4", "--resume"]) == 0
    assert load_checkpoint(tmp_path / "last.pt").step == 4


def test_schedule_warms_up_then_decays_to_the_floor():
    config = load_config(TINY_CONFIG).train
    assert lr_factor(0, config) == pytest.approx(1 / 30)
    assert lr_factor(29, config) == pytest.approx(1.0)
    assert lr_factor(30 + 185, config) == pytest.approx(config.min_lr_ratio + (1 - config.min_lr_ratio) * 0.5)
    assert lr_factor(400, config) == pytest.approx(config.min_lr_ratio)


@pytest.mark.parametrize("cli", [train, evaluation])
def test_bad_data_stops_with_a_message(cli, tmp_path, capsys, write_manifest):
    def run(data):
        extra = ["--config", str(TINY_CONFIG)] if cli is train else ["--model-dir", str(untrained)]
        code = cli.main(["--data", str(data), "--out", str(tmp_path / "out"), *extra])
        return code, capsys.readouterr().err

    untrained = tmp_path / "untrained"
    if cli is evaluation:
        assert export.main(["--config", str(TINY_CONFIG), "--untrained", "--out", str(untrained)]) == 0
    assert run(tmp_path / "missing") == (1, f"error: data folder {tmp_path / 'missing'} does not exist (make one with python -m dance.data.extract)\n")
    (tmp_path / "no-manifest").mkdir()
    code, message = run(tmp_path / "no-manifest")
    assert code == 1 and "manifest.json missing" in message
    code, message = run(write_manifest(tmp_path / "empty"))
    assert code == 1 and "empty manifest" in message
    code, message = run(write_manifest(tmp_path / "old", feature_version="aist35-v0"))
    assert code == 1 and "'aist35-v0'" in message and FEATURE_VERSION in message


def test_cli_errors_are_messages_not_tracebacks(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "dance.reward.train", "--data", str(tmp_path), "--out", str(tmp_path / "out"), "--resume"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert result.stderr.startswith("error: ")


def test_resume_refuses_a_checkpoint_of_another_store(tiny_store, tmp_path, capsys):
    args = ["--config", str(TINY_CONFIG), "--out", str(tmp_path / "run"), "--batch-size", "32", "--eval-every", "0"]
    assert train.main(["--data", str(tiny_store), *args, "--steps", "1"]) == 0
    other = tmp_path / "other"
    shutil.copytree(tiny_store, other)
    (other / "manifest.json").write_text((other / "manifest.json").read_text().replace('"dis"', '"raft"', 1))
    capsys.readouterr()
    assert train.main(["--data", str(other), *args, "--steps", "2", "--resume"]) == 1
    assert "another store" in capsys.readouterr().err


@pytest.mark.slow
def test_paper_config_trains_end_to_end_on_cpu(tiny_store, tmp_path):
    # ResNet-50 at 224x224: a couple of steps prove the whole path; a real run needs a GPU.
    args = ["--data", str(tiny_store), "--config", "paper", "--out", str(tmp_path), "--steps", "2", "--batch-size", "4"]
    assert train.main([*args, "--warmup-steps", "1", "--eval-every", "0"]) == 0
    checkpoint = load_checkpoint(tmp_path / "last.pt")
    assert checkpoint.step == 2 and checkpoint.config.name == "paper"
    assert export.main(["--checkpoint", str(tmp_path / "last.pt"), "--out", str(tmp_path / "model")]) == 0
