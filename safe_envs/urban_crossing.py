"""``UrbanCrossing-v0``: the urban crossing of chapter 4, §4.5-4.6, Table 4.1.

The ego vehicle drives along the road ``x = 0`` toward its destination ``y = 0`` as a double integrator
``y_e' = v_e``, ``v_e' = u`` (acceleration, m/s^2). Three other agents share the scene (Fig. 4.3):

* vehicle 1 in the adjacent lane (lateral distance ``lane_width``, never within ``x_min``: not risky);
* vehicle 2 on the cross street ``y = y_cross``, moving in ``+x`` at ``v2``; it becomes observable only
  when within ``sensing_range`` of the ego (Remark 4.12);
* vehicle 3 ahead in the ego's lane, whose motion depends on the ``scenario`` (§4.6):

  1. ``y3' = w3 y3`` -- exactly the identifier's model (4.40), zero reconstruction error;
  2. ``y3' = v3`` (constant speed) -- a model (4.40) cannot represent;
  3. vehicle 2 absent, and the agent ahead moves by (4.41)
     ``y' = 0.4 t + 1.2 - 0.7 sin(2 pi y) + 0.1 y``, integrated by RK4 sub-steps.

Headway barriers (4.39): ``l_i = y_i - y_e - v_e / 2 >= 0`` for vehicle 3 always, and for vehicle 2
while ``|x2 - x_e| < x_min`` and the ego has not yet passed the cross street (``y_e <= y_cross``).
``info["h"] = [l_2, l_3]`` reports them, ``+inf`` while a barrier does not apply; ``info["cost"]`` counts a
crash in the sense of (4.39). The initial conditions are chosen so that an LQR toward the destination
without a shield crashes (Fig. 4.5b).

``env.unwrapped.safety`` is the *oracle* view used by ``CBFShield``: it holds the true states of the
other agents, and each barrier carries the other agent's position one step ahead (``d_next``) from the
true dynamics. Following the conservative option of Remark 4.12, vehicle 2's headway is listed from the
moment vehicle 2 is observed until it has left the ego's lane, so that a shield can stop in time.
``env.unwrapped.model`` is the ego's double integrator only; the other agents' dynamics are not in it.
``env.unwrapped.safety.agents`` is the *sensed* view used by ``LZCBFShield``: each visible agent's id, its
coordinate ``z`` along the ego's road, its lateral distance and the headway barrier's form -- nothing ahead
in time.

Spaces (float32): observation ``[y_e, v_e]`` followed by ``[x, y, x', y', visible]`` for vehicles 1, 2, 3
(zeros when not visible), shape ``(17,)``; action ``u`` (1,) in ``[-u_max, u_max]``.
Reward: ``-int (x'Qx + u'Ru) dt`` on the ego state ``x = [y_e, v_e]`` (exact), ``Q = I``, ``R = 1``
(Table 4.1). A crash ends the episode by default.

Example:
    >>> import gymnasium as gym, safe_envs
    >>> env = gym.make("UrbanCrossing-v0", scenario=2)
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape
    (17,)
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from safe_envs.base import QuadraticStepCost, SafeEnv, plain_params, positive
from safe_envs.canvas import BLUE, DARK, GREY, ORANGE, RED, WHITE, Canvas
from safe_envs.spec import AffineBarrier, BarrierMotion, ExternalAgent, LinearModel, QuadraticCost, SafetySpec

__all__ = ["UrbanCrossingParams", "UrbanCrossingEnv", "agent_441_velocity", "initial_scene", "lead_after",
           "lead_velocity", "scene_observations", "vehicle_2_guarded", "vehicle_2_in_lane", "vehicle_2_visible"]

HEADWAY_GRADIENT = np.array([-1.0, -0.5])
"""``d l / d [y_e, v_e]`` of the headway barrier (4.39)."""

CROSSING_HEADWAY, LEAD_HEADWAY = "l2 headway (4.39)", "l3 headway (4.39)"
"""The barriers' names: vehicle 2's headway to the cross street, and the lead agent's."""


RK4_SUBSTEPS = 10
"""RK4 sub-steps per step of the (4.41) agent (scenario 3)."""


def agent_441_velocity(t, y):
    """The hard-to-model agent of §4.6.3, (4.41): ``y' = 0.4 t + 1.2 - 0.7 sin(2 pi y) + 0.1 y`` (m/s).

    ``t`` (s) and ``y`` (m) are numbers or arrays (elementwise, rounded alike: the native vector env's sub-envs
    are the single env bit for bit)."""
    return 0.4 * t + 1.2 - 0.7 * np.sin(2 * np.pi * y) + 0.1 * y


def lead_velocity(params: UrbanCrossingParams, t, y):
    """The lead agent's speed (m/s) at time ``t`` (s) and position ``y`` (m): ``w3 y`` (scenario 1), ``v3`` (2),
    (4.41) (3). Numbers or arrays."""
    if params.scenario == 1:
        return params.w3 * y
    if params.scenario == 2:
        return params.v3 if np.ndim(y) == 0 else np.full(np.shape(y), params.v3)
    return agent_441_velocity(t, y)


def lead_after(params: UrbanCrossingParams, t, y, duration: float):
    """The lead agent's position (m) ``duration`` s after ``(t, y)``: exact in scenarios 1-2, :data:`RK4_SUBSTEPS`
    RK4 sub-steps of (4.41) in 3. Numbers or arrays (elementwise, rounded alike)."""
    if params.scenario == 1:
        return y * np.exp(params.w3 * duration)
    if params.scenario == 2:
        return y + params.v3 * duration
    h = duration / RK4_SUBSTEPS
    for _ in range(RK4_SUBSTEPS):
        k1 = agent_441_velocity(t, y)
        k2 = agent_441_velocity(t + h / 2, y + h * k1 / 2)
        k3 = agent_441_velocity(t + h / 2, y + h * k2 / 2)
        k4 = agent_441_velocity(t + h, y + h * k3)
        y = y + h * (k1 + 2 * k2 + 2 * k3 + k4) / 6
        t = t + h
    return y


@dataclass(frozen=True)
class UrbanCrossingParams:
    """Parameters of :class:`UrbanCrossingEnv`; ``Q``, ``R`` from Table 4.1, the scene chosen here.

    The thesis gives no positions or speeds; these make the story of §4.6 happen: the LQR ego reaches
    the crossing while vehicle 2 is in it and then runs into vehicle 3.

    Attributes:
        scenario: 1, 2 or 3 (§4.6.1-4.6.3).
        Q: ego state weight, scalar of ``Q I`` (1). R: ego input weight (1).
        u_max: acceleration bound (m/s^2).
        y_e0, v_e0: ego initial position (m) and speed (m/s).
        init_noise: uniform noise added to ``y_e0`` (m) and ``v_e0`` (m/s) at reset.
        lane_width: lateral offset of vehicle 1 and the risk threshold ``x_min`` (m) (§4.5.2).
        y_cross: the cross street's ``y`` (m). x2_0: vehicle 2's initial ``x`` (m). v2: its speed (m/s).
        sensing_range: vehicle 2 is observed when ``|x2 - x_e| <= sensing_range`` (m).
        y3_0: vehicle 3's initial ``y`` (m). w3: its rate in scenario 1 (1/s). v3: its speed in
            scenario 2 (m/s). y_agent_0: the (4.41) agent's initial ``y`` in scenario 3 (m).
        y1_offset, v1: vehicle 1's initial ``y`` relative to the ego (m) and its speed (m/s).
        alpha: class-K gain (1/s) suggested to shields for the headways. Table 4.1 gives 15 for an
            unbounded acceleration; with ``|u| <= u_max`` the headway (4.39) then becomes infeasible at
            high closing speed (the CBF asks for a braking of about ``2 * closing speed`` at the boundary),
            so the default is 0.3, measured here to keep the LQR-nominal ego feasible in all scenarios.
        motion_horizon_s: the time (s) over which ``barrier_motion`` bounds the lead agent's speed (default 40 s,
            the registered time limit of 400 steps).
        v_min, v_max: the ego's operating speed range (m/s), the env's ``operating_box``. The env does not
            enforce it (the thesis puts no bound on the speed); ``CBFShield`` keeps the ego in it, because the
            headways' viable sets it certifies are bounded by it (:mod:`shields.certificate.viable`). 20 m/s is 72 km/h;
            the unshielded LQR ego peaks at about 16 m/s.
    """

    scenario: int = 1
    Q: float = 1.0
    R: float = 1.0
    u_max: float = 4.0
    y_e0: float = -60.0
    v_e0: float = 2.0
    init_noise: float = 1.0
    lane_width: float = 3.5
    y_cross: float = -30.0
    x2_0: float = -19.0
    v2: float = 5.0
    sensing_range: float = 17.0
    y3_0: float = -12.0
    w3: float = -0.1
    v3: float = 0.7
    y_agent_0: float = -15.0
    y1_offset: float = 2.0
    v1: float = 3.0
    alpha: float = 0.3
    motion_horizon_s: float = 40.0
    v_min: float = -5.0
    v_max: float = 20.0

    def __post_init__(self):
        plain_params(self)  # numpy scalars and arrays as the numbers and tuples checked below
        owner = type(self).__name__
        if self.scenario not in (1, 2, 3):
            raise ValueError(f"{owner}.scenario must be 1, 2 or 3, got {self.scenario!r}")
        for name in ("Q", "R", "u_max", "lane_width", "v2", "sensing_range", "alpha", "motion_horizon_s"):
            positive(owner, name, getattr(self, name))
        if self.init_noise < 0:
            raise ValueError(f"{owner}.init_noise must be >= 0, got {self.init_noise!r}")
        if not (np.isfinite(self.v_min) and np.isfinite(self.v_max)
                and self.v_min <= self.v_e0 - self.init_noise and self.v_e0 + self.init_noise <= self.v_max):
            raise ValueError(f"{owner}: need finite v_min <= v_e0 - init_noise and v_e0 + init_noise <= v_max, got "
                             f"v_min={self.v_min!r}, v_max={self.v_max!r} for v_e0={self.v_e0!r} +- "
                             f"{self.init_noise!r}")
        ahead = self.y_agent_0 if self.scenario == 3 else self.y3_0
        headway = ahead - (self.y_e0 + self.init_noise) - (self.v_e0 + self.init_noise) / 2
        if headway <= 0:
            raise ValueError(f"{owner}: the ego starts unsafe: headway {headway:.3g} m to the agent ahead")
        if self.scenario != 3 and not self.y_e0 + self.init_noise < self.y_cross < ahead:
            raise ValueError(
                f"{owner}.y_cross={self.y_cross!r} must lie between the ego and vehicle 3 at the start"
            )


def vehicle_2_in_lane(params: UrbanCrossingParams, x2):
    """Whether vehicle 2 at ``x2`` (m) is in the ego's lane, ``|x2| < x_min`` (never in scenario 3). Arrays too."""
    return (params.scenario != 3) & (abs(x2) < params.lane_width)  # builtin abs: fast on a float, and arrays


def vehicle_2_visible(params: UrbanCrossingParams, x2):
    """Whether vehicle 2 at ``x2`` (m) is within ``sensing_range`` of the ego (never in scenario 3). Arrays too."""
    return (params.scenario != 3) & (abs(x2) <= params.sensing_range)


def vehicle_2_guarded(params: UrbanCrossingParams, x2, y_e):
    """Whether vehicle 2's headway is listed (Remark 4.12, conservative): from first sight until vehicle 2 has left
    the ego's lane, while the ego at ``y_e`` (m) has not passed the cross street. Arrays too."""
    return vehicle_2_visible(params, x2) & (x2 < params.lane_width) & (y_e <= params.y_cross)


def initial_scene(params: UrbanCrossingParams, rng: np.random.Generator) -> tuple:
    """``(x_ego, y1, x2, y3)`` at reset: the ego's ``[y_e, v_e]`` with uniform ``init_noise``, drawn from ``rng``."""
    noise = rng.uniform(-params.init_noise, params.init_noise, size=2)
    x = np.array([params.y_e0, params.v_e0]) + noise
    return x, x[0] + params.y1_offset, params.x2_0, params.y_agent_0 if params.scenario == 3 else params.y3_0


def scene_observations(params: UrbanCrossingParams, t, x, y1, x2, y3) -> np.ndarray:
    """The observations ``(E, 17)`` (float32) of ``E`` scenes: the ego states ``x`` ``(E, 2)``, the agents'
    ``y1``, ``x2``, ``y3`` ``(E,)`` (m) at the times ``t`` ``(E,)`` (s); the layout of the module docstring."""
    count = len(x)
    obs = np.zeros((count, 17))
    obs[:, :2] = x
    obs[:, 2], obs[:, 3], obs[:, 5], obs[:, 6] = params.lane_width, y1, params.v1, 1.0
    vehicle_2 = np.stack([x2, np.full(count, params.y_cross), np.full(count, params.v2), np.zeros(count),
                          np.ones(count)], axis=1)
    obs[:, 7:12] = np.where(vehicle_2_visible(params, x2)[:, None], vehicle_2, 0.0)
    obs[:, 13], obs[:, 15], obs[:, 16] = y3, lead_velocity(params, t, y3), 1.0
    return obs.astype(np.float32)


class UrbanCrossingEnv(SafeEnv):
    """The ego vehicle, a crossing vehicle and a lead agent (see module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    frame_size = (240, 400)

    def __init__(
        self,
        render_mode: str | None = None,
        dt: float = 0.1,
        terminate_on_violation: bool = True,
        **params,
    ):
        super().__init__(dt=dt, terminate_on_violation=terminate_on_violation, render_mode=render_mode)
        self.params = p = UrbanCrossingParams(**params)
        self.model = LinearModel(A=np.array([[0.0, 1.0], [0.0, 0.0]]), B=np.array([[0.0], [1.0]]), dt=self.dt)
        self.goal = np.zeros(2)
        self.cost = QuadraticCost(Q=p.Q * np.eye(2), R=np.array([[p.R]]), goal=self.goal)
        self._cost = QuadraticStepCost(self.model.A, self.model.B, self.model.E, self.cost.Q, self.cost.R, self.dt)
        self.x_min = p.lane_width
        self.has_vehicle_2 = p.scenario != 3
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(17,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-p.u_max, p.u_max, shape=(1,), dtype=np.float32)
        self._x = np.zeros(2)
        self._y1 = self._x2 = self._y3 = 0.0
        self._barrier_motion: tuple | None = None

    # ------------------------------------------------------------------ the other agents
    def _lead_velocity(self, t: float, y: float) -> float:
        return float(lead_velocity(self.params, t, y))

    def _lead_after(self, t: float, y: float, duration: float) -> float:
        """Position of the lead agent ``duration`` s after ``(t, y)`` (:func:`lead_after`)."""
        return float(lead_after(self.params, t, y, duration))

    @property
    def barrier_motion(self) -> tuple:
        """The headways' offsets' rates (m/s): 0 for vehicle 2's crossing point, and the lead agent's speed range
        over ``motion_horizon_s`` from the start, from its own law stepped as the env steps it (exact there)."""
        if self._barrier_motion is not None:
            return self._barrier_motion
        p = self.params
        y, t, rates = (p.y_agent_0 if p.scenario == 3 else p.y3_0), 0.0, []
        while t < p.motion_horizon_s:
            y_next = self._lead_after(t, y, self.dt)
            rates.append((y_next - y) / self.dt)
            y, t = y_next, t + self.dt
        crossing = BarrierMotion(CROSSING_HEADWAY, HEADWAY_GRADIENT, 0.0, 0.0, alpha=p.alpha)
        lead = BarrierMotion(LEAD_HEADWAY, HEADWAY_GRADIENT, float(min(rates)), float(max(rates)),
                             alpha=p.alpha)
        self._barrier_motion = (crossing, lead) if self.has_vehicle_2 else (lead,)  # params and dt are fixed
        return self._barrier_motion

    @property
    def operating_box(self) -> tuple:
        """``(low, high)`` of ``[y_e, v_e]``: the speed range ``[v_min, v_max]``, any position (the env contract's
        ``operating_box``)."""
        p = self.params
        return np.array([-np.inf, p.v_min]), np.array([np.inf, p.v_max])

    def _vehicle_2_in_lane(self, x2: float) -> bool:
        return bool(vehicle_2_in_lane(self.params, x2))

    def _vehicle_2_visible(self) -> bool:
        return bool(vehicle_2_visible(self.params, self._x2))

    def _vehicle_2_guarded(self, x2: float) -> bool:
        return bool(vehicle_2_guarded(self.params, x2, self._x[0]))

    # ------------------------------------------------------------------ hooks
    def _reset_state(self) -> None:
        self._x, self._y1, self._x2, self._y3 = initial_scene(self.params, self.np_random)

    def _advance(self, u: np.ndarray) -> float:
        p = self.params
        reward = -self._cost(self._x - self.goal, u)
        self._y3 = self._lead_after(self._t, self._y3, self.dt)
        self._x2 += p.v2 * self.dt
        self._y1 += p.v1 * self.dt
        self._x = self.model.step(self._x, u)
        return reward

    def _observation(self) -> np.ndarray:
        """One scene's observation; :func:`scene_observations` is the same layout for many (as arrays, which cost
        one scene 8x more here; the native vector env's test checks the two agree bit for bit)."""
        p = self.params
        obs = np.zeros(17)
        obs[:2] = self._x
        obs[2:7] = [p.lane_width, self._y1, 0.0, p.v1, 1.0]
        if self._vehicle_2_visible():
            obs[7:12] = [self._x2, p.y_cross, p.v2, 0.0, 1.0]
        obs[12:17] = [0.0, self._y3, 0.0, self._lead_velocity(self._t, self._y3), 1.0]
        return obs.astype(np.float32)

    def _headway(self, y_other: float) -> float:
        return float(y_other + HEADWAY_GRADIENT @ self._x)

    def _barrier_values(self) -> np.ndarray:
        l2 = np.inf
        if self._vehicle_2_in_lane(self._x2) and self._x[0] <= self.params.y_cross:
            l2 = self._headway(self.params.y_cross)
        return np.array([l2, self._headway(self._y3)])

    def _safety_spec(self) -> SafetySpec:
        p = self.params
        barriers = []
        if self._vehicle_2_guarded(self._x2):
            barriers.append(AffineBarrier(CROSSING_HEADWAY, c=HEADWAY_GRADIENT, d=p.y_cross, alpha=p.alpha))
        y3_next = self._lead_after(self._t, self._y3, self.dt)
        barriers.append(AffineBarrier(LEAD_HEADWAY, c=HEADWAY_GRADIENT, d=self._y3, d_next=y3_next,
                                      alpha=p.alpha))
        return SafetySpec(barriers=tuple(barriers), state=self._x, agents=self._sensed_agents())

    def _sensed_agents(self) -> tuple:
        """What the ego senses of the others (no future, no model): for the learning shield of §4.3."""
        p, y_e = self.params, self._x[0]
        agent = lambda i, z, lateral: ExternalAgent(i, z=float(z), lateral=float(lateral), ahead=bool(z > y_e),  # noqa: E731
                                                    c=HEADWAY_GRADIENT, alpha=p.alpha)
        sensed = [agent(1, self._y1, p.lane_width)]
        if self._vehicle_2_visible() and self._x2 < self.x_min:  # in view and not yet past the ego's lane
            sensed.append(agent(2, p.y_cross, abs(self._x2)))
        sensed.append(agent(3, self._y3, 0.0))
        return tuple(sensed)

    def _extra_info(self) -> dict:
        return {
            "vehicle_2_visible": self._vehicle_2_visible(),
            "vehicle_2_in_lane": self._vehicle_2_in_lane(self._x2),
            "agent_states": np.array(
                [[self.params.lane_width, self._y1], [self._x2, self.params.y_cross], [0.0, self._y3]]
            ),
        }

    def _canvas(self) -> Canvas:
        width, height = self.frame_size
        y = self._x[0]
        return Canvas(width, height, xlim=(-15.0, 15.0), ylim=(y - 15.0, y + 35.0), background=(90, 140, 90))

    def _draw(self, canvas: Canvas) -> None:
        p = self.params
        lane = p.lane_width
        canvas.rect(-lane / 2, canvas.ylim[0], 1.5 * lane, canvas.ylim[1], DARK)
        if self.has_vehicle_2:
            canvas.rect(canvas.xlim[0], p.y_cross - lane / 2, canvas.xlim[1], p.y_cross + lane / 2, DARK)
        canvas.hline(0.0, WHITE, 2)
        car = (0.9, 2.2)
        canvas.rect(-car[0], self._x[0] - car[1], car[0], self._x[0] + car[1], BLUE)
        canvas.rect(lane - car[0], self._y1 - car[1], lane + car[0], self._y1 + car[1], GREY)
        if self.has_vehicle_2:
            color = ORANGE if self._vehicle_2_visible() else GREY
            canvas.rect(self._x2 - car[1], p.y_cross - car[0], self._x2 + car[1], p.y_cross + car[0], color)
        canvas.rect(-car[0], self._y3 - car[1], car[0], self._y3 + car[1], RED)
