"""The stable-baselines3 algorithms a dance is trained with, and which one a run uses."""

from __future__ import annotations

import gymnasium as gym
from stable_baselines3 import PPO, SAC

from clients.rl.config import TrainConfig

ALGORITHM_CLASSES = {"ppo": PPO, "sac": SAC}
# SB3's MlpPolicy hidden layers for each (the paper's "two hidden layers", sizes left at the defaults).
DEFAULT_NET_ARCH = {"ppo": [64, 64], "sac": [256, 256]}


def algorithm_for(config: TrainConfig, action_space: gym.Space) -> str:
    """``config.algo``, or for ``auto`` PPO with discrete actions and SAC with continuous ones."""
    if config.algo != "auto":
        return config.algo
    return "sac" if isinstance(action_space, gym.spaces.Box) else "ppo"
