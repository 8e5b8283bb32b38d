"""Section 2: the shield's QP against a numpy floor and cvxpy (``cvxpy`` rows need the ``bench`` extra)."""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the envs)
from benchmarks.harness import Row, Settings, compare_timings, section
from shields import CBFShield
from shields.core.qp import ProjectionQP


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


@section("qp", "the projection QP against a numpy floor and cvxpy", number=2)
def run(rows: list, settings: Settings) -> None:
    bench_qp(rows, settings.repeats, settings.inner)
