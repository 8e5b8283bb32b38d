"""``InfoGapSwarmController``: Algorithm 4 of chapter 5 as an agent, with a symmetry-breaking rule.

The outer loop (the shares of (5.27), event-triggered) and the inner loop (each agent's QP (5.28)) are
:class:`shields.InfoGapCBFShield`; this controller supplies the nominal: the LQR toward each agent's goal with
``Q = R = 1`` (§5.4), which for a single integrator is ``u_hat_i = -(p_i - g_i)`` (the Riccati solution is 1),
clipped to the speed bound.

Symmetric swaps deadlock under CBF-QPs: on the circle every agent heads for the centre, the rows balance
the nominals and all agents stall there (measured: with the plain LQR nominal and no error, the five agents
stop near the centre and never reach their goals). The rule used here is a right-hand rule: when an agent's
nearest measured neighbour is within ``yield_distance``, its nominal velocity is turned clockwise by
``turn`` (rad) -- every agent turns the same way, so the crossing becomes a roundabout. It is deterministic,
uses only the agent's own measurements, and leaves the nominal untouched away from other agents.

Example:
    >>> import gymnasium as gym, safe_envs
    >>> controller = InfoGapSwarmController(gym.make("MultiRobotSwap-v0", dt=0.01, max_episode_steps=3000))
    >>> result = controller.rollout(seed=0)                       # doctest: +SKIP
    >>> result.reached_all, result.min_distance >= 0.3            # doctest: +SKIP
    (True, True)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from safe_envs.spec import read_contract
from shields.core.types import Allocation
from shields.filters.infogap import InfoGapCBFShield

__all__ = ["InfoGapSwarmController", "SwarmRollout"]


@dataclass
class SwarmRollout:
    """One episode: true positions ``(T + 1, N, 2)``, times (s), the smallest true pairwise distance per step,
    each agent's time to reach its goal (``inf`` if never), infeasible steps and share re-negotiations."""

    positions: np.ndarray
    t: np.ndarray
    min_distance_per_step: np.ndarray
    reach_time: np.ndarray
    infeasible_steps: int
    renegotiations: int
    horizon: np.ndarray

    @property
    def min_distance(self) -> float:
        return float(self.min_distance_per_step.min())

    @property
    def reached_all(self) -> bool:
        return bool(np.all(np.isfinite(self.reach_time)))

    @property
    def time_to_goals(self) -> float:
        """When the last agent reached its goal (s), ``inf`` if one never did."""
        return float(np.max(self.reach_time))


class InfoGapSwarmController:
    """Algorithm 4: LQR nominal per agent, the info-gap shield as the inner loop, a right-hand rule.

    Args:
        env: ``MultiRobotSwap-v0`` (or any env :class:`shields.InfoGapCBFShield` accepts, whose ``cost``
            has the agents' goals, ``(N d,)``); wrapped in the shield unless it already is one. Reads
            ``cost`` and ``dt`` besides what the shield reads.
        allocation, alpha, sensing_radius: passed to the shield.
        symmetry_breaking: ``"right-hand"`` (default) or ``None`` (the plain LQR nominal).
        turn: the right-hand rule's clockwise turn (rad), default 0.5.
        yield_distance: the rule acts when the nearest measured neighbour is closer than this (m); default
            ``D_s + 1.2`` (about a second of travel at the speed bound 1 m/s, plus D_s).
        goal_tolerance: an agent has reached its goal within this distance (m).
    """

    def __init__(self, env, allocation: Allocation = "info-gap", alpha: float | None = None,
                 sensing_radius: float | None = None, symmetry_breaking: str | None = "right-hand",
                 turn: float = 0.5, yield_distance: float | None = None, goal_tolerance: float = 0.05,
                 shield_kwargs: dict | None = None):
        if symmetry_breaking not in ("right-hand", None):
            raise ValueError(f"InfoGapSwarmController: symmetry_breaking must be 'right-hand' or None, "
                             f"got {symmetry_breaking!r}")
        if not (math.isfinite(turn) and 0 <= turn < math.pi / 2):
            raise ValueError(f"InfoGapSwarmController: turn must be in [0, pi/2) rad, got {turn!r}")
        if isinstance(env, InfoGapCBFShield):
            self.env = env
        else:
            self.env = InfoGapCBFShield(env, allocation=allocation, alpha=alpha, sensing_radius=sensing_radius,
                                        **(shield_kwargs or {}))
        self.n, self.dim = self.env.filter.n, self.env.filter.dim
        self.goals = np.asarray(read_contract(self.env, "cost", "InfoGapSwarmController").goal,
                                dtype=np.float64).reshape(self.n, self.dim)
        self.dt = float(read_contract(self.env, "dt", "InfoGapSwarmController"))
        self.safe_distance = self.env.filter.safe_distance
        self.yield_distance = self.safe_distance + 1.2 if yield_distance is None else float(yield_distance)
        self.symmetry_breaking = symmetry_breaking
        self.goal_tolerance = float(goal_tolerance)
        c, s = math.cos(turn), math.sin(turn)
        self._clockwise = np.array([[c, s], [-s, c]])
        space = self.env.action_space
        self.low, self.high = space.low.reshape(self.n, self.dim), space.high.reshape(self.n, self.dim)  # type: ignore[attr-defined]

    def nominal(self, positions: np.ndarray, measurements: np.ndarray | None = None) -> np.ndarray:
        """The joint nominal ``(N d,)``: LQR toward the goals, turned by the right-hand rule near neighbours."""
        p = np.asarray(positions, dtype=np.float64).reshape(self.n, self.dim)
        u = -(p - self.goals)
        if self.symmetry_breaking == "right-hand" and measurements is not None and self.dim == 2:
            distance = np.linalg.norm(measurements, axis=2)
            np.fill_diagonal(distance, np.inf)
            near = distance.min(axis=1) < self.yield_distance
            u[near] = u[near] @ self._clockwise.T
        return np.clip(u, self.low, self.high).reshape(-1).astype(np.float32)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3-style ``predict``: the nominal from the positions and the shield's latest measurements."""
        try:
            spec = self.env.safety_spec
        except RuntimeError:  # before reset: no measurement yet, the plain nominal
            return self.nominal(observation, None), None
        measurements = None if spec.measurements is None else spec.measurements.relative
        return self.nominal(observation, measurements), None

    def rollout(self, seed: int = 0, max_steps: int | None = None) -> SwarmRollout:
        """One episode through the shield; stops when every agent is at its goal or the episode ends."""
        obs, info = self.env.reset(seed=seed)
        dt = self.dt
        positions, times, closest, horizons = [info["positions"].copy()], [0.0], [self._closest(info)], []
        reach = np.full(self.n, np.inf)
        steps = 0
        while True:
            action, _ = self.predict(obs)
            obs, _, terminated, truncated, info = self.env.step(action)
            steps += 1
            p = info["positions"]
            positions.append(p.copy())
            times.append(steps * dt)
            closest.append(self._closest(info))
            horizons.append(info["shield"]["horizon"])
            arrived = np.linalg.norm(p - self.goals, axis=1) <= self.goal_tolerance
            reach = np.where(arrived & ~np.isfinite(reach), steps * dt, reach)
            if np.all(np.isfinite(reach)) or terminated or truncated or (max_steps is not None and steps >= max_steps):
                break
        return SwarmRollout(positions=np.array(positions), t=np.array(times), min_distance_per_step=np.array(closest),
                            reach_time=reach, infeasible_steps=self.env.infeasible_steps,
                            renegotiations=info["shield"]["renegotiations"], horizon=np.array(horizons))

    def _closest(self, info) -> float:
        p = info["positions"]
        delta = p[:, None, :] - p[None, :, :]
        distance = np.linalg.norm(delta, axis=2)
        np.fill_diagonal(distance, np.inf)
        return float(distance.min())
