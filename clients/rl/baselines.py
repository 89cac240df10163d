"""Baseline dancers of the paper's Table 1, as SB3-like policies that `clients.rl.rollouts.perform` can drive.

- `BPMPolicy`: "BPM-based control" (paper §4.3.1): a constant command, re-drawn at random on every
  quarter-note beat of the music. On the UR5e the command is a joint-position delta per step at
  60 Hz, i.e. a joint-velocity command.
- `RandomPolicy`: a fresh random action every step (a reference row, not in the paper).

Neither looks at the music embedding in its observation: they keep the music clock themselves.
`perform` asks for one action per music frame, in order, from frame 0; so the clock is the number
of `predict` calls since the last reset (``episode_start`` or `MusicClock.reset`). A dance that is
restarted mid-song (CartPole leaving the view) keeps the song's clock, since the music goes on.
"""

from __future__ import annotations

import zlib

import gymnasium as gym
import numpy as np


class MusicClock:
    """Counts the music frames a policy has acted on: frame ``k`` is the ``k``-th `tick` since `reset`."""

    def __init__(self) -> None:
        self.frame = 0

    def reset(self) -> None:
        self.frame = 0

    def tick(self) -> int:
        """The frame this call acts on; the next call acts on the one after."""
        frame = self.frame
        self.frame += 1
        return frame


def song_starts(episode_start: np.ndarray | None) -> bool:
    """Whether SB3's ``episode_start`` flags (``(N,)`` or None) say the song starts again."""
    return episode_start is not None and bool(np.any(episode_start))


def _batch_size(observation: np.ndarray) -> int:
    """Envs in a batched ``(N, ...)`` observation; a single ``(D,)`` observation counts as one."""
    observation = np.asarray(observation)
    return 1 if observation.ndim <= 1 else len(observation)


class BPMPolicy:
    """Holds one random action and re-draws it on each beat frame: ``predict`` returns ``(N, *action_shape)``.

    ``beats`` ``(B,)`` are music frame indices (e.g. `dance.music.MusicFeatures.beats`, the
    quarter-note beats of the track). The first action is drawn at frame 0, the next on each beat
    frame; between beats the action stays the same. Actions are drawn uniformly from
    ``action_space`` (a bounded Box, or Discrete), all envs of a batch sharing the song's clock and
    the same command.
    """

    def __init__(self, action_space: gym.Space, beats: np.ndarray, seed: int = 0):
        if isinstance(action_space, gym.spaces.Box) and not action_space.is_bounded():
            raise ValueError(f"BPM control draws commands uniformly and needs a bounded action space, got {action_space}")
        self.action_space = action_space
        self.beats = {int(b) for b in np.asarray(beats).reshape(-1)}
        self.clock = MusicClock()
        self._seed = seed
        self._rng = np.random.default_rng(seed)
        self._command: np.ndarray | None = None

    def reset(self) -> None:
        """Start the song again, with the same sequence of commands."""
        self.clock.reset()
        self._rng = np.random.default_rng(self._seed)
        self._command = None

    def predict(
        self,
        observation: np.ndarray,
        state: tuple | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, None]:
        """The current command for each of the ``N`` observations; ``deterministic`` does not apply (the
        commands are random by design, reproducible through ``seed``)."""
        if song_starts(episode_start):
            self.reset()
        frame = self.clock.tick()
        if self._command is None or frame in self.beats:
            self._command = np.asarray(_uniform_action(self.action_space, self._rng))
        return np.stack([self._command] * _batch_size(observation)), None


class RandomPolicy:
    """A new uniform random action every step: ``predict`` returns ``(N, *action_shape)``."""

    def __init__(self, action_space: gym.Space, seed: int = 0):
        if isinstance(action_space, gym.spaces.Box) and not action_space.is_bounded():
            raise ValueError(f"a random policy draws uniformly and needs a bounded action space, got {action_space}")
        self.action_space = action_space
        self._rng = np.random.default_rng(seed)

    def predict(
        self,
        observation: np.ndarray,
        state: tuple | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, None]:
        """Independent draws for each of the ``N`` observations."""
        return np.stack([np.asarray(_uniform_action(self.action_space, self._rng)) for _ in range(_batch_size(observation))]), None


def song_seed(seed: int, song: str) -> int:
    """A `RandomPolicy` seed of its own for each ``song`` of a run seeded ``seed``: with one seed for
    all songs, every song would get the same dance."""
    return zlib.crc32(f"{seed}:{song}".encode())


def _uniform_action(space: gym.Space, rng: np.random.Generator) -> np.ndarray | int:
    # Drawn from our own generator rather than space.sample(), so a seed gives the same dance
    # whatever else has used the space's generator.
    if isinstance(space, gym.spaces.Box):
        return rng.uniform(space.low, space.high).astype(space.dtype)
    if isinstance(space, gym.spaces.Discrete):
        return int(space.start + rng.integers(space.n))
    raise ValueError(f"baseline policies support Box and Discrete action spaces, got {space}")
