"""The nonlinear shield's feasibility proven on cells (shields.certificate.cell_proof), on SafePendulum-v0."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import safe_envs  # noqa: F401 - registers the ids
from safe_envs.spec import Barrier, ControlAffineModel, SafetySpec
from shields import CBFShield
from shields.certificate import UncertifiedShieldWarning
from shields.certificate.cell_proof import derivative_bounds, prove_on_cells
from shields.core.tolerances import ROUNDING_MARGIN
from shields.filters.nonlinear import NonlinearCBFFilter, certify_nonlinear

ACTIONS = np.linspace(-2.0, 2.0, 2001).astype(np.float32).astype(np.float64)  # every 2 mN m


def pendulum(**kwargs):
    env = gym.make("SafePendulum-v0", **kwargs)
    model, barriers = env.get_wrapper_attr("model"), env.get_wrapper_attr("barriers")
    return model, barriers, NonlinearCBFFilter(model, [-2.0], [2.0])


def rows_at(filter, barriers, x):
    filter.reset()
    residuals, _, chains = filter.rows_at(np.asarray(x, dtype=np.float64), SafetySpec(barriers, state=x))
    return residuals, chains


def best_row(filter, barriers, x):
    """The largest smallest row over a dense grid of actions, each against the filter's rounding margin: an
    independent search, not the proof's candidates."""
    residuals, _ = rows_at(filter, barriers, x)
    targets = np.abs(np.asarray(residuals.targets))
    best = -np.inf
    for u in ACTIONS:
        rows = np.array([float(v.real) for v in residuals(np.array([u]))])
        best = max(best, float(np.min(rows - ROUNDING_MARGIN * (1.0 + np.abs(rows) + targets))))
    return best


def test_the_pendulum_at_its_defaults_is_certified_by_the_proof():
    certificate = CBFShield(gym.make("SafePendulum-v0")).certificate
    assert certificate.certified and certificate.method == "lipschitz-cells"
    assert "step_jacobian_bounds" in " ".join(certificate.assumptions)
    env = gym.make("SafePendulum-v0")
    inside = 0
    for seed in range(50):
        env.reset(seed=seed)
        inside += certificate.holds(env.get_wrapper_attr("safety").state)
    assert inside == 50  # the reset box |theta|, |theta_dot| <= 0.1 lies in the kept set
    assert not certificate.contains([0.29, 1.0])  # heading for the limit too fast: outside the kept set


def test_the_certified_set_has_a_safe_action_at_every_sampled_state():
    """The proof's claim, checked by a dense search of actions at states drawn in the kept set."""
    model, barriers, filter = pendulum()
    certificate = certify_nonlinear(model, barriers, [-2.0], [2.0], filter=filter)
    assert certificate.certified
    rng = np.random.default_rng(0)
    checked = 0
    while checked < 30:
        x = rng.uniform([-0.3, -2.0], [0.3, 2.0])
        if certificate.contains(x):
            assert best_row(filter, barriers, x) >= 0, x
            checked += 1


@pytest.mark.parametrize("kwargs", [dict(theta_max=0.5), dict(theta_max=0.6), dict(alpha=1.0), dict(alpha=8.0)])
def test_a_refuted_pendulum_has_a_true_counterexample(kwargs):
    with pytest.warns(UncertifiedShieldWarning, match="no action was found"):
        certificate = CBFShield(gym.make("SafePendulum-v0", **kwargs)).certificate
    assert not certificate.certified and certificate.method == "lipschitz-cells"
    x = certificate.counterexample
    _, barriers, filter = pendulum(**kwargs)
    residuals, _ = rows_at(filter, barriers, x)
    assert np.all(residuals.stages >= 0)  # a state the shield keeps
    assert best_row(filter, barriers, x) < 0  # and no action of the dense grid satisfies its rows


def test_theta_max_half_a_radian_is_refuted_where_a_sample_passed():
    """At 0.5 rad the sampled check found a safe action at all 300 of its states; the proof finds the sliver where
    the pole, swinging back from beyond 0.41 rad, is pulled over by gravity faster than the rows allow."""
    model, barriers, filter = pendulum(theta_max=0.5)
    certificate = certify_nonlinear(model, barriers, [-2.0], [2.0], filter=filter)
    assert abs(certificate.counterexample[0]) > 0.41
    sampled = ControlAffineModel(f=model.f, g=model.g, dt=model.dt, integrator=model.integrator,
                                 state_bounds=model.state_bounds)  # no derivative bounds: the sample
    sample = certify_nonlinear(sampled, barriers, [-2.0], [2.0])
    assert sample.method == "sampled" and sample.counterexample is None and not sample.certified


@settings(max_examples=200, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(-8, 8), st.floats(-0.05, 0.05), st.floats(-0.5, 0.5),
       st.floats(-2, 2))
def test_the_derivative_bounds_bound_the_rows_anywhere(theta, speed, d_theta, d_speed, u):
    model, barriers, filter = pendulum()
    x = np.array([theta, speed])
    y = x + np.array([d_theta, d_speed])
    # the step wraps the angle into [-pi, pi) as the env reports it: a jump, not a slope, and far outside the
    # state bounds the proof covers; the bounds are claimed between states whose steps (and chains) do not wrap
    assume(all(abs(state[0] + k * 0.05 * 8.5) < np.pi for state in (x, y) for k in range(-3, 4)))
    rx, chains = rows_at(filter, barriers, x)
    ry, _ = rows_at(filter, barriers, y)
    S, R = derivative_bounds(model, barriers, chains)
    gap = np.abs(x - y)
    action = np.array([np.float32(u)], dtype=np.float64)
    rows_x = np.array([float(v.real) for v in rx(action)])
    rows_y = np.array([float(v.real) for v in ry(action)])
    assert np.all(np.abs(rx.stages - ry.stages) <= S @ gap + 1e-12)
    assert np.all(np.abs(rows_x - rows_y) <= R @ gap + 1e-12)
    M = np.maximum(np.abs(model.step_jacobian_bounds[0]), np.abs(model.step_jacobian_bounds[1]))
    assert np.all(np.abs(model.step(x, action) - model.step(y, action)) <= M @ gap + 1e-12)


def test_loose_bounds_make_the_proof_say_it_did_not_close():
    """Declared bounds far wider than the truth: the proof cannot close within its cells and says so; the sampled
    check then reports, not certified."""
    model, barriers, _ = pendulum()
    wide = (model.step_jacobian_bounds[0] - 5.0, model.step_jacobian_bounds[1] + 5.0)
    loose = ControlAffineModel(f=model.f, g=model.g, dt=model.dt, integrator=model.integrator,
                               state_bounds=model.state_bounds, step_jacobian_bounds=wide)
    filter = NonlinearCBFFilter(loose, [-2.0], [2.0])
    proof = prove_on_cells(filter, barriers, *loose.state_bounds, max_cells=300)
    assert not proof.proven and proof.counterexample is None and proof.unsettled is not None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        certificate = certify_nonlinear(loose, barriers, [-2.0], [2.0], filter=filter, max_cells=300)
    assert certificate.method == "sampled" and "did not close" in certificate.reason


def test_bad_bounds_are_refused():
    with pytest.raises(ValueError, match="gradient_bounds"):
        Barrier("x <= 1", h=lambda x: 1 - x[0], gradient_bounds=((0.0, 0.0), (-1.0, 0.0)))  # low > high
    with pytest.raises(ValueError, match="step_jacobian_bounds"):
        ControlAffineModel(f=lambda x: x, g=lambda x: np.eye(2)[:, :1], dt=0.1, state_dim=2,
                           step_jacobian_bounds=(np.zeros((3, 3)), np.ones((3, 3))))
    with pytest.raises(ValueError, match="gradient_bounds"):
        Barrier("x <= 1", h=lambda x: 1 - x[0], gradient_bounds=((np.nan, 0.0), (0.0, 0.0)))


def test_the_rows_derivative_check_is_made_inside_the_action_box():
    """The first correction at a bang-bang action on the torque bound: the complex step's check against central
    differences is made at the box's centre, where the env's clip and float32 cast do not bend the differences
    (at the bound they halve one, the check failed, and the shield went infeasible on differences)."""
    model, barriers, filter = pendulum()
    x = np.array([-0.08287017, -0.0526379])
    u, report = filter.certify(x, np.array([-2.0], dtype=np.float32), SafetySpec(barriers, state=x))
    assert filter.derivative_method == "complex-step"
    assert report["feasible"] and report["solver"] == "closed-form" and u[0] > -2.0


def test_each_step_reports_whether_its_state_is_in_the_proven_set():
    """info['shield']['certified'] (read from the step's own stages) against the certificate's holds(), from
    starts inside the kept set and outside it."""
    env = CBFShield(gym.make("SafePendulum-v0"))
    certificate = env.certificate
    seen = {True: 0, False: 0}
    for start in ([0.0, 0.0], [0.28, 3.0], [-0.2, 1.0]):
        env.reset(seed=0, options={"state": start})
        for step in range(40):
            state = env.get_wrapper_attr("safety").state
            _, _, _, _, info = env.step(np.array([2.0 if step % 7 < 3 else -2.0], dtype=np.float32))
            assert info["shield"]["certified"] == certificate.holds(state)
            seen[info["shield"]["certified"]] += 1
    assert seen[True] > 20 and seen[False] > 3


def counting_proofs(monkeypatch):
    """An empty proof cache and a count of the proofs made (``shields.filters.nonlinear.prove_on_cells`` calls)."""
    import shields.filters.nonlinear as nonlinear

    calls = []

    def counted(*args, **kwargs):
        calls.append(args)
        return prove_on_cells(*args, **kwargs)

    monkeypatch.setattr(nonlinear, "CELL_PROOFS", {})
    monkeypatch.setattr(nonlinear, "prove_on_cells", counted)
    return calls


def test_pendulums_built_alike_share_one_proof_and_each_shield_reads_its_own_region(monkeypatch):
    calls = counting_proofs(monkeypatch)
    shields = [CBFShield(gym.make("SafePendulum-v0")) for _ in range(3)]
    assert len(calls) == 1
    first = shields[0].certificate
    for shield in shields[1:]:
        certificate = shield.certificate
        assert certificate.certified and certificate.reason == first.reason
        assert certificate.region is not first.region  # the region evaluates this shield's own model
        assert certificate.region.filter.model is shield.get_wrapper_attr("model")
        shield.reset(seed=0)
        for step in range(30):
            state = shield.get_wrapper_attr("safety").state
            _, _, _, _, info = shield.step(np.array([2.0 if step % 7 < 3 else -2.0], dtype=np.float32))
            assert info["shield"]["certified"] == certificate.holds(state)
            assert not info["violation"]
    CBFShield(gym.make("SafePendulum-v0", theta_max=0.25))  # another limit: another proof
    CBFShield(gym.make("SafePendulum-v0", g=9.0))  # another plant: another proof
    assert len(calls) == 3


def test_a_changed_plant_is_proved_again_and_a_model_without_a_key_every_time(monkeypatch):
    calls = counting_proofs(monkeypatch)
    CBFShield(gym.make("SafePendulum-v0"))
    env = gym.make("SafePendulum-v0")
    env.unwrapped.m = 1.2  # the model's key reads the plant as it is when the shield is built
    CBFShield(env)
    assert len(calls) == 2
    model, barriers, _ = pendulum()
    unnamed = ControlAffineModel(f=model.f, g=model.g, dt=model.dt, integrator=model.integrator,
                                 state_bounds=model.state_bounds, step_jacobian_bounds=model.step_jacobian_bounds)
    for _ in range(2):
        certificate = certify_nonlinear(unnamed, barriers, [-2.0], [2.0])
        assert certificate.certified
    assert len(calls) == 4


def test_keys_must_be_hashable():
    with pytest.raises(TypeError, match="key must be hashable"):
        Barrier("x <= 1", h=lambda x: 1 - x[0], key=[1.0])
    with pytest.raises(TypeError, match="key must be hashable"):
        ControlAffineModel(f=lambda x: x, g=lambda x: np.eye(2)[:, :1], dt=0.1, state_dim=2, key={"g": 9.8})
    model, barriers, _ = pendulum()
    listed = ControlAffineModel(f=model.f, g=model.g, dt=model.dt, integrator=model.integrator,
                                state_bounds=model.state_bounds, step_jacobian_bounds=model.step_jacobian_bounds,
                                key=lambda: [9.8])
    with pytest.raises(TypeError, match="key\\(\\) must return a hashable"):
        certify_nonlinear(listed, barriers, [-2.0], [2.0])


def test_a_false_jacobian_declaration_is_refused_and_the_honest_one_still_proves():
    """The issue's case: the pendulum's step_jacobian_bounds collapsed to their midpoint made a refuted limit
    (0.5 rad) come out CERTIFIED; the declaration is now checked against the step and refused, naming the entry."""
    import dataclasses

    from shields.filters.nonlinear import certify_nonlinear

    env = gym.make("SafePendulum-v0", theta_max=0.5)
    model, barriers = env.get_wrapper_attr("model"), env.get_wrapper_attr("barriers")
    low, high = env.action_space.low, env.action_space.high
    honest = certify_nonlinear(model, barriers, low, high)
    assert not honest.certified and honest.counterexample is not None  # 0.5 rad is refuted, honestly
    middle = (model.step_jacobian_bounds[0] + model.step_jacobian_bounds[1]) / 2
    false = dataclasses.replace(model, step_jacobian_bounds=(middle, middle), key=None)
    with pytest.raises(ValueError, match=r"step_jacobian_bounds is declared, but d step/dx\[\d, \d\]"):
        certify_nonlinear(false, barriers, low, high)
    proven = gym.make("SafePendulum-v0")
    assert certify_nonlinear(proven.get_wrapper_attr("model"), proven.get_wrapper_attr("barriers"),
                             proven.action_space.low, proven.action_space.high).certified


def test_a_false_gradient_declaration_is_refused():
    import dataclasses

    from shields.certificate.declarations import check_declared_derivatives

    env = gym.make("SafePendulum-v0")
    model, (barrier, *others) = env.get_wrapper_attr("model"), env.get_wrapper_attr("barriers")
    low, high = barrier.gradient_bounds
    shrunk = dataclasses.replace(barrier, gradient_bounds=(low / 2, high / 2), key=None)
    with pytest.raises(ValueError, match="gradient_bounds is declared, but dh/dx"):
        check_declared_derivatives(model, [shrunk, *others], env.action_space.low, env.action_space.high)
