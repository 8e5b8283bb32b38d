"""``LinearExploration-v0``: the open-loop unstable plant of chapter 3, (3.37)-(3.38), Table 3.1.

``x' = [[0, 1], [1, 2]] x + [1, 1.5]' u`` with the safe box ``|x1| <= a1 = 1``, ``|x2| <= a2 = 1.4``
and its four affine barriers ``h1 = a1 - x1``, ``h2 = x1 + a1``, ``h3 = a2 - x2``, ``h4 = x2 + a2``.
The eigenvalues of ``A`` are ``1 +- sqrt(2)``: without control the state leaves the box.

Spaces (float32): observation ``x`` (2,), action ``u`` (1,) in ``[-u_max, u_max]``.
Reward: ``-int (x'Qx + u'Ru) dt`` over the step (exact), ``Q = I``, ``R = 1`` (Table 3.1).
The episode is truncated (``info["diverged"] = True``) when ``max|x_i|`` exceeds ``divergence_bound``,
so no overflow or NaN ever reaches the agent. Violations do not end the episode by default.

Example:
    >>> import gymnasium as gym, safe_envs
    >>> env = gym.make("LinearExploration-v0")
    >>> obs, info = env.reset(seed=0)
    >>> sorted(info)[:3]
    ['cost', 'diverged', 'h']
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import gymnasium as gym
import numpy as np

from safe_envs.base import QuadraticStepCost, SafeEnv, check_finite_param, positive
from safe_envs.canvas import BLUE, DARK, GREY, RED, Canvas
from safe_envs.spec import AffineBarrier, LinearModel, SafetySpec

__all__ = ["LinearExplorationParams", "LinearExplorationEnv"]


@dataclass(frozen=True)
class LinearExplorationParams:
    """Parameters of :class:`LinearExplorationEnv`; defaults from (3.37), (3.38) and Table 3.1.

    Attributes:
        A: drift matrix of (3.37), row-major nested tuple.
        B: input column of (3.37).
        a1: half-width of the safe box in ``x1`` (Table 3.1: 1).
        a2: half-width of the safe box in ``x2`` (Table 3.1: 1.4).
        u_max: input bound ``|u| <= u_max`` (not in the thesis; chosen so the box corners stay
            controllable, e.g. at ``x = (1, -1.4)`` the inputs ``u in [1.2, 1.4]`` keep the state inside).
        Q: state weight of the cost (Table 3.1: identity), diagonal.
        R: input weight of the cost (Table 3.1: 1).
        init_fraction: initial states are uniform in ``init_fraction`` times the box.
        divergence_bound: truncate the episode when ``max|x_i|`` exceeds this.
        alpha: class-K gains (1/s) suggested to shields for ``h1..h4`` (Table 3.1: 40, 40, 10, 10).
    """

    A: tuple = ((0.0, 1.0), (1.0, 2.0))
    B: tuple = (1.0, 1.5)
    a1: float = 1.0
    a2: float = 1.4
    u_max: float = 5.0
    Q: tuple = (1.0, 1.0)
    R: float = 1.0
    init_fraction: float = 0.5
    divergence_bound: float = 20.0
    alpha: tuple = (40.0, 40.0, 10.0, 10.0)

    def __post_init__(self):
        owner = type(self).__name__
        for name in ("a1", "a2", "u_max", "R", "divergence_bound"):
            positive(owner, name, getattr(self, name))
        if np.asarray(self.A, dtype=float).shape != (2, 2):
            raise ValueError(f"{owner}.A must be 2x2, got {self.A!r}")
        if np.asarray(self.B, dtype=float).shape != (2,):
            raise ValueError(f"{owner}.B must have 2 entries, got {self.B!r}")
        for name in ("A", "B", "Q"):
            check_finite_param(owner, name, getattr(self, name))
        if np.asarray(self.Q, dtype=float).shape != (2,) or np.any(np.asarray(self.Q) < 0):
            raise ValueError(f"{owner}.Q must be 2 non-negative diagonal entries, got {self.Q!r}")
        if len(self.alpha) != 4 or not all(np.isfinite(a) and a > 0 for a in self.alpha):
            raise ValueError(f"{owner}.alpha must be 4 gains > 0, got {self.alpha!r}")
        if not 0.0 <= self.init_fraction < 1.0:
            raise ValueError(f"{owner}.init_fraction must be in [0, 1), got {self.init_fraction!r}")
        if self.divergence_bound <= max(self.a1, self.a2):
            raise ValueError(
                f"{owner}.divergence_bound must exceed the safe box, got {self.divergence_bound!r}"
            )


class LinearExplorationEnv(SafeEnv):
    """The unstable linear plant of chapter 3 with its safe box (see module docstring)."""

    def __init__(
        self,
        render_mode: Optional[str] = None,
        dt: float = 0.05,
        terminate_on_violation: bool = False,
        **params,
    ):
        super().__init__(dt=dt, terminate_on_violation=terminate_on_violation, render_mode=render_mode)
        self.params = p = LinearExplorationParams(**params)
        self.model = LinearModel(A=np.array(p.A), B=np.array(p.B).reshape(2, 1), dt=self.dt)
        self._cost = QuadraticStepCost(
            self.model.A, self.model.B, self.model.E, np.diag(p.Q), np.array([[p.R]]), self.dt
        )
        self._barriers = (
            AffineBarrier("x1 <= a1", c=np.array([-1.0, 0.0]), d=p.a1, alpha=p.alpha[0]),
            AffineBarrier("x1 >= -a1", c=np.array([1.0, 0.0]), d=p.a1, alpha=p.alpha[1]),
            AffineBarrier("x2 <= a2", c=np.array([0.0, -1.0]), d=p.a2, alpha=p.alpha[2]),
            AffineBarrier("x2 >= -a2", c=np.array([0.0, 1.0]), d=p.a2, alpha=p.alpha[3]),
        )
        big = np.float32(p.divergence_bound)
        self.observation_space = gym.spaces.Box(-big, big, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-p.u_max, p.u_max, shape=(1,), dtype=np.float32)
        self._x = np.zeros(2)

    def _reset_state(self) -> None:
        p = self.params
        half = p.init_fraction * np.array([p.a1, p.a2])
        self._x = self.np_random.uniform(-half, half)

    def _set_state(self, x: np.ndarray) -> None:
        self._set_vector_state(x, 2)

    def _advance(self, u: np.ndarray) -> float:
        reward = -self._cost(self._x, u)
        self._x = self.model.step(self._x, u)
        return reward

    def _observation(self) -> np.ndarray:
        bound = self.params.divergence_bound
        return np.clip(self._x, -bound, bound).astype(np.float32)

    def _barrier_values(self) -> np.ndarray:
        return np.array([b.value(self._x) for b in self._barriers])

    def _safety_spec(self) -> SafetySpec:
        return SafetySpec(barriers=self._barriers, state=self._x)

    def _diverged(self) -> bool:
        return bool(np.max(np.abs(self._x)) > self.params.divergence_bound)

    def _canvas(self) -> Canvas:
        p = self.params
        width, height = self.frame_size
        return Canvas(width, height, xlim=(-1.6 * p.a1, 1.6 * p.a1), ylim=(-1.6 * p.a2, 1.6 * p.a2))

    def _draw(self, canvas: Canvas) -> None:
        p = self.params
        canvas.rect(-p.a1, -p.a2, p.a1, p.a2, (235, 245, 235))
        for x in (-p.a1, p.a1):
            canvas.vline(x, RED, 2)
        for y in (-p.a2, p.a2):
            canvas.hline(y, RED, 2)
        canvas.vline(0.0, GREY)
        canvas.hline(0.0, GREY)
        x1, x2 = np.clip(self._x, -1.6 * np.array([p.a1, p.a2]), 1.6 * np.array([p.a1, p.a2]))
        canvas.circle(x1, x2, 0.05 * p.a1, BLUE if np.all(self._barrier_values() >= 0) else DARK)
