"""RL side of flowdance: agents that learn to dance against the reward service."""
