"""Sections 4 and 7: the multi-robot shields' cost as the number of robots grows."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the envs)
from benchmarks.harness import Row, Settings, compare_timings, section, stepper
from shields import CBFShield, InfoGapCBFShield


def bench_robot_scaling(rows, repeats, inner, sizes):
    base_time = None
    for n in sizes:
        radius = max(3.0, 0.5 * n / np.pi)
        env = CBFShield(gym.make("MultiRobotSwap-v0", n_agents=n, radius=radius))
        space = env.action_space
        actions = np.random.default_rng(0).uniform(space.low, space.high, size=(97,) + space.shape).astype(space.dtype)
        bare = stepper(gym.make("MultiRobotSwap-v0", n_agents=n, radius=radius), actions)
        pairs = n * (n - 1) // 2
        result = compare_timings(stepper(env, actions), bare, repeats, max(5, inner // n))
        target = " (target <= 4x)" if n >= 50 else ""
        rows.append(Row("4 robot scaling", f"N = {n}, {pairs} pairs{target}", "shielded step", "bare env step",
                        *result, max(3, repeats // (3 if n >= 200 else 1))))
        per_pair = (result[0] - result[1]) / pairs
        base_time = base_time or per_pair
        rows[-1].case += f", shield us/pair {per_pair:.1f}"


def bench_infogap_scaling(rows, repeats, inner, sizes):
    """Info-gap shield (one QP per agent, 5.28) with a 1.5 m sensing radius, agents 1 m apart on the circle."""
    for n in sizes:
        radius = max(3.0, 0.5 * n / np.pi)
        make = lambda: gym.make("MultiRobotSwap-v0", n_agents=n, radius=radius)  # noqa: E731
        env = InfoGapCBFShield(make(), sensing_radius=1.5)
        space = env.action_space
        actions = np.random.default_rng(0).uniform(space.low, space.high, size=(97,) + space.shape).astype(space.dtype)
        env.reset(seed=0)
        pairs = env.step(actions[0])[4]["shield"]["neighbour_pairs"]
        result = compare_timings(stepper(env, actions), stepper(make(), actions), repeats, max(5, inner // n))
        rows.append(Row("7 info-gap scaling", f"N = {n}, {pairs} sensed pairs", "shielded step", "bare env step",
                        *result, repeats))
        rows[-1].case += f", shield us/agent {(result[0] - result[1]) / n:.1f}"


@section("robots", "the centralized CBF shield's cost against the number of robots", number=4)
def run_robots(rows: list, settings: Settings) -> None:
    bench_robot_scaling(rows, settings.repeats, settings.inner // 5,
                        (5, 10, 20, 50) if settings.quick else (5, 10, 20, 50, 200))


@section("infogap", "the info-gap shield's cost against the number of robots", number=7)
def run_infogap(rows: list, settings: Settings) -> None:
    bench_infogap_scaling(rows, settings.repeats, settings.inner // 5, (5, 20) if settings.quick else (5, 10, 20, 50))
