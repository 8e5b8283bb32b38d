"""HighwayIntersection-v0 (highway-env): the unchanged L-ZCBF shield gives zero crashes where agents crash."""

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from shields import LZCBFShield

pytest.importorskip("highway_env")


def episode(shield: bool, policy: str, seed: int):
    env = gym.make("HighwayIntersection-v0")
    env = LZCBFShield(env) if shield else env
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    crashed = False
    while True:
        action = rng.uniform(-5, 5, 1) if policy == "random" else np.array([5.0])
        obs, _, terminated, truncated, info = env.step(action.astype(np.float32))
        crashed |= info["crashed"]
        if terminated or truncated:
            return crashed, info


@pytest.mark.parametrize("policy, bare_crashes", [("random", 3), ("full-throttle", 2)])
def test_lzcbf_gives_zero_crashes_where_the_agent_crashes(policy, bare_crashes):
    """5 seeded episodes each (the 20-episode count is `benchmarks/run.py --only highway`)."""
    seeds = range(5)
    bare = [episode(False, policy, s)[0] for s in seeds]
    shielded = [episode(True, policy, s)[0] for s in seeds]
    assert sum(bare) == bare_crashes  # measured: 3 of 5 (random), 2 of 5 (full throttle)
    assert sum(shielded) == 0


def test_route_coordinates_and_info():
    env = gym.make("HighwayIntersection-v0")
    obs, info = env.reset(seed=0)
    base = env.unwrapped
    assert obs.shape == (22,) and obs.dtype == np.float32
    assert {"crashed", "arrived", "h", "cost", "violation"} <= set(info)
    s0 = base.safety.state[0]
    for _ in range(5):
        obs, reward, _, _, info = env.step(np.array([2.0], dtype=np.float32))
    assert base.safety.state[0] > s0 and reward > 0  # forward progress is rewarded
    assert all(agent.ahead and np.isfinite(agent.z) for agent in base.safety.agents)
    speeds = []
    for _ in range(15):
        env.step(np.array([-5.0], dtype=np.float32))
        speeds.append(base.safety.state[1])
    assert min(speeds) >= 0.0  # braking stops the ego; it never reverses


def test_bad_parameters_are_named():
    with pytest.raises(ValueError, match="destination"):
        gym.make("HighwayIntersection-v0", destination="o7")
    with pytest.raises(ValueError, match="multiple of policy_frequency"):
        gym.make("HighwayIntersection-v0", policy_frequency=4)
