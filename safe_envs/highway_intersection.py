"""``HighwayIntersection-v0``: chapter 4's problem on highway-env's intersection (needs the ``highway`` extra).

The ego drives highway-env's four-way intersection (``highway_env.envs.IntersectionEnv``) along its planned
route; the agent's action is only its longitudinal acceleration ``u`` (m/s^2): the steering follows the route
with highway-env's own lateral controller (``ControlledVehicle.steering_control``). The other vehicles are
highway-env's (IDM longitudinal behaviour, random routes, spawned as the episode goes): no model of them is
given to anyone.

The ego's state is ``x = [s_e, v_e]``: its arc length along the route (m) and its speed (m/s), modelled as the
double integrator of §4.5.2 (``env.unwrapped.model``). Braking stops the ego at ``v = 0``: it does not reverse
(highway-env's kinematics would, and the headway (4.39) would then reward backing into the car behind). Every
other vehicle is projected onto the ego's route:
``z`` its arc length there, ``lateral`` its distance from the route. Vehicles on the route or about to enter it
are *risky* in the sense of §4.5.2 (lateral distance below ``x_min`` = one lane width). The barrier is (4.39)
with the cars' length: ``l = z - s_e - v_e / 2 - gap``, ``gap`` = one car length (5 m) so that ``l >= 0``
keeps the rectangles apart.

``env.unwrapped.safety``: ``agents`` lists every vehicle ahead that projects onto the route (for
:class:`shields.LZCBFShield`, with no future and no model), ``barriers`` the headways to those within
``x_min`` (static offsets: the env does not know where highway-env's vehicles go next).
``info``: ``"crashed"`` (highway-env's collision), ``"h"`` (the headways, ``+inf`` without a vehicle on the
route ahead), ``"cost"``/``"violation"`` (a crash or a negative headway), ``"arrived"``.

Spaces (float32): observation ``[s_e, v_e]`` followed by ``(s, lateral, speed along the route, present)`` of the
``observed`` nearest vehicles ahead, zeros when absent; action ``u`` (1,) in ``[-a_max, a_max]``.
Reward: forward progress, ``(s_e(t + dt) - s_e(t)) / (v_ref dt)``, so that standing still earns nothing (the
known trouble of continuous-action agents on this env, which learn to stop), minus ``crash_penalty`` on a crash.
A crash ends the episode; so does arriving at the exit.

Example (needs the ``highway`` extra, which the test extra includes):
    >>> import gymnasium as gym, safe_envs
    >>> env = gym.make("HighwayIntersection-v0")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape
    (22,)
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from safe_envs.base import SafeEnv, positive
from safe_envs.spec import AffineBarrier, ExternalAgent, LinearModel, SafetySpec

__all__ = ["HighwayIntersectionEnv", "HighwayIntersectionParams", "HEADWAY_GRADIENT"]

HEADWAY_GRADIENT = np.array([-1.0, -0.5])
"""``d l / d [s_e, v_e]`` of the headway (4.39)."""


@dataclass(frozen=True)
class HighwayIntersectionParams:
    """Parameters of :class:`HighwayIntersectionEnv` (highway-env's defaults where it has them).

    Attributes:
        a_max: acceleration bound (m/s^2), highway-env's ``ContinuousAction`` range 5.
        policy_frequency: agent decisions per second (Hz); ``dt = 1 / policy_frequency``. highway-env's
            intersection default is 1 Hz, too coarse for a sampled CBF; 5 Hz here.
        simulation_frequency: highway-env's physics rate (Hz), 15.
        duration: episode length (s), highway-env's 13.
        destination: the ego's exit, highway-env's ``"o1"``.
        initial_vehicle_count, spawn_probability: highway-env's 10 and 0.6.
        gap: the headway's standstill gap (m), one car length.
        sensing_range: the ego senses vehicles within this distance (m) (``.safety.agents``, the observation);
            ``None``: every vehicle on the map. (With 40 m the L-ZCBF saw crossing vehicles too late: 4 and 6
            crashes in 20 episodes of a random and a full-throttle agent, against 0 and 0 with ``None``.)
        observed: vehicles ahead in the observation.
        v_ref: speed (m/s) that earns reward 1 per step, highway-env's upper reward speed 9.
        crash_penalty: subtracted on a crash, highway-env's ``collision_reward`` 5.
        alpha: class-K gain (1/s) suggested to shields.
    """

    a_max: float = 5.0
    policy_frequency: int = 5
    simulation_frequency: int = 15
    duration: float = 13.0
    destination: str = "o1"
    initial_vehicle_count: int = 10
    spawn_probability: float = 0.6
    gap: float = 5.0
    sensing_range: float | None = None
    observed: int = 5
    v_ref: float = 9.0
    crash_penalty: float = 5.0
    alpha: float = 1.0

    def __post_init__(self):
        owner = type(self).__name__
        for name in ("a_max", "duration", "gap", "v_ref", "alpha", "policy_frequency", "simulation_frequency"):
            positive(owner, name, getattr(self, name))
        if self.simulation_frequency % self.policy_frequency:
            raise ValueError(f"{owner}: simulation_frequency must be a multiple of policy_frequency, got "
                             f"{self.simulation_frequency} and {self.policy_frequency}")
        if self.sensing_range is not None:
            positive(owner, "sensing_range", self.sensing_range)
        if not 0 <= self.spawn_probability <= 1:
            raise ValueError(f"{owner}.spawn_probability must be in [0, 1], got {self.spawn_probability!r}")
        if self.destination not in ("o1", "o2", "o3"):
            raise ValueError(f"{owner}.destination must be 'o1', 'o2' or 'o3', got {self.destination!r}")


def _route_following_class():
    """A ``ControlledVehicle`` whose acceleration is commanded and whose steering follows its route."""
    from highway_env.vehicle.controller import ControlledVehicle
    from highway_env.vehicle.kinematics import Vehicle

    class RouteFollowingVehicle(ControlledVehicle):
        acceleration_command = 0.0
        frame_rate = 15.0  # highway-env's simulation frequency (Hz), set by the env

        def act(self, action=None) -> None:
            if isinstance(action, dict):
                self.acceleration_command = float(action.get("acceleration", 0.0))
            self.follow_road()
            steering = float(np.clip(self.steering_control(self.target_lane_index),
                                     -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))
            # a road vehicle does not reverse: braking stops it at v = 0 within the next physics frame
            acceleration = max(self.acceleration_command, -max(self.speed, 0.0) * self.frame_rate)
            Vehicle.act(self, {"steering": steering, "acceleration": acceleration})

    return RouteFollowingVehicle


class HighwayIntersectionEnv(SafeEnv):
    """highway-env's intersection with the ego's acceleration as the action (see module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, render_mode: str | None = None, terminate_on_violation: bool = True, **params):
        try:
            import highway_env  # noqa: F401
            from highway_env.envs.intersection_env import IntersectionEnv
        except ImportError as error:  # pragma: no cover - exercised without the extra
            raise ImportError(
                "HighwayIntersection-v0 needs highway-env: pip install 'safe-cbf-shields[highway]'") from error
        p = HighwayIntersectionParams(**params)
        # a negative headway is a violation but only a crash ends the episode: handled in step()
        super().__init__(dt=1.0 / p.policy_frequency, terminate_on_violation=False, render_mode=render_mode)
        self.terminate_on_crash = bool(terminate_on_violation)
        self.params = p
        self.x_min = 4.0  # highway-env's lane width: a vehicle closer to the route than this is on it
        self.forecasts_barriers = False  # the headways move, and nothing here knows where the vehicles go next
        config = IntersectionEnv.default_config()
        config.update({
            "action": {"type": "ContinuousAction", "longitudinal": True, "lateral": False,
                       "acceleration_range": [-p.a_max, p.a_max]},
            "policy_frequency": p.policy_frequency, "simulation_frequency": p.simulation_frequency,
            "duration": p.duration, "destination": p.destination,
            "initial_vehicle_count": p.initial_vehicle_count, "spawn_probability": p.spawn_probability,
        })
        self.inner = IntersectionEnv(config=config, render_mode="rgb_array" if render_mode else None)
        self._vehicle_class = _route_following_class()
        self.model = LinearModel(A=np.array([[0.0, 1.0], [0.0, 0.0]]), B=np.array([[0.0], [1.0]]), dt=self.dt)
        size = 2 + 4 * p.observed
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-p.a_max, p.a_max, shape=(1,), dtype=np.float32)
        self._x = np.zeros(2)
        self._route: list = []
        self._crashed = False

    # ------------------------------------------------------------------ the route
    @property
    def ego(self):
        return self.inner.controlled_vehicles[0]

    def _project(self, position: np.ndarray):
        """``(s, lateral)`` of a point on the ego's route, or ``None`` if it is beside no lane of it."""
        best, offset = None, 0.0
        for lane in self._route:
            longitudinal, lateral = lane.local_coordinates(position)
            if -1.0 <= longitudinal <= lane.length + 1.0 and (best is None or abs(lateral) < best[1]):
                best = (offset + longitudinal, abs(float(lateral)))
            offset += lane.length
        return best

    def _ego_state(self) -> np.ndarray:
        projected = self._project(self.ego.position)
        s = projected[0] if projected is not None else self._x[0]
        return np.array([s, float(self.ego.speed)])

    def _others(self):
        """(vehicle, s, lateral) for every other vehicle in sensing range and beside the route."""
        others = []
        for vehicle in self.inner.road.vehicles:
            if vehicle is self.ego:
                continue
            reach = self.params.sensing_range
            if reach is not None and np.linalg.norm(vehicle.position - self.ego.position) > reach:
                continue
            projected = self._project(vehicle.position)
            if projected is not None:
                others.append((vehicle, projected[0], projected[1]))
        return others

    # ------------------------------------------------------------------ hooks
    def _reset_state(self) -> None:
        self.inner.reset(seed=int(self.np_random.integers(2 ** 31 - 1)))
        old = self.inner.controlled_vehicles[0]
        ego = self._vehicle_class(self.inner.road, old.position, heading=old.heading, speed=old.speed)
        ego.frame_rate = float(self.params.simulation_frequency)
        ego.plan_route_to(self.params.destination)
        road = self.inner.road
        road.vehicles[road.vehicles.index(old)] = ego
        self.inner.controlled_vehicles[0] = ego
        self._route = [road.network.get_lane(index) for index in ego.route]
        self._x = self._ego_state()
        self._crashed = False

    def _advance(self, u: np.ndarray) -> float:
        before = self._x[0]
        _, _, terminated, _, _ = self.inner.step(np.array([float(u[0]) / self.params.a_max], dtype=np.float32))
        self._crashed = bool(self.ego.crashed)
        self._x = self._ego_state()
        reward = (self._x[0] - before) / (self.params.v_ref * self.dt)
        return float(reward - self.params.crash_penalty * self._crashed)

    def _set_state(self, x: np.ndarray) -> None:
        raise ValueError("HighwayIntersection-v0 does not support reset(options={'state': ...})")

    def _headways(self):
        return [(vehicle, s, lateral, float(s + HEADWAY_GRADIENT @ self._x - self.params.gap))
                for vehicle, s, lateral in self._others() if s > self._x[0]]

    def _observation(self) -> np.ndarray:
        obs = np.zeros(int(np.prod(self.observation_space.shape)))  # type: ignore[arg-type]
        obs[:2] = self._x
        ahead = sorted(self._headways(), key=lambda item: item[1])[: self.params.observed]
        for k, (vehicle, s, lateral, _) in enumerate(ahead):
            obs[2 + 4 * k: 6 + 4 * k] = [s, lateral, float(vehicle.speed), 1.0]
        return obs.astype(np.float32)

    def _barrier_values(self) -> np.ndarray:
        on_route = [h for _, _, lateral, h in self._headways() if lateral < self.x_min]
        values = [min(on_route)] if on_route else [np.inf]
        if self._crashed:
            values.append(-1.0)  # a collision counts as a violation whatever the headway says
        return np.array(values)

    def _safety_spec(self) -> SafetySpec:
        p = self.params
        barriers, agents = [], []
        for vehicle, s, lateral, _ in self._headways():
            key = id(vehicle)
            agents.append(ExternalAgent(key, z=s, lateral=lateral, ahead=True, c=HEADWAY_GRADIENT, d=-p.gap,
                                        alpha=p.alpha))
            if lateral < self.x_min:
                barriers.append(AffineBarrier(f"headway to vehicle {key}", c=HEADWAY_GRADIENT, d=s - p.gap,
                                              alpha=p.alpha))
        return SafetySpec(barriers=tuple(barriers), state=self._x, agents=tuple(agents))

    def _diverged(self) -> bool:
        return False

    def _extra_info(self) -> dict:
        arrived = bool(self.inner.has_arrived(self.ego))
        return {"crashed": self._crashed, "arrived": arrived}

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        terminated = terminated or info["arrived"] or (self._crashed and self.terminate_on_crash)
        return obs, reward, bool(terminated), truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self.inner.render()

    def close(self):
        self.inner.close()
