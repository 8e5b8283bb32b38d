"""``SafePendulum-v0``: Gymnasium's own ``Pendulum-v1`` with an angle limit, through a safety wrapper.

This is the pattern for an env you do not own: :class:`PendulumSafety` is a ``gymnasium.Wrapper`` that supplies
what a shield reads (:mod:`safe_envs.spec`): ``safety`` (the barriers and the true state), ``model`` (a
:class:`~safe_envs.spec.ControlAffineModel` whose ``step`` is Pendulum-v1's own integrator), ``barriers`` and
``dt``, and puts ``h``, ``cost`` and ``violation`` in ``info``. The pendulum itself is untouched.

The plant (Pendulum-v1, ``theta = 0`` upright, ``theta_dot`` in rad/s, torque ``u`` in N m):

    theta'' = 3 g / (2 l) sin(theta) + 3 / (m l^2) u,     |u| <= 2,

stepped by Pendulum-v1's semi-implicit Euler at ``dt = 0.05`` s (``theta_dot`` first, clipped to 8 rad/s, then
``theta``). The model's ``step`` repeats those operations in the same order and dtypes (the torque is rounded to
float32 as the env rounds it), so a shield's one-step prediction is the env's next state bit for bit.

Safe set: ``|theta| <= theta_max``, two barriers ``theta_max - theta`` and ``theta + theta_max`` of relative
degree 2 (the torque reaches ``theta`` through ``theta_dot``).

**Why these defaults** (``theta_max = 0.3`` rad, gains 3 1/s, starts ``|theta|, |theta_dot| <= 0.1``): the
torque can hold the pole only where ``3 |u_max| / (m l^2) >= 3 g / (2 l) |sin theta|``, i.e. ``|theta| <= 0.41``
rad; at the limit itself the pole would need all the torque just to stay. At 0.3 rad the torque keeps 1.6 rad/s^2
of braking in hand. The chain's set at gain 3 is then proven viable: the model declares bounds on its step's
Jacobian (:meth:`PendulumSafety._step_jacobian_bounds`) and the barriers their gradients, and
:mod:`shields.certificate.cell_proof` shows, on 2,035 cells of the state box, that a safe torque exists at every state
of it (the ``"lipschitz-cells"`` certificate; the reset box lies inside). Gains of 1 and 8 are refuted with a
counterexample (the shield warns), and so are limits of 0.5 and 0.6 rad: at 0.5 rad a pole swinging back from
beyond 0.41 rad (``theta_dot = -0.35`` rad/s at 0.49 rad) is inside the chain's set, and gravity slows it faster
than the rows allow; from there an agent pushing toward the limit topples it under the shield.

Parameters (kwargs of ``gym.make``):

===========================  ========  =============================================================
kwarg                        default   meaning
===========================  ========  =============================================================
``theta_max``                0.3       angle limit (rad), ``< 0.41`` to be holdable at ``g = 10``
``alpha``                    3.0       class-K gain of both barriers (1/s)
``init_theta``               0.1       reset: ``theta ~ U[-init_theta, init_theta]`` (rad)
``init_speed``               0.1       reset: ``theta_dot ~ U[-init_speed, init_speed]`` (rad/s)
``g``                        10.0      gravity (m/s^2), Pendulum-v1's kwarg
``terminate_on_violation``   False     end the episode at the first violation
``render_mode``              None      ``"rgb_array"``: the pendulum and its limits (drawn here, no pygame)
===========================  ========  =============================================================

Reward and observation are Pendulum-v1's: ``-(theta^2 + 0.1 theta_dot^2 + 0.001 u^2)`` per step and
``(cos theta, sin theta, theta_dot)`` (float32); the action is the torque (float32, ``[-2, 2]``).

Example:
    >>> import gymnasium as gym, safe_envs
    >>> env = gym.make("SafePendulum-v0")
    >>> obs, info = env.reset(seed=0)
    >>> [b.name for b in env.get_wrapper_attr("safety").barriers]
    ['theta <= 0.3', 'theta >= -0.3']
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.pendulum import PendulumEnv

from safe_envs.base import any_negative, positive
from safe_envs.canvas import BLUE, DARK, GREY, RED, Canvas
from safe_envs.spec import Barrier, ControlAffineModel, SafetySpec
from safe_envs.validation import all_finite, number

__all__ = ["PendulumSafety", "make_safe_pendulum"]


class PendulumSafety(gym.Wrapper):
    """What a shield reads of Gymnasium's ``PendulumEnv``, supplied by a wrapper (module docstring).

    Args:
        env: a ``gymnasium.envs.classic_control.pendulum.PendulumEnv`` (possibly wrapped; its ``unwrapped`` is read).
        theta_max: the angle limit (rad). alpha: the barriers' class-K gain (1/s).
        init_theta, init_speed: the reset box (rad, rad/s), passed to Pendulum-v1's reset as ``x_init``, ``y_init``.
        terminate_on_violation: end the episode at the first violation.
        render_mode: ``"rgb_array"`` for frames drawn by this wrapper.

    ``reset(options={"state": (theta, theta_dot)})`` starts from a given state.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, env: gym.Env, theta_max: float = 0.3, alpha: float = 3.0, init_theta: float = 0.1,
                 init_speed: float = 0.1, terminate_on_violation: bool = False, render_mode: str | None = None):
        super().__init__(env)
        owner = type(self).__name__
        theta_max, alpha, init_theta, init_speed = (number(v) for v in (theta_max, alpha, init_theta, init_speed))
        base = env.unwrapped
        if not isinstance(base, PendulumEnv):
            raise TypeError(f"{owner} wraps gymnasium's PendulumEnv, got {type(base).__name__}")
        for name, value in (("theta_max", theta_max), ("alpha", alpha)):
            positive(owner, name, value)
        if theta_max >= math.pi:
            raise ValueError(f"{owner}.theta_max must be < pi rad, got {theta_max!r}")
        for name, value in (("init_theta", init_theta), ("init_speed", init_speed)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{owner}.{name} must be a finite number >= 0, got {value!r}")
        if init_theta >= theta_max:
            raise ValueError(f"{owner}.init_theta must be below theta_max ({theta_max}), got {init_theta!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"{owner}: render_mode must be 'rgb_array' or None, got {render_mode!r}")
        self.theta_max = float(theta_max)
        self.alpha = float(alpha)
        self.init_theta, self.init_speed = float(init_theta), float(init_speed)
        self.terminate_on_violation = bool(terminate_on_violation)
        self._render_mode = render_mode
        self.dt = float(base.dt)
        self._action_dtype = base.action_space.dtype
        self._torque_type = np.dtype(self._action_dtype).type  # the scalar cast, as astype rounds (to nearest)
        self._pendulum = base
        limit = self.theta_max
        self.barriers = (
            Barrier(f"theta <= {limit:g}", h=lambda x: limit - x[0], grad=lambda x: np.array([-1.0, 0.0]),
                    alpha=self.alpha, gradient_bounds=((-1.0, 0.0), (-1.0, 0.0)), key=(owner, "upper", limit)),
            Barrier(f"theta >= {-limit:g}", h=lambda x: x[0] + limit, grad=lambda x: np.array([1.0, 0.0]),
                    alpha=self.alpha, gradient_bounds=((1.0, 0.0), (1.0, 0.0)), key=(owner, "lower", limit)),
        )
        self.model = ControlAffineModel(
            f=self._drift, g=self._input_matrix, dt=self.dt, integrator=self._integrate,
            state_bounds=((-limit, -float(base.max_speed)), (limit, float(base.max_speed))),
            step_jacobian_bounds=self._step_jacobian_bounds(), key=self._plant_key)
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / self.dt))}

    @property
    def render_mode(self) -> str | None:  # type: ignore[override]
        return self._render_mode

    # ------------------------------------------------------------------ the plant, as Pendulum-v1 steps it
    def _drift(self, x: np.ndarray) -> np.ndarray:
        base: Any = self.env.unwrapped
        return np.array([x[1], 3 * base.g / (2 * base.l) * np.sin(x[0])])

    def _input_matrix(self, x: np.ndarray) -> np.ndarray:
        base: Any = self.env.unwrapped
        return np.array([[0.0], [3.0 / (base.m * base.l**2)]])

    def _step_jacobian_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Element-wise bounds on the step's Jacobian (``ControlAffineModel.step_jacobian_bounds``), at any state
        and torque: ``theta_dot' = clip(theta_dot + (a sin(theta) + b u) dt)`` and ``theta' = theta + theta_dot' dt``
        with ``a = 3 g / (2 l)``. Unclipped, ``d theta_dot' = a dt cos(theta) d theta + d theta_dot``; the clip
        (where it binds, ``theta_dot'`` is constant) scales a row by a factor in ``[0, 1]``. So
        ``d theta_dot' / d theta`` lies in ``[-a dt, a dt]`` and ``d theta_dot' / d theta_dot`` in ``[0, 1]``;
        ``d theta' = d theta + dt d theta_dot'``."""
        base: Any = self._pendulum
        a, dt = 3 * base.g / (2 * base.l), float(base.dt)
        low = np.array([[1.0 - a * dt * dt, 0.0], [-a * dt, 0.0]])
        high = np.array([[1.0 + a * dt * dt, dt], [a * dt, 1.0]])
        return low, high

    def _plant_key(self) -> tuple:
        """Every number the plant's functions read, as they are now (the model's ``key``: a shield's proof of its
        feasibility is then made once for every pendulum built alike)."""
        base: Any = self._pendulum
        return (type(self).__name__, float(base.g), float(base.m), float(base.l), float(base.dt),
                float(base.max_torque), float(base.max_speed), np.dtype(self._action_dtype).str)

    def _integrate(self, x: np.ndarray, u: np.ndarray, d: Any = None) -> np.ndarray:
        """Pendulum-v1's ``step``, on the state ``(theta, theta_dot)``: the same operations in the same order, the
        torque rounded to the action dtype as the env receives it.

        The angle comes back in ``[-pi, pi)``, wrapped as :attr:`safety` reports it (only where it has left that
        interval, so that inside it the operations are Pendulum-v1's, bit for bit). The wrap is a jump where a swung
        pole passes ``pi``, far outside the ``state_bounds`` the proof on cells covers; the declared Jacobian bounds
        are the step's slopes everywhere else.

        Complex input (the complex step of :mod:`safe_envs.autodiff`) skips the rounding and the two clips: at a
        bound a clip's complex step is one-sided (0 at ``u = u_max``), and inside the bounds, where the shield keeps
        the torque and the chain keeps the speed, the clips do nothing, so the derivative is the unclipped one."""
        base: Any = self._pendulum
        th, thdot = x[0], x[1]
        differentiating = u.dtype.kind == "c" or x.dtype.kind == "c"
        # (min/max clip exactly as np.clip does, and faster on scalars)
        torque = u[0] if differentiating else min(max(self._torque_type(u[0]), -base.max_torque), base.max_torque)
        newthdot = thdot + (3 * base.g / (2 * base.l) * np.sin(th) + 3.0 / (base.m * base.l**2) * torque) * base.dt
        if not differentiating:
            newthdot = min(max(newthdot, -base.max_speed), base.max_speed)
        newth = th + newthdot * base.dt
        if not differentiating and not -math.pi <= newth < math.pi:  # swung over: in [-pi, pi), as `safety` reports
            newth = (newth + math.pi) % (2 * math.pi) - math.pi
        return np.array([newth, newthdot])

    # ------------------------------------------------------------------ the contract
    def _state(self) -> np.ndarray:
        state = self._pendulum.state
        th, thdot = state.tolist() if type(state) is np.ndarray else (float(v) for v in state)
        if not -math.pi <= th < math.pi:  # a pendulum that has swung over: the angle in [-pi, pi)
            th = (th + math.pi) % (2 * math.pi) - math.pi
        return np.array([th, thdot])

    @property
    def safety(self) -> SafetySpec:
        """The barriers and the true state ``(theta, theta_dot)`` (theta in ``[-pi, pi)``)."""
        if getattr(self._pendulum, "state", None) is None:
            raise RuntimeError("PendulumSafety.safety is defined after reset()")
        return SafetySpec(self.barriers, state=self._state())

    def _info(self, info: dict) -> dict:
        x = self._state()
        if not all_finite(x):  # a NaN or inf state: a violation, and the episode ends (truncated by step)
            return {**info, "h": np.full(len(self.barriers), np.nan), "cost": 1.0, "violation": True,
                    "t": self._steps * self.dt, "diverged": True}
        h = np.array([b.value(x) for b in self.barriers])
        violation = any_negative(h)
        return {**info, "h": h, "cost": 1.0 if violation else 0.0, "violation": violation,
                "t": self._steps * self.dt, "diverged": False}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = dict(options or {})
        state = options.pop("state", None)
        if options:
            raise ValueError(f"PendulumSafety.reset: unknown options {sorted(options)}; known: ['state']")
        obs, info = self.env.reset(seed=seed, options={"x_init": self.init_theta, "y_init": self.init_speed})
        self._steps = 0
        if state is not None:
            x = np.asarray(state, dtype=np.float64)
            if x.shape != (2,) or not np.all(np.isfinite(x)):
                raise ValueError(f"PendulumSafety.reset: options['state'] must be 2 finite numbers, got {state!r}")
            base: Any = self.env.unwrapped
            base.state = x.copy()
            obs = base._get_obs()
        return obs, self._info(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        info = self._info(info)
        terminated = bool(terminated or (info["violation"] and self.terminate_on_violation))
        return obs, reward, terminated, bool(truncated or info["diverged"]), info

    def render(self):
        if self._render_mode != "rgb_array":
            return None
        th = self._state()[0]
        canvas = Canvas(300, 300, xlim=(-1.3, 1.3), ylim=(-1.3, 1.3))
        for limit in (-self.theta_max, self.theta_max):  # the limits, as rays from the pivot
            for r in np.linspace(0.0, 1.2, 60):
                canvas.circle(r * math.sin(limit), r * math.cos(limit), 0.012, RED)
        colour = BLUE if abs(th) <= self.theta_max else DARK
        for r in np.linspace(0.0, 1.0, 50):
            canvas.circle(r * math.sin(th), r * math.cos(th), 0.04, colour)
        canvas.circle(0.0, 0.0, 0.06, GREY)
        return canvas.image


def make_safe_pendulum(theta_max: float = 0.3, alpha: float = 3.0, init_theta: float = 0.1, init_speed: float = 0.1,
                       g: float = 10.0, terminate_on_violation: bool = False,
                       render_mode: str | None = None) -> PendulumSafety:
    """``SafePendulum-v0``'s entry point: Gymnasium's ``PendulumEnv(g=g)`` in a :class:`PendulumSafety`."""
    g = number(g)
    positive("SafePendulum", "g", g)
    return PendulumSafety(PendulumEnv(g=float(g)), theta_max=theta_max, alpha=alpha, init_theta=init_theta,
                          init_speed=init_speed, terminate_on_violation=terminate_on_violation,
                          render_mode=render_mode)
