"""``BarrierCost``: the barrier-augmented reward of chapter 2, (2.9)-(2.11).

The utility is augmented with ``B_gamma(x) = -log(gamma h / (gamma h + 1))`` per barrier (2.10), so the
reward becomes ``r - sum_i B_gamma_i(h_i) dt``. ``B_gamma`` is positive, decreasing in ``h`` and tends to
infinity as ``h -> 0+`` (a barrier in the cost, not a constraint); ``gamma`` sets how close to the
boundary it starts to bite (Table 2.1: ``gamma_1 = 0.95``, ``gamma_2 = 2`` for lane keeping).
At ``h <= 0`` the log is undefined: the term is capped at ``cap`` (default 50, i.e. the value at
``gamma h ~ 2e-22``) so that rewards stay finite for any agent.

The env's reward is already ``-cost dt``; the barrier term is multiplied by ``dt`` too (a rate integrated
over the step, the thesis' (2.9)).

Example:
    >>> import gymnasium as gym, safe_envs
    >>> from shields import BarrierCost
    >>> env = BarrierCost(gym.make("LaneKeeping-v0"), gamma=(0.95, 2.0))
    >>> obs, info = env.reset(seed=0)
    >>> _, r, *_ , info = env.step(env.action_space.sample() * 0)
    >>> info["barrier_cost"] > 0
    True
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.utils import RecordConstructorArgs

from safe_envs.spec import read_contract
from safe_envs.validation import require_positive

__all__ = ["BarrierCost", "barrier_cost"]


def barrier_cost(h: np.ndarray, gamma: np.ndarray, cap: float = 50.0) -> np.ndarray:
    """``B_gamma(h) = -log(gamma h / (gamma h + 1))`` (2.10) element-wise, ``cap`` where ``h <= 0``."""
    h = np.asarray(h, dtype=np.float64)
    gh = np.asarray(gamma, dtype=np.float64) * h
    out = np.full(h.shape, float(cap))
    positive = gh > 0
    with np.errstate(over="ignore"):
        out[positive] = np.minimum(np.log1p(1.0 / gh[positive]), cap)
    out[np.isposinf(h)] = 0.0
    return out


class BarrierCost(gym.Wrapper, RecordConstructorArgs):
    """Reward wrapper ``r - dt * sum_i B_gamma_i(h_i)`` over the env's barriers ``info["h"]`` (2.10).

    Args:
        env: an env reporting ``info["h"]`` (every env of :mod:`safe_envs`) with a step period ``dt``
            (read at construction; an env without one is an error, :class:`~safe_envs.spec.EnvContractError`).
        gamma: one ``gamma > 0`` for every barrier or one per barrier (Table 2.1: ``(0.95, 2)``).
        cap: value of ``B_gamma`` at ``h <= 0`` (finite, so no agent ever sees inf).

    ``info["barrier_cost"]`` is the term subtracted this step; ``info["env_reward"]`` is the env's own
    reward before any wrapper changed it (set by the innermost shaping wrapper).
    """

    def __init__(self, env: gym.Env, gamma=1.0, cap: float = 50.0):
        RecordConstructorArgs.__init__(self, gamma=gamma, cap=cap)
        gym.Wrapper.__init__(self, env)
        gamma_array = np.atleast_1d(np.asarray(gamma, dtype=np.float64))
        if gamma_array.ndim != 1 or not np.all(np.isfinite(gamma_array)) or np.any(gamma_array <= 0):
            raise ValueError(f"BarrierCost: gamma must be numbers > 0, got {gamma!r}")
        require_positive("BarrierCost", "cap", cap)
        self.gamma = gamma_array
        self.cap = float(cap)
        self.dt = float(read_contract(env, "dt", "BarrierCost"))

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info.setdefault("env_reward", float(reward))
        h = np.asarray(info["h"], dtype=np.float64)
        if self.gamma.size not in (1, h.size):
            raise ValueError(f"BarrierCost: {self.gamma.size} gammas for {h.size} barriers")
        term = float(np.sum(barrier_cost(h, self.gamma, self.cap))) * self.dt
        info["barrier_cost"] = term
        return obs, float(reward) - term, terminated, truncated, info
