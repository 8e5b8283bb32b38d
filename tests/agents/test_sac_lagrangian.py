"""SAC-Lagrangian on the constrained MDP of ``test_lagrangian`` (known optimum ``a = 0.5``, ``lambda* = 3``), against
SAC; the per-step budget, the multiplier's direction, saving and loading, and bad input named."""

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import torch  # noqa: E402
from stable_baselines3 import SAC  # noqa: E402

import safe_envs  # noqa: E402,F401
from agents import SACLagrangian  # noqa: E402
from tests.agents.test_lagrangian import BUDGET, DUAL, Budget, evaluate  # noqa: E402

SETTINGS = {"learning_starts": 200, "verbose": 0}


@pytest.fixture
def one_thread():
    """One torch thread: the slow tier runs two tests at once on two cores, and SAC's many small updates slow down
    several-fold when their threads contend."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.slow
def test_sac_chases_the_cost_and_sac_lagrangian_ends_within_the_budget_near_the_dual_value(one_thread):
    """Measured by these settings: SAC after 2,000 steps spends 49.9 per episode (the unconstrained a = 2).
    SAC-Lagrangian (lagrangian_lr 3e-3) after 3,000 steps: seed 0 at 34.8 with lambda 2.97 (35.2 and 3.04 after
    8,000), seed 1 at 35.3 with 3.03, seed 2 at 34.9 with 3.04. Tolerances: the cost within [0.8, 1.1] of the budget,
    lambda within 1.5 of lambda* = 3."""
    sac = SAC("MlpPolicy", Budget(), seed=0, **SETTINGS).learn(2_000)
    assert evaluate(sac)[0] >= 45.0  # far over the budget
    model = SACLagrangian("MlpPolicy", Budget(), cost_limit=BUDGET, episode_length=10, lagrangian_lr=3e-3, seed=0,
                          **SETTINGS)
    model.learn(3_000)
    cost, _ = evaluate(model)
    assert cost <= 1.1 * BUDGET
    assert cost >= 0.8 * BUDGET  # not bought by giving up the reward: near the constrained optimum
    assert abs(model.lagrange_multiplier - DUAL) <= 1.5


def test_the_per_step_budget_comes_from_the_episode_length():
    model = SACLagrangian("MlpPolicy", gym.make("LinearExploration-v0"), cost_limit=5.0, seed=0)
    assert model.episode_length == 200 and model.per_step_budget == pytest.approx(5.0 / 200)
    assert SACLagrangian("MlpPolicy", Budget(), cost_limit=35.0, episode_length=10).per_step_budget == 3.5
    with pytest.raises(ValueError, match="episode_length"):
        SACLagrangian("MlpPolicy", Budget(), cost_limit=35.0)  # no spec: T must be given
    for bad in ({"cost_limit": -1.0}, {"initial_lambda": 0.0}, {"lagrangian_lr": float("nan")},
                {"replay_buffer_class": object}):
        with pytest.raises(ValueError, match="SACLagrangian"):
            SACLagrangian("MlpPolicy", Budget(), episode_length=10, **bad)


@pytest.mark.slow  # 8 s under load; the default tier keeps the budget, save/load and missing-cost tests
def test_the_multiplier_rises_over_the_budget_and_falls_under_it(one_thread):
    """A budget of 5 per episode, where the untrained policy spends about 30: lambda rises. A budget of 100, far
    above anything it can spend (at most 60): lambda falls. The three keys are logged."""
    quick = {"learning_starts": 50, "batch_size": 64, "verbose": 0}
    over = SACLagrangian("MlpPolicy", Budget(), cost_limit=5.0, episode_length=10, lagrangian_lr=3e-3, seed=0, **quick)
    over.learn(200)
    assert over.lagrange_multiplier > 1.0
    logged = over.logger.name_to_value
    assert {"lagrangian/lambda", "lagrangian/episode_cost", "lagrangian/cost_value_loss"} <= set(logged)
    under = SACLagrangian("MlpPolicy", Budget(), cost_limit=100.0, episode_length=10, lagrangian_lr=3e-3, seed=0,
                          **quick)
    under.learn(200)
    assert under.lagrange_multiplier < 1.0


def test_it_saves_loads_and_predicts_like_sac(tmp_path, one_thread):
    model = SACLagrangian("MlpPolicy", Budget(), cost_limit=5.0, episode_length=10, seed=0, **SETTINGS)
    model.learn(300)
    path = tmp_path / "sac_lagrangian.zip"
    model.save(path)
    loaded = SACLagrangian.load(path)  # no env: the episode length comes with the model
    assert loaded.lagrange_multiplier == pytest.approx(model.lagrange_multiplier)
    assert loaded.per_step_budget == model.per_step_budget == 0.5
    obs = np.array([0.3], np.float32)
    assert loaded.predict(obs, deterministic=True)[0] == pytest.approx(model.predict(obs, deterministic=True)[0])
    for a, b in zip(loaded.cost_critic.parameters(), model.cost_critic.parameters()):
        assert np.array_equal(a.detach().numpy(), b.detach().numpy())
    loaded.set_env(Budget())
    loaded.learn(100)  # and trains on


def test_an_env_without_a_cost_is_named():
    with pytest.raises(KeyError, match="info\\['cost'\\]"):
        SACLagrangian("MlpPolicy", "Pendulum-v1", learning_starts=10, verbose=0).learn(20)
