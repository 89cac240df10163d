"""A run records the reward model it was trained with; resuming, dancing or evaluating it with
another model is refused before any work."""

import hashlib
import json
import shutil

import pytest

from clients.rl import dance, evaluate, train
from clients.rl.local_reward import LocalRewardModel
from clients.rl.model_identity import IDENTITY_FILE
from flowdance_client import RewardClient


def _fingerprint(model_dir) -> str:
    """sha256 over flow_encoder.onnx then music_encoder.onnx, computed here, not by the runtime."""
    digest = hashlib.sha256()
    for name in ("flow_encoder.onnx", "music_encoder.onnx"):
        digest.update((model_dir / name).read_bytes())
    return digest.hexdigest()[:16]


@pytest.fixture(scope="module")
def run(reward_url, music_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    args = ["cartpole", "--reward-url", reward_url, "--music", str(music_dir), "--out", str(out), "--n-envs", "2", "--vec-env", "dummy",
            "--frame-size", "32", "--total-steps", "256", "--ppo-n-steps", "128", "--batch-size", "128", "--ppo-n-epochs", "1",
            "--net-arch", "16,16", "--checkpoint-every", "128"]
    assert train.main(args) == 0
    return out, args


def test_the_service_and_the_local_model_name_the_export_by_its_files(reward_url, model_dir):
    with RewardClient(reward_url) as client:
        served = client.model_info()
    local = LocalRewardModel(model_dir).model_info()
    assert served.fingerprint == local.fingerprint == _fingerprint(model_dir)
    assert served.providers == ("CPUExecutionProvider",)
    assert (served.window, served.input_size, served.embed_dim) == (local.window, local.input_size, local.embed_dim) == (60, 64, 512)


def test_training_records_the_model(run, model_dir, reward_url):
    recorded = json.loads((run[0] / IDENTITY_FILE).read_text())
    assert recorded["fingerprint"] == _fingerprint(model_dir) and recorded["source"] == reward_url


def _with_another_model(run, tmp_path):
    """A copy of the run whose record names another export."""
    copy = tmp_path / "run"
    shutil.copytree(run[0], copy)
    recorded = json.loads((copy / IDENTITY_FILE).read_text())
    (copy / IDENTITY_FILE).write_text(json.dumps({**recorded, "fingerprint": "0123456789abcdef"}))
    return copy


def test_dance_and_evaluate_refuse_a_policy_trained_with_another_model(run, reward_url, music_dir, tmp_path, capsys):
    copy = _with_another_model(run, tmp_path)
    song = str(music_dir / "mBR0.wav")
    assert dance.main(["--policy", str(copy / "model.zip"), "--audio", song, "--out", str(tmp_path / "d"), "--reward-url", reward_url]) == 1
    err = capsys.readouterr().err
    assert "was trained with reward model 0123456789abcdef" in err and f"delete {copy / IDENTITY_FILE}" in err
    assert not (tmp_path / "d" / "dance.mp4").exists()
    code = evaluate.main(["--agent", "cartpole", "--policy", f"rm={copy / 'model.zip'}", "--music", str(music_dir), "--reward-url", reward_url,
                          "--seeds", "0", "--max-seconds", "2", "--no-videos", "--out", str(tmp_path / "e")])
    assert code == 1 and "was trained with reward model 0123456789abcdef" in capsys.readouterr().err
    # The checkpoints in the run's checkpoints/ folder belong to the same run and are refused too.
    checkpoint = sorted((copy / "checkpoints").glob("model_*.zip"))[0]
    assert dance.main(["--policy", str(checkpoint), "--audio", song, "--out", str(tmp_path / "c"), "--reward-url", reward_url]) == 1
    assert "was trained with reward model" in capsys.readouterr().err


def test_resume_refuses_another_model(run, tmp_path, capsys):
    copy = _with_another_model(run, tmp_path)
    args = list(run[1])
    args[args.index("--out") + 1] = str(copy)
    args[args.index("--total-steps") + 1] = "512"
    assert train.main([*args, "--resume"]) == 1
    assert "was trained with reward model 0123456789abcdef" in capsys.readouterr().err
