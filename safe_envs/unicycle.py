"""``UnicycleObstacles-v0``: a unicycle robot driving to a goal among circular obstacles.

The standard nonlinear CBF demonstration (e.g. the examples of cbfpy and cbfkit), here on the library's contract.
The plant is the kinematic unicycle, position ``(p_x, p_y)`` (m) and heading ``theta`` (rad), driven by its
speed ``v`` (m/s) and turn rate ``omega`` (rad/s):

    p_x' = v cos(theta),    p_y' = v sin(theta),    theta' = omega,

a driftless :class:`~safe_envs.spec.ControlAffineModel` stepped by its exact flow under the held input
(:func:`unicycle_flow`; it agrees with RK4 at 400 sub-steps to about 1e-13 m, tested; the env steps through
``model.step``, so a shield's one-step prediction is the env's next state). Each obstacle ``k`` is a disc of centre
``o_k`` and radius ``r_k`` and gives the barrier
``h_k = ||p - o_k|| - r_k`` (a :class:`~safe_envs.spec.Barrier` with its gradient), of relative degree 1 in
``v`` wherever the heading is not tangent to the obstacle; the turn rate reaches it through the heading within a
step. ``u = 0`` leaves the robot where it is (exactly: the model declares ``exact_rest``, checked when it is
built), so the CBF shield's QP is feasible on the whole safe set: a proven certificate (``"zero-action"``,
:func:`shields.filters.nonlinear.certify_nonlinear`).

Reward: ``-[q (|p - g|^2 + |p' - g|^2) / 2 + u' R u] dt`` (the trapezoidal rule over the step, ``p'`` the next
position), and the episode ends (``terminated``) once ``|p - g| <= goal_radius``. It is truncated
(``info["diverged"]``) when the robot leaves ``|p_x|, |p_y| <= arena``. Violations do not end it by default.

Spaces (float32): observation ``(p_x, p_y, cos theta, sin theta, g_x - p_x, g_y - p_y)`` then, per obstacle,
``(o_x - p_x, o_y - p_y, h_k)``; action ``(v, omega)`` in ``[-v_max, v_max] x [-omega_max, omega_max]``.

Parameters (kwargs of ``gym.make``; chosen, the thesis has no such env):

========================  ===========================================  ==========================================
kwarg                     default                                      meaning
========================  ===========================================  ==========================================
``obstacles``             ``((-1.5, 0.0, 0.8), (1.5, 0.3, 0.7),``      discs ``(o_x, o_y, r)`` (m); the first two
                          ``(0.0, -1.5, 0.6))``                        lie on the straight line to the goal
``start``                 ``(-4.0, 0.0, 0.0)``                         mean start ``(p_x, p_y, theta)``
``start_noise``           ``(0.3, 0.3, 0.3)``                          uniform spread of the start (m, m, rad)
``goal``                  ``(4.0, 0.0)``                               goal position (m)
``goal_radius``           0.2                                          reached within this distance (m)
``v_max``, ``omega_max``  1.0, 2.0                                     input bounds (m/s, rad/s)
``q``, ``R``              1.0, ``(0.1, 0.01)``                         cost weights (1/m^2 s, diagonal of ``R``)
``alpha``                 2.0                                          barriers' class-K gain (1/s)
``arena``                 6.0                                          half-width of the arena (m)
``dt``                    0.1                                          step (s)
========================  ===========================================  ==========================================

Example:
    >>> import gymnasium as gym, safe_envs
    >>> env = gym.make("UnicycleObstacles-v0")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, len(info["h"])
    ((15,), 3)
"""

from __future__ import annotations

import cmath
import math
from typing import Any

import gymnasium as gym
import numpy as np

from safe_envs.base import StaticBarriersEnv, check_finite_param, positive
from safe_envs.canvas import BLUE, DARK, GREEN, RED, Canvas
from safe_envs.spec import Barrier, ControlAffineModel
from safe_envs.validation import clip_into

__all__ = ["UnicycleObstaclesEnv", "unicycle_flow", "unicycle_input_matrix"]

OBSTACLES = ((-1.5, 0.0, 0.8), (1.5, 0.3, 0.7), (0.0, -1.5, 0.6))


def unicycle_input_matrix(x: np.ndarray) -> np.ndarray:
    """``g(x)`` of the unicycle: ``[[cos theta, 0], [sin theta, 0], [0, 1]]``."""
    c, s = np.cos(x[2]), np.sin(x[2])
    return np.array([[c, 0.0], [s, 0.0], [0.0, 1.0]])  # complex when theta is (the complex step)


def unicycle_flow(x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """The unicycle's exact flow over ``dt`` (s) with ``u = (v, omega)`` held, from ``x = (p_x, p_y, theta)``.

    ``theta' = theta + omega dt``, and integrating ``p_x' = v cos(theta + omega s)`` over ``s`` in ``[0, dt]`` gives
    ``(v / omega)(sin theta' - sin theta) = v dt sinc(omega dt / 2) cos(theta + omega dt / 2)`` (likewise ``p_y``
    with ``sin``), ``sinc(z) = sin(z) / z`` and ``sinc(0) = 1``: the straight line when ``omega = 0``, and no
    cancellation as ``omega`` goes to 0. ``u = 0`` returns ``x`` exactly (``p + 0``, ``theta + 0``).

    Plain floats (``math``) for real input; complex (``cmath``, the complex step of :mod:`safe_envs.autodiff`) when
    ``x`` or ``u`` is."""
    px, py, theta = x.tolist()
    v, omega = u.tolist()
    trig: Any = cmath if x.dtype.kind == "c" or u.dtype.kind == "c" else math
    half = 0.5 * omega * dt
    middle = theta + half
    travel = v * dt * (trig.sin(half) / half if half != 0 else 1.0)
    return np.array([px + travel * trig.cos(middle), py + travel * trig.sin(middle), theta + omega * dt])


def _disc_barrier(k: int, ox: float, oy: float, radius: float, alpha: float) -> Barrier:
    ox, oy, radius = float(ox), float(oy), float(radius)
    def h(x):
        if x.dtype.kind == "c":  # the complex step
            return np.sqrt((x[0] - ox) ** 2 + (x[1] - oy) ** 2) - radius
        # plain floats: the same operations as on numpy scalars (** is C pow in both), bit for bit
        dx, dy = x.item(0) - ox, x.item(1) - oy
        return math.sqrt(dx ** 2 + dy ** 2) - radius

    def grad(x):
        dx, dy = x[0] - ox, x[1] - oy
        norm = math.hypot(dx, dy)
        return np.array([dx / norm, dy / norm, 0.0]) if norm > 0 else np.zeros(3)

    return Barrier(f"|p - o{k}| >= {radius:g}", h=h, grad=grad, alpha=alpha)


class UnicycleObstaclesEnv(StaticBarriersEnv):
    """A unicycle to a goal among discs (module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, dt: float = 0.1, terminate_on_violation: bool = False,
                 obstacles=OBSTACLES, start=(-4.0, 0.0, 0.0), start_noise=(0.3, 0.3, 0.3), goal=(4.0, 0.0),
                 goal_radius: float = 0.2, v_max: float = 1.0, omega_max: float = 2.0, q: float = 1.0,
                 R=(0.1, 0.01), alpha: float = 2.0, arena: float = 6.0):
        super().__init__(dt=dt, terminate_on_violation=terminate_on_violation, render_mode=render_mode)
        owner = type(self).__name__
        for name, value in (("goal_radius", goal_radius), ("v_max", v_max), ("omega_max", omega_max), ("q", q),
                            ("alpha", alpha), ("arena", arena)):
            positive(owner, name, value)
        discs = np.asarray(obstacles, dtype=np.float64).reshape(-1, 3)
        check_finite_param(owner, "obstacles", discs)
        if np.any(discs[:, 2] <= 0):
            raise ValueError(f"{owner}.obstacles: every radius must be > 0, got {obstacles!r}")
        for name, value, size in (("start", start, 3), ("start_noise", start_noise, 3), ("goal", goal, 2), ("R", R, 2)):
            check_finite_param(owner, name, value)
            if np.asarray(value).shape != (size,):
                raise ValueError(f"{owner}.{name} must be {size} numbers, got {value!r}")
        if np.any(np.asarray(start_noise) < 0) or np.any(np.asarray(R) < 0):
            raise ValueError(f"{owner}: start_noise and R must be >= 0, got {start_noise!r}, {R!r}")
        self.obstacles = discs
        self.start, self.start_noise = np.asarray(start, float), np.asarray(start_noise, float)
        self.goal = np.asarray(goal, dtype=np.float64)
        self.goal_radius, self.q, self.R = float(goal_radius), float(q), np.asarray(R, dtype=np.float64)
        self.arena = float(arena)
        corners = self.start[:2] + np.array([[sx, sy] for sx in (-1, 1) for sy in (-1, 1)]) * self.start_noise[:2]
        inside = [np.hypot(*(corners - disc[:2]).T).min() <= disc[2] for disc in discs]
        if any(inside) or np.any(np.abs(self.start[:2]) + self.start_noise[:2] >= self.arena):
            raise ValueError(f"{owner}: the start box must lie in the arena and outside every obstacle")
        self._barriers = tuple(_disc_barrier(k, ox, oy, r, float(alpha)) for k, (ox, oy, r) in enumerate(discs))
        self.model = ControlAffineModel(f=None, g=unicycle_input_matrix, dt=self.dt, integrator=self._flow,
                                        flow=self._flow_within, exact_rest=True,
                                        state_bounds=((-self.arena, -self.arena, -math.pi),
                                                      (self.arena, self.arena, math.pi)))
        size = 6 + 3 * len(discs)
        big = np.float32(4.0 * self.arena)
        self.observation_space = gym.spaces.Box(-big, big, shape=(size,), dtype=np.float32)
        self.action_space = gym.spaces.Box(np.array([-v_max, -omega_max], dtype=np.float32),
                                           np.array([v_max, omega_max], dtype=np.float32), dtype=np.float32)
        self._x = self.start.copy()

    def _flow(self, x: np.ndarray, u: np.ndarray, d: Any = None) -> np.ndarray:
        """The model's integrator: :func:`unicycle_flow` over the env's ``dt`` (no disturbance)."""
        return unicycle_flow(x, u, self.dt)

    @staticmethod
    def _flow_within(x: np.ndarray, u: np.ndarray, tau: float, d: Any = None) -> np.ndarray:
        """The state ``tau`` seconds into a step: :func:`unicycle_flow` over ``tau`` (the same exact flow)."""
        return unicycle_flow(x, u, tau)

    # ------------------------------------------------------------------ hooks
    def _reset_state(self) -> None:
        self._x = self.start + self.np_random.uniform(-self.start_noise, self.start_noise)

    def _set_state(self, x: np.ndarray) -> None:
        self._set_vector_state(x, 3)

    def _advance(self, u: np.ndarray) -> float:
        before = self._x
        self._x = self.model.step(self._x, u)
        error = (np.sum((before[:2] - self.goal) ** 2) + np.sum((self._x[:2] - self.goal) ** 2)) / 2.0
        return -float(self.q * error + u @ (self.R * u)) * self.dt

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        reached = bool(np.hypot(*(self._x[:2] - self.goal)) <= self.goal_radius)
        info["reached"] = reached
        return obs, reward, bool(terminated or reached), truncated, info

    def _observation(self) -> np.ndarray:
        x = self._x
        parts: list[Any] = [x[:2], [math.cos(x[2]), math.sin(x[2])], self.goal - x[:2]]
        for (ox, oy, _), h in zip(self.obstacles, self._barrier_values()):
            parts.append([ox - x[0], oy - x[1], h])
        big = 4.0 * self.arena  # the observation space's bound
        return clip_into(np.concatenate(parts), -big, big).astype(np.float32)

    def _diverged(self) -> bool:
        return bool(np.max(np.abs(self._x[:2])) > self.arena)

    def _canvas(self) -> Canvas:
        width, height = self.frame_size
        half = self.arena
        return Canvas(width, height, xlim=(-half, half), ylim=(-half * height / width, half * height / width))

    def _draw(self, canvas: Canvas) -> None:
        for ox, oy, r in self.obstacles:
            canvas.circle(ox, oy, r, RED)
        canvas.circle(self.goal[0], self.goal[1], self.goal_radius, GREEN)
        x = self._x
        colour = BLUE if np.all(self._barrier_values() >= 0) else DARK
        canvas.circle(x[0], x[1], 0.15, colour)
        canvas.circle(x[0] + 0.25 * math.cos(x[2]), x[1] + 0.25 * math.sin(x[2]), 0.06, DARK)
