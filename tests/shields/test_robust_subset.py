"""The AR-CBF's certified subset (shields.certificate.robust_subset): found where the prior's box is refuted, held under
the stress battery from every state of it, and, at Table 3.1's prior, proven not to exist."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from scipy.optimize import linprog

import safe_envs  # noqa: F401
from safeshield.stress import StressConfig, stress
from shields import ARCBFShield
from shields.certificate import Polytope, UncertifiedShieldWarning, certify_robust
from shields.certificate.robust_subset import METHOD, _RobustStep, robust_invariant_subset, subset_barriers
from shields.core.rows import robust_zoh

NARROW = 0.1
"""A prior box of this half-width around a guess 0.005 off the plant: refuted on the box, a subset certified."""


def base_env(**kwargs):
    return gym.make("LinearExploration-v0", **kwargs)


def narrow_prior():
    model = base_env().unwrapped.model
    return {"A0": (model.A + 0.005).tolist(), "B0": (model.B + 0.005).tolist(), "prior_bound": NARROW}


def robust_next_state_exists(step: _RobustStep, F, target, x, low, high) -> bool:
    """Independent LP in (u, s), s >= |u|: some admissible u puts every model's next state in {F x <= target}."""
    m = step.m
    x = np.asarray(x, dtype=np.float64)
    rhs = target - F @ (step.Ad @ x) - np.abs(F) @ (step.Dx @ np.abs(x))
    A_ub = np.vstack([np.hstack([F @ step.Bd, np.abs(F) @ step.Du]),
                      np.hstack([np.eye(m), -np.eye(m)]), np.hstack([-np.eye(m), -np.eye(m)])])
    b_ub = np.concatenate([rhs, np.zeros(2 * m)])
    bounds = list(zip(low, high)) + [(0, None)] * m
    return linprog(np.zeros(2 * m), A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs").status == 0


def safe_box() -> Polytope:
    return Polytope(np.vstack([np.eye(2), -np.eye(2)]), np.array([1.0, 1.4, 1.0, 1.4]), ("x1", "x2", "-x1", "-x2"))


def prior_step(prior) -> _RobustStep:
    env = base_env().unwrapped
    centre = np.hstack([np.array(prior["A0"]), np.array(prior["B0"]).reshape(2, -1)])
    return _RobustStep(*robust_zoh(centre, np.full(centre.shape, prior["prior_bound"]), env.dt))


def table_step() -> _RobustStep:
    env = base_env().unwrapped
    prior = env.model_prior
    centre = np.hstack([prior.A, prior.B.reshape(2, -1)])
    return _RobustStep(*robust_zoh(centre, np.broadcast_to(prior.bound, centre.shape), env.dt))


def test_a_subset_is_certified_where_the_prior_box_is_refuted():
    prior = narrow_prior()
    with pytest.warns(UncertifiedShieldWarning):
        whole = ARCBFShield(base_env(), keep="barriers", **prior)
    assert not whole.certificate.certified and whole.filter.kept_barriers is None
    shield = ARCBFShield(base_env(), **prior)
    certificate = shield.certificate
    assert certificate.certified and certificate.method == METHOD, certificate.summary()
    subset = certificate.set
    # inside the safe box, and the box's counterexample (a corner) is outside it
    assert np.all(np.abs(subset.vertices()) <= np.array([1.0, 1.4]) + 1e-9)
    assert not subset.contains(whole.certificate.counterexample)
    # the filter keeps the subset's rows, and at every vertex an independent LP finds an admissible action that
    # puts every model's next state back in the subset
    assert shield.filter.kept_barriers is not None and len(shield.filter.kept_barriers) == len(subset.b)
    step = prior_step(prior)
    low, high = shield.filter.low, shield.filter.high
    for vertex in subset.vertices():
        assert robust_next_state_exists(step, subset.A, subset.b, vertex, low, high)
    # a step whose barriers are not the certified ones is refused, not kept with a set built for others
    from safe_envs.spec import SafetySpec
    from shields.certificate import box_barriers

    shield.reset(seed=0)
    narrower = SafetySpec(barriers=box_barriers([-0.5, -0.5], [0.5, 0.5]), state=np.zeros(2))
    with pytest.raises(ValueError, match="certified for the env's static affine barriers"):
        shield.filter.certify(np.zeros(2), np.zeros(1), narrower)
    # and the proof can fail: the safe box itself has a vertex without one
    box = safe_box()
    assert not all(robust_next_state_exists(step, box.A, box.b, v, low, high) for v in box.vertices())


def test_the_robust_pre_set_is_exact_on_sampled_states():
    """S_1 = box ∩ Pre(λ box) by the projection, against the independent LP at 400 states of the box (Table
    3.1's prior, where the first step already cuts the box)."""
    step = table_step()
    F = np.vstack([np.eye(2), -np.eye(2)])
    g = np.array([1.0, 1.4, 1.0, 1.4])
    low, high = np.array([-5.0]), np.array([5.0])
    F1, g1 = step.pre(F, g, 0.98 * g, low, high)
    states = np.random.default_rng(0).uniform(-1, 1, size=(400, 2)) * np.array([1.0, 1.4])
    inside = [bool(np.all(F1 @ x <= g1 + 1e-9)) for x in states]
    exists = [robust_next_state_exists(step, F, 0.98 * g, x, low, high) for x in states]
    margins = np.min(g1[None, :] - states @ F1.T, axis=1)
    decided = np.abs(margins) > 1e-7  # the LP tolerance decides the states on a facet
    assert np.array_equal(np.array(inside)[decided], np.array(exists)[decided])
    assert 0 < sum(inside) < len(inside)  # the step cuts the box


def test_the_pre_set_with_unbounded_inputs_scales_with_the_set():
    """The lemma behind the proof that no subset exists: Pre_inf(mu S) = mu Pre_inf(S)."""
    step = table_step()
    F = np.vstack([np.eye(2), -np.eye(2)])
    g = np.array([1.0, 1.4, 1.0, 1.4])
    free = np.full(1, np.inf)
    F1, g1 = step.pre(F, g, g, -free, free)
    F_mu, g_mu = step.pre(F, 0.3 * g, 0.3 * g, -free, free)
    directions = np.random.default_rng(1).normal(size=(20, 2))

    def support(A, b, c):
        return -linprog(-c, A_ub=A, b_ub=b, bounds=[(None, None)] * 2, method="highs").fun

    for c in directions:
        assert support(F_mu, g_mu, c) == pytest.approx(0.3 * support(F1, g1, c), rel=1e-7, abs=1e-9)


def test_table_prior_has_no_robust_invariant_subset_and_the_shield_says_why():
    with pytest.warns(UncertifiedShieldWarning, match="shrinks to the origin"):
        shield = ARCBFShield(base_env())
    certificate = shield.certificate
    assert not certificate.certified and shield.filter.kept_barriers is None
    assert certificate.counterexample is not None  # the box's own refutation is kept
    with pytest.raises(ValueError, match="no certified subset"):
        ARCBFShield(base_env(), keep="subset")
    # candidates that pass at the narrow prior do not at Table 3.1's: its subset, and the box shrunk
    env = base_env().unwrapped
    prior = env.model_prior
    narrow = ARCBFShield(base_env(), **narrow_prior()).certificate.set
    box = safe_box()
    for candidate in (narrow, box, Polytope(box.A, 0.1 * box.b, box.names), Polytope(box.A, 0.01 * box.b, box.names)):
        barriers = subset_barriers(candidate)
        assert not certify_robust(prior.A, prior.B, prior.bound, env.dt, barriers, -5.0, 5.0).certified


def test_keep_is_validated():
    with pytest.raises(ValueError, match="keep must be one of"):
        ARCBFShield(base_env(), keep="everything")
    with pytest.raises(ValueError, match="contraction"):
        robust_invariant_subset(*narrow_prior().values(), 0.05, base_env().unwrapped.barriers, -5.0, 5.0,
                                contraction=1.5)


@pytest.mark.parametrize("shield", ["arcbf", "none"])
def test_battery_from_the_subset_holds_shielded_and_fails_bare(shield):
    """The stress battery (every agent, 2 episodes each; half the starts drawn in the certified subset) under the
    narrow prior: 0 violating and 0 infeasible steps shielded; the bare env violates under the same battery."""
    kwargs = {"shield_kwargs": narrow_prior()} if shield != "none" else {}
    with warnings.catch_warnings():
        warnings.simplefilter("error", UncertifiedShieldWarning)  # the subset is certified: no warning
        report = stress(StressConfig("LinearExploration-v0", shield=shield, budget=2, seed=3, max_steps=30,
                                     **kwargs))
    violating = sum(result.violating_steps for result in report.results)
    infeasible = sum(result.infeasible_steps for result in report.results)
    if shield == "none":
        assert violating > 0
    else:
        assert (violating, infeasible) == (0, 0) and report.passed
        assert "certified" in report.starts  # the drawn starts are the subset's: the shield claims them
        assert sum(result.unholdable_starts for result in report.results) == 0


@pytest.mark.slow
def test_random_plants_subsets_hold_while_learning_and_their_vertices_have_a_robust_action():
    """Random plants with n <= 2 (LinearExploration-v0's A, B, box) and a prior box around a guess off the plant,
    where the box is refuted: every subset found holds from 3 starts drawn in it (bang-bang and uniform agents,
    learning on: 0 violating, 0 infeasible steps), and at each of its vertices an independent LP finds an action
    that puts every model's next state back in it; the unshielded plant from the same starts violates."""
    from tests.shields.test_certificate import random_prior_shields, run_episodes

    found = unshielded_violations = 0
    for seed, params, prior, shield in random_prior_shields(40, max_states=2):
        certificate = shield.certificate
        if certificate.method != METHOD or not certificate.certified:
            continue
        found += 1
        subset = certificate.set
        centre = np.hstack([prior["A0"], prior["B0"]])
        step = _RobustStep(*robust_zoh(centre, np.full(centre.shape, prior["prior_bound"]), shield.unwrapped.dt))
        for vertex in (subset.vertices() if subset.dim > 1 else subset.bounds()):
            assert robust_next_state_exists(step, subset.A, subset.b, np.atleast_1d(vertex), shield.filter.low,
                                            shield.filter.high), (seed, vertex)
        starts = subset.sample(np.random.default_rng(seed), 3)
        assert (run_episodes(shield, 3, seed, starts=starts)[:2]) == (0, 0), (seed, params, prior)
        bare = gym.make("LinearExploration-v0", max_episode_steps=25, **params)
        unshielded_violations += run_episodes(bare, 3, seed, starts=starts)[0]
    assert found >= 5 and unshielded_violations > 0, (found, unshielded_violations)
