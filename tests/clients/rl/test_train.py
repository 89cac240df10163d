import dataclasses
import os

import gymnasium as gym
import numpy as np
import pytest
import torch
import yaml
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.callbacks import BaseCallback
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from clients.rl import train
from clients.rl.algorithms import algorithm_for
from clients.rl.config import ConfigError, TrainConfig

SHORT_PPO = ["--n-envs", "4", "--vec-env", "dummy", "--frame-size", "32", "--ppo-n-steps", "128", "--batch-size", "256",
             "--ppo-n-epochs", "1", "--net-arch", "32,32", "--checkpoint-every", "512"]


def tensorboard_tags(folder):
    tags = set()
    for events in folder.rglob("events.out.tfevents.*"):
        accumulator = EventAccumulator(str(events))
        accumulator.Reload()
        tags |= set(accumulator.Tags()["scalars"])
    return tags


def test_help_documents_every_config_field(capsys):
    with pytest.raises(SystemExit) as exit_:
        train.main(["--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    for f in dataclasses.fields(TrainConfig):
        assert "--" + f.name.replace("_", "-") in text
    for flag in ("--config", "--resume", "cartpole", "ur5"):
        assert flag in text
    # Each flag states its default once: unset ones none, those whose help explains it no second one.
    flat = " ".join(text.split())
    assert "(default: None)" not in flat and "(default: 4)" in flat and "(default: auto)" in flat
    assert "for other agents; validation, evaluate and dance always start standing) --" in flat


def test_paper_defaults():
    config = TrainConfig()
    assert (config.batch_size, config.learning_rate, config.net_arch, config.activation) == (2048, 1e-4, [256, 256], "gelu")
    assert (config.sac_buffer_size, config.sac_learning_starts, config.sac_train_freq, config.sac_gradient_steps) == (3_000_000, 30_000, 1, 1)
    assert config.max_episode_steps == 1000


def test_yaml_overrides_defaults_and_the_command_line_overrides_yaml(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump({"batch_size": 256, "learning_rate": 3e-4, "net_arch": [64, 64], "env": "ur5"}))
    args = train.build_parser().parse_args(["--config", str(path), "--batch-size", "128", "--music-split", "none"])
    config = train.config_from_args(args)
    assert (config.batch_size, config.learning_rate, config.net_arch, config.env) == (128, 3e-4, [64, 64], "ur5")
    assert config.music_split is None and config.out_dir.name == "ur5"
    path.write_text("bach_size: 3\n")
    with pytest.raises(ConfigError, match="bach_size"):
        train.config_from_args(train.build_parser().parse_args(["--config", str(path)]))


def _config(*argv):
    return train.config_from_args(train.build_parser().parse_args(list(argv)))


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the preset picked on a machine without CUDA")
def test_continuous_agents_take_the_cpu_preset_without_a_gpu_and_flags_win():
    config = _config("ur5")
    assert (config.preset, config.algo, config.n_envs, config.vec_env) == ("cpu", "ppo", 8, "dummy")
    assert (config.ppo_n_steps, config.batch_size, config.learning_rate, config.total_steps) == (256, 256, 3e-4, 300_000)
    assert (config.validate_every, config.validate_songs, config.validate_penalty_limit) == (25_000, 5, 0.05)
    flagged = _config("ur5", "--batch-size", "512", "--n-envs", "2")
    assert (flagged.batch_size, flagged.n_envs, flagged.ppo_n_steps) == (512, 2, 256)
    # SAC asked for on a CPU: the preset's small buffer, not the paper's 3M transitions (13 GB).
    sac = _config("ur5", "--algo", "sac")
    assert (sac.algo, sac.sac_buffer_size, sac.sac_learning_starts) == ("sac", 300_000, 5_000)
    # Any gymnasium env with continuous actions is a continuous agent too.
    assert _config("--env", "Pendulum-v1").algo == "ppo"
    # A quarter of the UR5e's training episodes start below its base, whatever the preset; others never do.
    assert config.recovery_starts == 0.25 and _config("ur5", "--preset", "paper").recovery_starts == 0.25
    assert _config("ur5", "--recovery-starts", "0").recovery_starts == 0.0
    assert _config("--env", "Pendulum-v1").recovery_starts == 0.0
    with pytest.raises(ConfigError, match="Pendulum-v1 has no such start"):
        _config("--env", "Pendulum-v1", "--recovery-starts", "0.5")
    # Discrete actions keep the defaults (the paper's PPO trains CartPole on a CPU); the preset is still recorded.
    cartpole = _config("cartpole")
    assert (cartpole.preset, cartpole.algo, cartpole.batch_size, cartpole.n_envs, cartpole.total_steps) == ("cpu", "auto", 2048, 4, 1_000_000)


def test_the_paper_preset_is_the_papers_sac():
    config = _config("ur5", "--preset", "paper")
    assert (config.algo, config.batch_size, config.learning_rate, config.sac_buffer_size, config.sac_learning_starts) == (
        "sac", 2048, 1e-4, 3_000_000, 30_000)
    assert (config.sac_train_freq, config.sac_gradient_steps, config.preset) == (1, 1, "paper")
    from clients.rl.config import resolve_preset

    assert resolve_preset({"env": "ur5"}, continuous=True, cuda=True)["algo"] == "sac"
    assert resolve_preset({"env": "ur5"}, continuous=True, cuda=False)["algo"] == "ppo"
    assert "algo" not in resolve_preset({"env": "cartpole"}, continuous=False, cuda=False)
    with pytest.raises(ConfigError, match="preset must be one of auto, paper, cpu"):
        _config("ur5", "--preset", "gpu")


def test_unclear_booleans_are_refused(capsys):
    assert _config("ur5", "--save-replay-buffer", "on").save_replay_buffer is True
    assert _config("ur5", "--save-replay-buffer", "No").save_replay_buffer is False
    with pytest.raises(SystemExit):
        _config("ur5", "--save-replay-buffer", "maybe")
    assert "expected true or false, got 'maybe'" in capsys.readouterr().err


def test_a_new_run_refuses_a_folder_that_holds_one(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.yaml").write_text("env: cartpole\n")
    assert train.main(["cartpole", "--out", str(tmp_path / "run")]) == 1
    err = capsys.readouterr().err
    assert "already holds a run (config.yaml)" in err and "--resume" in err


def test_bad_values_are_reported_without_a_traceback(capsys, tmp_path):
    assert train.main(["cartpole", "--n-envs", "0"]) == 2
    assert "n_envs must be >= 1" in capsys.readouterr().err
    assert train.main(["cartpole", "--update-threads", "-1"]) == 2
    assert "update_threads must be >= 0 (0: every core)" in capsys.readouterr().err
    assert train.main(["cartpole", "--resume", "--out", str(tmp_path / "nothing")]) == 2
    assert "nothing to resume" in capsys.readouterr().err


def test_unreachable_reward_service_gives_a_clear_message(capsys, music_dir, tmp_path, unused_port):
    url = f"http://127.0.0.1:{unused_port}"
    code = train.main(["cartpole", "--reward-url", url, "--ready-timeout", "0.5", "--music", str(music_dir), "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 1
    assert "reward service" in err and url in err and "unreachable" in err and "python -m services.reward" in err
    assert "Traceback" not in err


def test_a_missing_music_folder_is_reported_before_waiting_for_the_services(capsys, music_dir, tmp_path, unused_port):
    # The service is down and would be waited for 30 s: the folder's error must come first.
    url = f"http://127.0.0.1:{unused_port}"
    common = ["cartpole", "--reward-url", url, "--ready-timeout", "30", "--out", str(tmp_path / "run")]
    assert train.main([*common, "--music", str(tmp_path / "no-such-folder")]) == 1
    err = capsys.readouterr().err
    assert f"music folder {tmp_path / 'no-such-folder'} does not exist" in err and "unreachable" not in err
    (tmp_path / "empty").mkdir()
    assert train.main([*common, "--music", str(music_dir), "--validate-every", "100", "--validate-music", str(tmp_path / "empty")]) == 1
    err = capsys.readouterr().err
    assert err.count("--validate-music: no audio files") == 1 and "unreachable" not in err


def test_an_interrupt_before_the_first_checkpoint_does_not_suggest_resuming(monkeypatch, capsys, music_dir, tmp_path):
    def interrupted(config):
        raise KeyboardInterrupt

    monkeypatch.setattr(train, "connect", interrupted)
    assert train.main(["cartpole", "--music", str(music_dir), "--out", str(tmp_path / "run")]) == 130
    err = capsys.readouterr().err
    assert "no checkpoint to resume from" in err and "--resume" not in err


@pytest.mark.parametrize("start", [0, 1000])
def test_learn_end_is_where_sb3_stops_collecting(start):
    from stable_baselines3.common.env_util import make_vec_env

    ppo = PPO("MlpPolicy", make_vec_env("CartPole-v1", n_envs=4), n_steps=64, batch_size=64, n_epochs=1, device="cpu")
    sac = SAC("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=2), train_freq=3, learning_starts=10_000, device="cpu")
    # By hand: PPO collects rollouts of 4 x 64 = 256 steps, SAC chunks of 2 x 3 = 6, until past the target.
    for model, target, end in ((ppo, 300, 512), (ppo, 256, 256), (sac, 100, 102), (sac, 96, 96)):
        model.num_timesteps = start
        assert train.learn_end(model, start + target) == start + end
        # And SB3 itself stops there.
        model.learn(target, reset_num_timesteps=False)
        assert model.num_timesteps == start + end
    assert train.learn_end(ppo, ppo.num_timesteps) == ppo.num_timesteps  # nothing left to collect


def test_algorithm_follows_the_action_space():
    auto = TrainConfig()
    assert algorithm_for(auto, gym.spaces.Discrete(2)) == "ppo"
    assert algorithm_for(auto, gym.spaces.Box(-1, 1, (7,))) == "sac"
    assert algorithm_for(TrainConfig(algo="ppo"), gym.spaces.Box(-1, 1, (7,))) == "ppo"


def test_short_ppo_run_checkpoints_logs_and_resumes(reward_url, music_dir, tmp_path):
    out = tmp_path / "run"
    common = ["--reward-url", reward_url, "--music", str(music_dir), "--out", str(out)]
    assert train.main(["cartpole", *common, *SHORT_PPO, "--total-steps", "1536"]) == 0
    checkpoints = sorted(p.name for p in (out / "checkpoints").glob("*.zip"))
    assert checkpoints == ["model_1024_steps.zip", "model_1536_steps.zip", "model_512_steps.zip"]
    saved = TrainConfig.load(out / "config.yaml")
    assert (saved.total_steps, saved.n_envs, saved.net_arch, saved.reward_url) == (1536, 4, [32, 32], reward_url)
    model = PPO.load(out / "model.zip")
    assert model.num_timesteps == 1536 and model.observation_space.shape == (512 + 5,)
    assert isinstance(model.policy.mlp_extractor.policy_net[1], torch.nn.GELU)
    tags = tensorboard_tags(out / "tb")
    assert {"dance/similarity", "dance/penalty", "rollout/ep_rew_mean", "time/fps"} <= tags

    # Resume: the saved config is the base, the command line raises the step budget.
    assert train.main(["--resume", "--out", str(out), "--reward-url", reward_url, "--total-steps", "2048"]) == 0
    assert (out / "checkpoints" / "model_2048_steps.zip").is_file()
    resumed = PPO.load(out / "model.zip")
    assert resumed.num_timesteps == 2048
    first = PPO.load(out / "checkpoints" / "model_1536_steps.zip")
    assert not np.allclose(
        first.policy.action_net.weight.detach().numpy(), resumed.policy.action_net.weight.detach().numpy()
    )  # it kept learning from where it stopped


def test_reward_model_in_process_trains_without_any_service(model_dir, music_dir, tmp_path, unused_port, capsys):
    out = tmp_path / "local"
    # A reward URL where nothing listens: the run must not need it.
    args = ["cartpole", "--reward-model", str(model_dir), "--reward-url", f"http://127.0.0.1:{unused_port}",
            "--music", str(music_dir), "--out", str(out), *SHORT_PPO, "--total-steps", "300"]
    assert train.main(args) == 0
    model = PPO.load(out / "model.zip")
    # Whole rollouts of 4 x 128 steps: 300 steps end at 512, and the progress bar says so.
    assert model.num_timesteps == 512 and model.observation_space.shape == (512 + 5,)
    assert "512/512" in capsys.readouterr().err
    assert TrainConfig.load(out / "config.yaml").reward_model == str(model_dir)
    assert "dance/similarity" in tensorboard_tags(out / "tb")

    assert train.main(["cartpole", "--reward-model", str(tmp_path / "missing"), "--music", str(music_dir), "--out", str(tmp_path / "other")]) == 1
    err = capsys.readouterr().err
    assert "cannot load the reward model" in err and "Traceback" not in err
    with pytest.raises(ConfigError, match="reward_model"):
        TrainConfig(reward_model=str(model_dir), reward="l1-flow", flow_url="http://127.0.0.1:1")


def test_any_gym_env_trains_with_sac_through_the_services(reward_url, music_dir, tmp_path):
    out = tmp_path / "pendulum"
    args = ["--env", "Pendulum-v1", "--algo", "sac", "--reward-url", reward_url, "--music", str(music_dir), "--out", str(out), "--n-envs", "2",
            "--vec-env", "dummy", "--frame-size", "32", "--total-steps", "200", "--sac-learning-starts", "100",
            "--batch-size", "32", "--sac-buffer-size", "1000", "--net-arch", "32,32", "--checkpoint-every", "100",
            "--save-replay-buffer", "yes"]
    assert train.main(args) == 0
    model = SAC.load(out / "model.zip")
    assert model.num_timesteps == 200 and model.observation_space.shape == (512 + 3,)
    # Checkpoints at 100 and 200 steps; only the newest replay buffer is kept (each is the whole buffer).
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == [
        "model_100_steps.zip", "model_200_steps.zip", "model_replay_buffer_200_steps.pkl"]


@pytest.mark.robosuite
def test_ur5_trains_end_to_end_with_sac(reward_url, music_dir, tmp_path):
    out = tmp_path / "ur5"
    args = ["ur5", "--preset", "paper", "--reward-url", reward_url, "--music", str(music_dir), "--out", str(out), "--n-envs", "2",
            "--frame-size", "32", "--total-steps", "120", "--sac-learning-starts", "60", "--batch-size", "32",
            "--sac-buffer-size", "1000", "--net-arch", "32,32", "--checkpoint-every", "60"]
    assert train.main(args) == 0
    model = SAC.load(out / "model.zip")
    assert model.num_timesteps == 120 and model.action_space.shape == (7,)
    assert model.observation_space.shape == (512 + 27,)


def test_ctrl_c_saves_a_checkpoint_and_resume_continues_from_it(model_dir, music_dir, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "stopped"
    # A real process and a real SIGINT (what Ctrl-C sends), part-way through a run too long to finish.
    args = [sys.executable, "-m", "clients.rl.train", "--env", "Pendulum-v1", "--algo", "sac", "--reward-model", str(model_dir),
            "--music", str(music_dir), "--out", str(out), "--n-envs", "2", "--frame-size", "32",
            "--total-steps", "1000000", "--sac-learning-starts", "50", "--batch-size", "16", "--sac-buffer-size", "2000",
            "--net-arch", "16,16", "--checkpoint-every", "1000000", "--save-replay-buffer", "true"]
    # A suite started in the background (`make test &`) ignores SIGINT, and children inherit that:
    # give the trainer the disposition a terminal's Ctrl-C meets.
    process = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while not (out / "config.yaml").exists() and time.monotonic() < deadline:  # written just before learning starts
        time.sleep(0.2)
    time.sleep(3.0)
    process.send_signal(signal.SIGINT)
    printed, err = process.communicate(timeout=120)
    assert process.returncode == 130, err[-2000:]
    assert "interrupted at step" in printed and "--resume" in err
    saved = train.latest_checkpoint(out)
    steps = int(saved.stem.split("_")[1])
    assert steps > 50 and steps % 2 == 0  # a vector step of 2 envs at a time, well past the warm-up
    assert (out / "checkpoints" / f"model_replay_buffer_{steps}_steps.pkl").is_file()
    assert not (out / "model.zip").exists()
    assert train.main(["--resume", "--out", str(out), "--reward-model", str(model_dir), "--total-steps", str(steps + 20)]) == 0
    assert SAC.load(out / "model.zip").num_timesteps == steps + 20


@pytest.mark.robosuite
def test_ur5_trains_with_the_cpu_preset(model_dir, music_dir, tmp_path):
    out = tmp_path / "ur5-cpu"
    args = ["ur5", "--preset", "cpu", "--reward-model", str(model_dir), "--music", str(music_dir), "--out", str(out),
            "--n-envs", "2", "--frame-size", "32", "--total-steps", "128", "--ppo-n-steps", "32", "--batch-size", "32",
            "--net-arch", "16,16"]
    assert train.main(args) == 0
    model = PPO.load(out / "model.zip")
    assert model.num_timesteps == 128 and model.action_space.shape == (7,)
    saved = TrainConfig.load(out / "config.yaml")
    assert (saved.preset, saved.algo, saved.learning_rate, saved.vec_env) == ("cpu", "ppo", 3e-4, "dummy")


def test_hyperparams_reach_the_algorithm_and_the_saved_config(model_dir, music_dir, tmp_path, capsys):
    out = tmp_path / "hp"
    args = ["cartpole", "--reward-model", str(model_dir), "--music", str(music_dir), "--out", str(out), *SHORT_PPO,
            "--total-steps", "512", "--hyperparams", "ent_coef:0.05", "gae_lambda:0.9", "normalize_advantage:false"]
    assert train.main(args) == 0
    model = PPO.load(out / "model.zip")
    assert (model.ent_coef, model.gae_lambda, model.normalize_advantage) == (0.05, 0.9, False)
    assert TrainConfig.load(out / "config.yaml").hyperparams == {"ent_coef": 0.05, "gae_lambda": 0.9, "normalize_advantage": False}
    # YAML hyperparams and the command line's merge, the command line winning.
    (tmp_path / "run.yaml").write_text("hyperparams: {ent_coef: 0.1, vf_coef: 0.3}\n")
    config = _config("cartpole", "--config", str(tmp_path / "run.yaml"), "--hyperparams", "ent_coef:0.2")
    assert config.hyperparams == {"ent_coef": 0.2, "vf_coef": 0.3}
    assert train.main([*args[:5], "--out", str(tmp_path / "bad"), *SHORT_PPO, "--hyperparams", "no_such_argument:1"]) == 2
    assert "PPO does not take them" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train.build_parser().parse_args(["cartpole", "--hyperparams", "ent_coef=0.01"])
    assert "NAME:VALUE" in capsys.readouterr().err


def test_ppo_updates_on_the_update_threads_and_collects_rollouts_on_the_torch_threads(monkeypatch):
    seen = {"rollout": set(), "update": set()}

    class Rollout(BaseCallback):
        def _on_step(self):
            seen["rollout"].add(torch.get_num_threads())
            return True

    model = PPO("MlpPolicy", "CartPole-v1", n_steps=32, batch_size=32, n_epochs=1, seed=0)
    learn_update = model.train

    def update():
        seen["update"].add(torch.get_num_threads())
        learn_update()

    model.train = update
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(3)
        model.learn(96, callback=[train.UpdateThreads(rollout=1, update=2), Rollout()])
        assert seen == {"rollout": {1}, "update": {2}}
        assert torch.get_num_threads() == 1  # back to the rollout's after the last update
    finally:
        torch.set_num_threads(before)
    assert train.update_threads(TrainConfig(env="cartpole", update_threads=3)) == 3
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert train.update_threads(TrainConfig(env="cartpole")) == len(os.sched_getaffinity(0))
    monkeypatch.setenv("OMP_NUM_THREADS", "5")  # as Ray sets it for a task with 5 CPUs
    assert train.update_threads(TrainConfig(env="cartpole")) == 5
