"""Minimal means minimal: on random states, each filter's correction is within a small tolerance of the smallest
correction an independent method finds on the same rows (a dense grid for one or two inputs, scipy's SLSQP for the
convex linear rows), and every answer meets the rows.

The rows are the filter's own (``rows_at``: ``psi_i(F(x, u)) >= (1 - gamma) psi_i(x)`` on the model's step),
evaluated by the independent method at every candidate; only the search for the nearest action is independent.
For the unicycle the rows are also written here from scratch (the exact flow and ``|p - o| - r``)."""

import math
import warnings
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import scipy.optimize

import safe_envs  # noqa: F401
from safe_envs.spec import Barrier, ControlAffineModel, SafetySpec
from shields import CBFShield
from shields.filters.nonlinear import NonlinearCBFFilter

DISCS = ((-1.5, 0.0, 0.8), (1.5, 0.3, 0.7), (0.0, -1.5, 0.6))  # UnicycleObstacles-v0's defaults


def unicycle_grid_best(x, u_nom, alpha=2.0, dt=0.1, steps=(201, 401)):
    """The smallest ``|u - u_nom|`` on a grid of ``[-1, 1] x [-2, 2]`` meeting ``h_k(F(x, u)) >= e^(-alpha dt)
    h_k(x)`` for every disc, ``F`` the unicycle's exact flow under the held input (written here from scratch)."""
    v, w = (a.ravel() for a in np.meshgrid(np.linspace(-1, 1, steps[0]), np.linspace(-2, 2, steps[1]),
                                            indexing="ij"))
    half = w * dt / 2
    travel = v * dt * np.sinc(half / np.pi)  # np.sinc(t) = sin(pi t) / (pi t)
    px, py = x[0] + travel * np.cos(x[2] + half), x[1] + travel * np.sin(x[2] + half)
    keep = math.exp(-alpha * dt)
    ok = np.ones(v.size, dtype=bool)
    for ox, oy, r in DISCS:
        ok &= np.hypot(px - ox, py - oy) - r >= keep * (math.hypot(x[0] - ox, x[1] - oy) - r)
    return float(np.hypot(v - u_nom[0], w - u_nom[1])[ok].min())


def unicycle_states(count, seed):
    """States within 0.3 m of a disc (where the rows bind), outside every disc, any heading."""
    rng = np.random.default_rng(seed)
    while count:
        ox, oy, r = DISCS[rng.integers(len(DISCS))]
        angle, distance = rng.uniform(0, 2 * np.pi), r + rng.uniform(0.0, 0.3)
        x = np.array([ox + distance * math.cos(angle), oy + distance * math.sin(angle), rng.uniform(-np.pi, np.pi)])
        if all(math.hypot(x[0] - a, x[1] - b) >= c for a, b, c in DISCS):
            count -= 1
            yield x, rng.uniform([-1, -2], [1, 2]).astype(np.float32)


@pytest.fixture(scope="module")
def unicycle():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = CBFShield(gym.make("UnicycleObstacles-v0"))
    env.reset(seed=0)
    return env


def test_the_unicycle_no_longer_stops_where_a_small_correction_meets_the_rows(unicycle):
    """The issue's state: ``u_nom = (1, 2)`` at ``x = (-0.867, -0.521, 3.808)`` used to get the backup ``(0, 0)``
    (correction 2.24, ``iterations=8`` after one round), where ``(0.05, 2)`` meets the rows (correction 0.95)."""
    x = np.array([-0.867, -0.521, 3.808])
    spec = replace(unicycle.unwrapped.safety, state=x)
    u, report = unicycle.filter.certify(x, np.array([1.0, 2.0], dtype=np.float32), spec)
    rows, _, _ = unicycle.filter.rows_at(x, spec)
    assert report["feasible"] and min(float(r.real) for r in rows(u.astype(np.float64))) >= 0.0
    assert report["correction"] < 0.95
    assert report["correction"] <= unicycle_grid_best(x, [1.0, 2.0]) + 0.01
    assert 1 <= report["iterations"] <= unicycle.filter.max_iterations


def test_the_unicycles_corrections_are_the_grids_smallest(unicycle):
    """100 corrected states near the discs: never more than 0.02 above the grid's smallest correction (the grid's
    spacing, 0.01, puts its own best within 0.007 of the true one), and every answer meets the rows."""
    gaps, checked = [], 0
    for x, u_nom in unicycle_states(2000, seed=1):
        spec = replace(unicycle.unwrapped.safety, state=x)
        unicycle.filter.reset()
        u, report = unicycle.filter.certify(x, u_nom, spec)
        if not report["intervened"]:
            continue
        assert report["feasible"]  # u = 0 meets every row on the safe set (the zero-action certificate)
        rows, _, _ = unicycle.filter.rows_at(x, spec)
        assert min(float(r.real) for r in rows(u.astype(np.float64))) >= 0.0
        gaps.append(report["correction"] - unicycle_grid_best(x, u_nom.astype(np.float64)))
        checked += 1
        if checked == 100:
            break
    assert checked == 100
    assert max(gaps) <= 0.02, sorted(gaps)[-5:]


def meets(rows, u):
    return min(float(r.real) for r in rows(u)) >= 0.0


def grid_best_on_rows(rows, u_nom, low, high, spacing):
    """The smallest ``|u - u_nom|`` on a grid of the box ``[low, high]`` (one or two inputs) meeting every row of
    ``rows``: a coarse grid first, then the grid of ``spacing`` inside the ball around ``u_nom`` that the coarse
    best bounds (the true smallest correction lies in it), so the answer is the fine grid's best."""
    low, high = np.asarray(low, float), np.asarray(high, float)

    def points(spacing, centre=None, radius=None):
        axes = [np.arange(lo, hi + spacing / 2, spacing) for lo, hi in zip(low, high)]
        if centre is not None:
            axes = [a[np.abs(a - c) <= radius] for a, c in zip(axes, centre)]
        mesh = np.meshgrid(*axes, indexing="ij")
        candidates = np.stack([m.ravel() for m in mesh], axis=1)
        if centre is not None:
            candidates = candidates[np.linalg.norm(candidates - centre, axis=1) <= radius]
        return candidates

    coarse = points(float(np.max(high - low)) / 40)
    feasible = [float(np.linalg.norm(u - u_nom)) for u in coarse if meets(rows, u)]
    bound = min(feasible) + 1e-9
    fine = sorted(points(spacing, u_nom, bound), key=lambda u: float(np.linalg.norm(u - u_nom)))
    return next((float(np.linalg.norm(u - u_nom)) for u in fine if meets(rows, u)), bound)


def corrected_cases(filt, draw_state, spec_of, draw_nominal, count):
    """``count`` draws ``(rows, u_nom, report)`` of states where every chain stage is non-negative (the set the chains
    keep: no claim outside it) and the filter corrected the nominal feasibly; each answer is checked to meet the
    rows."""
    found = 0
    while found < count:
        x = draw_state()
        spec = spec_of(x)
        rows, _, _ = filt.rows_at(x, spec)
        if np.any(rows.stages < 0.0):
            continue
        u_nom = draw_nominal().astype(np.float32)
        filt.reset()
        u, report = filt.certify(x, u_nom, spec)
        if report["intervened"] and report["feasible"]:
            assert meets(rows, u.astype(np.float64))
            found += 1
            yield rows, u_nom.astype(np.float64), report


def test_the_pendulums_corrections_are_the_grids_smallest():
    """``SafePendulum-v0`` (one input, relative degree 2): 60 corrected states drawn where every chain stage is
    non-negative, the nominal torque random; against the torques of ``[-2, 2]`` 0.001 apart."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = CBFShield(gym.make("SafePendulum-v0"))
    env.reset(seed=0)
    rng = np.random.default_rng(2)
    cases = corrected_cases(env.filter, lambda: np.array([rng.uniform(-0.3, 0.3), rng.uniform(-1.5, 1.5)]),
                            lambda x: replace(env.safety_spec, state=x), lambda: rng.uniform(-2.0, 2.0, 1), 60)
    for rows, u_nom, report in cases:
        best = grid_best_on_rows(rows, u_nom, [-2.0], [2.0], spacing=1e-3)
        assert report["correction"] <= best + 1e-3


@pytest.mark.slow  # 11 s: the default tier keeps the unicycle's and the pendulum's grid tests
def test_a_user_double_integrator_with_a_disc_gets_the_grids_smallest_correction():
    """A planar double integrator (``p'' = u``, ``|u_i| <= 1``) and a disc of radius 1 at the origin (relative degree
    2), as a user would declare them; 20 corrected states, against the inputs' grid 0.02 apart."""
    model = ControlAffineModel(f=lambda x: np.array([x[2], x[3], 0.0, 0.0]),
                               g=lambda x: np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]),
                               dt=0.1, state_dim=4)
    disc = Barrier("|p| >= 1", h=lambda x: (x[0] ** 2 + x[1] ** 2) ** 0.5 - 1.0, alpha=2.0)
    filt = NonlinearCBFFilter(model, low=[-1.0, -1.0], high=[1.0, 1.0], alpha=2.0)
    rng = np.random.default_rng(3)

    def state():
        angle = rng.uniform(0, 2 * np.pi)
        return np.array([*(rng.uniform(1.05, 1.6) * np.array([math.cos(angle), math.sin(angle)])),
                         *rng.uniform(-0.8, 0.8, 2)])

    cases = corrected_cases(filt, state, lambda x: SafetySpec((disc,), state=x), lambda: rng.uniform(-1, 1, 2), 20)
    for rows, u_nom, report in cases:
        # the grid's spacing, 0.02, puts its best within 0.015 of the true one
        best = grid_best_on_rows(rows, u_nom, [-1.0, -1.0], [1.0, 1.0], spacing=0.02)
        assert report["correction"] <= best + 0.02


@pytest.mark.parametrize("env_id", ["LinearExploration-v0", pytest.param("MultiRobotSwap-v0", marks=pytest.mark.slow)])
def test_the_linear_filters_corrections_are_slsqps(env_id):
    """The linear CBF filter on its own rows ``G u >= b`` at 20 random states of each env (from the env's resets and
    random steps), against scipy's SLSQP started from the box's centre."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = CBFShield(gym.make(env_id))
    rng, checked = np.random.default_rng(4), 0
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    env.reset(seed=0)
    while checked < 20:
        spec = env.unwrapped.safety
        u_nom = rng.uniform(low, high).astype(np.float32)
        G, b = env.filter.constraints(spec.state, spec.barriers)
        u, report = env.filter.certify(spec.state, u_nom, spec)
        if report["intervened"] and report["feasible"]:
            checked += 1
            target = u_nom.astype(np.float64)
            result = scipy.optimize.minimize(
                lambda v: np.sum((v - target) ** 2), (low + high) / 2, jac=lambda v: 2 * (v - target),
                bounds=list(zip(low, high)), method="SLSQP", options={"ftol": 1e-14, "maxiter": 500},
                constraints=[{"type": "ineq", "fun": lambda v: G @ v - b, "jac": lambda v: G}])
            assert result.success
            assert report["correction"] <= float(np.linalg.norm(result.x - target)) + 1e-5
        _, _, terminated, truncated, _ = env.step(rng.uniform(low, high).astype(np.float32))
        if terminated or truncated:
            env.reset(seed=int(rng.integers(1000)))
