"""Shared fixtures and helpers for the test suite."""

import gymnasium as gym
import numpy as np
import pytest

import safe_envs

ENV_IDS = tuple(safe_envs.ENVIRONMENTS)


@pytest.fixture(params=ENV_IDS)
def env_id(request):
    return request.param


def rollout(env, policy, seed, steps=None):
    """Run one episode; return (observations, rewards, actions, infos)."""
    obs, info = env.reset(seed=seed)
    observations, rewards, actions, infos = [obs], [], [], [info]
    for _ in range(steps or 10**6):
        action = policy(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        rewards.append(reward)
        actions.append(np.asarray(action))
        infos.append(info)
        if terminated or truncated:
            break
    return np.array(observations), np.array(rewards), np.array(actions), infos


def make(env_id, **kwargs):
    return gym.make(env_id, **kwargs)
