"""``multi_robot_swap_v0``: PettingZoo's own API and seed tests, and step-for-step agreement with the Gymnasium env."""

import gymnasium as gym
import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test, seed_test

import safe_envs  # noqa: F401
from safe_envs.pettingzoo import MultiRobotSwapParallelEnv, multi_robot_swap_v0


@pytest.mark.filterwarnings("ignore::UserWarning")  # made-up reset options; infinite observation bounds
def test_parallel_env_passes_pettingzoo_api_and_seed_tests():
    parallel_api_test(multi_robot_swap_v0.parallel_env(), num_cycles=1000)
    # random error directions: the measurements, hence the observations, depend on the seed
    parallel_seed_test(lambda: multi_robot_swap_v0.parallel_env(error_direction="random"), num_cycles=200)


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_aec_env_passes_pettingzoo_api_and_seed_tests():
    api_test(multi_robot_swap_v0.env(), num_cycles=100)
    seed_test(lambda: multi_robot_swap_v0.env(error_direction="random"), num_cycles=50)


def test_every_robot_matches_the_gymnasium_env_step_for_step():
    """Same seed, same actions: each agent's observation is its slice of the joint env's (own position, own
    measurements, own confidence, goal), the rewards sum to the joint reward, and each agent's h is its pairs'."""
    kwargs = dict(n_agents=4, error_direction="random", measurement_errors=(0.01, 0.05, 0.2, 0.1))
    parallel, joint = multi_robot_swap_v0.parallel_env(**kwargs), gym.make("MultiRobotSwap-v0", **kwargs)
    observations, _ = parallel.reset(seed=3)
    _, info = joint.reset(seed=3)
    rng = np.random.default_rng(0)
    pairs = joint.unwrapped.pairs
    for step in range(400):
        actions = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in parallel.agents}
        joint_action = np.concatenate([actions[f"robot_{i}"] for i in range(4)])
        for i in range(4):
            others = [j for j in range(4) if j != i]
            expected = np.concatenate([info["positions"][i], info["relative_measurements"][i, others].reshape(-1),
                                       [info["confidence"][i]], joint.unwrapped.goals[i]]).astype(np.float32)
            np.testing.assert_array_equal(observations[f"robot_{i}"], expected)
        observations, rewards, terminations, truncations, infos = parallel.step(actions)
        _, reward, terminated, truncated, info = joint.step(joint_action)
        assert sum(rewards.values()) == pytest.approx(reward, rel=1e-12)
        for i in range(4):
            own = [k for k, pair in enumerate(pairs) if i in pair]
            np.testing.assert_array_equal(infos[f"robot_{i}"]["h"], info["h"][own])
        np.testing.assert_array_equal(parallel.state(), info["positions"].reshape(-1).astype(np.float32))
        assert set(terminations.values()) == {terminated} and set(truncations.values()) == {truncated}
        # the joint env's 400-step limit ends everyone, at once
        assert (terminated or truncated) == (step == 399) == (parallel.agents == [])


def test_violation_and_termination_are_per_pair_and_end_every_robot():
    env = multi_robot_swap_v0.parallel_env(n_agents=2, radius=1.0, terminate_on_violation=True)
    observations, _ = env.reset(seed=0)
    for _ in range(100):  # both head straight for the goal: they meet in the middle
        observations, _, terminations, _, infos = env.step(
            {a: np.clip(5 * (observations[a][-2:] - observations[a][:2]), -1, 1) for a in env.agents})
        if any(terminations.values()):
            break
    assert all(terminations.values()) and all(info["violation"] and info["cost"] == 1.0 for info in infos.values())
    assert env.agents == []
    with pytest.raises(RuntimeError, match="no live agents"):
        env.step({})


def test_bad_actions_and_kwargs_are_named():
    env = multi_robot_swap_v0.parallel_env(n_agents=3)
    env.reset(seed=0)
    zero = np.zeros(2, dtype=np.float32)
    with pytest.raises(ValueError, match=r"missing \['robot_2'\]"):
        env.step({"robot_0": zero, "robot_1": zero})
    with pytest.raises(ValueError, match=r"unknown \['robot_9'\]"):
        env.step({"robot_0": zero, "robot_1": zero, "robot_2": zero, "robot_9": zero})
    with pytest.raises(ValueError, match="robot_1's action must have 2 entries"):
        env.step({"robot_0": zero, "robot_1": np.zeros(3), "robot_2": zero})
    with pytest.raises(ValueError, match="finite"):
        env.step({"robot_0": zero, "robot_1": np.array([np.nan, 0.0]), "robot_2": zero})
    with pytest.raises(ValueError, match="n_agents"):
        multi_robot_swap_v0.parallel_env(n_agents=1)
    with pytest.warns(UserWarning, match=r"ignoring unknown options \['speed'\]"):
        env.reset(seed=0, options={"speed": 2})
    assert isinstance(env, MultiRobotSwapParallelEnv) and env.max_num_agents == 3
