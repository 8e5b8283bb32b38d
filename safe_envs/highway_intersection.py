"""``HighwayIntersection-v0``: chapter 4's problem on highway-env's intersection (needs the ``highway`` extra).

The ego drives highway-env's four-way intersection (``highway_env.envs.IntersectionEnv``) along its planned
route; the agent's action is only its longitudinal acceleration ``u`` (m/s^2): the steering follows the route
with highway-env's own lateral controller (``ControlledVehicle.steering_control``). The other vehicles are
highway-env's (IDM longitudinal behaviour, random routes, spawned as the episode goes): no model of them is
given to anyone.

The ego's state is ``x = [s_e, v_e]``: its arc length along the route (m) and its speed (m/s). The model
(``env.unwrapped.model``) is the double integrator of §4.5.2 with the input term that makes its zero-order
hold equal to highway-env's integration (its frames step position first, then speed). Braking stops the ego
at ``v = 0``: it does not reverse (highway-env's kinematics would, and a headway would then reward backing
into the car behind).

**The barriers describe the conflicts** (a departure from §4.5, where every vehicle is projected onto the
ego's path and kept at the headway (4.39)). What the env knows of another vehicle: the road, the lane
sequence it follows to its exit (what a turn signal tells), its position and its speed; never its future
speed. :mod:`safe_envs.conflict_zones` finds, from the road alone, every zone where the ego's footprint on
its route can touch the vehicle's on its path. For each zone that neither has cleared, the vehicle is mapped
onto the ego's route and the ego gets one barrier ``l = c.x + b z + d`` in the form of (4.39), ``z`` the
mapped position (an :class:`~safe_envs.spec.ExternalAgent` whose motion :class:`shields.LZCBFShield` learns):

* **yield** (the default): the ego can stop, braking at ``stop_braking * a_max``, before the first entry
  into any zone of its route that it can still stop before (``stop``), or, once the vehicle has crossed far
  enough, behind the point where the vehicle would stop braking at ``other_braking`` (``follow``; on a
  shared lane this is the braking-safe headway to a lead vehicle). ``l = z - s_e - D(v_e) - gap``, with
  ``D`` the distance the ego travels braking at ``a_b`` in highway-env's frames (about ``v_e^2 / (2 a_b) +
  v_e f / 2``, ``f`` the frame), written as its tangent in ``v_e`` each step, its one-step error as the agent's
  row margin;
* **lead**: the ego goes first when, accelerating at ``commit_acceleration * a_max`` against the vehicle at
  its speed bound (the lanes' speed limit, or its own speed if faster: highway-env's IDM keeps it), it keeps
  ahead of the vehicle's mapped position by ``lead_headway`` seconds of that speed, clears the zone within
  ``commit_horizon``, and nothing it yields to stands before the zone's exit; it then stays committed until one
  of them has cleared the zone, ``l = s_e - z - lead_headway v_bound - gap`` less the catching-up term (in
  highway-env's frames too). The agent carries the bound as its ``approach_bound``, so the shield's guard
  holds for every motion within it.

A vehicle behind the ego on its own lane is not constrained (highway-env's IDM follows the ego).

``env.unwrapped.safety``: ``agents`` the barriers above (ids ``(vehicle, zone, piece)``, ``lateral = 0``:
every one is risky), ``barriers`` the same with the sensed offsets.
``info``: ``"crashed"`` (highway-env's collision); ``"h"`` the smallest measured safety margin (m): for a
crossing zone, how far the two are from being inside it at once; on a shared lane, the braking-safe headway
to the vehicle ahead (the ego, braking at ``a_max``, stops behind it braking at ``other_braking``); ``+inf``
with nothing in conflict; ``"cost"``/``"violation"`` (a crash or a negative ``h``); ``"violation_cause"``:
``None``, ``"ego"``, or ``"other"`` only when the other vehicle broke a bound stated here, judged from its own
trajectory alone, independent of the ego and of any shield: it is a wreck of a crash the ego was not in
(highway-env drives a wreck straight on, off its lanes), drives backwards faster than ``reversing_speed``, braked
harder than ``other_braking`` or drove above its speed bound over the last step, or drove into the ego from behind
along its own heading while the ego kept its own bounds. A violated margin is the other's only when its vehicle
broke such a bound in the step and the margin held before it; a cut-in, a vehicle first sensed too close, or a
conflict the ego's own commitment left it unable to undo is the ego's. ``"assumption_breaches"``: the constraints
(by agent id, as in ``safety.agents``) whose vehicle broke one of those bounds over the last step, each with a
sentence saying how (empty when none did); each flag lasts only as long as its condition.
``safeshield stress`` counts an infeasible step apart when the shield is feasible at the certified state without
the agents listed there; ``"arrived"``.

Spaces (float32): observation ``[s_e, v_e]`` followed by ``(z - s_e, b, the vehicle's speed, present)`` of the
``observed`` barriers whose ``z`` is nearest the ego (``b = 1``: the ego yields, ``-1``: it goes first), zeros when
absent; action ``u`` (1,) in ``[-a_max, a_max]``.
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

import math
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from safe_envs.base import SafeEnv, plain_params, positive
from safe_envs.conflict_zones import conflict_zones, path_lanes, stop_lines
from safe_envs.highway_kinematics import (
    Candidate,
    Constraint,
    frame_stopping_distance,
    speed_bound,
    stopping_distance,
)
from safe_envs.spec import AffineBarrier, ExternalAgent, LinearModel, SafetySpec

__all__ = ["HighwayIntersectionEnv", "HighwayIntersectionParams"]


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
        gap: the headway's standstill gap (m), centre to centre, behind a vehicle on the ego's centre line: one car
            length and 1 m. On the ego's left turn (13 m radius) two of highway-env's 5 m x 2 m cars centred on the
            lane touch at 5.34 m of arc, and the lateral controller does not keep them centred; with one car length
            (the default before) the ego touched a standing car ahead at ``h = +0.07`` m.
        crossing_gap: the standstill gap (m) to a crossing zone; 0: the zone's footprints carry the margins.
        lead_headway: time headway (s) the ego keeps ahead of a vehicle it goes before, (4.39)'s 0.5 s.
        commit_acceleration: the ego goes first only if it keeps the order at this fraction of ``a_max``
            against the other at its speed bound (the lanes' limit, or its own speed if faster).
        commit_horizon: ... and clears a crossing zone within this time (s) at that acceleration.
        stop_braking: the deceleration, as a fraction of ``a_max``, the barrier that stops the ego before a
            zone it yields at assumes (the rest is the margin for highway-env's integration).
        other_braking: the hardest the other vehicles brake (m/s^2), highway-env's ``IDMVehicle.ACC_MAX``.
        reversing_speed: the fastest (m/s) another vehicle may drive backwards within what the barriers assume:
            highway-env's IDM stops with a jitter below 0 (in bare episodes, most negative speeds are above
            -0.5 m/s); a vehicle backing faster breaks the assumption.
        route_projection_error: how far (m) the ego's arc length along its route may move in a step beyond the
            distance it travels: highway-env's lateral controller leaves the centre line, and the projection onto
            the route's lanes jumps where they meet. At most 0.20 m over 1114 bare steps (45 episodes of random,
            full-throttle and bang-bang agents); the model monitor allows this much (:meth:`model_error`).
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
    gap: float = 6.0
    crossing_gap: float = 0.0
    lead_headway: float = 0.5
    commit_acceleration: float = 0.8
    commit_horizon: float = 5.0
    stop_braking: float = 0.8
    other_braking: float = 6.0
    reversing_speed: float = 0.5
    route_projection_error: float = 0.5
    sensing_range: float | None = None
    observed: int = 5
    v_ref: float = 9.0
    crash_penalty: float = 5.0
    alpha: float = 3.0

    def __post_init__(self):
        plain_params(self)  # numpy scalars and arrays as the numbers and tuples checked below
        owner = type(self).__name__
        for name in ("a_max", "duration", "gap", "lead_headway", "commit_horizon", "other_braking", "reversing_speed",
                     "route_projection_error", "v_ref", "alpha",
                     "policy_frequency", "simulation_frequency"):
            positive(owner, name, getattr(self, name))
        if self.simulation_frequency % self.policy_frequency:
            raise ValueError(f"{owner}: simulation_frequency must be a multiple of policy_frequency, got "
                             f"{self.simulation_frequency} and {self.policy_frequency}")
        if not (np.isfinite(self.crossing_gap) and self.crossing_gap >= 0):
            raise ValueError(f"{owner}.crossing_gap must be a finite number >= 0, got {self.crossing_gap!r}")
        for name in ("commit_acceleration", "stop_braking"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"{owner}.{name} must be in (0, 1], got {getattr(self, name)!r}")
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
        # the promise of shields.certificate.extreme_action: full braking keeps the stop and follow barriers, full
        # throttle the lead barriers against the vehicle at its speed bound, as highway-env steps the ego (both
        # tested), and the row margin lines are exact there (:meth:`_row_margin`)
        self.extreme_action_keeps_barriers = True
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
        # highway-env integrates each of its n frames per step position first, then speed (forward Euler), so a
        # step moves the ego by v dt + u dt^2 (n - 1) / (2 n), not the double integrator's u dt^2 / 2: the
        # model is the continuous plant whose zero-order hold gives exactly that
        frames = p.simulation_frequency // p.policy_frequency
        self.model = LinearModel(A=np.array([[0.0, 1.0], [0.0, 0.0]]),
                                 B=np.array([[-self.dt / (2 * frames)], [1.0]]), dt=self.dt)
        size = 2 + 4 * p.observed
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-p.a_max, p.a_max, shape=(1,), dtype=np.float32)
        self._x = np.zeros(2)
        self._route: list = []
        self._route_indices: tuple = ()
        self._stop_lines: tuple = ()
        self._crashed = False
        self._constraints: list = []
        self._cause: str | None = None
        self._vehicles: dict = {}  # id(vehicle) -> (vehicle, serial, lane sequence)
        self._next_serial = 0
        self._committed: set = set()  # (serial, zone index) the ego goes first through
        self._reasons: dict = {}  # serial -> the stated bound its vehicle broke by its own motion over the last step
        self._breached: dict = {}  # (serial, zone index) -> the same, per constraint of that vehicle
        self._held_before: dict = {}  # (serial, zone index) -> its measured margin was >= 0 at the step before
        self._breach_origin: dict = {}  # (serial, zone index) -> ... at the step before its vehicle's breach began
        self._motion: dict = {}  # serial -> (speed, speed bound, breach sentence or None) at this step
        self._motion_before: dict = {}  # ... at the step before
        self._others_wrecks: set = set()  # ids of the others' wrecks: vehicles that crashed at a step without the ego
        self._newly_crashed: set = set()  # ids of the vehicles that crashed during the last step
        self._ego_before = 0.0  # the ego's speed at the step before (m/s)
        self._ego_speed_limit = math.inf  # the highest speed limit of the ego's route (m/s)

    # ------------------------------------------------------------------ the route and its conflicts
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

    def _tracked(self, vehicle):
        """``(serial, path, arc)``: a stable number for the vehicle, its lane sequence from where it was first
        seen to its destination, and its arc length along that sequence (m); ``None`` off the known roads."""
        entry = self._vehicles.get(id(vehicle))
        if entry is None or entry[0] is not vehicle:
            remaining = [index for index in (vehicle.route or []) if index[:2] != vehicle.lane_index[:2]]
            path = tuple(index[:2] + (0,) for index in [vehicle.lane_index, *remaining])
            entry = self._vehicles[id(vehicle)] = (vehicle, self._next_serial, path)
            self._next_serial += 1
        _, serial, path = entry
        lane_key = vehicle.lane_index[:2] + (0,)
        if lane_key not in path:
            return None
        network = self.inner.road.network
        offset = sum(network.get_lane(index).length for index in path[: path.index(lane_key)])
        return serial, path, offset + float(vehicle.lane.local_coordinates(vehicle.position)[0])

    def _refresh(self) -> None:
        """This step's constraints, one per conflict zone that neither the ego nor a vehicle in range has cleared.

        Each zone's vehicle is mapped onto the ego's route (:meth:`_mapped`). The ego goes first through a zone
        when :meth:`_can_lead` says it can and nothing it yields to (:meth:`_yield`) stands before
        the zone's exit; yielding at one zone can block going first through another, so the choice is iterated
        to its fixed point. Once the ego goes first it stays committed until one of them has cleared the zone.
        """
        p = self.params
        s, v = self._x
        network = self.inner.road.network
        on_route = {index[:2] for index in self._route_indices}
        seen, constraints = set(), []
        for vehicle in self.inner.road.vehicles:
            if vehicle is self.ego:
                continue
            reach = p.sensing_range
            if reach is not None and np.linalg.norm(vehicle.position - self.ego.position) > reach:
                continue
            tracked = self._tracked(vehicle)
            if tracked is None:
                continue
            serial, path, r = tracked
            seen.add(id(vehicle))
            speed = float(vehicle.speed)
            bound = speed_bound(speed, path_lanes(network, path))
            for k, zone in enumerate(conflict_zones(network, self._route_indices, path)):
                if s > zone.ego_out or r > zone.other_out:
                    continue
                candidate = Candidate(serial, k, zone, r, speed, bound, vehicle.lane_index[:2] in on_route, vehicle)
                constraints.append(candidate)
        self._vehicles = {key: entry for key, entry in self._vehicles.items() if key in seen}
        # the order: the ego goes first through a zone only if nothing it yields to stands before the zone's
        # exit; yielding at one zone can block going first through another, so iterate to the fixed point
        active = {}
        for candidate in constraints:
            zone, r, speed = candidate.zone, candidate.r, candidate.speed
            if zone.shared and candidate.on_route and r + zone.offset <= s:
                continue  # behind the ego on its lane: highway-env's IDM follows the ego
            active[(candidate.serial, candidate.zone_index)] = candidate
        leading = {key for key, candidate in active.items()
                   if key in self._committed or self._can_lead(s, v, candidate)}
        yields = {key: self._yield(candidate) for key, candidate in active.items()}  # (piece, obstacle)
        while True:
            blocked_from = min([yields[key][1] for key in active if key not in leading], default=math.inf)
            dropped = {key for key in leading - self._committed
                       if active[key].zone.joined + self._gap(active[key].zone) > blocked_from}
            if not dropped:
                break
            leading -= dropped
        self._committed = {key for key in self._committed if key in active} | leading
        self._constraints = []
        for key, candidate in active.items():
            piece, obstacle = ("lead", self._mapped(candidate, "lead")) if key in leading else yields[key]
            self._constraints.append(self._constraint(candidate, piece, obstacle))
        self._find_breaches(constraints)
        self._attribute()

    def _find_breaches(self, candidates) -> None:
        """Which constraints' vehicles broke, over the last step, a bound the barriers assume of them
        (``info["assumption_breaches"]``): :meth:`_own_breaches`, judged from each vehicle's own motion. A flag
        lasts as long as its condition: it is recomputed every step, and nothing is carried."""
        self._reasons = self._own_breaches(candidates)
        self._breached = {c.key[:2]: self._reasons[c.key[0]] for c in self._constraints if c.key[0] in self._reasons}

    def _own_breaches(self, candidates) -> dict:
        """``{serial: sentence}`` of the vehicles that broke a bound the env states, judged from each one's own
        trajectory (its speed now and at the step before, its lanes' speed limit, its crash record), never from
        the ego's motion or the shield's:

        * a wreck of the others: it crashed at an earlier step in which the ego did not crash (highway-env then
          drives it straight on, off its lanes);
        * driving backwards faster than ``reversing_speed`` (highway-env's IDM stops with a jitter of a few
          tenths of a m/s below 0, which is not reversing);
        * braking harder than ``other_braking`` over the last step;
        * driving above its speed bound of the step before (:func:`speed_bound`).

        A vehicle that crashed during the last step is judged on the step before (its motion since the impact is
        the impact's, and highway-env slows a wreck at its speed per second, harder than ``other_braking``).
        """
        p = self.params
        reasons: dict = {}
        for candidate in candidates:  # one per zone of a vehicle: the first of each vehicle decides
            serial, speed, vehicle = candidate.serial, candidate.speed, candidate.vehicle
            if serial in reasons:
                continue
            before = self._motion.get(serial)
            if id(vehicle) in self._others_wrecks and id(vehicle) not in self._newly_crashed:  # crashed earlier
                reasons[serial] = (f"vehicle {serial} is a wreck: it crashed into another vehicle at an earlier step, "
                                   "and highway-env drives a wreck straight on, off its lanes")
            elif id(vehicle) in self._newly_crashed:  # crashed in the last step: what it did before the impact
                if before is not None and before[2] is not None:
                    reasons[serial] = before[2]
            elif vehicle.crashed:
                continue  # a wreck of a crash the ego was in: the ego's
            elif speed < -p.reversing_speed:
                reasons[serial] = (f"vehicle {serial} drives backwards at {speed:.2f} m/s (reversing_speed: "
                                   f"{p.reversing_speed:g})")
            elif before is not None and before[0] - speed > p.other_braking * self.dt * (1 + 1e-9) + 1e-9:
                reasons[serial] = (f"vehicle {serial} braked at {(before[0] - speed) / self.dt:.2f} m/s^2 "
                                   f"(other_braking: {p.other_braking:g})")
            elif before is not None and speed > before[1] * (1 + 1e-9) + 1e-9:
                reasons[serial] = f"vehicle {serial} drives at {speed:.2f} m/s, above its speed bound {before[1]:.2f}"
        self._motion_before = self._motion
        self._motion = {candidate.serial: (candidate.speed, candidate.speed_bound, reasons.get(candidate.serial))
                        for candidate in candidates}
        return reasons

    @staticmethod
    def _mapped(candidate, piece: str) -> float:
        """The vehicle's position mapped onto the ego's route through the zone (m): along a shared centre line
        ``r + offset``; across a crossing, its exit at the ego's entry (``follow``) or its entry at the ego's exit
        (``lead``)."""
        zone = candidate.zone
        if zone.shared:
            return candidate.r + zone.offset
        return candidate.r + (zone.ego_in - zone.other_out if piece == "follow" else zone.ego_out - zone.other_in)

    def _yield(self, candidate) -> tuple[str, float]:
        """``(piece, obstacle)``: stop before the zone, or behind where the mapped vehicle would stop braking at
        ``other_braking``: whichever lies further on (the larger piece of the max of the two barriers).

        The ego stops at the first entry into any zone of its route
        (:func:`~safe_envs.conflict_zones.stop_lines`) that it can still stop before, not at this zone's own:
        waiting for one vehicle, it should not stand inside the zone of a vehicle not yet in sight.
        """
        zone = candidate.zone
        stops_at = self._mapped(candidate, "follow") + stopping_distance(candidate.speed, self.params.other_braking)
        if stops_at >= zone.ego_in:
            return "follow", stops_at
        for line in self._stop_lines:
            if line >= zone.ego_in:
                break
            if self._barrier(candidate, "stop", line) >= 0.0:
                return "stop", line
        return "stop", zone.ego_in

    def _gap(self, zone) -> float:
        return self.params.gap if zone.shared else self.params.crossing_gap

    def _can_lead(self, s: float, v: float, candidate) -> bool:
        """Whether the ego can go first through the candidate's zone: the lead barrier holds now (it already
        counts what the ego loses catching up to the vehicle's speed bound at ``commit_acceleration * a_max``),
        and at that acceleration the ego clears the zone (onto the lane ahead of a merging vehicle) within
        ``commit_horizon``."""
        p = self.params
        if self._barrier(candidate, "lead", self._mapped(candidate, "lead")) < 0.0:
            return False
        acceleration = p.commit_acceleration * p.a_max
        remaining = max(candidate.zone.joined - s, 0.0)
        return (-v + math.sqrt(v * v + 2 * acceleration * remaining)) / acceleration <= p.commit_horizon

    def _tangent(self, candidate, piece: str) -> tuple[np.ndarray, float, float, Callable]:
        """``(c, b, d, change)`` of one zone's barrier in L-ZCBF form ``l = c.x + b z + d``, and its true change
        over a step (``change(travel, speed)``, for :meth:`_row_margin`).

        ``lead``: the ego stays ahead of the vehicle mapped onto its route by the vehicle's own time headway, less
        what it loses catching up to the vehicle's speed at ``a_go = commit_acceleration * a_max``:
        ``s - z - lead_headway v_other - gap - C(v_other - v) >= 0``. ``C`` counts highway-env's frames, as ``D``
        below does (:func:`frame_stopping_distance` of the lag at ``a_go``; 0 for a lag <= 0; about
        ``lag^2 / (2 a_go) + lag f / 2``). With the continuous ``lag^2 / (2 a_go)`` (used before) a step of full
        throttle against the vehicle at its bound lost up to 1.3 cm (at a lag of 0.8 m/s).

        ``stop`` / ``follow``: the ego can stop before ``z``, the zone's entry or the point where the mapped
        vehicle would stop at ``other_braking``: ``z - s - D(v) - gap >= 0`` with ``D`` the distance the ego
        travels braking at ``a_b = stop_braking * a_max`` in highway-env's frames (:func:`frame_stopping_distance`,
        about ``v^2 / (2 a_b) + v f / 2``).

        Both are convex in ``v`` (piecewise linear): ``c, d`` are the tangent at the current speed (exact at the
        sensed state; the slope of the piece the speed is on),
        and its error over one step is the agent's row margin (:meth:`_row_margin`; the shield takes it off its
        rows).
        """
        p = self.params
        v = float(self._x[1])
        gap = p.crossing_gap if piece == "stop" else self._gap(candidate.zone)
        frame = 1.0 / p.simulation_frequency
        if piece == "lead":
            going, other = p.commit_acceleration * p.a_max, candidate.speed_bound

            def catch_up(speed):  # (loss, its slope in the ego's speed): C(v_other - v) of the docstring
                return frame_stopping_distance(other - speed, going, frame) if other > speed else (0.0, 0.0)

            lost, slope = catch_up(v)
            return (np.array([1.0, slope]), -1.0, -p.lead_headway * other - gap - lost - slope * v,
                    lambda travel, speed: travel - (catch_up(speed)[0] - lost))
        braking = p.stop_braking * p.a_max
        stopping, slope = frame_stopping_distance(v, braking, frame)
        return (np.array([-1.0, -slope]), 1.0, slope * v - stopping - gap,
                lambda travel, speed: -travel - frame_stopping_distance(speed, braking, frame)[0] + stopping)

    def _barrier(self, candidate, piece: str, obstacle: float) -> float:
        """``l`` (m) of one zone's barrier with ``z = obstacle`` at the sensed state (:meth:`_tangent`)."""
        c, b, d, _ = self._tangent(candidate, piece)
        return float(c @ self._x + b * obstacle + d)

    def _constraint(self, candidate, piece: str, obstacle: float) -> Constraint:
        """One zone's barrier with ``z = obstacle`` (m) (:meth:`_tangent`), its row margin and its measured value."""
        zone, r = candidate.zone, candidate.r
        s, v = self._x
        c, b, d, change = self._tangent(candidate, piece)
        margin, slope = self._row_margin(v, c, change)
        barrier = float(c @ self._x + b * obstacle + d)
        if zone.shared:
            measured = self._shared_measure(zone, r, candidate.speed) if s >= zone.ego_in and r >= zone.other_in \
                else math.inf
        else:  # both in the zone at once
            measured = max(zone.ego_in - s, s - zone.ego_out, zone.other_in - r, r - zone.other_out)
        return Constraint((candidate.serial, candidate.zone_index, piece), candidate.vehicle, obstacle, c, b, d,
                           margin, slope, barrier, measured, piece, candidate.speed, candidate.speed_bound)

    def _ego_travel(self, v: float, u: float) -> tuple[float, float]:
        """``(distance, speed)`` after one step under the command ``u``, as highway-env integrates the ego: its
        frames, position first then speed, the acceleration held above ``-speed * frame_rate`` (no reversing)."""
        p = self.params
        frame = 1.0 / p.simulation_frequency
        distance = 0.0
        for _ in range(p.simulation_frequency // p.policy_frequency):
            acceleration = max(u, -max(v, 0.0) / frame)
            distance += v * frame
            v += acceleration * frame
        return distance, v

    def _row_margin(self, v: float, gradient: np.ndarray, change) -> tuple[float, np.ndarray]:
        """``(row_margin, row_margin_slope)`` of a barrier written as its tangent ``gradient`` in ``[s_e, v_e]`` at
        speed ``v`` (m, and m per m/s^2).

        ``change(travel, speed)`` is the barrier's true change over a step in which the ego travels ``travel``
        and ends at ``speed``. The error ``e(u)`` of the tangent and the model against the plant as highway-env
        steps it (:meth:`_ego_travel`, ``n`` frames of ``f`` s) is piecewise: where braking stops the ego in frame
        ``k`` (``u`` between ``-v / ((k - 1) f)`` and ``-v / (k f)``) travel and final speed are affine in ``u``, so
        ``e`` is; where the ego keeps moving (``u >= -v / (n f)``) the speed is affine and ``e`` convex (the
        barriers' terms in the final speed are). So ``e`` lies below the polyline through its values at ``+-a_max``
        and at those kinks, and a line above those points is above ``e`` on the whole action range (tested on a
        fine grid). Of those lines the bound is the one exact at the end of the range where the row binds: the
        action that raises the barrier most (``+a_max`` for a barrier that grows with ``u``, the lead; ``-a_max``
        for the stop and the follow). At a standstill ``e`` bends down at ``u = 0`` (the model reverses, highway-env
        does not), and a line exact at both ends overstates the lead's error at ``+a_max`` by metres.

        (It used to be the chord through ``+-a_max``, checked at a few points other than the kinks, else the largest
        ``e`` as a constant; a rounding of ``1e-17`` at the chord's ends took that fall-back at most speeds, and near
        a stop line the constant asked for braking beyond ``a_max``: infeasible steps found by ``safeshield
        stress``.)
        """
        a_max, step = self.params.a_max, float(self.model.Bd[0, 0])
        frames = self.params.simulation_frequency // self.params.policy_frequency
        frame = 1.0 / self.params.simulation_frequency

        def error(u):
            travel, speed = self._ego_travel(v, u)
            return gradient[0] * (v * self.dt + step * u) + gradient[1] * u * self.dt - change(travel, speed)

        kinks = [-max(v, 0.0) / (k * frame) for k in range(1, frames + 1)]  # all 0 at a standstill
        points = np.unique(np.clip([-a_max, *kinks, a_max], -a_max, a_max))
        errors = np.array([error(u) for u in points])
        if gradient[0] * step + gradient[1] * self.dt >= 0.0:  # binds at +a_max: the line through the last point
            slope = float(np.min((errors[-1] - errors[:-1]) / (points[-1] - points[:-1])))
            margin = errors[-1] - slope * points[-1]
        else:  # binds at -a_max: the line through the first point
            slope = float(np.max((errors[1:] - errors[0]) / (points[1:] - points[0])))
            margin = errors[0] - slope * points[0]
        margin = max(float(margin), 0.0)  # e(0) = 0, so the line is >= 0 there but for rounding
        return float(margin), np.array([slope])

    def model_error(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """How far highway-env's step may depart from :attr:`model`'s from ``x`` under ``u`` (m, m/s): the
        difference between the double integrator and highway-env's frames where braking stops the ego at ``v = 0``
        (:meth:`_ego_travel`, exact; 0 while the ego keeps moving), plus ``route_projection_error`` on the arc
        length. The model monitor allows it (:class:`safe_envs.contract.HasModelError`)."""
        v, command = float(x[1]), float(u[0])
        travel, speed = self._ego_travel(v, command)
        linear_travel = v * self.dt + float(self.model.Bd[0, 0]) * command
        return np.array([abs(travel - linear_travel) + self.params.route_projection_error,
                         abs(speed - (v + float(self.model.Bd[1, 0]) * command))])

    def _shared_measure(self, zone, r, speed) -> float:
        """On a shared centre line: behind a vehicle, the braking-safe headway (the ego, braking at ``a_max``,
        stops behind it braking at ``other_braking``); ahead of one, the bumper room (m)."""
        p = self.params
        s, v = self._x
        mapped = r + zone.offset
        if mapped > s:
            return mapped + stopping_distance(speed, p.other_braking) - s - v * v / (2 * p.a_max) - p.gap
        return s - mapped - p.gap

    def _attribute(self) -> None:
        """``violation_cause``: ``None``; ``"other"`` when every violated constraint's vehicle broke a stated bound
        by its own motion over the last step (:meth:`_own_breaches`) and the constraint held at the step before that
        breach began (or was new then), and a crash, if any, is the other's (:meth:`_crash_cause`); else ``"ego"``.
        A margin already negative before the other's breach began is the ego's: the breach did not cause it."""
        # whether each breached constraint held when its vehicle's breach began (carried while the breach lasts)
        self._breach_origin = {key: self._breach_origin.get(key, self._held_before.get(key, True))
                               for key in (c.key[:2] for c in self._constraints) if key in self._breached}
        causes = ["other" if self._breach_origin.get(c.key[:2], False) else "ego"
                  for c in self._constraints if c.measured < 0.0]
        if self._crashed:
            causes.append(self._crash_cause())
        self._cause = None if not causes else ("ego" if "ego" in causes else "other")
        self._held_before = {c.key[:2]: c.measured >= 0.0 for c in self._constraints}

    def _crash_cause(self) -> str:
        """``"other"`` when the vehicle the ego collided with broke a stated bound by its own motion
        (:meth:`_own_breaches`: a wreck, reversing, braking beyond ``other_braking``, above its speed bound), or
        drove into the ego from behind along its own heading, closing on it, while the ego kept its own bounds
        (driving forward, within its route's speed limit); else ``"ego"``, the ego's own crash."""
        ego = self.ego
        partners = [vehicle for vehicle in self.inner.road.vehicles if vehicle is not ego and vehicle.crashed]
        if not partners:
            return "ego"
        partner = min(partners, key=lambda vehicle: np.linalg.norm(vehicle.position - ego.position))
        entry = self._vehicles.get(id(partner))
        if entry is not None and entry[1] in self._reasons:
            return "other"
        return "other" if self._rear_ended_by(partner) else "ego"

    def _rear_ended_by(self, partner) -> bool:
        """Whether ``partner`` drove into the ego from behind: it is behind the ego along the ego's heading, the
        ego is ahead of it along its own heading (within 45 degrees of the ego's), it closed on the ego, and the ego
        kept its own bounds at the step before the impact (speed in ``[0, the route's speed limit]``)."""
        ego = self.ego
        ego_heading = np.array([math.cos(ego.heading), math.sin(ego.heading)])
        heading = np.array([math.cos(partner.heading), math.sin(partner.heading)])
        towards = ego.position - partner.position
        distance = float(np.linalg.norm(towards))
        if distance == 0.0 or ego_heading @ towards <= 0.0 or heading @ towards <= 0.0:
            return False
        if heading @ ego_heading < math.cos(math.pi / 4):
            return False  # from the side or head on: not from behind
        before = self._ego_before
        closing = (self._partner_speed(partner) * heading - before * ego_heading) @ towards / distance
        return closing > 0.0 and 0.0 <= before <= self._ego_speed_limit * (1 + 1e-9)

    def _partner_speed(self, partner) -> float:
        """The vehicle's speed at the step before (m/s): the one it drove at into the impact."""
        entry = self._vehicles.get(id(partner))
        motion = self._motion_before.get(entry[1]) if entry is not None else None
        return float(motion[0]) if motion is not None else float(partner.speed)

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
        self._route_indices = tuple(index[:2] + (0,) for index in ego.route)
        self._stop_lines = stop_lines(road.network, self._route_indices)
        self._route = [road.network.get_lane(index) for index in self._route_indices]
        self._x = self._ego_state()
        self._crashed = False
        self._vehicles, self._next_serial = {}, 0
        self._committed = set()
        self._breached, self._reasons, self._held_before, self._breach_origin = {}, {}, {}, {}
        self._motion, self._motion_before = {}, {}
        self._newly_crashed, self._others_wrecks = set(), set()
        self._ego_before = float(self._x[1])
        self._ego_speed_limit = speed_bound(0.0, self._route)
        self._refresh()

    def _advance(self, u: np.ndarray) -> float:
        before = self._x[0]
        self._ego_before = float(self._x[1])
        crashed_before = {id(vehicle) for vehicle in self.inner.road.vehicles if vehicle.crashed}
        # float64, so that highway-env executes the command the shield certified, without a float32 rounding
        _, _, terminated, _, _ = self.inner.step(np.array([float(u[0]) / self.params.a_max]))
        self._crashed = bool(self.ego.crashed)
        self._newly_crashed = {id(vehicle) for vehicle in self.inner.road.vehicles
                               if vehicle.crashed and vehicle is not self.ego} - crashed_before
        if not self._crashed:  # a crash among the others alone (one with the ego in it, the ego's)
            self._others_wrecks |= self._newly_crashed
        self._x = self._ego_state()
        self._refresh()
        reward = (self._x[0] - before) / (self.params.v_ref * self.dt)
        return float(reward - self.params.crash_penalty * self._crashed)

    def _set_state(self, x: np.ndarray) -> None:
        raise ValueError("HighwayIntersection-v0 does not support reset(options={'state': ...})")

    def _observation(self) -> np.ndarray:
        obs = np.zeros(int(np.prod(self.observation_space.shape)))  # type: ignore[arg-type]
        obs[:2] = self._x
        nearest = sorted(self._constraints, key=lambda c: abs(c.mapped - self._x[0]))[: self.params.observed]
        for k, constraint in enumerate(nearest):
            obs[2 + 4 * k: 6 + 4 * k] = [constraint.mapped - self._x[0], constraint.b, constraint.speed, 1.0]
        return obs.astype(np.float32)

    def _barrier_values(self) -> np.ndarray:
        values = [min([c.measured for c in self._constraints], default=math.inf)]
        if self._crashed:
            values.append(-1.0)  # a collision counts as a violation whatever the headway says
        return np.array(values)

    def _safety_spec(self) -> SafetySpec:
        p = self.params
        barriers, agents = [], []
        for c in self._constraints:
            agents.append(ExternalAgent(c.key, z=c.mapped, lateral=0.0, ahead=True, c=c.c, b=c.b, d=c.d,
                                        alpha=p.alpha, row_margin=c.row_margin,
                                        row_margin_slope=c.row_margin_slope,
                                        approach_bound=c.speed_bound if c.mode == "lead" else 0.0))
            barriers.append(AffineBarrier(f"{c.mode} vehicle {c.key[0]} through zone {c.key[1]}", c=c.c,
                                          d=c.b * c.mapped + c.d, alpha=p.alpha))
        return SafetySpec(barriers=tuple(barriers), state=self._x, agents=tuple(agents))

    def _diverged(self) -> bool:
        return False

    def _extra_info(self) -> dict:
        arrived = bool(self.inner.has_arrived(self.ego))
        return {"crashed": self._crashed, "arrived": arrived, "violation_cause": self._cause,
                "assumption_breaches": {c.key: self._breached[c.key[:2]] for c in self._constraints
                                        if c.key[:2] in self._breached}}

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
