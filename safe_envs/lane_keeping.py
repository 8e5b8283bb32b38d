"""``LaneKeeping-v0``: lateral vehicle dynamics of chapter 2, §2.5, Table 2.1.

State ``x = [y, v, phi, psi]``: lateral displacement (m), lateral velocity (m/s), yaw-angle error (rad)
and its rate (rad/s); input ``u``: front steering angle (rad); disturbance ``d = v0 / R_r``: the desired
yaw rate from the road curvature (rad/s), entering ``phi' = psi - d``.

The model is the standard linear lateral error model (Rajamani, *Vehicle Dynamics and Control*, §2.5)::

    y'   = v + v0 phi
    v'   = -(Cf + Cr)/(M v0) v + ((b Cr - a Cf)/(M v0) - v0) psi + Cf/M u
    phi' = psi - d
    psi' = (b Cr - a Cf)/(Iz v0) v - (a^2 Cf + b^2 Cr)/(Iz v0) psi + a Cf/Iz u

The thesis prints ``A[3, 3] = 0`` (no yaw-rate damping); ``printed_model=True`` selects that matrix.
The reference model is the default because the yaw damping term is physical and the printed zero is,
by the cited source, a typo.

Safe set ``y_min <= y <= y_max`` (Table 2.1: ``+-0.45`` m), barriers ``h1 = y_max - y``,
``h2 = y - y_min``; they have relative degree 2 in the steering input (``y' = v + v0 phi``).

Curvature schedule: ``disturbance_schedule`` is a tuple of ``(t_start_s, d_rad_per_s)`` pairs, piecewise
constant; default ``((0, 0), (3, 0.1))`` reads Table 2.1's ``|R_r|: 0 -> 0.1`` as ``d`` stepping from 0
to 0.1 rad/s at ``t = 3`` s. ``d`` is held over each step (ZOH) at its value at the step's start.

Spaces (float32): observation ``x`` (4,), action ``u`` (1,) in ``[-u_max, u_max]`` rad.
Reward: ``-int (x'Qx + u'Ru) dt`` over the step (exact), ``Q = 2 I``, ``R = 1`` (Table 2.1). Leaving the
lane ends the episode by default (``terminate_on_violation=True``).

Example:
    >>> import gymnasium as gym, safe_envs
    >>> env = gym.make("LaneKeeping-v0")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, env.unwrapped.model.A.shape
    ((4,), (4, 4))
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from safe_envs.base import QuadraticStepCost, StaticBarriersEnv, ZOHStep, plain_params, positive, uniform_box
from safe_envs.canvas import BLUE, DARK, GREY, RED, WHITE, Canvas
from safe_envs.spec import AffineBarrier, LinearModel, QuadraticCost

__all__ = ["LaneKeepingParams", "LaneKeepingEnv", "lane_keeping_matrices"]


@dataclass(frozen=True)
class LaneKeepingParams:
    """Parameters of :class:`LaneKeepingEnv`; defaults from Table 2.1.

    Attributes:
        M: vehicle mass (kg), 1650.
        Iz: yaw moment of inertia (kg m^2), 2315.3.
        v0: longitudinal speed (m/s), 27.7.
        Cf: front cornering stiffness (N/rad), 133000.
        Cr: rear cornering stiffness (N/rad), 98800.
        a: distance from the centre of mass to the front axle (m), 1.11.
        b: distance from the centre of mass to the rear axle (m), 1.59.
        y_max: upper lateral bound (m), 0.45.
        y_min: lower lateral bound (m), -0.45.
        Q: state weight, the scalar of ``Q = Q I`` (Table 2.1: 2).
        R: input weight (Table 2.1: 1).
        u_max: steering bound (rad); not in the thesis, 0.1 rad (about 5.7 degrees).
        disturbance_schedule: ``((t_start_s, d), ...)``, piecewise constant ``d`` (rad/s).
        printed_model: use the thesis' printed ``A`` with ``A[3, 3] = 0``.
        init_y: initial ``y`` uniform in ``[-init_y, init_y]`` (m).
        init_rates: initial ``v``, ``phi``, ``psi`` uniform in ``+-init_rates`` (m/s, rad, rad/s).
        alpha: class-K gain (1/s) suggested to shields (not in the thesis, whose chapter 2 puts the
            barrier in the cost). 4/s is chosen so that ``alpha^2 (y_max - y_min) / 2`` exceeds the lateral
            acceleration ``v0 d = 2.8 m/s^2`` of the curvature step, which the shield must absorb.
    """

    M: float = 1650.0
    Iz: float = 2315.3
    v0: float = 27.7
    Cf: float = 133000.0
    Cr: float = 98800.0
    a: float = 1.11
    b: float = 1.59
    y_max: float = 0.45
    y_min: float = -0.45
    Q: float = 2.0
    R: float = 1.0
    u_max: float = 0.1
    disturbance_schedule: tuple = ((0.0, 0.0), (3.0, 0.1))
    printed_model: bool = False
    init_y: float = 0.2
    init_rates: tuple = (0.05, 0.005, 0.02)
    alpha: float = 4.0

    def __post_init__(self):
        plain_params(self)  # numpy scalars and arrays as the numbers and tuples checked below
        owner = type(self).__name__
        for name in ("M", "Iz", "v0", "Cf", "Cr", "a", "b", "Q", "R", "u_max", "alpha"):
            positive(owner, name, getattr(self, name))
        if not (np.isfinite(self.y_max) and np.isfinite(self.y_min) and self.y_min < self.y_max):
            raise ValueError(
                f"{owner}: the safe set is empty, need y_min < y_max, got y_min={self.y_min!r}, "
                f"y_max={self.y_max!r}"
            )
        schedule = np.asarray(self.disturbance_schedule, dtype=float)
        if schedule.ndim != 2 or schedule.shape[1] != 2 or schedule.shape[0] == 0:
            raise ValueError(
                f"{owner}.disturbance_schedule must be ((t_start, d), ...) pairs, got {self.disturbance_schedule!r}"
            )
        if not np.all(np.isfinite(schedule)) or np.any(np.diff(schedule[:, 0]) <= 0):
            raise ValueError(
                f"{owner}.disturbance_schedule start times must be finite and increasing, "
                f"got {self.disturbance_schedule!r}"
            )
        if not (self.init_y >= 0 and self.y_min < -self.init_y and self.init_y < self.y_max):
            raise ValueError(f"{owner}.init_y must start inside the lane, got {self.init_y!r}")
        if len(self.init_rates) != 3 or any(r < 0 for r in self.init_rates):
            raise ValueError(f"{owner}.init_rates must be 3 non-negative numbers, got {self.init_rates!r}")

    def disturbance_at(self, t: float) -> float:
        """``d(t)`` (rad/s) from the piecewise-constant schedule (0 before its first start time)."""
        value = 0.0
        for start, d in self.disturbance_schedule:
            if t + 1e-12 >= start:
                value = float(d)
        return value


def lane_keeping_matrices(p: LaneKeepingParams):
    """``(A, B, E)`` of the lateral error model for the parameters ``p`` (see module docstring)."""
    v0 = p.v0
    yaw_damping = 0.0 if p.printed_model else -(p.a**2 * p.Cf + p.b**2 * p.Cr) / (p.Iz * v0)
    A = np.array(
        [
            [0.0, 1.0, v0, 0.0],
            [0.0, -(p.Cf + p.Cr) / (p.M * v0), 0.0, (p.b * p.Cr - p.a * p.Cf) / (p.M * v0) - v0],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, (p.b * p.Cr - p.a * p.Cf) / (p.Iz * v0), 0.0, yaw_damping],
        ]
    )
    B = np.array([[0.0], [p.Cf / p.M], [0.0], [p.a * p.Cf / p.Iz]])
    E = np.array([[0.0], [0.0], [-1.0], [0.0]])
    return A, B, E


class LaneKeepingEnv(StaticBarriersEnv):
    """Lane keeping under a road-curvature step (see module docstring)."""

    def __init__(
        self,
        render_mode: str | None = None,
        dt: float = 0.05,
        terminate_on_violation: bool = True,
        **params,
    ):
        super().__init__(dt=dt, terminate_on_violation=terminate_on_violation, render_mode=render_mode)
        self.params = p = LaneKeepingParams(**params)
        A, B, E = lane_keeping_matrices(p)
        bound = max(abs(d) for _, d in p.disturbance_schedule)
        self.model = LinearModel(A=A, B=B, E=E, dt=self.dt, disturbance_bound=np.array([bound]))
        self.cost = QuadraticCost(Q=p.Q * np.eye(4), R=np.array([[p.R]]), goal=np.zeros(4))
        self._cost = QuadraticStepCost(A, B, E, self.cost.Q, self.cost.R, self.dt)
        self._zoh = ZOHStep(self.model, self._cost)
        self._barriers = (
            AffineBarrier("y <= y_max", c=np.array([-1.0, 0.0, 0.0, 0.0]), d=p.y_max, alpha=p.alpha),
            AffineBarrier("y >= y_min", c=np.array([1.0, 0.0, 0.0, 0.0]), d=-p.y_min, alpha=p.alpha),
        )
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-p.u_max, p.u_max, shape=(1,), dtype=np.float32)
        self._x = np.zeros(4)
        self._start_high = np.array([p.init_y, *p.init_rates])
        self._start_low = -self._start_high

    @property
    def disturbance(self) -> float:
        """The current curvature disturbance ``d`` (rad/s)."""
        return self.params.disturbance_at(self._t)

    def _reset_state(self) -> None:
        self._x = uniform_box(self.np_random, self._start_low, self._start_high)

    def _set_state(self, x: np.ndarray) -> None:
        self._set_vector_state(x, 4)

    def _advance(self, u: np.ndarray) -> float:
        self._x, cost = self._zoh(self._x, u, self.disturbance)
        return -cost

    def _observation(self) -> np.ndarray:
        return self._x.astype(np.float32)

    def _extra_info(self) -> dict:
        return {"disturbance": self.disturbance}

    def _canvas(self) -> Canvas:
        width, height = self.frame_size
        half = 2.0 * max(abs(self.params.y_min), self.params.y_max)
        return Canvas(width, height, xlim=(-half, half), ylim=(-0.75 * half, 0.75 * half), background=DARK)

    def _draw(self, canvas: Canvas) -> None:
        p = self.params
        canvas.rect(p.y_min, canvas.ylim[0], p.y_max, canvas.ylim[1], GREY)
        canvas.vline(p.y_min, RED, 2)
        canvas.vline(p.y_max, RED, 2)
        canvas.vline(0.0, WHITE)
        y = float(np.clip(self._x[0], canvas.xlim[0], canvas.xlim[1]))
        length, width = 0.3 * (canvas.ylim[1] - canvas.ylim[0]), 0.15
        canvas.rect(y - width, -length / 2, y + width, length / 2, BLUE)
