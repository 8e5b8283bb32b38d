"""BarrierCost: the barrier term of (2.10) in the reward."""

import gymnasium as gym
import numpy as np
import pytest

from shields import BarrierCost, barrier_cost


def test_formula_and_cap():
    h = np.array([0.5, 1e-30, 0.0, -1.0])
    values = barrier_cost(h, 2.0, cap=50.0)
    assert values[0] == pytest.approx(-np.log(1.0 / 2.0))
    assert values[1] == 50.0 and values[2] == 50.0 and values[3] == 50.0
    assert np.all(np.diff(barrier_cost(np.linspace(0.01, 1, 50), 0.95)) < 0)  # decreasing in h


def test_reward_is_reduced_by_dt_times_the_barrier_sum():
    plain = gym.make("LaneKeeping-v0")
    shaped = BarrierCost(gym.make("LaneKeeping-v0"), gamma=(0.95, 2.0))
    plain.reset(seed=0)
    shaped.reset(seed=0)
    action = np.zeros(1, dtype=np.float32)
    _, r_plain, _, _, info = plain.step(action)
    _, r_shaped, _, _, info_shaped = shaped.step(action)
    expected = 0.05 * np.sum(barrier_cost(info["h"], np.array([0.95, 2.0])))
    assert r_shaped == pytest.approx(r_plain - expected)
    assert info_shaped["barrier_cost"] == pytest.approx(expected)


def test_bad_gamma_raises():
    with pytest.raises(ValueError, match="gamma"):
        BarrierCost(gym.make("LaneKeeping-v0"), gamma=0.0)
