"""ExperienceReplayIdentifier (§3.4.1): convergence once (3.27) holds, and a bound never below the true error."""

import numpy as np
import pytest

from safe_envs.spec import zoh_discretize
from shields.filters.identifier import ExperienceReplayIdentifier


def random_plant(rng, n, m):
    A = rng.normal(size=(n, n))
    B = rng.normal(size=(n, m))
    K = np.linalg.lstsq(B, A + 2.0 * np.eye(n), rcond=None)[0]  # a feedback that keeps the data bounded
    if np.max(np.linalg.eigvals(A - B @ K).real) > -0.2:
        K = np.zeros((m, n)) if np.max(np.linalg.eigvals(A).real) < -0.2 else None
    return A, B, K


def drive(ident, A, B, K, dt, steps, rng, x0):
    """Simulate the exact ZOH plant under -K x + sinusoids; yield (true W, estimate, bound) after each step."""
    Ad, Bd, _ = zoh_discretize(A, B, np.zeros((A.shape[0], 0)), dt)
    m = B.shape[1]
    freqs, phases = rng.uniform(0.5, 8.0, (m, 6)), rng.uniform(0, 6.3, (m, 6))
    x = x0
    for k in range(steps):
        u = -K @ x + np.sin(freqs * k * dt + phases).sum(axis=1)
        x_next = Ad @ x + Bd @ u
        ident.update(x, u, x_next)
        x = x_next
        yield ident.W.copy(), ident.bound.copy()


@pytest.mark.parametrize("n, m, count", [(1, 1, 8), (2, 1, 8), pytest.param(3, 2, 4, marks=pytest.mark.slow)])
def test_bound_is_never_below_the_true_error_and_the_estimate_converges(n, m, count):
    rng = np.random.default_rng(10 * n + m)
    runs, checked, final_errors = 0, 0, []
    while runs < count:
        A, B, K = random_plant(rng, n, m)
        if K is None:
            continue
        runs += 1
        W = np.hstack([A, B])
        prior = 0.5 + rng.uniform(0, 0.5, size=W.shape)
        guess = W + rng.uniform(-1, 1, size=W.shape) * prior  # a guess inside the prior bound
        ident = ExperienceReplayIdentifier(guess[:, :n], guess[:, n:], dt=0.01, prior_bound=prior)
        initial_error = np.abs(guess - W).max()
        for W_hat, bound in drive(ident, A, B, K, 0.01, 1500, rng, rng.uniform(-1, 1, n)):
            assert np.all(bound >= np.abs(W_hat - W)), "the bound fell below the true error"
            checked += 1
        assert ident.rank_ok
        final_errors.append(np.abs(ident.W - W).max() / initial_error)
    assert checked == count * 1500
    # converged (at the rate the stack's excitation allows): every run by 10x, most to the O(dt^2) filter floor
    assert max(final_errors) < 0.1, final_errors
    assert np.median(final_errors) < 1e-3, final_errors


def test_the_bound_holds_only_if_the_prior_does():
    """What the bound assumes: a prior that understates the guess' error makes it wrong before (3.27) holds."""
    A, B = np.array([[0.0, 1.0], [1.0, 2.0]]), np.array([[1.0], [1.5]])
    ident = ExperienceReplayIdentifier(A + 0.5, B + 0.5, dt=0.01, prior_bound=0.01)  # true error 0.5
    W_hat, bound = next(drive(ident, A, B, np.array([[1.0, 3.0]]), 0.01, 1, np.random.default_rng(0),
                              np.array([0.1, 0.1])))
    assert np.any(bound < np.abs(W_hat - np.hstack([A, B])))


def test_rank_condition_needs_enough_distinct_samples():
    ident = ExperienceReplayIdentifier(np.zeros((2, 2)), np.ones((2, 1)), dt=0.01, prior_bound=2.0)
    assert not ident.rank_ok and ident.rank == 0
    ident.update([0.1, 0.2], [0.0], [0.1, 0.2])
    assert not ident.rank_ok  # one sample gives n = 2 rows of 6 unknowns
    assert np.array_equal(ident.bound, np.full((2, 3), 2.0))  # the prior until (3.27) holds


def test_large_replay_gains_do_not_blow_up():
    """(3.26) is stepped exactly, so gains far beyond 2 / (lambda dt) stay stable."""
    rng = np.random.default_rng(1)
    A, B = np.array([[-1.0, 0.5], [0.0, -2.0]]), np.array([[1.0], [0.5]])
    ident = ExperienceReplayIdentifier(A * 0, B * 0, dt=0.05, prior_bound=3.0, beta_psi1=1e5, beta_psi2=1e5)
    for _ in drive(ident, A, B, np.zeros((1, 2)), 0.05, 400, rng, np.array([0.5, -0.5])):
        assert np.all(np.isfinite(ident.W))
    assert np.abs(ident.W - np.hstack([A, B])).max() < 0.05


@pytest.mark.parametrize("kwargs, match", [
    ({"A0": np.zeros((2, 3))}, "need A0"),
    ({"dt": 0.0}, "dt must be"),
    ({"beta": -1.0}, "beta must be"),
    ({"prior_bound": -1.0}, "prior_bound"),
    ({"prior_bound": np.nan}, "prior_bound"),
    ({"stack_size": 1}, "stack_size"),
])
def test_bad_arguments_are_named(kwargs, match):
    args = {"A0": np.zeros((2, 2)), "B0": np.ones((2, 1)), "dt": 0.01, "prior_bound": 1.0}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ExperienceReplayIdentifier(**args)


def test_non_finite_samples_are_rejected():
    ident = ExperienceReplayIdentifier(np.zeros((2, 2)), np.ones((2, 1)), dt=0.01, prior_bound=1.0)
    with pytest.raises(ValueError, match="non-finite sample"):
        ident.update([0.0, np.nan], [0.0], [0.0, 0.0])
