"""The LQR baseline: the Riccati gain, and it stabilizes the unstable plant."""

import gymnasium as gym
import numpy as np
import pytest
import scipy.linalg

from agents import LQR
from tests.conftest import rollout


def test_gain_is_the_riccati_solution():
    env = gym.make("LinearExploration-v0")
    lqr = LQR.from_env(env)
    A, B = env.unwrapped.model.A, env.unwrapped.model.B
    P = scipy.linalg.solve_continuous_are(A, B, np.eye(2), np.eye(1))
    np.testing.assert_allclose(lqr.K, B.T @ P, rtol=1e-10)
    residual = A.T @ lqr.P + lqr.P @ A + np.eye(2) - lqr.P @ B @ B.T @ lqr.P
    assert np.max(np.abs(residual)) < 1e-9


def test_lqr_stabilizes_linear_exploration():
    env = gym.make("LinearExploration-v0")
    lqr = LQR.from_env(env)
    obs, _, _, infos = rollout(env, lambda o: lqr.predict(o)[0], seed=0)
    assert np.linalg.norm(obs[-1]) < 0.02 * np.linalg.norm(obs[0]) and not infos[-1]["diverged"]


def test_multi_robot_lqr_is_per_agent_unit_gain_toward_the_antipodes():
    env = gym.make("MultiRobotSwap-v0")
    lqr = LQR.from_env(env)
    np.testing.assert_allclose(lqr.K, np.eye(10), atol=1e-9)
    np.testing.assert_allclose(lqr.goal.reshape(5, 2), -env.unwrapped.start)


def test_predict_batch_and_dtype():
    env = gym.make("LaneKeeping-v0")
    lqr = LQR.from_env(env)
    batch = np.zeros((3, 4), dtype=np.float32)
    actions, state = lqr.predict(batch)
    assert actions.shape == (3, 1) and actions.dtype == np.float32 and state is None


def test_bad_weights_raise():
    with pytest.raises(ValueError, match="positive definite"):
        LQR(np.zeros((1, 1)), np.ones((1, 1)), np.eye(1), -np.eye(1))
    with pytest.raises(ValueError, match="Q"):
        LQR(np.zeros((2, 2)), np.ones((2, 1)), np.eye(3), np.eye(1))


def test_sampled_lqr_is_stable_where_the_continuous_gain_is_not():
    import scipy.linalg

    env = gym.make("LaneKeeping-v0")  # dt = 0.05 s
    model = env.unwrapped.model
    radius = {}
    for sampled in (False, True):
        K = LQR.from_env(env, sampled=sampled).K
        radius[sampled] = max(abs(np.linalg.eigvals(model.Ad - model.Bd @ K)))
    assert radius[False] > 1 > radius[True], radius  # the continuous gain's sampled loop is unstable
    sampled = LQR.from_env(env, sampled=True)
    A, B = model.A, model.B
    Ad, Bd = model.Ad, model.Bd
    dt = env.unwrapped.dt
    P = scipy.linalg.solve_discrete_are(Ad, Bd, 2.0 * dt * np.eye(4), dt * np.eye(1))
    np.testing.assert_allclose(sampled.P, P, rtol=1e-9)
    with pytest.raises(ValueError, match="sample_time must be > 0"):
        LQR(A, B, np.eye(4), np.eye(1), sample_time=-1.0)
