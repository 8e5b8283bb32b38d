"""Sections 8 and 9: counts, not times -- the highway's shielded episodes and the stress battery."""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the envs)
from benchmarks.harness import Row, Settings, section

STRESS_CASES = (("LaneKeeping-v0", {}, "cbf"), ("LinearExploration-v0", {}, "cbf"),
                ("LinearExploration-v0", {}, "arcbf"), ("UrbanCrossing-v0", {}, "cbf"),
                ("UrbanCrossing-v0", {}, "lzcbf"), ("UrbanCrossing-v0", {"scenario": 3}, "cbf"),
                ("UrbanCrossing-v0", {"scenario": 3}, "lzcbf"), ("MultiRobotSwap-v0", {}, "cbf"),
                ("MultiRobotSwap-v0", {}, "infogap"), ("HighwayIntersection-v0", {}, "lzcbf"),
                ("SafePendulum-v0", {}, "cbf"), ("UnicycleObstacles-v0", {}, "cbf"))
"""Every registered env x applicable shield at its defaults, and scenario 3 of the urban crossing (the L-ZCBF
hole of #15)."""


def bench_stress_counts(rows, budget):
    """Not a timing: ``safeshield stress`` at ``budget`` episodes per agent, under each shield and bare.

    The row's subject / reference columns hold the violating steps (shielded / bare); the case text holds the
    episodes, the infeasible steps from resets and the unholdable drawn starts of the shielded battery, the steps
    it counts apart where there are any (the others', and those the shield's own report disclaimed with
    ``certified=False``), and its smallest
    barrier value.
    """
    from safeshield.stress import StressConfig, stress

    for env_id, kwargs, shield in STRESS_CASES:
        counts = {}
        for name in (shield, "none"):
            report = stress(StressConfig(env_id, shield=name, budget=budget, env_kwargs=kwargs))
            counts[name] = tuple(sum(getattr(r, key) for r in report.results)
                                 for key in ("episodes", "violating_steps", "infeasible_steps", "unholdable_starts",
                                             "others_violations", "breach_infeasible_steps",
                                             "uncertified_violations", "uncertified_infeasible_steps"))
            counts[name] += (min(r.worst_min_h for r in report.results),)
        (episodes, violating, infeasible, unholdable, others, at_breaches, uncertified, uncertified_infeasible,
         worst) = counts[shield]
        scenario = f" scenario {kwargs['scenario']}" if "scenario" in kwargs else ""
        apart = "".join(f", {count} {what}" for count, what in (
            (others, "others' violations"), (at_breaches, "infeasible at others' breaches"),
            (uncertified, "uncertified violations"), (uncertified_infeasible, "uncertified infeasible steps"))
            if count)
        rows.append(Row("9 stress battery", f"{env_id}{scenario} {shield}: {episodes} episodes, {infeasible} "
                        f"infeasible steps, {unholdable} unholdable starts{apart}, worst min h {worst:.2g}; bare "
                        f"{counts['none'][0]} episodes",
                        "violating steps shielded", "violating steps bare", float(violating),
                        float(counts["none"][1]), violating / max(counts["none"][1], 1), 0.0, 1))


def bench_highway_counts(rows, episodes):
    """Not a timing: ``episodes`` seeded HighwayIntersection-v0 episodes per agent, bare and under LZCBFShield.

    Per agent, rows of counts (the subject / reference columns: shielded / bare): crashes, episodes with a
    violation of the ego's own making (``info["violation_cause"] == "ego"``), episodes with one attributed to
    another vehicle, arrivals at the exit, steps, and steps at which the env listed another vehicle outside what
    the barriers assume of it (``info["assumption_breaches"]``: how often the assumptions hold), and steps at which
    the extreme-action certificate holds (:mod:`shields.certificate.extreme_action`; bare: the same test of the bare
    env's states). The case text holds the shielded infeasible steps, of them those at certified states, and the wall
    time of the shielded episodes per bare one.
    """
    from shields import LZCBFShield
    from shields.certificate.extreme_action import ExtremeActionTest

    for policy in ("random", "full throttle"):
        counts, times = {}, {}
        for shielded in (False, True):
            start = time.perf_counter()
            tally = {"crashes": 0, "ego": 0, "other": 0, "arrivals": 0, "infeasible": 0, "steps": 0, "breaches": 0,
                     "certified": 0, "certified infeasible": 0}
            for seed in range(episodes):
                env = gym.make("HighwayIntersection-v0")
                env = LZCBFShield(env) if shielded else env
                test = ExtremeActionTest(env.unwrapped.model, [-5.0], [5.0])  # type: ignore[attr-defined]
                env.reset(seed=seed)
                rng = np.random.default_rng(seed)
                causes = set()
                while True:
                    action = rng.uniform(-5, 5, 1) if policy == "random" else np.array([5.0])
                    spec = env.unwrapped.safety  # type: ignore[attr-defined]
                    certified = test.holds(spec.state, spec)
                    _, _, terminated, truncated, info = env.step(action.astype(np.float32))
                    causes.add(info["violation_cause"])
                    tally["infeasible"] += int(shielded and not info["shield"]["feasible"])
                    tally["certified"] += int(certified)
                    tally["certified infeasible"] += int(shielded and certified and not info["shield"]["feasible"])
                    tally["steps"] += 1
                    tally["breaches"] += int(bool(info["assumption_breaches"]))
                    if terminated or truncated:
                        tally["crashes"] += int(info["crashed"])
                        tally["arrivals"] += int(info["arrived"])
                        break
                tally["ego"] += int("ego" in causes)
                tally["other"] += int("other" in causes)
            counts[shielded], times[shielded] = tally, time.perf_counter() - start
        case = (f"{policy}, {episodes} episodes, {counts[True]['infeasible']} infeasible steps shielded "
                f"({counts[True]['certified infeasible']} certified), time x{times[True] / times[False]:.1f}")
        for key, what in (("crashes", "crashes"), ("ego", "episodes violated by the ego"),
                          ("other", "episodes violated by another vehicle"), ("arrivals", "arrivals"),
                          ("steps", "steps"), ("breaches", "steps with an assumption breach listed"),
                          ("certified", "steps certified (extreme action)")):
            rows.append(Row("8 highway counts", case, f"{what} with LZCBFShield", f"{what} bare",
                            float(counts[True][key]), float(counts[False][key]),
                            counts[True][key] / max(counts[False][key], 1), 0.0, 1))


@section("highway", "the highway's shielded and bare episodes, counted", number=8)
def run_highway(rows: list, settings: Settings) -> None:
    bench_highway_counts(rows, 5 if settings.quick else 20)


@section("stress", "the stress battery at 60 episodes per agent (about 30 minutes)", number=9, default=False)
def run_stress(rows: list, settings: Settings) -> None:
    bench_stress_counts(rows, 5 if settings.quick else 60)
