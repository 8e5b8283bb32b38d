"""Safety-Gymnasium's six-tuple, both ways (safe_envs.compat)."""

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from safe_envs.compat import FromSafetyGymnasium, SafetyGymnasiumAdapter
from shields import CBFShield


class SixTuple(gym.Env):
    """An env in Safety-Gymnasium's convention: cost 1 whenever the action is above 0.5."""

    observation_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
    action_space = gym.spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        return np.zeros(1, np.float32), float(action[0]), float(action[0] > 0.5), False, False, {"level": 1}


@pytest.mark.parametrize("env_id", ["LinearExploration-v0", "LaneKeeping-v0", "UrbanCrossing-v0"])
def test_our_envs_step_as_safety_gymnasium_and_back_bit_for_bit(env_id):
    """The six-tuple's cost is info['cost'] at every step (violations included, under a push to the bound), and
    the round trip gives back the five-tuple exactly."""
    adapted, plain = SafetyGymnasiumAdapter(gym.make(env_id)), gym.make(env_id)
    round_trip = FromSafetyGymnasium(SafetyGymnasiumAdapter(gym.make(env_id)))
    for env in (adapted, plain, round_trip):
        env.reset(seed=3)
    costs = 0.0
    for _ in range(60):
        action = adapted.action_space.high.astype(np.float32)
        obs, reward, cost, terminated, truncated, info = adapted.step(action)
        expected = plain.step(action)
        back = round_trip.step(action)
        assert isinstance(cost, float) and cost == info["cost"] == expected[4]["cost"]
        np.testing.assert_array_equal(obs, expected[0])
        assert (reward, terminated, truncated) == tuple(expected[1:4]) == tuple(back[1:4])
        assert back[4]["cost"] == cost
        costs += cost
        if terminated or truncated:
            break
    assert costs > 0  # the push violates: the cost is not always 0


def test_a_shielded_env_keeps_its_report_and_a_safety_gymnasium_env_reaches_our_shield_tools():
    shielded = SafetyGymnasiumAdapter(CBFShield(gym.make("LinearExploration-v0")))
    shielded.reset(seed=0)
    *_, cost, _, _, info = shielded.step(np.full(1, 5.0, dtype=np.float32))
    assert cost == 0.0 and "shield" in info
    env = FromSafetyGymnasium(SixTuple())
    env.reset(seed=0)
    assert env.step(np.array([0.9], np.float32))[4] == {"level": 1, "cost": 1.0}
    assert env.step(np.array([0.1], np.float32))[4]["cost"] == 0.0


def test_wrong_conventions_are_named():
    five = FromSafetyGymnasium(gym.make("LinearExploration-v0"))
    five.reset(seed=0)
    with pytest.raises(TypeError, match="six-tuple"):
        five.step(np.zeros(1, np.float32))

    class NoCost(gym.Wrapper):
        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            return obs, reward, terminated, truncated, {}

    env = SafetyGymnasiumAdapter(NoCost(gym.make("LinearExploration-v0")))
    env.reset(seed=0)
    with pytest.raises(KeyError, match="no info\\['cost'\\]"):
        env.step(np.zeros(1, np.float32))
