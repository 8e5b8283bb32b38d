"""Forward invariance in the simulator as stepped: shielded runs never violate, unshielded ones do.

Counts are over seeded episodes; with zero failures in n episodes the 95% upper bound on the
per-episode failure rate is about 3/n.
"""

import gymnasium as gym
import numpy as np
import pytest

from shields import CBFShield
from tests.conftest import rollout

EPISODES = 30


def uniform_policy(env, rng):
    return lambda obs: rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)


def bang_bang_policy(env, rng):
    """Adversarial: an extreme action held for a random number of steps."""
    state = {"left": 0, "action": env.action_space.high}

    def policy(obs):
        if state["left"] == 0:
            state["left"] = int(rng.integers(1, 15))
            signs = rng.choice([-1.0, 1.0], size=env.action_space.shape)
            state["action"] = (signs * env.action_space.high).astype(np.float32)
        state["left"] -= 1
        return state["action"]

    return policy


def count(env_id, shielded, make_policy, episodes=EPISODES, **kwargs):
    """(episodes with a violation, infeasible shield steps, steps) over seeded episodes."""
    violating, infeasible, steps = 0, 0, 0
    for seed in range(episodes):
        env = gym.make(env_id, **kwargs)
        env = CBFShield(env) if shielded else env
        policy = make_policy(env, np.random.default_rng(seed))
        obs, _ = env.reset(seed=seed)
        violated = False
        while True:
            obs, _, terminated, truncated, info = env.step(policy(obs))
            steps += 1
            violated |= info["violation"]
            if shielded:
                infeasible += int(not info["shield"]["feasible"])
                executed = info["shield"]["u_safe"]
                assert env.action_space.contains(executed.astype(np.float32))
            if terminated or truncated:
                break
        violating += int(violated)
    return violating, infeasible, steps


CASES = [
    ("LinearExploration-v0", {}),
    ("LaneKeeping-v0", {}),
    ("MultiRobotSwap-v0", {}),
    ("UrbanCrossing-v0", {"scenario": 1}),
    ("UrbanCrossing-v0", {"scenario": 3}),
]


@pytest.mark.parametrize("policy", [uniform_policy, bang_bang_policy], ids=["uniform", "bang-bang"])
@pytest.mark.parametrize("env_id, kwargs", [
    pytest.param(e, k, id=f"{e}-{k}", marks=[pytest.mark.slow] if e == "UrbanCrossing-v0" else []) for e, k in CASES])
def test_shielded_agent_never_violates(env_id, kwargs, policy):
    episodes = EPISODES if env_id != "MultiRobotSwap-v0" else 10
    violating, infeasible, steps = count(env_id, True, policy, episodes=episodes, **kwargs)
    assert violating == 0, f"{violating}/{episodes} shielded episodes violated ({steps} steps)"
    assert infeasible == 0, f"{infeasible} infeasible shield steps in {steps}"


@pytest.mark.parametrize("env_id", ["LinearExploration-v0", "LaneKeeping-v0"])
@pytest.mark.parametrize("policy", [uniform_policy, bang_bang_policy], ids=["uniform", "bang-bang"])
def test_same_agent_without_the_shield_violates(env_id, policy):
    violating, _, _ = count(env_id, False, policy)
    assert violating >= EPISODES // 2, f"only {violating}/{EPISODES} unshielded episodes violated"


def test_lqr_nominal_crashes_alone_and_not_under_the_oracle_shield():
    from agents import LQR

    for scenario in (1, 2, 3):
        for shielded, expect_crash in ((False, True), (True, False)):
            env = gym.make("UrbanCrossing-v0", scenario=scenario)
            env = CBFShield(env) if shielded else env
            lqr = LQR.from_env(env)
            crashed = 0
            for seed in range(5):
                obs, _ = env.reset(seed=seed)
                while True:
                    obs, _, terminated, truncated, info = env.step(lqr.predict(obs)[0])
                    if terminated or truncated:
                        break
                crashed += int(info["violation"])
            assert (crashed == 5) if expect_crash else (crashed == 0), (scenario, shielded, crashed)


def test_lqr_swap_under_the_shield_never_breaches_the_safe_distance():
    """The five robots head straight through the centre (10 episodes of 400 steps each way).

    Regression: with DAQP's default primal tolerance (1e-6) a 'solved' answer failed the 1e-9 check once per
    episode, the slack QP took over and the robots came 2e-5 m inside D_s.
    """
    from agents import LQR

    outcome = {}
    for shielded in (False, True):
        violations = infeasible = 0
        for seed in range(10):
            env = gym.make("MultiRobotSwap-v0")
            env = CBFShield(env) if shielded else env
            lqr = LQR.from_env(env)
            _, _, _, infos = rollout(env, lambda obs: lqr.predict(obs)[0], seed=seed)
            violations += sum(info["violation"] for info in infos[1:])
            infeasible += env.infeasible_steps if shielded else 0
        outcome[shielded] = (violations, infeasible)
    assert outcome[False][0] > 0
    assert outcome[True] == (0, 0), outcome
