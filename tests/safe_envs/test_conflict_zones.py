"""Conflict zones of highway-env's intersection: found from the road alone, agreeing with highway-env's own
rectangle test, and the stop lines of the ego's route."""

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401

pytest.importorskip("highway_env")

from safe_envs.conflict_zones import (  # noqa: E402
    LENGTH_MARGIN,
    VEHICLE_LENGTH,
    VEHICLE_WIDTH,
    WIDTH_MARGIN,
    conflict_zones,
    footprints_overlap,
    stop_lines,
)


@pytest.fixture(scope="module")
def road():
    env = gym.make("HighwayIntersection-v0").unwrapped
    env.reset(seed=0)
    return env.inner.road.network, env._route_indices


def path(origin: int, exit_: int) -> tuple:
    return ((f"o{origin}", f"ir{origin}", 0), (f"ir{origin}", f"il{exit_}", 0), (f"il{exit_}", f"o{exit_}", 0))


def test_the_left_turn_from_the_south_meets_four_crossings_two_merges_and_its_own_approach(road):
    network, ego = road
    assert ego == path(0, 1)
    kinds = {}
    for origin in range(4):
        for exit_ in range(4):
            if exit_ != origin:
                zones = conflict_zones(network, ego, path(origin, exit_))
                kinds[(origin, exit_)] = [("shared" if zone.shared else "crossing") for zone in zones]
    assert kinds[(1, 2)] == kinds[(1, 3)] == kinds[(2, 0)] == kinds[(3, 0)] == ["crossing"]
    assert kinds[(2, 1)] == kinds[(3, 1)] == ["shared"]  # the right turn from the north, straight from the east
    assert kinds[(0, 2)] == kinds[(0, 3)] == ["shared"]  # the ego's own approach lane, until the paths part
    assert kinds[(1, 0)] == kinds[(2, 3)] == kinds[(3, 2)] == []
    merge = conflict_zones(network, ego, path(3, 1))[0]
    assert merge.ego_out == np.inf and merge.ego_in < merge.joined < 125.0
    # past the join the two centre lines coincide under the offset
    exit_lane = network.get_lane(("il1", "o1", 0))
    ego_lanes = [network.get_lane(index) for index in ego]
    other_lanes = [network.get_lane(index) for index in path(3, 1)]
    s_exit = sum(lane.length for lane in ego_lanes[:2]) + 30.0
    r_exit = sum(lane.length for lane in other_lanes[:2]) + 30.0
    assert s_exit - r_exit == pytest.approx(merge.offset, abs=0.5)
    assert exit_lane is ego_lanes[2]
    prefix = conflict_zones(network, ego, path(0, 2))[0]
    assert prefix.offset == pytest.approx(0.0) and prefix.ego_in == 0.0


def covers(centre, heading, points, length, width) -> np.ndarray:
    """Which ``points`` lie in the rectangle (``length`` along ``heading``)."""
    d = points - centre
    along = d @ np.array([np.cos(heading), np.sin(heading)])
    across = d @ np.array([-np.sin(heading), np.cos(heading)])
    return (np.abs(along) <= length / 2) & (np.abs(across) <= width / 2)


def test_the_footprint_test_agrees_with_sampling_the_rectangles():
    """An independent oracle: a dense grid of points of one rectangle tested against the other, on random pairs."""
    rng = np.random.default_rng(0)
    length, width = VEHICLE_LENGTH + 2 * LENGTH_MARGIN, VEHICLE_WIDTH + 2 * WIDTH_MARGIN
    centres_1, centres_2 = rng.uniform(-6, 6, (300, 2)), rng.uniform(-6, 6, (300, 2))
    headings_1, headings_2 = rng.uniform(-np.pi, np.pi, 300), rng.uniform(-np.pi, np.pi, 300)
    ours = footprints_overlap(centres_1, headings_1, centres_2, headings_2)
    along, across = np.meshgrid(np.linspace(-length / 2, length / 2, 141), np.linspace(-width / 2, width / 2, 61))
    agree, overlapping = 0, 0
    for i in range(300):
        rotation = np.array([[np.cos(headings_1[i]), -np.sin(headings_1[i])],
                             [np.sin(headings_1[i]), np.cos(headings_1[i])]])
        points = centres_1[i] + np.stack([along.ravel(), across.ravel()], axis=1) @ rotation.T
        sampled = bool(covers(centres_2[i], headings_2[i], points, length, width).any())
        agree += int(sampled == bool(ours[i, i]))
        overlapping += int(sampled)
    assert agree == 300 and 30 < overlapping < 270  # both outcomes are exercised


def test_the_stop_lines_are_the_zone_entries_in_order(road):
    network, ego = road
    lines = stop_lines(network, ego)
    assert list(lines) == sorted(lines) and lines[0] > 90.0
    entries = {zone.ego_in for origin in (1, 2, 3) for exit_ in range(4) if exit_ != origin
               for zone in conflict_zones(network, ego, path(origin, exit_))}
    assert set(lines) == entries
