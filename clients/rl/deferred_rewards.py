"""Rewards scored on threads while the policy and the simulators make the next step.

PPO needs a rollout's rewards only when the rollout ends (to compute returns and advantages), so a
step's reward need not hold up the next one: `DanceRewardVecEnv` with ``overlap=True`` hands each
step's scoring (DIS flow and the encoders in this process, or the request to the reward service)
to worker threads, answers the step with zero rewards, and `DeferredRewardRolloutBuffer` adds
the scored rewards to its own before computing returns. The flow, ONNX and HTTP work release the
GIL, so on two cores the scoring of step t runs beside the policy's forward pass and the
simulators of step t+1.

A scoring may come in stages (the frames' flow, then the reward of the flows), each on its own
worker thread, so that the flow of step t+1 runs beside the encoders of step t: one step in each
stage, no more. The next step waits for a free stage, so frames never pile up, and a scoring error
surfaces as many steps late as there are stages (one or two), not a rollout late.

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
from collections import deque
from collections.abc import Callable, Sequence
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
    """The steps of ``n_envs`` envs whose rewards are being scored on worker threads, in step order.

    `submit` hands a step's scoring to the workers and returns its placeholder rewards; `collect`
    returns every step's rewards since the last `collect` or `discard`, ``(steps, n_envs)``
    float32, in the order the steps were submitted.
    """

    def __init__(self, n_envs: int, reward: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]) -> None:
        """``reward(similarity, reward_scale, penalty)`` → rewards ``(n_envs,)`` (`dance_reward`)."""
        self.n_envs = n_envs
        self._reward = reward
        self._workers: list[ThreadPoolExecutor] = []  # one per stage, each running one step at a time
        self._scoring: deque[_Step] = deque()
        self._scored: list[np.ndarray] = []
        self._returns = np.zeros(n_envs, dtype=np.float32)  # VecMonitor's sums, to the bit
        self._lengths = np.zeros(n_envs, dtype=np.int64)
        self._start = time.monotonic()

    def submit(self, score: Callable[[], np.ndarray] | Sequence[Callable[..., Any]], reward_scale: np.ndarray, penalty: np.ndarray,
               dones: np.ndarray, infos: list[dict[str, Any]]) -> np.ndarray:
        """Scores a step on the workers: ``score()`` → its similarities ``(n_envs,)``, or stages
        ``(first, *rest)`` whose ``rest[-1](...(rest[0](first())))`` is, each on its own worker, so
        that as many steps as stages are scored at once. Waits while that many are. Gives
        each info an empty ``dance`` dict and each finished episode's info its ``episode`` (``r``
        NaN until scored), and returns zero rewards ``(n_envs,)`` float32 for PPO to store."""
        stages = (score,) if callable(score) else tuple(score)
        while len(self._scoring) >= len(stages):
            self._book(self._scoring.popleft())
        self._lengths += 1
        episodes: list[dict[str, float] | None] = [None] * self.n_envs
        for i in np.flatnonzero(dones):
            episodes[i] = infos[i]["episode"] = {"r": float("nan"), "l": int(self._lengths[i]), "t": round(time.monotonic() - self._start, 6)}
            self._lengths[i] = 0
        dance_infos = [info.setdefault("dance", {}) for info in infos]
        self._scoring.append(_Step(self._run(stages), np.asarray(reward_scale), np.asarray(penalty), np.asarray(dones, dtype=bool), dance_infos, episodes))
        return np.zeros(self.n_envs, dtype=np.float32)

    def _run(self, stages: tuple[Callable[..., Any], ...]) -> Future[np.ndarray]:
        """The future of the last stage. Stage k's task waits on the worker of stage k for the same
        step's stage k - 1: each worker takes the steps in order, so what it waits for is the
        next thing it would do anyway, and no worker waits for a later stage."""
        while len(self._workers) < len(stages):
            name = "dance-reward" if not self._workers else f"dance-reward-stage{len(self._workers) + 1}"
            self._workers.append(ThreadPoolExecutor(max_workers=1, thread_name_prefix=name))
        future = self._workers[0].submit(stages[0])
        for worker, stage in zip(self._workers[1:], stages[1:]):
            future = worker.submit(lambda stage=stage, previous=future: stage(previous.result()))
        return future

    def wait(self) -> None:
        """Waits for every step being scored and books its rewards (re-raising a scoring error)."""
        while self._scoring:
            self._book(self._scoring.popleft())

    def _book(self, step: _Step) -> None:
        """Waits for ``step``'s scoring and books its rewards, infos and finished episodes."""
        similarity = np.asarray(step.similarity.result(), dtype=np.float64)
        rewards = self._reward(similarity, step.reward_scale, step.penalty)
        for i, dance in enumerate(step.dance_infos):
            dance.update(similarity=float(similarity[i]), penalty=float(step.penalty[i]), reward_scale=float(step.reward_scale[i]))
        self._returns += rewards
        for i in np.flatnonzero(step.dones):
            step.episodes[i]["r"] = self._returns[i]  # a float32 scalar as VecMonitor books it: their logged means agree to the bit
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
        """Stops the workers without waiting for a step still being scored: once the envs close its
        reward is not needed, and a request retrying against a service that is down must not hold
        up Ctrl-C for its whole retry deadline."""
        self._scoring.clear()
        for worker in self._workers:
            worker.shutdown(wait=False, cancel_futures=True)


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
