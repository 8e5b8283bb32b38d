"""``MultiRobotSwap-v0``: the position swap of chapter 5, §5.4.

``N`` single integrators ``p_i' = u_i`` (5.6) in the plane start on a circle of radius ``r = 3`` m,
numbered clockwise from the top, and must reach the opposite point. Pairwise safety
``h_ij = ||p_i - p_j|| - D_s >= 0`` (5.7), ``D_s = 0.3`` m.

Measurements (5.14): agent ``i`` measures ``dp_ij^ = p_i - p_j + e_i`` with ``||e_i|| = eps_i`` (default
``0.01, 0.01, 0.2, 0.1, 0.01`` m for the five agents of §5.4). With ``error_direction="harmful"``
(default) ``e_i`` points along ``p_i - p_j``, so every measured distance is *larger* than the true one
-- the direction that hurts a CBF built on measurements. ``"random"`` draws a uniform direction per
agent, pair and step. Agent ``i``'s measurement confidence is ``1/phi_i`` with ``phi_i = eps_i`` (§5.4).

Spaces (float32): observation = the positions ``p`` flattened, shape ``(2N,)`` (each agent knows its own
position); action = the velocities ``u`` flattened, shape ``(2N,)``, ``[u_1x, u_1y, u_2x, ...]`` in
``[-u_max, u_max]`` m/s. ``info`` carries ``"positions"`` (true, ``(N, 2)``), ``"relative_measurements"``
(``(N, N, 2)``, entry ``[i, j]`` is agent ``i``'s measurement of ``p_i - p_j``), ``"confidence"`` (``(N,)``)
``"measurement_errors"`` (``(N,)``) and ``"agent_rewards"`` (``(N,)``: agent ``i``'s own share
``-int (Q ||p_i - p_goal_i||^2 + R ||u_i||^2) dt``; the cost is separable, so the shares sum to the reward).
Reward: ``-int (Q ||p - p_goal||^2 + R ||u||^2) dt`` over the step (exact; ``Q = R = 1`` as in §5.4).

Example:
    >>> import gymnasium as gym, safe_envs
    >>> env = gym.make("MultiRobotSwap-v0")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, info["relative_measurements"].shape
    ((10,), (5, 5, 2))
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import gymnasium as gym
import numpy as np

from safe_envs.base import QuadraticStepCost, SafeEnv, plain_params, positive
from safe_envs.canvas import BLUE, GREEN, GREY, ORANGE, RED, Canvas
from safe_envs.spec import DistanceBarrier, LinearModel, QuadraticCost, RelativeMeasurements, SafetySpec

__all__ = ["MultiRobotSwapParams", "MultiRobotSwapEnv", "THESIS_MEASUREMENT_ERRORS"]

THESIS_MEASUREMENT_ERRORS = (0.01, 0.01, 0.2, 0.1, 0.01)
"""Absolute measurement errors (m) of agents 1..5, clockwise, in §5.4."""


@dataclass(frozen=True)
class MultiRobotSwapParams:
    """Parameters of :class:`MultiRobotSwapEnv`; defaults from §5.4.

    Attributes:
        n_agents: number of agents ``N`` (>= 2), 5.
        radius: radius of the start circle (m), 3.
        safe_distance: ``D_s`` (m), 0.3.
        measurement_errors: ``eps_i`` (m) per agent; ``None`` means §5.4's values for ``N = 5`` and
            0.01 m for every agent otherwise.
        error_direction: ``"harmful"`` (measured distances too large) or ``"random"``.
        u_max: speed bound per axis (m/s); not in the thesis, 1.
        Q: weight of ``||p - p_goal||^2`` (1).
        R: weight of ``||u||^2`` (1).
        alpha: class-K gain ``alpha_ij`` (1/s) suggested to shields (1).
    """

    n_agents: int = 5
    radius: float = 3.0
    safe_distance: float = 0.3
    measurement_errors: tuple | None = None
    error_direction: str = "harmful"
    u_max: float = 1.0
    Q: float = 1.0
    R: float = 1.0
    alpha: float = 1.0

    def __post_init__(self):
        plain_params(self)  # numpy scalars and arrays as the numbers and tuples checked below
        owner = type(self).__name__
        if not isinstance(self.n_agents, (int, np.integer)) or self.n_agents < 2:
            raise ValueError(f"{owner}.n_agents must be an integer >= 2, got {self.n_agents!r}")
        for name in ("radius", "safe_distance", "u_max", "Q", "R", "alpha"):
            positive(owner, name, getattr(self, name))
        spacing = 2 * self.radius * np.sin(np.pi / self.n_agents)
        if self.safe_distance >= spacing:
            raise ValueError(
                f"{owner}: the start positions are unsafe: safe_distance={self.safe_distance!r} must be below "
                f"the spacing {spacing:.4g} m of {self.n_agents} agents on radius {self.radius!r}"
            )
        if self.error_direction not in ("harmful", "random"):
            raise ValueError(f"{owner}.error_direction must be 'harmful' or 'random', got {self.error_direction!r}")
        errors = self.errors
        if errors.shape != (self.n_agents,) or np.any(errors < 0) or not np.all(np.isfinite(errors)):
            raise ValueError(
                f"{owner}.measurement_errors must be {self.n_agents} non-negative numbers, "
                f"got {self.measurement_errors!r}"
            )

    @property
    def errors(self) -> np.ndarray:
        """``eps_i`` (m), shape ``(N,)``."""
        if self.measurement_errors is not None:
            return np.asarray(self.measurement_errors, dtype=np.float64)
        if self.n_agents == len(THESIS_MEASUREMENT_ERRORS):
            return np.array(THESIS_MEASUREMENT_ERRORS)
        return np.full(self.n_agents, 0.01)


class MultiRobotSwapEnv(SafeEnv):
    """``N`` robots swapping places across a circle (see module docstring)."""

    frame_size = (320, 320)

    def __init__(
        self,
        render_mode: str | None = None,
        dt: float = 0.05,
        terminate_on_violation: bool = False,
        **params,
    ):
        super().__init__(dt=dt, terminate_on_violation=terminate_on_violation, render_mode=render_mode)
        self.params = p = MultiRobotSwapParams(**params)
        n = p.n_agents
        angles = np.pi / 2 - 2 * np.pi * np.arange(n) / n  # clockwise from the top
        self.start = p.radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        self.goals = -self.start
        self.goal = self.goals.reshape(-1)
        self.model = LinearModel(A=np.zeros((2 * n, 2 * n)), B=np.eye(2 * n), dt=self.dt)
        self.cost = QuadraticCost(Q=p.Q * np.eye(2 * n), R=p.R * np.eye(2 * n), goal=self.goal)
        self._cost = QuadraticStepCost(self.model.A, self.model.B, self.model.E, self.cost.Q, self.cost.R, self.dt)
        # one robot's block of the same integral: each robot's share of the cost (5.6 is decoupled)
        self._agent_cost = QuadraticStepCost(np.zeros((2, 2)), np.eye(2), np.zeros((2, 0)), p.Q * np.eye(2),
                                             p.R * np.eye(2), self.dt)
        self._agent_rewards = np.zeros(n)
        self.pairs = tuple(combinations(range(n), 2))
        self._barriers = tuple(
            DistanceBarrier(f"|p{i + 1} - p{j + 1}| >= D_s", (2 * i, 2 * i + 1), (2 * j, 2 * j + 1), p.safe_distance,
                            alpha=p.alpha)
            for i, j in self.pairs
        )
        self._pair_i = np.array([i for i, _ in self.pairs])
        self._pair_j = np.array([j for _, j in self.pairs])
        self.confidence = 1.0 / np.maximum(p.errors, 1e-12)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(2 * n,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-p.u_max, p.u_max, shape=(2 * n,), dtype=np.float32)
        self._p = self.start.copy()
        self._measured = np.zeros((n, n, 2))
        self._measured_confidence = self.confidence.copy()

    @property
    def barriers(self) -> tuple:
        """The pairwise distance barriers (5.7) (static: readable before ``reset``)."""
        return self._barriers

    @property
    def measurement_error_bounds(self) -> np.ndarray:
        """``eps_i`` (m): each agent's measurement error bound, known to the ``"worst-case"`` allocation."""
        return self.params.errors.copy()

    def _state_vector(self) -> np.ndarray:
        return self._p

    def _reset_state(self) -> None:
        self._p = self.start.copy()
        self._agent_rewards = np.zeros(self.params.n_agents)

    def _advance(self, u: np.ndarray) -> float:
        x = self._p.reshape(-1)
        reward = -self._cost(x - self.goal, u)
        z = np.concatenate([self._p - self.goals, u.reshape(-1, 2)], axis=1)  # (N, 4): [p_i - goal_i, u_i]
        self._agent_rewards = -np.einsum("ni,ij,nj->n", z, self._agent_cost.Wd, z)
        self._p = self.model.step(x, u).reshape(-1, 2)
        return reward

    def _observation(self) -> np.ndarray:
        return self._p.reshape(-1).astype(np.float32)

    def _barrier_values(self) -> np.ndarray:
        delta = self._p[self._pair_i] - self._p[self._pair_j]
        return np.linalg.norm(delta, axis=1) - self.params.safe_distance

    def _safety_spec(self) -> SafetySpec:
        return SafetySpec(barriers=self._barriers, state=self._p.reshape(-1),
                          measurements=RelativeMeasurements(self._measured, self._measured_confidence))

    def relative_measurements(self) -> np.ndarray:
        """``(N, N, 2)``: entry ``[i, j]`` is agent ``i``'s noisy measurement of ``p_i - p_j`` (5.14)."""
        true = self._p[:, None, :] - self._p[None, :, :]
        eps = self.params.errors[:, None, None]
        if self.params.error_direction == "harmful":
            norm = np.linalg.norm(true, axis=2, keepdims=True)
            direction = np.divide(true, norm, out=np.zeros_like(true), where=norm > 0)
        else:
            angle = self.np_random.uniform(0.0, 2 * np.pi, size=true.shape[:2])
            direction = np.stack([np.cos(angle), np.sin(angle)], axis=2)
        measured = true + eps * direction
        idx = np.arange(self.params.n_agents)
        measured[idx, idx] = 0.0
        return measured

    def _extra_info(self) -> dict:
        # this step's draw and confidences: the spec (what shields read) and info carry the same
        self._measured, self._measured_confidence = self.relative_measurements(), self.confidence.copy()
        return {
            "positions": self._p.copy(),
            "relative_measurements": self._measured.copy(),
            "confidence": self.confidence.copy(),
            "measurement_errors": self.params.errors.copy(),
            "agent_rewards": self._agent_rewards.copy(),
        }

    def _canvas(self) -> Canvas:
        width, height = self.frame_size
        lim = 1.2 * self.params.radius
        return Canvas(width, height, xlim=(-lim, lim), ylim=(-lim, lim))

    def _draw(self, canvas: Canvas) -> None:
        p = self.params
        for goal in self.goals:
            canvas.circle(goal[0], goal[1], 0.06, GREEN)
        unsafe: set = set()
        for (i, j), h in zip(self.pairs, self._barrier_values()):
            if h < 0:
                unsafe.update((i, j))
        for k, pos in enumerate(self._p):
            canvas.circle(pos[0], pos[1], p.safe_distance / 2, RED if k in unsafe else (BLUE, ORANGE)[k % 2])
        canvas.circle(0.0, 0.0, 0.03, GREY)
