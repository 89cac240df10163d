"""One song per episode: a random track and a random start frame, one music frame per env step.

Paper §4.1: "each episode: a random track and a random start time"; episodes last at most 1,000
steps and are truncated when the track ends. The env only keeps the clock; the music embedding
h^m is looked up in the main process by the VecEnv wrapper from ``info["track_id"]`` and
``info["music_frame"]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym

MAX_EPISODE_STEPS = 1000


class MusicEpisodes(gym.Wrapper):
    """Picks the episode's track and start frame on reset and advances one frame per step.

    ``tracks``: ``(track_id, frames)`` pairs as registered with the reward service; without
    tracks the clock runs on frame numbers alone (``track_id`` None) and only ``max_steps``
    truncates. ``reset(options={"track_id": id, "start": frame})`` pins the song and start, e.g. to
    perform a whole song. The start is drawn from ``[0, frames - 1 - max_steps]`` when the track
    is long enough, so that episodes are not cut short by the end of the song.

    Adds ``info["track_id"]`` and ``info["music_frame"]`` (the frame the observation is at).
    """

    def __init__(self, env: gym.Env, tracks: Sequence[tuple[str, int]] | None = None, max_steps: int = MAX_EPISODE_STEPS):
        super().__init__(env)
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        self.tracks = {str(track_id): int(frames) for track_id, frames in (tracks or [])}
        short = [track_id for track_id, frames in self.tracks.items() if frames < 2]
        if short:
            raise ValueError(f"tracks need at least 2 frames: {short}")
        self.max_steps = max_steps
        self._track_id: str | None = None
        self._frame = 0
        self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        options = dict(options or {})
        track_id, start = options.pop("track_id", None), options.pop("start", None)
        obs, info = self.env.reset(seed=seed, options=options or None)
        rng = self.env.unwrapped.np_random
        if track_id is None and self.tracks:
            track_id = list(self.tracks)[int(rng.integers(len(self.tracks)))]
        if track_id is not None and track_id not in self.tracks:
            raise ValueError(f"unknown track {track_id!r}; known: {sorted(self.tracks)}")
        if start is None:
            latest = max(0, self.tracks[track_id] - 1 - self.max_steps) if track_id is not None else 0
            start = int(rng.integers(latest + 1))
        elif start < 0 or (track_id is not None and start > self.tracks[track_id] - 2):
            raise ValueError(f"start frame {start} leaves no step on track {track_id!r}")
        self._track_id, self._frame, self._steps = track_id, int(start), 0
        return obs, self._info(info)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._frame += 1
        self._steps += 1
        song_over = self._track_id is not None and self._frame >= self.tracks[self._track_id] - 1
        truncated = bool(truncated or song_over or self._steps >= self.max_steps)
        return obs, reward, terminated, truncated, self._info(info)

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        return dict(info, track_id=self._track_id, music_frame=self._frame)
