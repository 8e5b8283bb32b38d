"""An env for the sweep's failure tests: reset with seed 1 kills its process, seed 2 raises.

``gym.make("tests.safeshield.faulty_env:Faulty-v0")`` imports this module, so spawned workers find it.
"""

import os

import gymnasium as gym
import numpy as np


class FaultyEnv(gym.Env):
    """A one-dimensional integrator that fails on purpose for some seeds."""

    observation_space = gym.spaces.Box(-10.0, 10.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed == 1:
            os._exit(3)
        if seed == 2:
            raise RuntimeError("FaultyEnv refuses seed 2")
        self._x = np.zeros(1, np.float32)
        return self._x.copy(), {}

    def step(self, action):
        self._x = np.clip(self._x + 0.1 * np.asarray(action, np.float32), -10, 10)
        return self._x.copy(), -float(self._x[0] ** 2), False, False, {}


gym.register("Faulty-v0", entry_point=FaultyEnv, max_episode_steps=50)
