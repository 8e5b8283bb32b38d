"""The README's "your own env" example: any env with .safety and .model works with CBFShield."""

import gymnasium as gym
import numpy as np

from safe_envs import AffineBarrier, LinearModel, SafetySpec
from shields import CBFShield


class Cart(gym.Env):
    """A cart x'' = u that must stay left of a wall at x = 1 (the README example, verbatim)."""

    def __init__(self):
        self.model = LinearModel(A=[[0, 1], [0, 0]], B=[[0], [1]], dt=0.05)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)

    @property
    def safety(self):
        wall = AffineBarrier("x <= 1", c=np.array([-1.0, 0.0]), d=1.0, alpha=2.0)
        return SafetySpec(barriers=(wall,), state=self.x)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.array([0.0, 0.0])
        return self.x.astype(np.float32), {}

    def step(self, action):
        self.x = self.model.step(self.x, np.asarray(action, dtype=np.float64))
        h = 1.0 - self.x[0]
        return self.x.astype(np.float32), 0.0, False, False, {"h": np.array([h]), "violation": h < 0}


def test_users_own_env_is_kept_behind_the_wall_and_unshielded_is_not():
    for shielded in (False, True):
        env = CBFShield(Cart()) if shielded else Cart()
        env.reset(seed=0)
        worst = np.inf
        for _ in range(200):
            _, _, _, _, info = env.step(np.array([2.0], dtype=np.float32))  # full throttle at the wall
            worst = min(worst, info["h"][0])
        assert (worst >= 0) if shielded else (worst < 0)
