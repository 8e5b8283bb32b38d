"""Which path answered, on the cases each path is for, against an independent reference (scipy's SLSQP)."""

import numpy as np
import pytest
import scipy.optimize

from shields.core.qp import ProjectionQP, satisfies


def reference(u_nom, G, b, low, high):
    """The projection by SLSQP, started from the box centre (an independent solver)."""
    result = scipy.optimize.minimize(lambda u: np.sum((u - u_nom) ** 2), np.zeros_like(u_nom),
                                     jac=lambda u: 2 * (u - u_nom), bounds=list(zip(low, high)),
                                     constraints=[{"type": "ineq", "fun": lambda u: G @ u - b, "jac": lambda u: G}],
                                     method="SLSQP", options={"ftol": 1e-14, "maxiter": 500})
    return result.x


def test_one_input_is_the_interval_clip():
    qp = ProjectionQP(np.array([-1.0]), np.array([1.0]))
    u, status = qp.solve(np.array([0.9]), np.array([[-2.0], [1.0]]), np.array([-1.0, -0.8]))  # u <= 0.5, u >= -0.8
    assert status.solver == "closed-form" and u[0] == pytest.approx(0.5, abs=1e-15)


def test_one_violated_row_with_several_inputs_is_the_half_space_projection():
    low, high = -np.ones(2), np.ones(2)
    G, b, u_nom = np.array([[-1.0, -1.0], [1.0, -1.0]]), np.array([-0.5, -2.0]), np.array([0.5, 0.5])
    u, status = ProjectionQP(low, high).solve(u_nom, G, b)  # only u1 + u2 <= 0.5 is violated
    assert status.solver == "closed-form"
    np.testing.assert_allclose(u, [0.25, 0.25], atol=1e-15)
    np.testing.assert_allclose(u, reference(u_nom, G, b, low, high), atol=1e-7)


def test_two_violated_rows_go_to_daqp_and_match_the_reference():
    low, high = -np.ones(2), np.ones(2)
    G, b, u_nom = np.array([[-1.0, 0.0], [0.0, -1.0]]), np.array([-0.3, -0.2]), np.array([0.9, 0.8])
    u, status = ProjectionQP(low, high).solve(u_nom, G, b)
    assert status.solver == "daqp" and status.feasible
    np.testing.assert_allclose(u, [0.3, 0.2], atol=1e-9)
    np.testing.assert_allclose(u, reference(u_nom, G, b, low, high), atol=1e-7)


def test_a_bound_hit_by_the_projection_goes_to_daqp():
    low, high = -np.ones(2), np.ones(2)
    G, b, u_nom = np.array([[1.0, 0.0]]), np.array([0.5]), np.array([-0.5, 1.0])  # projection stays in the box
    assert ProjectionQP(low, high).solve(u_nom, G, b)[1].solver == "closed-form"
    u_nom = np.array([-0.5, 1.5])  # outside the box: the closed form declines
    u, status = ProjectionQP(low, high).solve(u_nom, G, b)
    assert status.solver == "daqp"
    np.testing.assert_allclose(u, reference(u_nom, G, b, low, high), atol=1e-7)


@pytest.mark.parametrize("m", [1, 3])
def test_osqp_answers_when_asked_and_matches_daqp(m):
    rng = np.random.default_rng(m)
    low, high = -np.ones(m), np.ones(m)
    G = rng.normal(size=(4, m))
    b = G @ rng.uniform(-0.3, 0.3, size=m) - 0.1
    u_nom = np.full(m, 2.0)
    u, status = ProjectionQP(low, high, solver="osqp").solve(u_nom, G, b)
    assert status.solver in ("osqp", "daqp") and satisfies(u, G, b, low, high)  # daqp only re-solves a miss
    np.testing.assert_allclose(u, ProjectionQP(low, high, solver="daqp").solve(u_nom, G, b)[0], atol=1e-7)


def test_infeasible_rows_give_the_slack_path():
    low, high = -np.ones(2), np.ones(2)
    G, b = np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([0.5, 0.5])  # u1 >= 0.5 and u1 <= -0.5
    u, status = ProjectionQP(low, high).solve(np.zeros(2), G, b)
    assert status.solver == "slack" and not status.feasible and np.all(np.abs(u) <= 1.0)
    assert u[0] == pytest.approx(0.0, abs=1e-6)  # the least-violating compromise between the two rows
