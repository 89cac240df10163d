"""Any gymnasium env that renders ``rgb_array`` frames, turned into a dancer.

The frame is rendered inside `step` (and `reset`) and handed over in ``info["frame"]``: a VecEnv
resets a finished env before the wrapper sees it, so rendering afterwards would lose the terminal
frame (docs/internals.md, pitfalls).
"""

from __future__ import annotations

import functools
from typing import Any

import cv2
import gymnasium as gym
import numpy as np

DEFAULT_FRAME_SIZE = 64
"""Side of the square frames sent to the reward model; the model resizes flows anyway."""


@functools.lru_cache(maxsize=8)
def backdrop(height: int, width: int) -> np.ndarray:
    """The still scene behind a drawn agent, ``(height, width, 3)`` uint8: light grey with a fixed blotchy
    texture. Optical flow needs texture to pin a still background at zero: on a flat white frame
    DIS spreads the agent's motion over the whole image, which looks like a moving camera."""
    noise = np.random.default_rng(0).normal(0.0, 1.0, (height, width)).astype(np.float32)
    noise = cv2.GaussianBlur(noise, (0, 0), max(1.0, width / 48))
    grey = 215.0 + 14.0 * noise / max(float(noise.std()), 1e-6)
    frame = np.repeat(np.clip(grey, 150, 255)[..., None], 3, axis=2).astype(np.uint8)
    frame.flags.writeable = False
    return frame


def resize_frame(frame: np.ndarray, height: int, width: int) -> np.ndarray:
    """``(h, w, 3)`` uint8 RGB → ``(height, width, 3)`` uint8, area-averaged when shrinking."""
    frame = np.ascontiguousarray(frame[..., :3], dtype=np.uint8)
    if frame.shape[:2] == (height, width):
        return frame
    return cv2.resize(frame, (width, height), interpolation=cv2.INTER_AREA)


def joint_speed(env: gym.Env) -> float | None:
    """Norm of the joint velocities of a MuJoCo-based env, or None when it has none."""
    data = getattr(env.unwrapped, "data", None)
    qvel = getattr(data, "qvel", None)
    return None if qvel is None else float(np.linalg.norm(qvel))


class FramesInInfo(gym.Wrapper):
    """Adds ``info["frame"]`` ``(H, W, 3)`` uint8 (and ``info["speed"]`` where the env has joints).

    The wrapped env must have been made with ``render_mode="rgb_array"``. Observations, actions,
    rewards and terminations pass through; the dancing reward replaces the env's reward later, in
    the VecEnv wrapper, which reads ``penalty`` 0 and ``reward_scale`` 1 from here.
    """

    def __init__(self, env: gym.Env, frame_size: int | tuple[int, int] = DEFAULT_FRAME_SIZE):
        super().__init__(env)
        if env.render_mode != "rgb_array":
            raise ValueError(f"{env.spec.id if env.spec else env}: needs render_mode='rgb_array', got {env.render_mode!r}")
        self.frame_height, self.frame_width = (frame_size, frame_size) if isinstance(frame_size, int) else frame_size

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        return obs, self._with_frame(info)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, _, terminated, truncated, info = self.env.step(action)
        return obs, 0.0, terminated, truncated, self._with_frame(info)

    def _with_frame(self, info: dict[str, Any]) -> dict[str, Any]:
        frame = self.env.render()
        if frame is None:
            raise RuntimeError("the wrapped env rendered no frame")
        info = dict(info, frame=resize_frame(np.asarray(frame), self.frame_height, self.frame_width))
        info.setdefault("penalty", 0.0)
        info.setdefault("reward_scale", 1.0)
        speed = joint_speed(self.env)
        if speed is not None:
            info["speed"] = speed
        return info
