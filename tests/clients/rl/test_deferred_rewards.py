"""Rewards scored on a worker thread (``overlap_reward``): the same training as waiting for them,
a step that returns before its reward is scored, and errors that surface a step late."""

import threading

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.vec_env import DummyVecEnv
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import clients.rl.envs as envs
from clients.rl import train
from clients.rl.deferred_rewards import DeferredRewardRolloutBuffer, DeferredRewards, use_deferred_rewards
from clients.rl.local_reward import LocalRewardModel
from clients.rl.music_library import MusicLibrary, audio_files
from clients.rl.reward_wrapper import DanceRewardVecEnv, dance_reward
from flowdance_client import ServiceError

FRAME = 32
N_ENVS = 2
# The in-process model scores in two stages, DIS and then the encoders: reward() runs on the second worker.
REWARD_STAGE = "dance-reward-stage2_0"


def scalars(folder, tag):
    values = []
    for events in sorted(folder.rglob("events.out.tfevents.*")):
        accumulator = EventAccumulator(str(events))
        accumulator.Reload()
        if tag in accumulator.Tags()["scalars"]:
            values += [(event.step, event.value) for event in accumulator.Scalars(tag)]
    return values


def test_overlapped_rewards_train_the_very_policy_that_waiting_for_them_trains(model_dir, music_dir, tmp_path):
    # Episodes of 40 steps end by truncation inside each rollout, so PPO's timeout bootstrap
    # (reward += gamma * V(terminal)) lands on the placeholders, and the episode returns are booked late.
    common = ["cartpole", "--reward-model", str(model_dir), "--music", str(music_dir), "--n-envs", str(N_ENVS), "--vec-env", "dummy",
              "--frame-size", str(FRAME), "--ppo-n-steps", "64", "--batch-size", "64", "--ppo-n-epochs", "2", "--net-arch", "16,16",
              "--max-episode-steps", "40", "--total-steps", "384", "--checkpoint-every", "100000", "--seed", "3"]
    runs = {}
    for overlap in ("true", "false"):
        out = tmp_path / f"overlap-{overlap}"
        assert train.main([*common, "--out", str(out), "--overlap-reward", overlap]) == 0
        runs[overlap] = out
    waited, overlapped = (PPO.load(runs[key] / "model.zip") for key in ("false", "true"))
    for (name, a), (_, b) in zip(waited.policy.state_dict().items(), overlapped.policy.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    assert waited._n_updates == overlapped._n_updates == 2 * 3  # 2 epochs of each of 3 rollouts: it learnt
    for tag in ("rollout/ep_rew_mean", "rollout/ep_len_mean", "dance/similarity", "dance/penalty"):
        expected = scalars(runs["false"] / "tb", tag)
        assert expected and scalars(runs["true"] / "tb", tag) == expected, tag
    assert [value for _, value in scalars(runs["true"] / "tb", "rollout/ep_len_mean")] == [40.0] * 3


class GatedScorer(LocalRewardModel):
    """The real in-process reward model, whose scoring waits for a gate: a real model cannot be
    paused, and the test must hold a step's scoring open to see that the step did not wait for it."""

    def __init__(self, model_dir):
        super().__init__(model_dir)
        self.gate = threading.Event()
        self.entered = threading.Event()
        self.threads: list[str] = []

    def reward(self, **kwargs):
        self.threads.append(threading.current_thread().name)
        self.entered.set()
        assert self.gate.wait(timeout=60)
        return super().reward(**kwargs)


def make_venv(library, seed=5):
    tracks = library.episodes()
    venv = DummyVecEnv([lambda: envs.make_dance_env("cartpole", tracks=tracks, frame_size=FRAME, max_steps=3)] * N_ENVS)
    venv.seed(seed)
    return venv


def test_a_step_returns_before_its_reward_is_scored_and_the_rewards_match_waiting_ones(model_dir, music_dir):
    scorer = GatedScorer(model_dir)
    library = MusicLibrary.register(scorer, audio_files(music_dir), progress=False)
    actions = [np.array([0, 1]), np.array([1, 1]), np.array([1, 0]), np.array([0, 0])]

    waiting = DanceRewardVecEnv(make_venv(library), scorer, library)
    scorer.gate.set()
    waiting.reset()
    expected = [waiting.step(a) for a in actions]
    waiting.close()

    scorer.gate.clear()
    scorer.entered.clear()  # the waiting run entered it too
    scorer.threads.clear()
    overlapped = DanceRewardVecEnv(make_venv(library), scorer, library, overlap=True)
    overlapped.reset()
    obs, rewards, dones, infos = overlapped.step(actions[0])
    # Step 0 is back while its scoring waits at the gate, on the worker thread.
    assert np.array_equal(rewards, np.zeros(N_ENVS, dtype=np.float32)) and infos[0]["dance"] == {}
    assert scorer.entered.wait(timeout=60) and scorer.threads == [REWARD_STAGE]
    np.testing.assert_array_equal(obs, expected[0][0])
    scorer.gate.set()
    got = [(obs, rewards, dones, infos)] + [overlapped.step(a) for a in actions[1:]]
    scored = overlapped.deferred.collect()
    assert scored.shape == (len(actions), N_ENVS) and scored.dtype == np.float32
    for (obs, _, dones, infos), (e_obs, e_rewards, e_dones, e_infos), row in zip(got, expected, scored, strict=True):
        np.testing.assert_array_equal(obs, e_obs)
        np.testing.assert_array_equal(dones, e_dones)
        np.testing.assert_array_equal(row, e_rewards)
        assert [i["dance"] for i in infos] == [i["dance"] for i in e_infos]
    # Episodes of 3 steps: the 3rd step ended both, with the return of their 3 scored rewards.
    assert all(got[2][2]) and not any(got[1][2])
    for i in range(N_ENVS):
        episode = got[2][3][i]["episode"]
        assert episode["l"] == 3 and episode["r"] == pytest.approx(float(scored[:3, i].sum()), abs=1e-5)
    assert overlapped.deferred.collect().shape == (0, N_ENVS)  # nothing twice
    assert all(name == REWARD_STAGE for name in scorer.threads)
    overlapped.close()


def test_a_scoring_error_surfaces_as_many_steps_late_as_the_scoring_has_stages(model_dir, music_dir):
    # The songs are registered with one model and scored by another, which does not know them:
    # the service's own 404 "unknown track", raised on the second stage's worker (the encoders,
    # after the flow on the first). Two steps are scored at once; the third waits for the first.
    library = MusicLibrary.register(LocalRewardModel(model_dir), audio_files(music_dir), progress=False)
    venv = DanceRewardVecEnv(make_venv(library), LocalRewardModel(model_dir), library, overlap=True)
    venv.reset()
    venv.step(np.array([0, 1]))
    venv.step(np.array([1, 1]))
    with pytest.raises(ServiceError, match="unknown track"):
        venv.step(np.array([0, 1]))
    venv.close()


def test_a_step_in_stages_has_its_first_stage_run_beside_the_second_of_the_step_before():
    rewards = DeferredRewards(1, dance_reward)
    second_flow_ran = threading.Event()
    log = []

    def flow(step):
        def run():
            log.append(("flow", step, threading.current_thread().name))
            if step == 1:
                second_flow_ran.set()
            return np.array([step / 10])
        return run

    def encode(step):
        def run(similarity):
            # Step 1's flow must run while step 0 is still in its second stage: one worker for both
            # stages would wait here for ever (30 s, then fail).
            assert step != 0 or second_flow_ran.wait(timeout=30)
            log.append(("encode", step, threading.current_thread().name))
            return similarity
        return run

    for step in range(3):
        rewards.submit((flow(step), encode(step)), np.array([1.0]), np.array([0.0]), np.array([False]), [{}])
    # Rewards (s + 1) / 2 of each step's similarity, in step order.
    np.testing.assert_allclose(rewards.collect()[:, 0], [0.5, 0.55, 0.6], rtol=1e-6)
    assert {(stage, name) for stage, _, name in log} == {("flow", "dance-reward_0"), ("encode", REWARD_STAGE)}
    assert [step for stage, step, _ in log if stage == "encode"] == [0, 1, 2]
    # Two steps at once, no more: step 2 was handed over only once step 0 was scored.
    assert log.index(("encode", 0, REWARD_STAGE)) < log.index(("flow", 2, "dance-reward_0"))
    rewards.close()


def test_the_buffer_adds_the_scored_rewards_and_refuses_a_rollout_they_do_not_fit():
    rewards = DeferredRewards(1, dance_reward)
    model = PPO("MlpPolicy", "CartPole-v1", n_steps=4, batch_size=4, seed=0)
    use_deferred_rewards(model, rewards)
    buffer = model.rollout_buffer
    assert isinstance(buffer, DeferredRewardRolloutBuffer) and buffer.rewards_source is rewards and buffer.buffer_size == 4
    assert model.rollout_buffer_class is not DeferredRewardRolloutBuffer  # saved zips load without this module
    obs = np.zeros((1, 4), dtype=np.float32)
    for step, similarity in enumerate((0.0, 1.0, -1.0)):
        placeholder = rewards.submit(lambda s=similarity: np.array([s]), np.array([2.0]), np.array([0.5]), np.array([False]), [{}])
        placeholder[0] += 0.25 * step  # what PPO's timeout bootstrap adds at step time
        buffer.add(obs, np.zeros((1, 1)), placeholder, np.array([False]), torch.zeros(1), torch.zeros(1))
    buffer.compute_returns_and_advantage(torch.zeros(1), np.array([False]))
    # 2 * (s + 1) / 2 + 0.5 for s = 0, 1, -1, plus each step's bootstrap.
    np.testing.assert_allclose(buffer.rewards[:3, 0], [1.5, 2.5 + 0.25, 0.5 + 0.5])
    buffer.reset()
    rewards.submit(lambda: np.array([0.0]), np.array([1.0]), np.array([0.0]), np.array([False]), [{}])
    buffer.add(obs, np.zeros((1, 1)), np.zeros(1), np.array([False]), torch.zeros(1), torch.zeros(1))
    rewards.submit(lambda: np.array([0.0]), np.array([1.0]), np.array([0.0]), np.array([False]), [{}])  # a step the buffer never got
    with pytest.raises(RuntimeError, match="2 steps were scored for a rollout of 1"):
        buffer.compute_returns_and_advantage(torch.zeros(1), np.array([False]))
    rewards.close()
    with pytest.raises(ValueError, match="SAC learns from each step"):
        use_deferred_rewards(SAC("MlpPolicy", "Pendulum-v1", buffer_size=10, seed=0), DeferredRewards(1, dance_reward))


def test_closing_does_not_wait_for_a_step_still_being_scored(model_dir, music_dir):
    # As when Ctrl-C stops a run whose reward request is retrying against a service that is down.
    scorer = GatedScorer(model_dir)
    library = MusicLibrary.register(scorer, audio_files(music_dir), progress=False)
    venv = DanceRewardVecEnv(make_venv(library), scorer, library, overlap=True)
    venv.reset()
    venv.step(np.array([0, 1]))
    assert scorer.entered.wait(timeout=60)
    venv.close()  # returns with the scoring still held at the gate
    assert not scorer.gate.is_set()
    scorer.gate.set()
