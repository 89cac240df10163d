"""clients.rl.ray_train: two seeds as Ray tasks on a real Ray instance on loopback, against one
shared reward service, each writing its own run folder."""

from __future__ import annotations

import pytest
import yaml
from stable_baselines3 import PPO

from clients.rl import ray_train
from clients.rl.config import TrainConfig

TINY_PPO = ["--n-envs", "2", "--vec-env", "dummy", "--frame-size", "32", "--ppo-n-steps", "64", "--batch-size", "64",
            "--ppo-n-epochs", "1", "--net-arch", "16,16", "--checkpoint-every", "128", "--validate-every", "0"]
SOURCE_ROOT = ray_train.Path(ray_train.__file__).resolve().parents[2]
# A Ray instance and two short trainings take ~1 min on 2 cores; a hang fails long before the suite's 900 s.
pytestmark = pytest.mark.timeout(300)


def test_help_documents_every_flag(capsys):
    with pytest.raises(SystemExit) as exit_:
        ray_train.main(["--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    for flag in ("--address", "--seeds", "--configs", "--out", "--cpus-per-run", "--gpus-per-run", "clients.rl.train"):
        assert flag in text


def test_the_launcher_owns_seed_and_out(capsys, tmp_path):
    for given in (["--seed", "3"], ["--out=elsewhere"]):
        with pytest.raises(SystemExit) as exit_:
            ray_train.main(["--out", str(tmp_path), "--", "cartpole", *given])
        assert exit_.value.code == 2
        assert "the launcher sets them per run" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ray_train.main(["--out", str(tmp_path), "--seeds", "0,0"])
    assert "distinct seeds" in capsys.readouterr().err


def test_runs_are_every_seed_of_every_config(tmp_path):
    (tmp_path / "fast.yaml").write_text("batch_size: 64\n")
    (tmp_path / "slow.yaml").write_text("batch_size: 128\n")
    runs = ray_train.plan_runs([0, 1], [tmp_path / "fast.yaml", tmp_path / "slow.yaml"], tmp_path / "out", ["cartpole"])
    assert [r.name for r in runs] == ["fast-seed0", "fast-seed1", "slow-seed0", "slow-seed1"]
    assert runs[3].argv == ["cartpole", "--config", str(tmp_path / "slow.yaml"), "--seed", "1", "--out", str(tmp_path / "out" / "slow-seed1")]


def test_two_seeds_train_as_ray_tasks_against_one_reward_service(reward_url, music_dir, tmp_path, monkeypatch, capsys):
    # The workers import this checkout, as the driver does (the venv's editable install may point elsewhere).
    monkeypatch.setenv("PYTHONPATH", str(SOURCE_ROOT))
    out = tmp_path / "sweep"
    code = ray_train.main(["--address", "local", "--seeds", "0,1", "--out", str(out), "--cpus-per-run", "1", "--",
                           "cartpole", "--reward-url", reward_url, "--music", str(music_dir), *TINY_PPO, "--total-steps", "256"])
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert "2 of 2 runs finished" in printed
    for seed in (0, 1):
        run = out / f"seed{seed}"
        config = TrainConfig.load(run / "config.yaml")
        assert (config.seed, config.reward_url, config.total_steps) == (seed, reward_url, 256)
        assert PPO.load(run / "model.zip").num_timesteps == 256
        assert yaml.safe_load((run / "config.yaml").read_text())["out"] == str(run)
    # Different seeds, different policies.
    first, second = (PPO.load(out / f"seed{s}" / "model.zip").policy.state_dict() for s in (0, 1))
    assert any((first[k] != second[k]).any() for k in first)


def test_a_failing_run_fails_the_launch_and_is_named(music_dir, tmp_path, monkeypatch, capsys, unused_port):
    monkeypatch.setenv("PYTHONPATH", str(SOURCE_ROOT))
    code = ray_train.main(["--address", "local", "--seeds", "4", "--out", str(tmp_path), "--",
                           "cartpole", "--reward-url", f"http://127.0.0.1:{unused_port}", "--ready-timeout", "0.5", "--music", str(music_dir)])
    assert code == 1
    assert "failed: seed4" in capsys.readouterr().out
