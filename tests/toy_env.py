"""A gymnasium environment with any observation and action space, for the SB3 tests."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class Toy(gym.Env):
    """Any observation and action space; random observations, 8 steps an episode."""

    def __init__(self, observation_space, action_space):
        self.observation_space, self.action_space = observation_space, action_space
        self.t = 0

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.observation_space.seed(seed)
        self.t = 0
        return self.observation_space.sample(), {}

    def step(self, action):
        self.t += 1
        reward = -float(np.sum(np.square(action))) if isinstance(self.action_space, spaces.Box) else float(action)
        return self.observation_space.sample(), reward, self.t >= 8, False, {}

    def action_masks(self):  # MaskablePPO
        return np.ones(self.action_space.n, dtype=bool)
