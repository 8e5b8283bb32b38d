"""Barriers: zero on the boundary, violated by bad policies, and reported in info."""

import gymnasium as gym
import numpy as np
import pytest

from agents import LQR
from safe_envs.spec import AffineBarrier, DistanceBarrier, SafetySpec
from tests.conftest import rollout


def test_box_barriers_are_exactly_zero_on_the_boundary():
    env = gym.make("LinearExploration-v0").unwrapped
    env.reset(seed=0)
    a1, a2 = env.params.a1, env.params.a2
    spec = env.safety
    for corner in ([a1, a2], [-a1, -a2]):
        values = spec.values(np.array(corner))
        assert np.count_nonzero(values == 0.0) == 2 and np.all(values >= 0)


def test_lane_barriers_are_exactly_zero_on_the_lane_edges():
    env = gym.make("LaneKeeping-v0").unwrapped
    env.reset(seed=0)
    spec = env.safety
    assert spec.values(np.array([0.45, 0.3, -0.1, 0.2]))[0] == 0.0
    assert spec.values(np.array([-0.45, 0.3, -0.1, 0.2]))[1] == 0.0


def test_distance_barrier_zero_at_distance_and_gradient_unit():
    barrier = DistanceBarrier("pair", (0, 1), (2, 3), 0.3)
    x = np.array([0.0, 0.0, 0.3, 0.0])
    assert barrier.value(x) == 0.0
    np.testing.assert_allclose(barrier.gradient(x), [-1.0, 0.0, 1.0, 0.0])


def test_uncontrolled_linear_exploration_leaves_the_box_and_info_says_so():
    env = gym.make("LinearExploration-v0")
    for seed in range(20):
        _, _, _, infos = rollout(env, lambda obs: np.zeros(1, dtype=np.float32), seed=seed)
        costs = [info["cost"] for info in infos]
        assert max(costs) == 1.0, f"seed {seed}: the unstable plant stayed in the box"
        assert infos[-1]["diverged"], f"seed {seed}: a diverging episode must be truncated"


def test_diverging_episode_is_truncated_without_nan_or_overflow():
    env = gym.make("LinearExploration-v0")
    with np.errstate(all="raise"):
        obs, rewards, _, infos = rollout(env, lambda obs: np.array([5.0], dtype=np.float32), seed=0)
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rewards))
    assert infos[-1]["diverged"] and len(rewards) < 200
    assert env.observation_space.contains(obs[-1])


def test_lqr_alone_crashes_in_every_urban_scenario():
    for scenario in (1, 2, 3):
        env = gym.make("UrbanCrossing-v0", scenario=scenario)
        lqr = LQR.from_env(env)
        for seed in range(3):
            _, _, _, infos = rollout(env, lambda obs: lqr.predict(obs)[0], seed=seed)
            assert infos[-1]["violation"], f"scenario {scenario}, seed {seed}: LQR did not crash"


def test_vehicle_2_observed_only_after_a_while():
    env = gym.make("UrbanCrossing-v0", scenario=1)
    obs, info = env.reset(seed=0)
    assert obs[11] == 0.0 and not info["vehicle_2_visible"]
    for _ in range(10):
        obs, _, _, _, info = env.step(np.array([-1.0], dtype=np.float32))
    assert obs[11] == 1.0 and info["vehicle_2_visible"]


def test_urban_oracle_barrier_carries_the_next_position_of_the_lead_agent():
    env = gym.make("UrbanCrossing-v0", scenario=3)
    env.reset(seed=0)
    lead = env.unwrapped.safety.barriers[-1]
    env.step(np.zeros(1, dtype=np.float32))
    assert env.unwrapped.safety.barriers[-1].d == pytest.approx(lead.d_next, abs=1e-12)
    assert lead.d_next != lead.d


def test_harmful_measurement_error_makes_distances_look_larger():
    env = gym.make("MultiRobotSwap-v0")
    _, info = env.reset(seed=0)
    true = info["positions"][:, None, :] - info["positions"][None, :, :]
    measured = info["relative_measurements"]
    errors = info["measurement_errors"]
    for i in range(5):
        for j in range(5):
            if i != j:
                gap = np.linalg.norm(measured[i, j]) - np.linalg.norm(true[i, j])
                assert gap == pytest.approx(errors[i], abs=1e-12)
    np.testing.assert_allclose(info["confidence"], 1.0 / np.array([0.01, 0.01, 0.2, 0.1, 0.01]))


def test_random_measurement_error_has_the_stated_magnitude():
    env = gym.make("MultiRobotSwap-v0", error_direction="random")
    _, info = env.reset(seed=0)
    true = info["positions"][:, None, :] - info["positions"][None, :, :]
    error = np.linalg.norm(info["relative_measurements"] - true, axis=2)
    np.fill_diagonal(error, 0.0)
    expected = np.repeat(info["measurement_errors"][:, None], 5, axis=1)
    np.fill_diagonal(expected, 0.0)
    np.testing.assert_allclose(error, expected, atol=1e-12)


def test_spec_values_default_to_its_state():
    spec = SafetySpec(barriers=(AffineBarrier("x <= 1", c=np.array([-1.0]), d=1.0),), state=np.array([0.5]))
    np.testing.assert_array_equal(spec.values(), [0.5])
