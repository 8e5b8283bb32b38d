"""Benchmarks of the shields: per-step overhead, the QP against a numpy floor and cvxpy, SB3 throughput,
multi-robot scaling, the chapter 2 learner, the batched shield, the certificate, the ecosystem adapters
(PettingZoo, the executed-action training mode), the nonlinear shield, and the native vector env.

Run ``python benchmarks/run.py`` (``--quick`` for a short run, ``--out FILE`` for the CSV, default
``benchmarks/results.csv``). Every figure is a *ratio taken in the same run* against a reference measured
alongside it (these machines are noisy; absolute times do not carry): each repeat times the reference and
the subject back to back, the ratio is taken per repeat, and the table gives the median ratio and its
spread (the interquartile range over repeats). Absolute medians are printed too, for orientation only.
``cvxpy`` rows need ``pip install cvxpy`` (the ``bench`` extra) and are skipped without it.
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import safe_envs  # noqa: E402,F401
from safe_envs.spec import SafetySpec  # noqa: E402
from safeshield.storage import atomic_write_bytes  # noqa: E402
from shields import ARCBFShield, BarrierCost, BatchCBFFilter, CBFShield, InfoGapCBFShield  # noqa: E402
from shields.base import InfoReport  # noqa: E402
from shields.core.qp import ProjectionQP  # noqa: E402
from shields.filters.cbf import CBFFilter  # noqa: E402

ENVS = (("LaneKeeping-v0", {"terminate_on_violation": False}), ("LinearExploration-v0", {}),
        ("UrbanCrossing-v0", {"scenario": 3, "terminate_on_violation": False}), ("MultiRobotSwap-v0", {}))


@dataclass
class Row:
    section: str
    case: str
    subject: str
    reference: str
    subject_us: float
    reference_us: float
    ratio: float
    spread: float
    repeats: int


def compare_timings(subject, reference, repeats: int, inner: int):
    """Median ratio (and IQR) of ``subject`` to ``reference`` seconds, each timed ``inner`` calls, per repeat."""
    ratios, subject_times, reference_times = [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            reference()
        t1 = time.perf_counter()
        for _ in range(inner):
            subject()
        t2 = time.perf_counter()
        reference_times.append((t1 - t0) / inner)
        subject_times.append((t2 - t1) / inner)
        ratios.append(subject_times[-1] / reference_times[-1])
    q1, median, q3 = np.percentile(ratios, [25, 50, 75])
    return float(np.median(subject_times)) * 1e6, float(np.median(reference_times)) * 1e6, float(median), float(q3 - q1)


def stepper(env, actions):
    """A callable doing one env step per call over a fixed action sequence (resetting at episode ends); ``env``
    is a Gymnasium env or a PettingZoo parallel env (its actions then dicts by agent)."""
    state = {"k": 0}
    env.reset(seed=0)
    parallel = hasattr(env, "possible_agents")

    def step():
        k = state["k"] % len(actions)
        state["k"] += 1
        result = env.step(actions[k])
        if (not env.agents) if parallel else (result[2] or result[3]):
            env.reset()

    return step


def batch_stepper(envs, actions):
    """A callable doing one step of a vector env per call over a fixed sequence of batched actions (the vector env
    resets its sub-envs itself)."""
    state = {"k": 0}
    envs.reset(seed=0)

    def step():
        envs.step(actions[state["k"] % len(actions)])
        state["k"] += 1

    return step


def bench_certify(rows, repeats):
    """The certificate's cost at construction (its cache cleared before each call) against one HiGHS LP of the
    lane's size (4 variables, 8 rows)."""
    from scipy.optimize import linprog

    import shields.certificate as certificate
    from shields import certify as certify_env

    rng = np.random.default_rng(0)
    A, b, c = rng.normal(size=(8, 4)), np.ones(8), rng.normal(size=4)

    def one_lp():
        linprog(c, A_ub=A, b_ub=b, bounds=[(None, None)] * 4, method="highs")

    cases = (("LinearExploration-v0", {}), ("LaneKeeping-v0", {}), ("LaneKeeping-v0", {"dt": 0.2}))
    for env_id, kwargs in cases:
        env = gym.make(env_id, **kwargs)

        def certify(env=env):
            certificate.clear_cache()
            certify_env(env)

        result = compare_timings(certify, one_lp, repeats, 1)
        label = env_id + "".join(f" {k}={v}" for k, v in kwargs.items())
        rows.append(Row("10 certificate", label, f"certify ({certify_env(env).method})", "one HiGHS LP",
                        *result, repeats))

    env = gym.make("LinearExploration-v0")
    base, prior = env.unwrapped, env.unwrapped.model_prior

    def robust():
        certificate.clear_cache()
        certificate.certify_robust(prior.A, prior.B, prior.bound, base.dt, base.barriers, env.action_space.low,
                                   env.action_space.high)

    rows.append(Row("10 certificate", "LinearExploration-v0, AR-CBF over the prior's box",
                    "certify_robust (vertices+lp)", "one HiGHS LP", *compare_timings(robust, one_lp, repeats, 1),
                    repeats))

    from shields.certificate.robust_subset import robust_invariant_subset

    narrow = (base.model.A + 0.005, base.model.B + 0.005, 0.1)
    for label, (A0, B0, bound) in (("Table 3.1's prior: no subset exists", (prior.A, prior.B, prior.bound)),
                                   ("a guess 0.005 off, prior_bound 0.1: a subset", narrow)):
        def subset(A0=A0, B0=B0, bound=bound):
            certificate.clear_cache()
            return robust_invariant_subset(A0, B0, bound, base.dt, base.barriers, env.action_space.low,
                                           env.action_space.high)

        rows.append(Row("10 certificate", f"LinearExploration-v0, AR-CBF subset ({label})",
                        f"robust_invariant_subset (certified: {subset().certified})", "one HiGHS LP",
                        *compare_timings(subset, one_lp, max(3, repeats // 3), 1), max(3, repeats // 3)))


def bench_physics_floor(rows, repeats, inner):
    """The single env's own cost: a bare step through ``gym.make`` against its plant's ZOH update ``Ad x + Bd u``
    (#18's target: at most 3x)."""
    for env_id, kwargs in ENVS[:2]:
        env = gym.make(env_id, **kwargs)
        env.reset(seed=0)
        space = env.action_space
        actions = np.random.default_rng(0).uniform(space.low, space.high, size=(997,) + space.shape).astype(space.dtype)
        model = env.unwrapped.model
        x, u = np.zeros(model.state_dim), np.zeros(model.action_dim)
        result = compare_timings(stepper(env, actions), lambda: model.Ad @ x + model.Bd @ u, repeats, inner)
        rows.append(Row("1 step overhead", f"{env_id} (target <= 3x)", "bare env step (gym.make)",
                        "physics floor Ad x + Bd u", *result, repeats))


def bench_step_overhead(rows, repeats, inner):
    for env_id, kwargs in ENVS:
        space = gym.make(env_id, **kwargs).action_space
        rng = np.random.default_rng(0)
        actions = rng.uniform(space.low, space.high, size=(997,) + space.shape).astype(space.dtype)
        bare = stepper(gym.make(env_id, **kwargs), actions)
        subjects = {
            "cbf (auto)": CBFShield(gym.make(env_id, **kwargs)),
            "cbf (keep=barriers)": CBFShield(gym.make(env_id, **kwargs), keep="barriers"),
            "cbf (osqp)": CBFShield(gym.make(env_id, **kwargs), solver="osqp"),
            "barrier-cost": BarrierCost(gym.make(env_id, **kwargs)),
        }
        if space.shape == (1,):  # the closed form, uncompiled (plain floats) beside the default compiled one
            subjects["cbf (auto, kernel=numpy)"] = CBFShield(gym.make(env_id, **kwargs), kernel="numpy")
        if getattr(gym.make(env_id, **kwargs).unwrapped, "model_prior", None) is not None:
            subjects["arcbf (learning)"] = ARCBFShield(gym.make(env_id, **kwargs))
        for name, env in subjects.items():
            result = compare_timings(stepper(env, actions), bare, repeats, inner)
            rows.append(Row("1 step overhead", env_id, f"shielded step, {name}", "bare env step", *result, repeats))


def _lane_rows():
    """The lane-keeping rows at a state where steering hard is corrected (found by steering hard)."""
    env = CBFShield(gym.make("LaneKeeping-v0", terminate_on_violation=False))
    env.reset(seed=0)
    u_nom = env.action_space.high.astype(np.float64)
    for _ in range(200):
        spec = env.unwrapped.safety
        G, b = env.filter.constraints(spec.state, spec.barriers)
        _, _, _, _, info = env.step(u_nom.astype(np.float32))
        if info["shield"]["intervened"]:
            return env, G, b, u_nom
    raise RuntimeError("the lane-keeping shield never intervened")


def _robot_rows():
    env = CBFShield(gym.make("MultiRobotSwap-v0"))
    env.reset(seed=0)
    from agents import LQR

    lqr = LQR.from_env(env)
    obs, _ = env.reset(seed=0)
    for _ in range(60):  # drive towards the centre until the distance rows bind
        obs, *_ = env.step(lqr.predict(obs)[0])
    spec = env.unwrapped.safety
    G, b = env.filter.constraints(spec.state, spec.barriers)
    return env, G, b, lqr.predict(obs)[0].astype(np.float64)


def _cvxpy_solver(G, b, low, high):
    import cvxpy as cp

    m = G.shape[1]
    u, u_nom, rhs = cp.Variable(m), cp.Parameter(m), cp.Parameter(len(b))
    problem = cp.Problem(cp.Minimize(cp.sum_squares(u - u_nom)), [G @ u >= rhs, u >= low, u <= high])

    def solve(nominal, rows_b):
        u_nom.value, rhs.value = nominal, rows_b
        problem.solve(solver=cp.OSQP, eps_abs=1e-9, eps_rel=1e-9, warm_start=True)
        return u.value

    return solve


def bench_qp(rows, repeats, inner):
    for case, (env, G, b, u_nom) in (("lane keeping, 1 input, %d rows", _lane_rows()),
                                     ("5 robots, 10 inputs, %d rows", _robot_rows())):
        case = case % len(b)
        low, high = env.filter.qp.low, env.filter.qp.high
        floor = lambda: G @ u_nom - b  # noqa: E731 - the rows' residual: the least any QP path must compute
        solvers = {name: ProjectionQP(low, high, solver=name) for name in ("closed-form", "daqp", "osqp")}
        if G.shape[1] > 1:
            solvers.pop("closed-form")
        answers = {}
        for name, qp in solvers.items():
            qp.solve(u_nom, G, b)
            answers[name] = qp.solve(u_nom, G, b)[0]
            result = compare_timings(lambda qp=qp: qp.solve(u_nom, G, b), floor, repeats, inner)
            rows.append(Row("2 QP", case, f"ProjectionQP {name}", "numpy G @ u - b", *result, repeats))
        try:
            solve = _cvxpy_solver(G, b, low, high)
        except ImportError:
            print("cvxpy is not installed: its rows are skipped (pip install cvxpy)", file=sys.stderr)
            continue
        solve(u_nom, b)
        def solve_time(name):
            return compare_timings(lambda: solvers[name].solve(u_nom, G, b), floor, 3, inner)[0]

        fastest = min(answers, key=solve_time)
        result = compare_timings(lambda: solve(u_nom, b), lambda: solvers[fastest].solve(u_nom, G, b), repeats,
                                 max(1, inner // 20))
        rows.append(Row("2 QP", case, "cvxpy re-solved (OSQP, eps 1e-9)", f"ProjectionQP {fastest}", *result, repeats))
        rows[-1].case += f" |u_cvxpy - u| = {np.abs(solve(u_nom, b) - answers[fastest]).max():.1e}"


def bench_sb3(rows, repeats, quick, runs=None):
    import torch
    from stable_baselines3 import PPO, SAC

    torch.set_num_threads(1)
    budgets = {"PPO": 2048 if quick else 4096, "SAC": 300 if quick else 600}
    for env_id in ("LaneKeeping-v0", "LinearExploration-v0"):
        kwargs = {"terminate_on_violation": False} if env_id.startswith("Lane") else {}
        for algo, cls in (("PPO", PPO), ("SAC", SAC)):
            steps = budgets[algo]
            extra = {"learning_starts": 100} if algo == "SAC" else {}

            def train(shielded, cls=cls, steps=steps, extra=extra):
                env = gym.make(env_id, **kwargs)
                env = CBFShield(env) if shielded else env
                model = cls("MlpPolicy", env, seed=0, device="cpu", verbose=0, **extra)
                model.learn(steps)

            runs = runs or (2 if quick else 3)
            # timing the bare run as the subject gives bare time / shielded time = the throughput ratio
            bare_us, shielded_us, ratio, spread = compare_timings(lambda: train(False), lambda: train(True), runs, 1)
            rows.append(Row("3 SB3 throughput", f"{env_id} {algo} {steps} steps (ratio: steps/s with / without)",
                            "train with CBF shield", "train without", shielded_us / steps, bare_us / steps, ratio,
                            spread, runs))


SB3_OTHER_ENVS = ("UrbanCrossing-v0", "MultiRobotSwap-v0", "SafePendulum-v0", "UnicycleObstacles-v0",
                  "HighwayIntersection-v0")
"""The envs section 3b trains on: every registered env but the two of section 3, each under its default shield."""


class StepClock:
    """The seconds an env instance spends in ``step``, summed: ``StepClock(env)`` times that instance's calls (its
    ``step`` attribute is replaced by a timed one), whoever calls it: SB3's ``Monitor`` on top, or a shield below."""

    def __init__(self, env: gym.Env):
        self.seconds, self.calls = 0.0, 0
        untimed = env.step

        def step(action):
            start = time.perf_counter()
            result = untimed(action)
            self.seconds += time.perf_counter() - start
            self.calls += 1
            return result

        env.step = step  # type: ignore[method-assign]


def bench_sb3_envs(rows, quick, runs=None, env_ids=SB3_OTHER_ENVS):
    """SB3 throughput with the env's default shield (``shields.registry.default_shield``) over without it, PPO and
    SAC, on every env section 3 does not train on, as registered (their defaults, resets and all).

    Only ``learn`` is timed: the shield's construction (its certificate: the pendulum's cell proof takes about
    0.65 s the first time; it is cached since, as the linear certificates are) would otherwise weigh on a short
    budget as it would not on a real one. The case names the slowest construction.

    Where the added time goes, from :class:`StepClock` s on the env and the shield (their cost is in both arms):
    the shield's own time (its step less the env's step beneath it) and the env's step on either arm's
    trajectories, which differ (a shielded episode runs longer: the highway's traffic grows with it)."""
    import torch
    from stable_baselines3 import PPO, SAC

    from shields.registry import default_shield, make_shield

    torch.set_num_threads(1)
    budgets = {"PPO": 1024 if quick else 2048, "SAC": 200 if quick else 400}
    runs = runs or (2 if quick else 5)
    for env_id in env_ids:
        shield = default_shield(gym.make(env_id))
        for algo, cls in (("PPO", PPO), ("SAC", SAC)):
            steps = budgets[algo]
            extra = {"learning_starts": 100} if algo == "SAC" else {}
            built, times = [], {False: [], True: []}
            env_us, own_us = {False: [], True: []}, []
            for _ in range(runs):
                for shielded in (False, True):
                    start = time.perf_counter()
                    inner = gym.make(env_id)
                    env_clock = StepClock(inner)
                    env = make_shield(shield, inner) if shielded else inner
                    shield_clock = StepClock(env) if shielded else None
                    model = cls("MlpPolicy", env, seed=0, device="cpu", verbose=0, **extra)
                    learning = time.perf_counter()
                    model.learn(steps)
                    times[shielded].append(time.perf_counter() - learning)
                    env_us[shielded].append(env_clock.seconds / env_clock.calls * 1e6)
                    if shield_clock is not None:
                        built.append(learning - start)
                        own_us.append((shield_clock.seconds - env_clock.seconds) / shield_clock.calls * 1e6)
            ratios = np.array(times[False]) / np.array(times[True])
            q1, median, q3 = np.percentile(ratios, [25, 50, 75])
            bare_us, shielded_us = (float(np.median(times[k])) / steps * 1e6 for k in (False, True))
            rows.append(Row("3b SB3 throughput, every env", f"{env_id} {algo} {steps} steps, shield {shield!r}, "
                            f"+{shielded_us - bare_us:.1f} us/step: the shield's own {np.median(own_us):.1f}, the "
                            f"env's step {np.median(env_us[True]):.1f} shielded vs {np.median(env_us[False]):.1f} "
                            f"bare (built in up to {max(built):.2f} s, untimed)",
                            "learn with the default shield", "learn without", shielded_us, bare_us, float(median),
                            float(q3 - q1), runs))


class InfoContractOnly(gym.Wrapper):
    """A wrapper that adds what a shield adds to a step's info (``env_reward``, ``executed_action``, an
    ``InfoReport`` with the report's keys) and certifies nothing: what the info contract alone costs under SB3,
    whose ``DummyVecEnv`` deep-copies every step's infos."""

    def step(self, action):
        sent = np.asarray(action, dtype=np.float32).reshape(self.action_space.shape)
        obs, reward, terminated, truncated, info = self.env.step(sent)
        info["env_reward"] = float(reward)
        info["executed_action"] = sent
        info["shield"] = InfoReport(u_nominal=sent.astype(np.float64), u_safe=sent.astype(np.float64),
                                    intervened=False, correction=0.0, feasible=True, solve_time_s=0.0, solver="none",
                                    min_residual=math.inf, interventions=0, infeasible_steps=0, certified=True)
        return obs, reward, terminated, truncated, info


def bench_sb3_parts(rows, quick, runs=None):
    """Where the shield's cost under PPO goes, on the box (``LinearExploration-v0``): an empty wrapper layer, the
    info contract alone (:class:`InfoContractOnly`), the CBF shield; each against the bare env in the same run."""
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    steps = 2048 if quick else 4096
    runs = runs or (2 if quick else 3)
    subjects = (("an empty gym.Wrapper", gym.Wrapper), ("the info contract alone, no certification", InfoContractOnly),
                ("the CBF shield", CBFShield))
    for name, wrap in subjects:
        def train(wrapped, wrap=wrap):
            env = gym.make("LinearExploration-v0")
            PPO("MlpPolicy", wrap(env) if wrapped else env, seed=0, device="cpu", verbose=0).learn(steps)

        bare_us, wrapped_us, ratio, spread = compare_timings(lambda: train(False), lambda: train(True), runs, 1)
        added = (wrapped_us - bare_us) / steps
        rows.append(Row("3 SB3 throughput", f"LinearExploration-v0 PPO {steps} steps, +{added:.1f} us/step",
                        f"train under {name}", "train without", wrapped_us / steps, bare_us / steps, ratio, spread,
                        runs))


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
    it counts apart where there are any (the others', and those beyond the shield's guarantee), and its smallest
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
                                             "uncovered_violations")) + (min(r.worst_min_h for r in report.results),)
        episodes, violating, infeasible, unholdable, others, at_breaches, uncovered, worst = counts[shield]
        scenario = f" scenario {kwargs['scenario']}" if "scenario" in kwargs else ""
        apart = "".join(f", {count} {what}" for count, what in (
            (others, "others' violations"), (at_breaches, "infeasible at others' breaches"),
            (uncovered, "violations beyond the guarantee")) if count)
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


def bench_learner(rows, repeats):
    from agents.safe_off_policy import SafeBehaviour, SafeOffPolicyRL

    cases = (("LinearExploration-v0", {}, 1.0),
             ("LaneKeeping-v0", {"disturbance_schedule": ((0.0, 0.0),)}, (0.95, 2.0)))
    for env_id, kwargs, gamma in cases:
        env = gym.make(env_id, dt=0.005, terminate_on_violation=False, max_episode_steps=1000, **kwargs)
        behaviour = SafeBehaviour.lane_keeping(env) if env_id.startswith("Lane") else SafeBehaviour(env, noise=1.0)
        behaviour.K = 0.5 * behaviour.K
        learner = SafeOffPolicyRL(env, gamma=gamma)
        data = learner.collect(behaviour, intervals=400, seed=0, episode_intervals=100)
        n = env.observation_space.shape[0]

        def fit(gamma=gamma):
            SafeOffPolicyRL(env, gamma=gamma, initial_actor=-behaviour.K).fit(data)

        collect = lambda: learner.collect(behaviour, intervals=400, seed=0, episode_intervals=100)  # noqa: E731
        result = compare_timings(fit, collect, max(2, repeats // 2), 1)
        iterations = SafeOffPolicyRL(env, gamma=gamma, initial_actor=-behaviour.K).fit(data).iterations
        rows.append(Row("5 learner", f"Algorithm 1, {env_id} (n = {n}), 400 intervals, {iterations} iterations",
                        "fit (policy iteration)",
                        "collect the data (4000 shielded env steps)", *result, max(2, repeats // 2)))


def bench_batched(rows, repeats, inner, counts):
    env = gym.make("LaneKeeping-v0")
    env.reset(seed=0)
    model, space = env.unwrapped.model, env.action_space
    per_env = CBFFilter(model, space.low.astype(float), space.high.astype(float))
    batch = BatchCBFFilter(CBFFilter(model, space.low.astype(float), space.high.astype(float)))
    numpy_batch = BatchCBFFilter(CBFFilter(model, space.low.astype(float), space.high.astype(float)), kernel="numpy")
    barriers = env.unwrapped.safety.barriers
    K = batch.filter.stacked(barriers).K
    for count in counts:
        rng = np.random.default_rng(count)
        states = np.stack([env.reset(seed=seed)[0] for seed in range(count)]).astype(np.float64)  # the env's starts
        actions = rng.uniform(space.low, space.high, size=(count, 1))
        sets = [barriers] * count
        gathered = batch.gather(sets)
        floor = lambda: states @ K.T  # noqa: E731 - one matrix product of the batch's size
        repeat_inner = max(1, inner // max(1, count // 8))
        if gathered is not None:
            arrays = compare_timings(lambda: batch.certify_affine(states, actions, *gathered, barrier_sets=sets), floor,
                                     repeats, repeat_inner)
            _, report = batch.certify_affine(states, actions, *gathered, barrier_sets=sets)
            corrected = int(report["intervened"].sum())
            kernel_name = "compiled" if batch._compiled else "numpy"
            rows.append(Row("6 batched shield", f"{count} envs ({corrected} corrected), us/env-step "
                            f"{arrays[0] / count:.3f}", f"certify_affine (arrays in, {kernel_name} kernel)",
                            "numpy states @ K.T", *arrays, repeats))
            if batch._compiled:  # the same call on the numpy kernel, and the compiled kernel alone
                stack, d, d_next = gathered
                kernel, u = batch.kernel(stack), actions[:, 0].astype(np.float32).astype(np.float64)
                alone = compare_timings(lambda: kernel.certify(states, u, d, d_next), floor, repeats, repeat_inner)
                rows.append(Row("6 batched shield", f"{count} envs, us/env-step {alone[0] / count:.3f}",
                                "the compiled kernel alone (rows to verified executed action, no report)",
                                "numpy states @ K.T", *alone, repeats))
                versus = compare_timings(lambda: batch.certify_affine(states, actions, *gathered, barrier_sets=sets),
                                         lambda: numpy_batch.certify_affine(states, actions, *gathered,
                                                                            barrier_sets=sets),
                                         repeats, repeat_inner)
                rows.append(Row("6 batched shield", f"{count} envs", "certify_affine, compiled kernel",
                                "certify_affine, numpy kernel", *versus, repeats))
        whole = compare_timings(lambda: batch.certify_batch(states, actions, sets), floor, repeats, repeat_inner)
        rows.append(Row("6 batched shield", f"{count} envs, us/env-step {whole[0] / count:.3f}",
                        "certify_batch (barrier objects in)", "numpy states @ K.T", *whole, repeats))
        specs = [SafetySpec(barriers, states[e]) for e in range(count)]
        loop = lambda: [per_env.certify(states[e], actions[e], specs[e]) for e in range(count)]  # noqa: E731
        looped = compare_timings(lambda: batch.certify_batch(states, actions, sets), loop, max(3, repeats // 3),
                                 max(1, inner // max(1, count)))
        rows.append(Row("6 batched shield", f"{count} envs", "certify_batch (barrier objects in)",
                        "per-env CBFFilter.certify loop", *looped, max(3, repeats // 3)))


def bench_ecosystem(rows, repeats, inner, quick):
    """Section 11: a PettingZoo step of the swap against a step of the Gymnasium env it wraps (bare and under the
    info-gap shield), and SB3 training in the executed-action mode against the default (proposed) mode."""
    import torch
    from stable_baselines3 import PPO, SAC

    from safe_envs.pettingzoo import multi_robot_swap_v0
    from shields.integrations.pettingzoo import InfoGapParallelShield
    from shields.integrations.training_modes import ExecutedActionCallback

    rng = np.random.default_rng(0)
    joint_actions = rng.uniform(-1, 1, size=(997, 10)).astype(np.float32)
    for name, parallel, joint in (
            ("bare", multi_robot_swap_v0.parallel_env(), gym.make("MultiRobotSwap-v0")),
            ("info-gap shield", InfoGapParallelShield(multi_robot_swap_v0.parallel_env()),
             InfoGapCBFShield(gym.make("MultiRobotSwap-v0")))):
        agents = parallel.possible_agents
        actions = [{a: row[2 * i: 2 * i + 2] for i, a in enumerate(agents)} for row in joint_actions]
        result = compare_timings(stepper(parallel, actions), stepper(joint, joint_actions), repeats, inner)
        rows.append(Row("11 ecosystem", f"MultiRobotSwap-v0, {name}", "PettingZoo parallel step",
                        "Gymnasium joint step", *result, repeats))

    torch.set_num_threads(1)
    steps = {"PPO": 1024 if quick else 2048, "SAC": 200 if quick else 400}
    for algo, cls in (("PPO", PPO), ("SAC", SAC)):
        extra = {"learning_starts": 50} if algo == "SAC" else {}

        def train(executed, cls=cls, algo=algo, extra=extra):
            model = cls("MlpPolicy", CBFShield(gym.make("LaneKeeping-v0")), seed=0, device="cpu", **extra)
            model.learn(steps[algo], callback=ExecutedActionCallback() if executed else None)

        runs = 2 if quick else 3
        result = compare_timings(lambda: train(True), lambda: train(False), runs, 1)
        rows.append(Row("11 ecosystem", f"LaneKeeping-v0 {algo} {steps[algo]} steps", "train, executed mode",
                        "train, proposed mode", *result, runs))


def _pd_stepper(env):
    """One closed-loop step per call of the pendulum under ``u = -8 theta - 2 theta_dot`` (from the observation
    ``(cos, sin, theta_dot)``), resetting at episode ends."""
    state = {"obs": env.reset(seed=0)[0]}

    def step():
        obs = state["obs"]
        action = np.array([-8.0 * math.atan2(obs[1], obs[0]) - 2.0 * obs[2]], dtype=np.float32)
        obs, _, terminated, truncated, _ = env.step(np.clip(action, -2.0, 2.0))
        state["obs"] = env.reset()[0] if terminated or truncated else obs

    return step


def bench_nonlinear(rows, repeats, inner):
    """Section 12: the CBF shield on the nonlinear envs (shields.filters.nonlinear) against their bare steps, for agents
    whose actions the shield mostly passes and mostly corrects, and the complex-step Jacobian of the rows against
    one evaluation of them (the autodiff's cost)."""
    cases = (("SafePendulum-v0", "PD agent", None),
             ("SafePendulum-v0", "torque at +-2 N m", lambda rng, n: np.where(rng.uniform(size=(n, 1)) < 0.5, -2, 2)),
             ("UnicycleObstacles-v0", "uniform (v, omega)", lambda rng, n: rng.uniform([-1, -2], [1, 2], (n, 2))),
             ("UnicycleObstacles-v0", "full speed ahead, into obstacle 0", lambda rng, n: np.tile([1.0, 0.0], (n, 1))))
    for env_id, agent, draw in cases:
        shielded = CBFShield(gym.make(env_id))
        if draw is None:  # a stabilizing agent, u = -8 theta - 2 theta_dot from the observation: the shield passes it
            result = compare_timings(_pd_stepper(shielded), _pd_stepper(gym.make(env_id)), repeats, inner)
        else:
            actions = draw(np.random.default_rng(0), 997).astype(np.float32)
            result = compare_timings(stepper(shielded, actions), stepper(gym.make(env_id), actions), repeats, inner)
        share = shielded.interventions / (repeats * inner)  # the shielded stepper took repeats * inner steps
        rows.append(Row("12 nonlinear", f"{env_id}, {agent} ({100 * share:.0f}% corrected)",
                        "shielded step, cbf (nonlinear)", "bare env step", *result, repeats))
        filter = shielded.filter
        spec = shielded.get_wrapper_attr("safety")
        residuals, _, _ = filter.rows_at(spec.state, spec)
        u = np.asarray(shielded.action_space.sample(), dtype=np.float64)
        arguments = residuals.arguments
        result = compare_timings(lambda: filter._jacobian(u, arguments), lambda: residuals(u), repeats, inner)
        rows.append(Row("12 nonlinear", env_id, f"rows' Jacobian in u ({filter.derivative_method})",
                        "one evaluation of the rows", *result, repeats))


def bench_vector(rows, repeats, inner, counts, quick=False):
    """Section 13: the native vector envs (safe_envs.vector, one numpy pass) against gymnasium's SyncVectorEnv over
    the single env, bare and under VectorCBFShield, per env-step."""
    from shields import VectorCBFShield

    for env_id, bound, kwargs, count in [(e, b, k, n) for e, b, k in (
            ("LinearExploration-v0", 5.0, {}), ("LaneKeeping-v0", 0.1, {"terminate_on_violation": False}),
            ("MultiRobotSwap-v0", 1.0, {}), ("UrbanCrossing-v0", 4.0, {"scenario": 1})) for n in counts]:
        rng = np.random.default_rng(0)
        size = gym.make(env_id).action_space.shape[0]
        actions = rng.uniform(-bound, bound, size=(97, count, size)).astype(np.float32)

        def make(mode, env_id=env_id, count=count, kwargs=kwargs):
            return gym.make_vec(env_id, num_envs=count, vectorization_mode=mode, **kwargs)

        for name, wrap in (("bare", lambda envs: envs), ("VectorCBFShield", VectorCBFShield)):
            result = compare_timings(batch_stepper(wrap(make("vector_entry_point")), actions),
                                     batch_stepper(wrap(make("sync")), actions), repeats, inner)
            per_env = tuple(value / count for value in result[:2]) + result[2:]
            rows.append(Row("13 vector", f"{env_id}, {count} envs, {name}", "native vector env",
                            "SyncVectorEnv of the single env", *per_env, repeats))

    bench_vector_shield_floor(rows, repeats, inner)

    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    from safe_envs.native_sb3 import make_native_vec_env

    torch.set_num_threads(1)

    def train(venv):
        PPO("MlpPolicy", venv, n_steps=256, batch_size=256, n_epochs=1, seed=0, device="cpu").learn(4096)

    runs = 3
    result = compare_timings(lambda: train(make_native_vec_env("LinearExploration-v0", 16, seed=0)),
                             lambda: train(make_vec_env("LinearExploration-v0", n_envs=16, seed=0)), runs, 1)
    rows.append(Row("13 vector", "LinearExploration-v0, PPO 4096 steps, 16 envs", "train on NativeVecEnv",
                    "train on make_vec_env (DummyVecEnv)", *result, runs))
    bench_vector_sb3_shield(rows, 3 if quick else 11, 16384 if quick else 65536)


def bench_vector_sb3_shield(rows, runs, steps, count=16):
    """SB3 throughput with the batched shield on the native vector env (``VecCBFShield`` over ``NativeVecEnv``,
    ``safeshield compare --n-envs``) over the same env bare, PPO, one warm-up run of each first (the compiled
    kernel's first call compiles it). The ratio is bare time / shielded time, per run, as section 3's."""
    import torch
    from stable_baselines3 import PPO

    from safe_envs.native_sb3 import make_native_vec_env
    from shields.integrations.sb3_vec_env import VecCBFShield

    torch.set_num_threads(1)
    for env_id in ("LinearExploration-v0", "LaneKeeping-v0"):
        def train(shielded, budget=steps, env_id=env_id):
            venv = make_native_vec_env(env_id, count, seed=0)
            model = PPO("MlpPolicy", VecCBFShield(venv) if shielded else venv, n_steps=256, batch_size=256,
                        n_epochs=1, seed=0, device="cpu")
            start = time.perf_counter()
            model.learn(budget)
            return time.perf_counter() - start

        train(False, 2048), train(True, 2048)
        times = {False: [], True: []}
        for _ in range(runs):
            for shielded in (False, True):
                times[shielded].append(train(shielded))
        ratios = np.array(times[False]) / np.array(times[True])
        q1, median, q3 = np.percentile(ratios, [25, 50, 75])
        bare_us, shielded_us = (float(np.median(times[k])) / steps * 1e6 for k in (False, True))
        rows.append(Row("13 vector", f"{env_id}, PPO {steps} steps, {count} envs (ratio: steps/s with / without)",
                        "train under VecCBFShield on NativeVecEnv", "train on NativeVecEnv", shielded_us, bare_us,
                        float(median), float(q3 - q1), runs))


def bench_vector_shield_floor(rows, repeats, inner, count=1024):
    """#18's batched-shield targets at 1024 native sub-envs, per env-step: the certification from the env's arrays
    (one input: target <= 0.05 us), against one matrix product of the batch's size, and a VectorCBFShield step
    against the bare native step; then the torch path against numpy on the same arrays."""
    from shields import TorchCBFFilter, VectorCBFShield

    for env_id, bound in (("LinearExploration-v0", 5.0), ("LaneKeeping-v0", 0.1)):
        kwargs = {"terminate_on_violation": False} if env_id == "LaneKeeping-v0" else {}
        shielded = VectorCBFShield(gym.make_vec(env_id, num_envs=count, vectorization_mode="vector_entry_point",
                                                **kwargs))
        shielded.reset(seed=0)
        core, stack = shielded._native.core, shielded._native.stack
        rng = np.random.default_rng(0)
        actions = rng.uniform(-bound, bound, size=(count, 1)).astype(np.float32)
        states = core.states.copy()
        offsets = core.barrier_offsets
        batch = shielded.batch
        sets = [core.barriers] * count

        def certify():
            batch.certify_batch(states, actions, sets, arrays=(stack, offsets, offsets))

        result = compare_timings(certify, lambda: stack.K @ states.T, repeats, inner)
        corrected = int(batch.certify_batch(states, actions, sets, arrays=(stack, offsets, offsets))[1]
                        ["intervened"].sum())
        rows.append(Row("13 vector", f"{env_id}, {count} envs ({corrected} corrected), certify us/env-step "
                        f"{result[0] / count:.3f} (target <= 0.05)", "VectorCBFShield certification (arrays in)",
                        "numpy K @ X.T", *result, repeats))
        bare = gym.make_vec(env_id, num_envs=count, vectorization_mode="vector_entry_point", **kwargs)
        moves = rng.uniform(-bound, bound, size=(97, count, 1)).astype(np.float32)
        result = compare_timings(batch_stepper(shielded, moves), batch_stepper(bare, moves), repeats, inner)
        rows.append(Row("13 vector", f"{env_id}, {count} envs, us/env-step {result[0] / count:.3f} shielded, "
                        f"{result[1] / count:.3f} bare", "VectorCBFShield step", "bare native step", *result, repeats))
        import torch

        torch_filter = TorchCBFFilter.from_env(gym.make(env_id, **kwargs))
        states_t, actions_t = torch.as_tensor(states), torch.as_tensor(actions)
        result = compare_timings(lambda: torch_filter.certify(states_t, actions_t), certify, repeats, inner)
        rows.append(Row("13 vector", f"{env_id}, {count} envs, CPU torch", "TorchCBFFilter.certify",
                        "VectorCBFShield certification (arrays in)", *result, repeats))
    bench_two_input_floor(rows, repeats, inner, count)


def bench_two_input_floor(rows, repeats, inner, count):
    """#18's multi-input target (<= 0.2 us per env-step at 1024 envs): a 2-input LinearExploration-v0 (B with
    cross terms), its box's 4 rows, certified from the native env's arrays, the corrected sub-envs by the batched
    active-set projection (shields.core.projection); against the numpy product ``K @ X.T``."""
    from shields import VectorCBFShield

    kwargs = {"B": ((1.0, 0.3), (0.2, 1.0))}
    shielded = VectorCBFShield(gym.make_vec("LinearExploration-v0", num_envs=count,
                                            vectorization_mode="vector_entry_point", **kwargs))
    shielded.reset(seed=0)
    native = shielded._native
    core, stack, batch = native.core, native.stack, shielded.batch
    states, offsets, sets = core.states.copy(), core.barrier_offsets, [core.barriers] * count
    numpy_batch = BatchCBFFilter(batch.filter, kernel="numpy")
    for label, bound in (("uniform in the bounds", 5.0), ("full actions", None)):
        rng = np.random.default_rng(0)
        actions = (rng.uniform(-bound, bound, size=(count, 2)) if bound else
                   np.where(rng.random((count, 2)) < 0.5, -5.0, 5.0)).astype(np.float32)
        for kernel_name, chosen in (("compiled", batch), ("numpy", numpy_batch)):
            if kernel_name == "compiled" and not batch._compiled:
                continue

            def certify(actions=actions, chosen=chosen):
                return chosen.certify_batch(states, actions, sets, arrays=(stack, offsets, offsets))

            corrected = int(certify()[1]["intervened"].sum())
            result = compare_timings(certify, lambda: stack.K @ states.T, repeats, inner)
            rows.append(Row("13 vector", f"LinearExploration-v0, 2 inputs, {count} envs, {label} ({corrected} "
                            f"corrected), certify us/env-step {result[0] / count:.3f} (target <= 0.2)",
                            f"VectorCBFShield certification (arrays in, {kernel_name} kernel)", "numpy K @ X.T",
                            *result, repeats))


def render(rows) -> str:
    header = ["section", "case", "subject", "reference", "subject (us)", "reference (us)", "ratio", "IQR"]
    table = [header] + [[r.section, r.case, r.subject, r.reference, f"{r.subject_us:.2f}", f"{r.reference_us:.2f}",
                         f"{r.ratio:.3f}", f"{r.spread:.3f}"] for r in rows]
    widths = [max(len(line[i]) for line in table) for i in range(len(header))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(line, widths)).rstrip() for line in table]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def main(argv=None) -> list:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats and sizes (about a minute)")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results.csv")
    parser.add_argument("--only", default="",
                        help="comma-separated sections to run: step,qp,sb3,robots,learner,batched,infogap,highway,"
                             "certify,ecosystem,nonlinear,vector (the default); stress (the battery at 60 episodes "
                             "per agent, about 30 minutes) and sb3-envs (SB3 on every other env, about 15 minutes)")
    parser.add_argument("--sb3-runs", type=int, default=None,
                        help="training runs per SB3 row (default 3, 2 with --quick): more narrow the IQR")
    parser.add_argument("--sb3-envs", type=lambda text: tuple(filter(None, text.split(","))), default=(),
                        help=f"comma-separated env ids for sb3-envs (default: {','.join(SB3_OTHER_ENVS)})")
    args = parser.parse_args(argv)
    unknown = sorted(set(args.sb3_envs) - set(SB3_OTHER_ENVS))
    if unknown:
        parser.error(f"--sb3-envs: unknown env id(s) {unknown}; known: {list(SB3_OTHER_ENVS)}")
    repeats, inner = (7, 200) if args.quick else (21, 500)
    only = set(filter(None, args.only.split(","))) or {"step", "qp", "sb3", "robots", "learner", "batched", "infogap",
                                                       "highway", "certify", "ecosystem", "nonlinear", "vector"}
    rows: list = []
    if "step" in only:
        bench_physics_floor(rows, repeats, inner)
        bench_step_overhead(rows, repeats, inner)
    if "qp" in only:
        bench_qp(rows, repeats, inner)
    if "sb3" in only:
        bench_sb3(rows, repeats, args.quick, args.sb3_runs)
        bench_sb3_parts(rows, args.quick, args.sb3_runs)
    if "sb3-envs" in only:
        bench_sb3_envs(rows, args.quick, args.sb3_runs, args.sb3_envs or SB3_OTHER_ENVS)
    if "robots" in only:
        bench_robot_scaling(rows, repeats, inner // 5, (5, 10, 20, 50) if args.quick else (5, 10, 20, 50, 200))
    if "learner" in only:
        bench_learner(rows, repeats)
    if "batched" in only:
        bench_batched(rows, repeats, inner, (1, 8, 64, 1024))
    if "infogap" in only:
        bench_infogap_scaling(rows, repeats, inner // 5, (5, 20) if args.quick else (5, 10, 20, 50))
    if "highway" in only:
        bench_highway_counts(rows, 5 if args.quick else 20)
    if "certify" in only:
        bench_certify(rows, 3 if args.quick else 7)
    if "stress" in only:
        bench_stress_counts(rows, 5 if args.quick else 60)
    if "ecosystem" in only:
        bench_ecosystem(rows, repeats, inner // 5, args.quick)
    if "nonlinear" in only:
        bench_nonlinear(rows, repeats, inner // 5)
    if "vector" in only:
        bench_vector(rows, repeats, inner // 20, (8, 256) if args.quick else (8, 64, 256), args.quick)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"numpy {np.__version__}")
    print(render(rows))
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["section", "case", "subject", "reference", "subject_us", "reference_us", "ratio", "iqr",
                     "repeats"])
    for r in rows:
        writer.writerow([r.section, r.case, r.subject, r.reference, repr(r.subject_us), repr(r.reference_us),
                         repr(r.ratio), repr(r.spread), r.repeats])
    atomic_write_bytes(args.out, buffer.getvalue().encode())
    print(f"\nwrote {args.out}")
    return rows


if __name__ == "__main__":
    main()
