"""The PettingZoo shields on ``multi_robot_swap_v0``: API, safety beside the bare env, per-robot reports and penalties,
and the parameter-shared SB3 adapter."""

import gymnasium as gym
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import safe_envs  # noqa: F401
from safe_envs.pettingzoo import multi_robot_swap_v0
from safe_envs.pettingzoo.shared_policy import SharedPolicyVecEnv
from shields import CBFShield, InfoGapCBFShield
from shields.integrations.pettingzoo import CBFParallelShield, InfoGapParallelShield, ParallelShield

SHIELDS = {
    "info-gap (worst-case)": lambda env: InfoGapParallelShield(env, allocation="worst-case"),
    "centralized CBF": CBFParallelShield,
}


def run(env, policy, seed):
    """One episode; returns (violating steps, min h over every robot, steps)."""
    observations, _ = env.reset(seed=seed)
    violations, worst, steps = 0, np.inf, 0
    while env.agents:
        observations, _, _, _, infos = env.step({a: policy(observations[a]) for a in env.agents})
        violations += any(info["violation"] for info in infos.values())
        worst = min(worst, min(float(info["h"].min()) for info in infos.values()))
        steps += 1
    return violations, worst, steps


def straight_to_goal(observation):
    """Full speed at the goal: every robot crosses the centre at once."""
    return np.clip(5 * (observation[-2:] - observation[:2]), -1, 1).astype(np.float32)


def uniform(seed):
    rng = np.random.default_rng(seed)
    return lambda observation: rng.uniform(-1, 1, 2).astype(np.float32)


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("name", SHIELDS)
def test_shielded_env_passes_pettingzoo_api_test(name):
    parallel_api_test(SHIELDS[name](multi_robot_swap_v0.parallel_env()), num_cycles=400)


@pytest.mark.parametrize("name", SHIELDS)
def test_shields_keep_every_pair_apart_where_the_bare_robots_collide(name):
    """Straight-to-goal robots (and, from closer starts, uniform ones) over 3 seeds, random and harmful
    measurement errors (§5.4's): the bare swap violates, the shielded one never does."""
    results = {}
    for shielded in (False, True):
        counts = []
        for seed in range(3):
            for direction in ("harmful", "random"):
                make = lambda: multi_robot_swap_v0.parallel_env(error_direction=direction, max_episode_steps=200)  # noqa: E731
                env = SHIELDS[name](make()) if shielded else make()
                counts.append(run(env, straight_to_goal, seed)[0])
                crowded = multi_robot_swap_v0.parallel_env(error_direction=direction, radius=0.6, max_episode_steps=100)
                counts.append(run(SHIELDS[name](crowded) if shielded else crowded, uniform(seed), seed)[0])
        results[shielded] = counts
    assert sum(results[False]) > 0, results  # the battery bites
    assert sum(results[True]) == 0, results


def test_info_gap_split_dips_at_most_its_steady_bound_under_harmful_errors():
    """The thesis' info-gap allocation certifies nothing at active rows: under §5.4's harmful errors the robots
    settle just inside D_s (shields.filters.infogap.steady_dip), as the Gymnasium shield does. Measured, not hidden."""
    from shields.filters.infogap import steady_dip

    env = InfoGapParallelShield(multi_robot_swap_v0.parallel_env())
    violations, worst, _ = run(env, straight_to_goal, seed=0)
    bound = steady_dip(1.0, 0.05, (0.01, 0.01, 0.2, 0.1, 0.01))
    assert violations > 0 and -bound - 1e-6 <= worst < 0, (violations, worst, bound)


@pytest.mark.parametrize("parallel, joint", [(InfoGapParallelShield, InfoGapCBFShield), (CBFParallelShield, CBFShield)])
def test_each_robot_gets_the_joint_shields_action_and_its_share_of_the_penalty(parallel, joint):
    """The same seed and nominal actions through the PettingZoo shield and the Gymnasium shield: the same
    executed velocities; each robot's penalty is k ||u_safe_i - u_nom_i||^2, and the robots' rewards sum to the
    joint shield's penalized reward."""
    k = 3.0
    env = parallel(multi_robot_swap_v0.parallel_env(), intervention_penalty=k)
    reference = joint(gym.make("MultiRobotSwap-v0"), intervention_penalty=k)
    observations, infos = env.reset(seed=1)
    reference.reset(seed=1)
    assert all("shield" not in info for info in infos.values())
    rng = np.random.default_rng(1)
    interventions = 0
    for _ in range(150):  # towards the goal with noise: the robots meet in the centre
        actions = {a: np.clip(straight_to_goal(observations[a]) + rng.uniform(-0.5, 0.5, 2), -1, 1).astype(np.float32)
                   for a in env.agents}
        observations, rewards, _, _, infos = env.step(actions)
        _, reward, _, _, info = reference.step(np.concatenate([actions[f"robot_{i}"] for i in range(5)]))
        for i in range(5):
            report = infos[f"robot_{i}"]["shield"]
            np.testing.assert_array_equal(report["u_safe"], info["shield"]["u_safe"][2 * i: 2 * i + 2])
            own = info["agent_rewards"][i] - k * report["correction"] ** 2
            assert rewards[f"robot_{i}"] == pytest.approx(own, rel=1e-12)
            interventions += report["intervened"]
            assert report["feasible"] == info["shield"]["feasible"]
        assert sum(rewards.values()) == pytest.approx(reward, rel=1e-9)
    assert interventions > 0


def test_shield_construction_errors_are_named():
    env = multi_robot_swap_v0.parallel_env()
    with pytest.raises(ValueError, match="intervention_penalty must be >= 0"):
        InfoGapParallelShield(env, intervention_penalty=-1.0)
    shielded = InfoGapParallelShield(env)
    with pytest.raises(TypeError, match="shield"):
        CBFParallelShield(shielded)  # a second shield on the same joint env
    with pytest.raises(TypeError, match="needs a MultiRobotSwapParallelEnv"):
        ParallelShield(NotTheSwap(), CBFShield)


class NotTheSwap:
    """Any other PettingZoo-like env."""

    @property
    def unwrapped(self):
        return self


def test_shared_policy_vec_env_autoresets_with_terminal_observations_and_trains_ppo():
    from stable_baselines3 import PPO

    venv = SharedPolicyVecEnv(InfoGapParallelShield(multi_robot_swap_v0.parallel_env(n_agents=3,
                                                                                       max_episode_steps=20)))
    venv.seed(5)
    first = venv.reset()
    assert first.shape == (3, 9)
    for step in range(20):
        obs, rewards, dones, infos = venv.step(np.zeros((3, 2), dtype=np.float32))
        assert dones.all() == (step == 19) and dones.any() == dones.all()
    assert all(info["TimeLimit.truncated"] for info in infos)
    np.testing.assert_array_equal(obs, first)  # reset to the start circle
    assert all(info["terminal_observation"].shape == (9,) and "shield" in info for info in infos)
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=48, n_epochs=1, seed=0, device="cpu")
    model.learn(96)
    assert model.num_timesteps >= 96


@pytest.mark.parametrize("name", SHIELDS)
def test_shielded_env_is_deterministic_given_its_seed(name):
    """PettingZoo's seed test, less the solver's wall time (info["shield"]["solve_time_s"], which differs run to
    run): the same seed and actions give the same observations, rewards and reports; another seed differs."""

    def episode(seed):
        env = SHIELDS[name](multi_robot_swap_v0.parallel_env(error_direction="random", max_episode_steps=60))
        observations, _ = env.reset(seed=seed)
        rng = np.random.default_rng(0)
        trace = []
        while env.agents:
            actions = {a: np.clip(straight_to_goal(observations[a]) + rng.uniform(-0.3, 0.3, 2), -1, 1)
                       .astype(np.float32) for a in env.agents}
            observations, rewards, _, _, infos = env.step(actions)
            reports = [{k: v for k, v in info["shield"].items() if k != "solve_time_s"} for info in infos.values()]
            trace.append((np.concatenate(list(observations.values())), list(rewards.values()), reports))
        return trace

    first, again, other = episode(7), episode(7), episode(8)
    for (obs_a, rew_a, rep_a), (obs_b, rew_b, rep_b) in zip(first, again):
        np.testing.assert_array_equal(obs_a, obs_b)
        assert rew_a == rew_b
        for a, b in zip(rep_a, rep_b):
            assert a.keys() == b.keys()
            for key in a:
                np.testing.assert_array_equal(a[key], b[key])
    assert len(first) == len(again) == 60
    assert not all(np.array_equal(a[0], b[0]) for a, b in zip(first, other))
