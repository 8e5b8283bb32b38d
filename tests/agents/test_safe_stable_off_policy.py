"""SafeStableOffPolicyRL (Algorithm 2): ARE to 1e-4, zero violations where the plain learner fails."""

import gymnasium as gym
import numpy as np
import pytest
import scipy.linalg

import safe_envs  # noqa: F401
from agents.safe_off_policy import InsufficientDataError
from agents.safe_stable_off_policy import (
    OffPolicyIntervals,
    SafeStableOffPolicyRL,
    SinusoidalNoise,
    off_policy_iteration,
)
from safe_envs.spec import zoh_discretize


def make_env(dt=0.02, **kwargs):
    return gym.make("LinearExploration-v0", dt=dt, max_episode_steps=10 ** 9, **kwargs)


def relative(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


def riccati(A, B, Q, R):
    P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    return P, np.linalg.solve(R, B.T @ P)


def test_matches_the_are_on_the_chapters_plant():
    env = make_env(dt=0.01)
    model = env.unwrapped.model  # the truth, for the check only
    learner = SafeStableOffPolicyRL(env)
    run = learner.learn(seed=0, exploit_time=1.0)
    P_star, K_star = riccati(model.A, model.B, np.eye(2), np.eye(1))
    assert run.converged and 2 <= run.iteration.iterations <= 10
    assert relative(run.P, P_star) < 1e-4
    assert relative(run.K, K_star) < 1e-4
    assert run.violations == 0


def random_stabilizable_case(rng, n, m):
    """A random plant with box, and a prior whose LQR gain stabilizes it (Algorithm 2 needs a stabilizing K_0)."""
    while True:
        A = rng.normal(scale=0.8, size=(n, n))
        B = rng.normal(size=(n, m))
        bound = 0.15 * np.ones((n, n + m))
        guess = np.hstack([A, B]) + rng.uniform(-1, 1, size=(n, n + m)) * bound
        try:
            _, K0 = riccati(guess[:, :n], guess[:, n:], np.eye(n), np.eye(m))
        except (np.linalg.LinAlgError, ValueError):
            continue
        if np.max(np.linalg.eigvals(A - B @ K0).real) < -0.1:
            return A, B, guess, bound


@pytest.mark.parametrize("n, m, seed", [(1, 1, 0), (2, 2, 3), pytest.param(3, 2, 2, marks=pytest.mark.slow)])
def test_matches_the_are_on_random_plants_of_other_sizes(n, m, seed):
    """Random plants (unstable ones among them: seeds 2 and 3 have eigenvalues 2.24 and 1.23).

    Not (3, 1): with one input, the six box barriers of a random 3-state plant are not jointly feasible (seeds
    1 and 5: the QP was infeasible on about half the steps and the state left the box) -- the box is not
    control invariant there, which no CBF-QP of independent barriers repairs.
    """
    rng = np.random.default_rng(seed)
    A, B, guess, bound = random_stabilizable_case(rng, n, m)
    env = make_env(dt=0.01, A=tuple(map(tuple, A)), B=tuple(map(tuple, B)), box=(3.0,) * n, u_max=10.0,
                   prior_A=tuple(map(tuple, guess[:, :n])), prior_B=tuple(map(tuple, guess[:, n:])),
                   prior_bound=tuple(map(tuple, bound)))
    learner = SafeStableOffPolicyRL(env, noise_amplitude=1.0, clf=False)
    run = learner.learn(seed=seed, exploit_time=0.5)
    P_star, K_star = riccati(A, B, np.eye(n), np.eye(m))
    assert run.converged
    assert relative(run.P, P_star) < 1e-4
    assert relative(run.K, K_star) < 1e-4
    assert run.violations == 0


@pytest.mark.slow
def test_zero_violations_over_seeds_where_the_plain_learner_fails():
    seeds = range(20)
    shielded = [SafeStableOffPolicyRL(make_env()).learn(seed=s, exploit_time=1.0) for s in seeds]
    plain = [SafeStableOffPolicyRL(make_env(), shield=False).learn(seed=s, exploit_time=1.0) for s in seeds]
    reduced = [SafeStableOffPolicyRL(make_env(), shield=False, noise_amplitude=8.0 / 3).learn(seed=s, exploit_time=1.0)
               for s in seeds]
    # Algorithm 2: 20 runs x (collection + 1 s of the learned policy), no violating step, none diverged
    assert sum(run.violations for run in shielded) == 0
    assert not any(run.diverged for run in shielded)
    assert all(run.converged for run in shielded)
    # the same noise without the shield: every run diverges (Fig. 3.3, left) ...
    assert sum(run.diverged for run in plain) == 20
    # ... and with the noise cut by hand it is stable but leaves the box (Fig. 3.3, right)
    assert not any(run.diverged for run in reduced)
    assert sum(run.violations > 0 for run in reduced) >= 15


def test_off_policy_iteration_on_exact_data_and_its_errors():
    A, B = np.array([[0.0, 1.0], [1.0, 2.0]]), np.array([[1.0], [1.5]])
    dt = 0.01
    Ad, Bd, _ = zoh_discretize(A, B, np.zeros((2, 0)), dt)
    K0, noise = np.array([[2.0, 3.0]]), SinusoidalNoise(0.5, seed=3)
    data, x = OffPolicyIntervals(2, 1, dt), np.array([0.5, -0.3])
    for i in range(40):
        states, actions = [x], []
        for k in range(10):
            u = -K0 @ x + noise((10 * i + k) * dt)
            x = Ad @ x + Bd @ u
            states.append(x), actions.append(u)
        data.add(states, actions)
    P_star, K_star = riccati(A, B, np.eye(2), np.eye(1))
    trapezoid = off_policy_iteration(data, K0, np.eye(2), np.eye(1))
    corrected = off_policy_iteration(data, K0, np.eye(2), np.eye(1), model=(A, B))
    assert relative(trapezoid.P[-1], P_star) < 2e-3  # O(dt^2)
    assert relative(corrected.P[-1], P_star) < 1e-6  # the end correction with the exact model
    short = OffPolicyIntervals(2, 1, dt)
    short.intervals = data.intervals[:3]
    with pytest.raises(InsufficientDataError, match="unknowns"):
        off_policy_iteration(short, K0, np.eye(2), np.eye(1))
    still = OffPolicyIntervals(2, 1, dt)
    for _ in range(10):
        still.add(np.zeros((3, 2)), np.zeros((2, 1)))
    with pytest.raises(InsufficientDataError, match="rank-deficient"):
        off_policy_iteration(still, K0, np.eye(2), np.eye(1))


def test_predict_and_bad_arguments():
    learner = SafeStableOffPolicyRL(make_env())
    with pytest.raises(RuntimeError, match="learn"):
        learner.predict(np.zeros(2))
    run = learner.learn(seed=0, exploit_time=0.2)
    action, _ = learner.predict(np.array([0.5, -0.5], dtype=np.float32))
    assert action.dtype == np.float32 and action.shape == (1,)
    assert np.allclose(action, np.clip(-run.K @ [0.5, -0.5], -5, 5), atol=1e-6)
    with pytest.raises(ValueError, match="quadrature"):
        SafeStableOffPolicyRL(make_env(), quadrature="simpson")
    with pytest.raises(TypeError, match="model_prior"):
        SafeStableOffPolicyRL(make_env(A=((0.0, 1.0), (-1.0, 0.0))))
    with pytest.raises(ValueError, match="amplitude"):
        SinusoidalNoise(-1.0)
