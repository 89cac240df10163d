"""Dancing agents as gymnasium envs: ``flowdance/CartPole-v0``, ``flowdance/UR5e-v0``, or any env id.

Every dancer renders its frame inside `step` (``info["frame"]``), reports ``penalty`` and
``reward_scale`` for the VecEnv wrapper, and (through `MusicEpisodes`) the ``track_id`` and
``music_frame`` its observation is at.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping, Sequence
from typing import Any

# triton, which torch imports lazily (e.g. when SB3 builds its optimizers), segfaults when its
# native libraries load after those of software EGL (MuJoCo rendering; both bring LLVM). Load it
# before any env can render.
with contextlib.suppress(ImportError):
    import triton  # noqa: F401

import gymnasium as gym

from clients.rl.envs.frames import DEFAULT_FRAME_SIZE, FramesInInfo
from clients.rl.envs.music_episodes import MAX_EPISODE_STEPS, MusicEpisodes

CARTPOLE_ID = "flowdance/CartPole-v0"
UR5E_ID = "flowdance/UR5e-v0"
SHORT_NAMES = {"cartpole": CARTPOLE_ID, "ur5": UR5E_ID, "ur5e": UR5E_ID}
"""The agent names the command line takes, as in ``python -m clients.rl.train cartpole``."""

gym.register(CARTPOLE_ID, entry_point="clients.rl.envs.cartpole:DancingCartPoleEnv", max_episode_steps=MAX_EPISODE_STEPS)
gym.register(UR5E_ID, entry_point="clients.rl.envs.ur5e:DancingUR5eEnv", max_episode_steps=MAX_EPISODE_STEPS)


def resolve_env_id(name: str) -> str:
    """``cartpole`` / ``ur5`` → the registered flowdance id; any other name is taken as a gymnasium id."""
    return SHORT_NAMES.get(name.lower(), name)


def make_dance_env(
    env_id: str,
    *,
    tracks: Sequence[tuple[str, int]] | None = None,
    frame_size: int | tuple[int, int] = DEFAULT_FRAME_SIZE,
    max_steps: int = MAX_EPISODE_STEPS,
    env_options: Mapping[str, Any] | None = None,
) -> gym.Env:
    """Make ``env_id`` (a flowdance id, a short name, or any gymnasium id that renders ``rgb_array``)
    as a dancer to ``tracks`` (``(track_id, frames)`` pairs), episodes of at most ``max_steps``.

    ``env_options`` go to a flowdance env's constructor (e.g. ``{"renderer": "mujoco"}`` for the
    UR5e's photoreal frames). Raises ``gymnasium.error.Error`` for an unknown id and ``ValueError`` for an env that cannot
    render frames.
    """
    env_id = resolve_env_id(env_id)
    if env_id in (CARTPOLE_ID, UR5E_ID):
        env = gym.make(env_id, frame_size=frame_size, max_episode_steps=max_steps, **(env_options or {}))
    else:
        env = FramesInInfo(gym.make(env_id, render_mode="rgb_array", max_episode_steps=max_steps), frame_size)
    return MusicEpisodes(env, tracks, max_steps)
