"""No quiet NaN: a state that becomes NaN is a violation and ends the episode (or the env raises, naming it)."""

import gymnasium as gym
import numpy as np
import pytest

import safe_envs


def poison(env_id, base):
    """Make the env's own state NaN, as a diverging integrator or a bad reset would."""
    if env_id == "SafePendulum-v0":
        base.state = np.array([np.nan, 0.0])
    elif env_id == "MultiRobotSwap-v0":
        base._p = np.full_like(base._p, np.nan)
    else:
        base._x = np.full_like(base._x, np.nan)


@pytest.mark.parametrize("env_id", [e for e in safe_envs.ENVIRONMENTS if e != "HighwayIntersection-v0"])
def test_a_nan_state_is_a_violation_that_ends_the_episode_or_raises(env_id):
    """(The highway's state is highway-env's vehicles, which its own simulator steps.)"""
    env = gym.make(env_id)
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape, dtype=env.action_space.dtype)
    info = env.step(zero)[4]
    assert not info["diverged"] and np.all(np.isfinite(info["h"]) | np.isposinf(info["h"]))  # as before the fault
    env.reset(seed=0)
    poison(env_id, env.unwrapped)
    try:
        _, _, _, truncated, info = env.step(zero)
    except ValueError as error:  # a barrier that cannot be evaluated says so
        assert "not finite" in str(error)
        return
    assert info["violation"] and info["diverged"] and truncated and info["cost"] == 1.0


@pytest.mark.parametrize("env_id", sorted(safe_envs.VECTOR_ENTRY_POINTS))
def test_the_vector_envs_flag_the_nan_sub_env_alone(env_id):
    envs = gym.make_vec(env_id, 3, vectorization_mode="vector_entry_point")
    envs.reset(seed=0)
    envs.unwrapped.states[1] = np.nan
    _, _, _, truncated, info = envs.step(np.zeros((3, *envs.single_action_space.shape), dtype=np.float32))
    assert info["violation"].tolist() == info["diverged"].tolist() == truncated.tolist() == [False, True, False]
