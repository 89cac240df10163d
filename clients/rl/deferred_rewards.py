"""Rewards scored on a thread while the policy and the simulators make the next step.

PPO needs a rollout's rewards only when the rollout ends (to compute returns and advantages), so a
step's reward need not hold up the next one: `DanceRewardVecEnv` with ``overlap=True`` hands each
step's scoring (DIS flow and the encoders in this process, or the request to the reward service)
to one worker thread, answers the step with zero rewards, and `DeferredRewardRolloutBuffer` adds
the scored rewards to its own before computing returns. The flow, ONNX and HTTP work release the
GIL, so on two cores the scoring of step t runs beside the policy's forward pass and the
simulators of step t+1. At most one step is scored ahead: the next step waits for it, so frames
never pile up and a scoring error surfaces one step late, not a rollout late.

Everything PPO does with a step's reward at step time is additive, so adding the scored reward
later gives the buffer PPO would have had: the timeout bootstrap (``reward += gamma * V(terminal
state)``) lands on the placeholder zero. What reads rewards at step time instead reads them when
they are scored: the episode returns (``info["episode"]``, here instead of `VecMonitor`, filled in
when the episode's last step is scored, before SB3 logs them at the rollout's end) and
``info["dance"]`` (an empty dict at step time, filled in on this thread, the main one).

Off-policy learners (SAC) learn from each transition as it is stored, so they always wait.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm


@dataclass
class _Step:
    """A step handed to the worker: its scoring, and what turns the similarity into the step's
    rewards and infos once it is scored."""

    similarity: Future[np.ndarray]
    reward_scale: np.ndarray
    penalty: np.ndarray
    dones: np.ndarray
    dance_infos: list[dict[str, float]]
    episodes: list[dict[str, float] | None]


class DeferredRewards:
    """The steps of ``n_envs`` envs whose rewards are being scored on one worker thread, in step order.

    `submit` hands a step's scoring to the worker (after the previous step's is done) and returns
    its placeholder rewards; `collect` returns every step's rewards since the last `collect` or
    `discard`, ``(steps, n_envs)`` float32, in the order the steps were submitted.
    """

    def __init__(self, n_envs: int, reward: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]) -> None:
        """``reward(similarity, reward_scale, penalty)`` → rewards ``(n_envs,)`` (`dance_reward`)."""
        self.n_envs = n_envs
        self._reward = reward
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dance-reward")
        self._scoring: _Step | None = None
        self._scored: list[np.ndarray] = []
        self._returns = np.zeros(n_envs, dtype=np.float32)  # VecMonitor's sums, to the bit
        self._lengths = np.zeros(n_envs, dtype=np.int64)
        self._start = time.monotonic()

    def submit(self, score: Callable[[], np.ndarray], reward_scale: np.ndarray, penalty: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]) -> np.ndarray:
        """Scores a step on the worker: ``score()`` → its similarities ``(n_envs,)``. Gives each
        info an empty ``dance`` dict and each finished episode's info its ``episode`` (``r`` NaN
        until scored), and returns zero rewards ``(n_envs,)`` float32 for PPO to store."""
        self.wait()
        self._lengths += 1
        episodes: list[dict[str, float] | None] = [None] * self.n_envs
        for i in np.flatnonzero(dones):
            episodes[i] = infos[i]["episode"] = {"r": float("nan"), "l": int(self._lengths[i]), "t": round(time.monotonic() - self._start, 6)}
            self._lengths[i] = 0
        dance_infos = [info.setdefault("dance", {}) for info in infos]
        self._scoring = _Step(self._worker.submit(score), np.asarray(reward_scale), np.asarray(penalty), np.asarray(dones, dtype=bool), dance_infos, episodes)
        return np.zeros(self.n_envs, dtype=np.float32)

    def wait(self) -> None:
        """Waits for the step being scored and books its rewards (re-raising its scoring error)."""
        step, self._scoring = self._scoring, None
        if step is None:
            return
        similarity = np.asarray(step.similarity.result(), dtype=np.float64)
        rewards = self._reward(similarity, step.reward_scale, step.penalty)
        for i, dance in enumerate(step.dance_infos):
            dance.update(similarity=float(similarity[i]), penalty=float(step.penalty[i]), reward_scale=float(step.reward_scale[i]))
        self._returns += rewards
        for i in np.flatnonzero(step.dones):
            step.episodes[i]["r"] = round(float(self._returns[i]), 6)
            self._returns[i] = 0.0
        self._scored.append(rewards)

    def collect(self) -> np.ndarray:
        """The rewards of every step submitted since the last `collect` or `discard`: ``(steps, n_envs)`` float32."""
        self.wait()
        scored, self._scored = self._scored, []
        return np.stack(scored) if scored else np.zeros((0, self.n_envs), dtype=np.float32)

    def discard(self) -> None:
        """Forgets the steps not collected (a rollout that was cut short); episode bookkeeping goes on."""
        self.collect()

    def close(self) -> None:
        """Stops the worker without waiting for a step still being scored: once the envs close its
        reward is not needed, and a request retrying against a service that is down must not hold
        up Ctrl-C for its whole retry deadline."""
        self._scoring = None
        self._worker.shutdown(wait=False, cancel_futures=True)


class DeferredRewardRolloutBuffer(RolloutBuffer):
    """SB3's rollout buffer, whose rewards at step time are placeholders: before returns and
    advantages are computed it adds the rewards ``rewards_source`` scored for the rollout's steps.
    Without a source it is SB3's buffer."""

    rewards_source: DeferredRewards | None = None

    def reset(self) -> None:
        super().reset()
        if self.rewards_source is not None:
            self.rewards_source.discard()

    def compute_returns_and_advantage(self, last_values: Any, dones: np.ndarray) -> None:
        if self.rewards_source is not None:
            scored = self.rewards_source.collect()
            if len(scored) != self.pos:
                raise RuntimeError(f"{len(scored)} steps were scored for a rollout of {self.pos}: the env was stepped outside the rollout")
            self.rewards[: self.pos] += scored
        super().compute_returns_and_advantage(last_values, dones)


def use_deferred_rewards(model: BaseAlgorithm, rewards: DeferredRewards) -> None:
    """Gives an on-policy ``model`` a rollout buffer that takes its rewards from ``rewards``.
    The model's own ``rollout_buffer_class`` is left as it was, so its saved zip loads anywhere.
    ValueError for an off-policy model, which would learn from the placeholders."""
    if not isinstance(model, OnPolicyAlgorithm):
        raise ValueError(f"{type(model).__name__} learns from each step as it is stored: rewards cannot be scored later")
    buffer = model.rollout_buffer
    deferred = DeferredRewardRolloutBuffer(
        buffer.buffer_size, buffer.observation_space, buffer.action_space, device=buffer.device,
        gae_lambda=buffer.gae_lambda, gamma=buffer.gamma, n_envs=buffer.n_envs,
    )
    deferred.rewards_source = rewards
    model.rollout_buffer = deferred
