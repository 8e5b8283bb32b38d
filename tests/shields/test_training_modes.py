"""shields.integrations.training_modes: the executed action lands in SB3's buffers where the shield intervened, and only
there."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import A2C, DDPG, PPO, SAC, TD3

import safe_envs  # noqa: F401
from shields import CBFShield
from shields.integrations.training_modes import ExecutedActionCallback


class StepLog(gym.Wrapper):
    """Outside the shield: what the agent proposed, what was executed, whether the shield intervened."""

    def __init__(self, env):
        super().__init__(env)
        self.proposed, self.executed, self.intervened = [], [], []

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.proposed.append(np.asarray(info["shield"]["u_nominal"], dtype=np.float64).copy())
        self.executed.append(np.asarray(info["executed_action"], dtype=np.float64).copy())
        self.intervened.append(bool(info["shield"]["intervened"]))
        return obs, reward, terminated, truncated, info


def shielded_lane():
    return StepLog(CBFShield(gym.make("LaneKeeping-v0")))


@pytest.mark.parametrize("algo", [SAC, TD3, DDPG])
def test_off_policy_replay_buffer_holds_the_executed_action_where_the_shield_intervened(algo):
    env = shielded_lane()
    model = algo("MlpPolicy", env, learning_starts=300, buffer_size=1000, seed=0, device="cpu")
    callback = ExecutedActionCallback()
    model.learn(300, callback=callback)
    stored = model.replay_buffer.actions[:300, 0]
    scale = model.policy.scale_action
    intervened = np.array(env.intervened)
    assert intervened.sum() > 20 and callback.replaced == intervened.sum()
    np.testing.assert_allclose(stored[intervened], scale(np.array(env.executed))[intervened], atol=1e-6)
    np.testing.assert_allclose(stored[~intervened], scale(np.array(env.proposed))[~intervened], atol=1e-6)
    # the proposed mode (no callback) keeps the proposals: the two differ exactly where the shield acted
    assert not np.allclose(scale(np.array(env.proposed))[intervened], stored[intervened], atol=1e-3)


@pytest.mark.parametrize("algo", [PPO, A2C])
def test_on_policy_rollout_holds_the_executed_action_and_its_log_probability(algo):
    env = shielded_lane()
    n_steps = 256
    model = algo("MlpPolicy", env, n_steps=n_steps, learning_rate=0.0, seed=0, device="cpu")  # frozen policy
    callback = ExecutedActionCallback()
    model.learn(n_steps, callback=callback)
    buffer = model.rollout_buffer  # flattened by the training pass: (n_steps * n_envs, ...)
    actions = buffer.actions
    intervened = np.array(env.intervened)
    assert intervened.sum() > 20 and callback.replaced == intervened.sum()
    np.testing.assert_allclose(actions[intervened], np.array(env.executed)[intervened], atol=1e-6)
    with torch.no_grad():
        _, log_prob, _ = model.policy.evaluate_actions(torch.as_tensor(buffer.observations),
                                                       torch.as_tensor(actions))
    np.testing.assert_allclose(buffer.log_probs.reshape(-1), log_prob.numpy(), rtol=1e-5, atol=1e-5)
    # where the shield did not act, the proposal stays, unclipped (SB3's own choice): clipped, it is what the agent
    # proposed
    space = env.action_space
    clipped = np.clip(actions[~intervened], space.low, space.high)
    np.testing.assert_allclose(clipped, np.array(env.proposed)[~intervened], atol=1e-6)


def test_executed_mode_without_a_shield_is_an_error():
    model = SAC("MlpPolicy", gym.make("LaneKeeping-v0"), learning_starts=0, seed=0, device="cpu")
    with pytest.raises(RuntimeError, match="put a shield"):
        model.learn(8, callback=ExecutedActionCallback())


def test_the_batched_sb3_shield_reports_the_executed_action_the_callback_stores():
    """VecCBFShield (one batched QP for every sub-env): SAC's replay buffer holds its executed actions where it
    intervened, sub-env by sub-env."""
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv

    from shields import VecCBFShield

    venv = VecCBFShield(DummyVecEnv([lambda: gym.make("LaneKeeping-v0")] * 2))
    model = SAC("MlpPolicy", venv, learning_starts=200, buffer_size=1000, seed=0, device="cpu")
    log = []

    class Record(BaseCallback):  # runs after the executed-action callback
        def _on_step(self):
            log.append([(bool(i["shield"]["intervened"]), np.asarray(i["executed_action"]).copy())
                        for i in self.locals["infos"]])
            return True

    callback = ExecutedActionCallback()
    model.learn(200, callback=[callback, Record()])
    stored = model.replay_buffer.actions[:100]  # (steps, n_envs, 1)
    intervened = np.array([[flag for flag, _ in step] for step in log])
    executed = np.array([[action for _, action in step] for step in log])
    assert intervened.sum() > 10 and callback.replaced == intervened.sum()
    np.testing.assert_allclose(stored[intervened], model.policy.scale_action(executed[intervened]), atol=1e-6)
