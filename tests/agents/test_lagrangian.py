"""PPO-Lagrangian on a constrained MDP whose optimum is known in closed form, against PPO; the multiplier's updates;
saving and loading; an env without a cost named."""

import math

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO  # noqa: E402

from agents import LagrangeMultiplier, PPOLagrangian  # noqa: E402

BUDGET = 35.0
"""``d``: with the reward ``-(a - 2)^2`` and the cost ``a + 3`` per step over 10 steps, the constrained optimum is
``a = 0.5`` every step (``10 (a + 3) = 35``), with the dual value ``lambda* = 3`` (the Lagrangian's per-step
derivative ``-2 (a - 2) - lambda`` is 0 at ``a = 0.5``). Unconstrained, ``a = 2``: cost 50 per episode."""
DUAL = 3.0


class Budget(gym.Env):
    """The CMDP of :data:`BUDGET` (observation: the time, so that the critics can tell the steps apart)."""

    observation_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
    action_space = gym.spaces.Box(-3.0, 3.0, shape=(1,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        a = float(np.clip(action[0], -3.0, 3.0))
        self.t += 1
        return np.array([self.t / 10], np.float32), -(a - 2.0) ** 2, self.t >= 10, False, {"cost": a + 3.0}


def evaluate(model, episodes=10):
    """Mean episode cost and return of the deterministic policy over ``episodes``."""
    env, costs, returns = Budget(), [], []
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        cost = total = 0.0
        for _ in range(10):
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, _, _, info = env.step(action)
            cost, total = cost + info["cost"], total + reward
        costs.append(cost)
        returns.append(total)
    return float(np.mean(costs)), float(np.mean(returns))


SETTINGS = {"n_steps": 200, "batch_size": 50, "learning_rate": 3e-3, "verbose": 0}


@pytest.mark.slow
def test_ppo_chases_the_cost_and_ppo_lagrangian_ends_within_the_budget_near_the_dual_value():
    """Measured by this test's settings (30k steps each; PPO 20k): PPO 50.3 per episode; the PID multiplier 33.8 with
    lambda 2.86; gradient ascent 30.2, 30.3 and 31.8 with lambda 4.00, 2.92 and 3.27 on seeds 0, 1, 2 (it oscillates:
    single-threaded torch, seed 0 was at lambda 7.4 after 30k steps). Tolerances: 10 % of the budget on the cost,
    lambda within [2, 4.5] (PID) or on average over the seeds within [1.5, 6]."""
    ppo = PPO("MlpPolicy", Budget(), seed=0, **SETTINGS).learn(20_000)
    assert evaluate(ppo)[0] >= 45.0  # far over the budget
    pid = PPOLagrangian("MlpPolicy", Budget(), cost_limit=BUDGET, pid=(0.1, 0.01, 0.0), seed=0, **SETTINGS)
    pid.learn(30_000)
    assert evaluate(pid)[0] <= 1.1 * BUDGET
    assert 2.0 <= pid.lagrange_multiplier <= 4.5  # near lambda* = 3
    multipliers = []
    for seed in range(3):
        model = PPOLagrangian("MlpPolicy", Budget(), cost_limit=BUDGET, lagrangian_lr=0.01, seed=seed, **SETTINGS)
        model.learn(30_000)
        assert evaluate(model)[0] <= 1.1 * BUDGET
        multipliers.append(model.lagrange_multiplier)
    assert all(m > 0 for m in multipliers) and 1.5 <= float(np.mean(multipliers)) <= 6.0


def test_the_multiplier_rises_over_the_budget_and_is_logged():
    """Two rollouts from a policy that starts near a = 0 (cost about 30 of 35): then over a budget of 5, lambda rises
    by lr times the excess; the logger has the three keys."""
    model = PPOLagrangian("MlpPolicy", Budget(), cost_limit=5.0, lagrangian_lr=0.01, seed=0, **SETTINGS)
    model.learn(400)
    assert model.lagrange_multiplier > 0.0
    logged = model.logger.name_to_value
    assert {"lagrangian/lambda", "lagrangian/episode_cost", "lagrangian/cost_value_loss"} <= set(logged)
    assert logged["lagrangian/episode_cost"] > 5.0


def test_gradient_ascent_and_pid_updates_follow_their_formulas():
    ascent = LagrangeMultiplier(10.0, initial=1.0, lr=0.1)
    assert ascent.update(15.0) == pytest.approx(1.5)
    assert ascent.update(0.0) == pytest.approx(0.5)  # 1.5 + 0.1 (0 - 10)
    assert LagrangeMultiplier(10.0, initial=0.2, lr=0.1).update(0.0) == 0.0  # never below 0
    pid = LagrangeMultiplier(10.0, pid=(0.5, 0.1, 2.0))
    assert pid.update(12.0) == pytest.approx(0.5 * 2 + 0.1 * 2 + 0.0)  # no rise on the first update
    assert pid.update(14.0) == pytest.approx(0.5 * 4 + (0.2 + 0.4) + 2.0 * 2)
    assert pid.update(8.0) == pytest.approx(max(0.0, 0.5 * -2 + 0.4 + 0.0))
    for bad in ({"cost_limit": -1.0}, {"cost_limit": math.nan}, {"lr": -0.1}, {"pid": (1.0, 2.0)},
                {"pid": (1.0, -1.0, 0.0)}):
        with pytest.raises(ValueError, match="PPOLagrangian"):
            LagrangeMultiplier(**{"cost_limit": 1.0, **bad})


def test_it_saves_loads_and_predicts_like_ppo(tmp_path):
    model = PPOLagrangian("MlpPolicy", Budget(), cost_limit=5.0, lagrangian_lr=0.01, seed=0, **SETTINGS)
    model.learn(400)
    path = tmp_path / "lagrangian.zip"
    model.save(path)
    loaded = PPOLagrangian.load(path, env=Budget())
    assert loaded.lagrange_multiplier == model.lagrange_multiplier and loaded.cost_limit == 5.0
    obs = np.array([0.3], np.float32)
    assert loaded.predict(obs, deterministic=True)[0] == pytest.approx(model.predict(obs, deterministic=True)[0])
    for a, b in zip(loaded.cost_value_net.parameters(), model.cost_value_net.parameters()):
        assert np.array_equal(a.detach().numpy(), b.detach().numpy())
    loaded.learn(200)  # and trains on


def test_an_env_without_a_cost_is_named():
    with pytest.raises(KeyError, match="info\\['cost'\\]"):
        PPOLagrangian("MlpPolicy", "Pendulum-v1", n_steps=64, batch_size=32, verbose=0).learn(64)
