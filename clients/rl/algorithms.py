"""The stable-baselines3 algorithms a dance is trained with, and which one a run uses."""

from __future__ import annotations

import gymnasium as gym
from stable_baselines3 import PPO, SAC

from clients.rl.config import TrainConfig

ALGORITHM_CLASSES = {"ppo": PPO, "sac": SAC}


def algorithm_for(config: TrainConfig, action_space: gym.Space) -> str:
    """``config.algo``, or for ``auto`` PPO with discrete actions and SAC with continuous ones."""
    if config.algo != "auto":
        return config.algo
    return "sac" if isinstance(action_space, gym.spaces.Box) else "ppo"
