"""The projection QP: every path gives the same, feasible minimizer; failures are handled."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shields.core.qp import ProjectionQP, satisfies


def random_problem(seed, m, rows):
    rng = np.random.default_rng(seed)
    G = rng.normal(size=(rows, m))
    center = rng.uniform(-0.5, 0.5, size=m)  # a strictly feasible point inside the bounds
    b = G @ center - rng.uniform(0.0, 1.0, size=rows)
    u_nom = rng.uniform(-3, 3, size=m)
    return u_nom, G, b


def kkt_optimal(u, u_nom, G, b, low, high, tol=1e-6):
    """Check optimality via the projected-gradient fixed point on the feasible set (by sampling)."""
    rng = np.random.default_rng(0)
    best = np.sum((u - u_nom) ** 2)
    for _ in range(2000):
        v = u + rng.normal(scale=0.05, size=u.shape)
        if satisfies(v, G, b, low, high) and np.sum((v - u_nom) ** 2) < best - tol:
            return False
    return True


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10**6), m=st.integers(1, 4), rows=st.integers(1, 6))
def test_all_paths_agree_and_are_feasible(seed, m, rows):
    u_nom, G, b = random_problem(seed, m, rows)
    low, high = -np.ones(m), np.ones(m)
    answers = {}
    for solver in ("closed-form", "daqp", "osqp"):
        u, status = ProjectionQP(low, high, solver=solver).solve(u_nom, G, b)
        assert status.feasible and satisfies(u, G, b, low, high)
        answers[solver] = u
    np.testing.assert_allclose(answers["daqp"], answers["osqp"], atol=1e-6)
    np.testing.assert_allclose(answers["closed-form"], answers["daqp"], atol=1e-6)
    assert kkt_optimal(answers["daqp"], u_nom, G, b, low, high)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10**6), rows=st.integers(1, 6))
def test_one_input_closed_form_is_the_interval_clip(seed, rows):
    u_nom, G, b = random_problem(seed, 1, rows)
    u, status = ProjectionQP(-np.ones(1), np.ones(1)).solve(u_nom, G, b)
    assert status.solver == "closed-form"
    grid = np.linspace(-1, 1, 200001)
    feasible = grid[np.all(G[:, 0][None, :] * grid[:, None] >= b[None, :] - 1e-12, axis=1)]
    best = feasible[np.argmin(np.abs(feasible - u_nom[0]))]
    assert u[0] == pytest.approx(best, abs=1e-5)


def test_infeasible_problem_gives_least_violating_finite_action():
    G = np.array([[1.0], [-1.0]])
    b = np.array([0.6, 0.6])  # u >= 0.6 and u <= -0.6
    for solver in ("auto", "closed-form", "daqp", "osqp"):
        u, status = ProjectionQP(-np.ones(1), np.ones(1), solver=solver).solve(np.array([0.9]), G, b)
        assert not status.feasible and np.all(np.isfinite(u))
        assert u[0] == pytest.approx(0.0, abs=1e-4)  # the least violating point of the two rows


def test_osqp_iteration_limit_falls_back_to_a_verified_answer(monkeypatch):
    import osqp

    original = osqp.OSQP.setup

    def one_iteration(self, *args, **kwargs):
        kwargs["max_iter"] = 1
        return original(self, *args, **kwargs)

    monkeypatch.setattr(osqp.OSQP, "setup", one_iteration)
    u_nom, G, b = random_problem(3, 3, 5)
    low, high = -np.ones(3), np.ones(3)
    u, status = ProjectionQP(low, high, solver="osqp").solve(u_nom, G, b)
    reference, _ = ProjectionQP(low, high, solver="daqp").solve(u_nom, G, b)
    assert status.solver == "daqp" and status.feasible  # OSQP's unconverged iterate is not trusted
    np.testing.assert_allclose(u, reference, atol=1e-4)


def test_osqp_is_silent(capfd):
    u_nom = np.array([0.1, 0.1])
    G, b = np.array([[1.0, 1.0]]), np.array([-1.5])  # inactive row: OSQP's polisher would print
    qp = ProjectionQP(-np.ones(2), np.ones(2), solver="osqp")
    for _ in range(3):
        qp.solve(u_nom, G, b)
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_bad_solver_name_raises():
    with pytest.raises(ValueError, match="solver"):
        ProjectionQP(-np.ones(1), np.ones(1), solver="cvxpy")
