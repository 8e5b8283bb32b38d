"""The LQR nominal controller used throughout the thesis (Remark 4.11, §3.6, §5.4).

``u = -K (x - x_goal)`` with ``K = R^-1 B' P`` and ``P`` the solution of the continuous-time algebraic
Riccati equation (3.7), ``A'P + PA + Q - P B R^-1 B' P = 0`` (``scipy.linalg.solve_continuous_are``),
clipped to the action bounds. With ``sample_time`` (``from_env(env, sampled=True)``) it is instead the
discrete-time LQR of the zero-order-hold model at that sample time, with weights ``Q dt``, ``R dt`` (the
first-order discretization of the cost): the right design when the env's ``dt`` does not resolve the
continuous closed loop. For ``MultiRobotSwap-v0`` the joint model is block diagonal with
``Q = R = I``, so the joint LQR *is* one LQR per agent (``K = I`` for each single integrator).

The controller reads the state from the first ``n`` entries of the observation -- true for every env of
:mod:`safe_envs` (``UrbanCrossing-v0`` puts the ego state first).

Example:
    >>> import gymnasium as gym, safe_envs
    >>> from agents import LQR
    >>> env = gym.make("LinearExploration-v0")
    >>> agent = LQR.from_env(env)
    >>> obs, _ = env.reset(seed=0)
    >>> action, _ = agent.predict(obs)
    >>> action.shape
    (1,)
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from safe_envs.spec import read_contract

__all__ = ["LQR"]


def _zero_order_hold(A: np.ndarray, B: np.ndarray, dt: float):
    """``(Ad, Bd)`` of ``x' = A x + B u`` with ``u`` held over ``dt`` (one matrix exponential)."""
    n, m = B.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = A, B
    exponential = scipy.linalg.expm(block * dt)
    return exponential[:n, :n], exponential[:n, n:]


class LQR:
    """Continuous-time LQR toward ``goal`` with SB3's ``predict`` signature.

    Args:
        A, B: the continuous-time model ``x' = A x + B u``.
        Q, R: state and input weights (positive semi-definite / definite).
        goal: target state (``A goal = 0`` so it is an equilibrium), default the origin.
        action_low, action_high: bounds the action is clipped to; default no clipping.
        dtype: dtype of the returned action (the env's action dtype, float32 for :mod:`safe_envs`).
        sample_time: design a discrete-time LQR for this sample time (s) instead (see the module notes).
    """

    def __init__(self, A, B, Q, R, goal=None, action_low=None, action_high=None, dtype=np.float32,
                 sample_time: float | None = None):
        A = np.atleast_2d(np.asarray(A, dtype=np.float64))
        B = np.asarray(B, dtype=np.float64).reshape(A.shape[0], -1)
        Q = np.atleast_2d(np.asarray(Q, dtype=np.float64))
        R = np.atleast_2d(np.asarray(R, dtype=np.float64))
        n, m = B.shape
        if Q.shape != (n, n) or R.shape != (m, m):
            raise ValueError(f"LQR: need Q {n}x{n} and R {m}x{m}, got Q {Q.shape} and R {R.shape}")
        if np.any(np.linalg.eigvalsh(0.5 * (R + R.T)) <= 0):
            raise ValueError(f"LQR: R must be positive definite, got {R.tolist()}")
        try:
            if sample_time is None:
                self.P = scipy.linalg.solve_continuous_are(A, B, Q, R)
                self.K = np.linalg.solve(R, B.T @ self.P)
            else:
                if not (np.isfinite(sample_time) and sample_time > 0):
                    raise ValueError(f"sample_time must be > 0 (s), got {sample_time!r}")
                Ad, Bd = _zero_order_hold(A, B, float(sample_time))
                Qd, Rd = Q * sample_time, R * sample_time
                self.P = scipy.linalg.solve_discrete_are(Ad, Bd, Qd, Rd)
                self.K = np.linalg.solve(Rd + Bd.T @ self.P @ Bd, Bd.T @ self.P @ Ad)
        except (np.linalg.LinAlgError, ValueError) as error:
            raise ValueError(f"LQR: no stabilizing Riccati solution for this (A, B, Q, R): {error}") from error
        self.sample_time = sample_time
        self.goal = np.zeros(n) if goal is None else np.asarray(goal, dtype=np.float64).reshape(n)
        self.action_low = None if action_low is None else np.asarray(action_low, dtype=np.float64)
        self.action_high = None if action_high is None else np.asarray(action_high, dtype=np.float64)
        self.dtype = dtype
        self.state_dim = n

    @classmethod
    def from_env(cls, env, Q=None, R=None, sampled: bool = False) -> LQR:
        """LQR on an env's known ``model`` toward its ``cost``'s goal, with the cost's ``Q`` and ``R`` by default.

        Reads of the env: ``model``, ``cost`` (required unless both ``Q`` and ``R`` are given; without it the
        goal is the origin), ``dt`` (``sampled=True`` only), the action space.

        ``sampled=True`` designs for the env as stepped (discrete-time LQR on its ZOH model at its ``dt``):
        use it where the continuous-time gain is too fast for ``dt``, as on ``LaneKeeping-v0`` at 0.05 s,
        where the continuous gain's sampled loop has spectral radius 7 and chatters against the bounds.
        """
        model = read_contract(env, "model", "LQR")
        cost = read_contract(env, "cost", "LQR", required=Q is None or R is None)
        Q = cost.Q if Q is None else Q
        R = cost.R if R is None else R
        goal = None if cost is None else cost.goal
        space = env.unwrapped.action_space
        return cls(model.A, model.B, Q, R, goal=goal, action_low=space.low, action_high=space.high,
                   dtype=space.dtype, sample_time=float(read_contract(env, "dt", "LQR")) if sampled else None)

    def action(self, state: np.ndarray) -> np.ndarray:
        """``-K (x - goal)`` clipped to the bounds, for one state."""
        u = -self.K @ (np.asarray(state, dtype=np.float64) - self.goal)
        if self.action_low is not None or self.action_high is not None:
            u = np.clip(u, self.action_low, self.action_high)
        return u.astype(self.dtype)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3-style ``predict``: one observation ``(d,)`` or a batch ``(k, d)`` -> ``(action, None)``."""
        obs = np.asarray(observation, dtype=np.float64)
        if obs.ndim == 1:
            return self.action(obs[: self.state_dim]), None
        return np.stack([self.action(row[: self.state_dim]) for row in obs]), None
