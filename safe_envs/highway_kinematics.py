"""The highway's kinematics and the records its barriers are built of: stopping distances (continuous, and in
highway-env's frames), the others' speed bound, and the per-step candidates and constraints of
:class:`~safe_envs.highway_intersection.HighwayIntersectionEnv` (beside :mod:`safe_envs.conflict_zones`, the
geometry of where two paths meet)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from safe_envs.conflict_zones import ConflictZone

__all__ = ["KINEMATIC_SPEED_MAX", "Candidate", "Constraint", "frame_stopping_distance", "speed_bound",
           "stopping_distance"]


@dataclass(frozen=True)
class Candidate:
    """A conflict zone the ego has not cleared with one vehicle, before the order is decided."""

    serial: int
    zone_index: int
    zone: ConflictZone
    r: float  # the vehicle's arc length along its own path (m)
    speed: float  # its speed (m/s)
    speed_bound: float  # the fastest it can drive from now on (m/s): :func:`speed_bound`
    on_route: bool  # it is on a lane of the ego's route
    vehicle: object


def stopping_distance(speed: float, braking: float) -> float:
    """Where a vehicle at ``speed`` (m/s) stops braking at ``braking`` (m/s^2), from where it is (m): ahead when it
    drives forward, behind when it drives backwards (highway-env lets an IDM vehicle reverse, down to -40 m/s, after
    an impact nearby)."""
    return speed * abs(speed) / (2 * braking)


def frame_stopping_distance(speed: float, braking: float, frame: float) -> tuple[float, float]:
    """``(D, dD/dv)``: how far (m) the ego at ``speed`` (m/s) travels until it stands, braking at ``braking`` (m/s^2)
    in highway-env's frames of ``frame`` s (position first, then speed; the last frame's braking held to
    ``speed / frame``, so it stops at 0), and the slope of ``D`` in ``speed`` (s).

    With ``K = floor(v / (a f)) + 1`` frames, ``D = f (K v - a f K (K - 1) / 2)``: piecewise linear in ``v``,
    through the continuous ``v^2 / (2 a) + v f / 2`` at ``v = k a f``, above it in between (by at most
    ``a f^2 / 8``). It obeys ``D(v) = v f + D(v - a f)``, so from any speed a frame of braking at ``a`` or harder
    moves the ego no closer to where it would stop than ``D`` said. The continuous ``v^2 / (2 a)`` (used before)
    does not, because a frame moves the ego ``v f`` before it slows: at the defaults, a step of full braking from
    below 1.17 m/s lost up to 1.3 cm (from 0.8 m/s) of a stop or follow barrier, whatever the ego did (an
    infeasible step of the shield's own in the SAC evaluation of #19).
    """
    v = max(float(speed), 0.0)
    frames = math.floor(v / (braking * frame)) + 1
    return frame * (frames * v - braking * frame * frames * (frames - 1) / 2), frame * frames


KINEMATIC_SPEED_MAX = 40.0
"""highway-env's ``Vehicle.MAX_SPEED`` (m/s)."""


def speed_bound(speed: float, lanes) -> float:
    """The fastest (m/s) a vehicle at ``speed`` can drive from now on along ``lanes``: its speed or the lanes'
    highest speed limit, whichever is higher. highway-env's IDM holds that: its target speed is clipped to the
    lane's limit and its free-road acceleration ``3 (1 - (v / v_target)^delta)`` is ``<= 0`` above the target
    (a vehicle ahead only lowers it); a lane without a limit bounds nothing but the kinematics' 40 m/s."""
    limits = [lane.speed_limit for lane in lanes]
    limit = KINEMATIC_SPEED_MAX if any(value is None for value in limits) else max(limits, default=0.0)
    return max(speed, float(limit))


@dataclass(frozen=True)
class Constraint:
    """One zone's barrier ``l = c.x + b mapped + d`` this step, and the value ``info["h"]`` measures."""

    key: tuple  # (vehicle serial, zone index, mode): the L-ZCBF agent id
    vehicle: object
    mapped: float  # the vehicle's position mapped onto the ego's route (m)
    c: np.ndarray
    b: float
    d: float
    row_margin: float
    row_margin_slope: np.ndarray | None
    barrier: float  # l at the sensed state (m)
    measured: float
    mode: str  # "follow", "lead" or "stop"
    speed: float
    speed_bound: float
