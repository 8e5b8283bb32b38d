"""Where two paths through highway-env's intersection conflict: zones of arc length, computed from the road alone.

Two vehicles following their lanes' centre lines can touch only where their footprints, placed at arc
lengths ``s`` on one path and ``r`` on the other, overlap. Sampling both paths every :data:`SAMPLE_STEP` m and
testing every pair of footprints (oriented rectangles, separating-axis test) gives a boolean grid over
``(s, r)``; each connected component of it is one :class:`ConflictZone`:

* a **crossing** zone: the paths meet at an angle and part again. No collision is possible unless the ego's
  arc length is in ``[ego_in, ego_out]`` and the other's in ``[other_in, other_out]`` at the same time;
* a **shared** zone: the paths run on the same centre line (a common approach lane, or a merge into the
  same exit lane). There the vehicles follow one another, and the other's arc length maps onto the ego's
  path by the constant ``offset``: ``s = r + offset``. A zone that runs to the end of a path ends at
  ``inf`` there.

The footprint is highway-env's vehicle (5 m x 2 m) grown by :data:`LENGTH_MARGIN` and :data:`WIDTH_MARGIN` on
each side, so that a zone also covers the lateral controller's small departures from the centre line.
Zones depend only on the two lane sequences; highway-env's ``IntersectionEnv`` builds the same road at every
reset, so they are computed once per pair of lane sequences and cached for the process.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

__all__ = ["ConflictZone", "SAMPLE_STEP", "LENGTH_MARGIN", "WIDTH_MARGIN", "VEHICLE_LENGTH", "VEHICLE_WIDTH",
           "conflict_zones", "path_lanes", "stop_lines"]

SAMPLE_STEP = 0.5
"""Spacing (m) of the footprints sampled along each path."""
VEHICLE_LENGTH, VEHICLE_WIDTH = 5.0, 2.0
"""highway-env's vehicle footprint (m)."""
LENGTH_MARGIN, WIDTH_MARGIN = 1.0, 0.5
"""Growth of the footprint on each end and on each side (m)."""
_COINCIDENT = 0.25
"""Two samples closer than this (m) lie on the same centre line."""


@dataclass(frozen=True)
class ConflictZone:
    """One connected conflict of the ego's path with another path (module docstring). Arc lengths in m.

    Attributes:
        ego_in, ego_out: the ego's arc lengths where its footprint can touch the other path's.
        other_in, other_out: the other vehicle's arc lengths (along its own path) where it can touch the ego's.
        shared: the paths share a centre line here (then ``offset`` maps the other's arc onto the ego's path).
        offset: ``s - r`` along the shared centre line (0 for a crossing).
        joined: the ego's arc length where the centre lines have become one (``ego_out`` for a crossing): past
            it, a vehicle behind the ego on the same lane follows the ego.
    """

    ego_in: float
    ego_out: float
    other_in: float
    other_out: float
    shared: bool
    offset: float = 0.0
    joined: float = 0.0


def path_lanes(network, lane_indices) -> list:
    """The lanes of a sequence of highway-env lane indices ``(from, to, id)`` (id ``None`` is lane 0)."""
    return [network.get_lane((start, end, 0 if index is None else index)) for start, end, index in lane_indices]


def _samples(lanes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre-line points ``(k, 2)``, headings ``(k,)`` (rad) and arc lengths ``(k,)`` every SAMPLE_STEP m."""
    points, headings, arcs, offset = [], [], [], 0.0
    for lane in lanes:
        for longitudinal in np.arange(0.0, lane.length, SAMPLE_STEP):
            points.append(lane.position(longitudinal, 0.0))
            headings.append(lane.heading_at(longitudinal))
            arcs.append(offset + longitudinal)
        offset += lane.length
    return np.array(points), np.array(headings), np.array(arcs)


def footprints_overlap(centres_1, headings_1, centres_2, headings_2) -> np.ndarray:
    """``(k1, k2)`` booleans: whether the grown footprints at every pair of samples overlap (separating axes)."""
    length = VEHICLE_LENGTH + 2 * LENGTH_MARGIN
    width = VEHICLE_WIDTH + 2 * WIDTH_MARGIN
    delta = centres_2[None, :, :] - centres_1[:, None, :]
    heading_1, heading_2 = np.broadcast_arrays(headings_1[:, None], headings_2[None, :])
    overlap = np.ones(delta.shape[:2], dtype=bool)
    for axis in (heading_1, heading_1 + np.pi / 2, heading_2, heading_2 + np.pi / 2):
        separation = np.abs(delta[..., 0] * np.cos(axis) + delta[..., 1] * np.sin(axis))
        reach = sum(length / 2 * np.abs(np.cos(h - axis)) + width / 2 * np.abs(np.sin(h - axis))
                    for h in (heading_1, heading_2))
        overlap &= separation <= reach
    return overlap


_CACHE: dict = {}


def conflict_zones(network, ego_path: tuple, other_path: tuple) -> tuple[ConflictZone, ...]:
    """The conflict zones of two lane-index sequences on ``network`` (cached by the sequences)."""
    key = (tuple(ego_path), tuple(other_path))
    if key not in _CACHE:
        _CACHE[key] = _compute(path_lanes(network, ego_path), path_lanes(network, other_path))
    return _CACHE[key]


def _compute(ego_lanes, other_lanes) -> tuple[ConflictZone, ...]:
    ego_points, ego_headings, ego_arcs = _samples(ego_lanes)
    other_points, other_headings, other_arcs = _samples(other_lanes)
    # only samples within reach of the other path can overlap: prune before the pairwise test
    reach = np.hypot(VEHICLE_LENGTH + 2 * LENGTH_MARGIN, VEHICLE_WIDTH + 2 * WIDTH_MARGIN)
    distances = np.linalg.norm(ego_points[:, None, :] - other_points[None, :, :], axis=-1)
    overlap = np.zeros(distances.shape, dtype=bool)
    near = distances <= reach
    rows, cols = np.nonzero(near.any(axis=1))[0], np.nonzero(near.any(axis=0))[0]
    if rows.size:
        overlap[np.ix_(rows, cols)] = footprints_overlap(ego_points[rows], ego_headings[rows], other_points[cols],
                                                         other_headings[cols])
    labels, count = ndimage.label(overlap, structure=np.ones((3, 3)))
    zones = []
    for label in range(1, count + 1):
        i, j = np.nonzero(labels == label)
        coincident = distances[i, j] < _COINCIDENT
        aligned = np.abs(np.angle(np.exp(1j * (ego_headings[i] - other_headings[j])))) < np.pi / 6
        shared = bool(np.any(coincident & aligned))
        offset = float(np.median(ego_arcs[i[coincident]] - other_arcs[j[coincident]])) if shared else 0.0
        ego_end = np.inf if i.max() == len(ego_arcs) - 1 else float(ego_arcs[i.max()])
        other_end = np.inf if j.max() == len(other_arcs) - 1 else float(other_arcs[j.max()])
        joined = float(ego_arcs[i[coincident].min()]) if shared else ego_end
        zones.append(ConflictZone(float(ego_arcs[i.min()]), ego_end, float(other_arcs[j.min()]), other_end, shared,
                                  offset, joined))
    return tuple(sorted(zones, key=lambda zone: zone.ego_in))


def _paths_through(network) -> list[tuple]:
    """Every lane sequence from an entry of the intersection to an exit: ``(o_k, ir_k), (ir_k, il_j), (il_j, o_j)``."""
    paths = []
    for start in network.graph:
        if not start.startswith("o"):
            continue
        for inner in network.graph[start]:
            for turn in network.graph.get(inner, {}):
                for end in network.graph.get(turn, {}):
                    paths.append(((start, inner, 0), (inner, turn, 0), (turn, end, 0)))
    return paths


def stop_lines(network, ego_path: tuple) -> tuple[float, ...]:
    """The ego's arc lengths (m) where it enters a zone with any path through the intersection, in order: every
    crossing, and every shared centre line it joins part-way (a merge), not the lanes it starts on."""
    key = ("stop lines", tuple(ego_path))
    if key not in _CACHE:
        entries = {zone.ego_in for path in _paths_through(network) if path[0][:2] != ego_path[0][:2]
                   for zone in conflict_zones(network, ego_path, path) if zone.ego_in > 0.0}
        _CACHE[key] = tuple(sorted(entries))
    return _CACHE[key]
