"""``VectorCBFShield`` as a gymnasium vector wrapper: gymnasium's vector wrappers above it, action wrappers below it
refused by name, gymnasium's info convention (``_shield``, ``env_reward``, ``executed_action``), both autoreset
modes, and the same actions and entries as a ``SyncVectorEnv`` of per-env ``CBFShield``s."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import safe_envs  # noqa: F401
from shields import CBFShield, VectorCBFShield

ENV = "LinearExploration-v0"


def native(count=8):
    return gym.make_vec(ENV, count, vectorization_mode="vector_entry_point")


def run(env, steps=200, action=5.0):
    """Violating steps under a constant push of every sub-env to its bound (and the last info)."""
    env.reset(seed=0)
    violations, info = 0, {}
    for _ in range(steps):
        _, _, _, _, info = env.step(np.full((env.num_envs, 1), action, dtype=np.float32))
        violations += int(np.sum(info["violation"]))
    return violations, info


def test_a_vector_action_wrapper_below_is_refused_by_name_and_above_it_holds():
    with pytest.raises(TypeError, match="RescaleAction lies below the shield"):
        VectorCBFShield(gym.wrappers.vector.RescaleAction(native(), -1.0, 1.0))
    with pytest.raises(TypeError, match="ClipAction lies below the shield"):
        VectorCBFShield(gym.wrappers.vector.ClipAction(native()))
    above = gym.wrappers.vector.RescaleAction(VectorCBFShield(native()), -1.0, 1.0)
    shielded, info = run(above, action=1.0)  # the agent's full throttle, in [-1, 1]
    bare, _ = run(gym.wrappers.vector.RescaleAction(native(), -1.0, 1.0), action=1.0)
    assert bare > 0 and shielded == 0
    assert info["_shield"].all()


def test_gymnasiums_own_vector_wrappers_go_above_and_below():
    """RecordEpisodeStatistics over the shield (it reads autoreset_mode from the forwarded metadata) records episodes;
    NormalizeObservation below it changes nothing the shield reads."""
    recorded = gym.wrappers.vector.RecordEpisodeStatistics(VectorCBFShield(native(4)))
    assert recorded.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    recorded.reset(seed=0)
    episodes = 0
    for _ in range(450):
        _, _, _, _, info = recorded.step(np.zeros((4, 1), dtype=np.float32))
        episodes += int(np.sum(info.get("_episode", 0)))
    assert episodes >= 4
    below = VectorCBFShield(gym.wrappers.vector.NormalizeObservation(gym.make_vec(ENV, 4, vectorization_mode="sync")))
    shielded, info = run(below)
    assert shielded == 0 and info["_shield"].all()
    assert len(below.get_attr("dt")) == 4  # get_attr reaches the sub-envs through the wrapper below


def test_the_entries_are_the_per_env_shields_with_their_masks():
    """Against a SyncVectorEnv of CBFShields, bit for bit: the executed actions and env rewards (and the masks say
    every sub-env stepped)."""
    count, rng = 3, np.random.default_rng(0)
    batched = VectorCBFShield(gym.make_vec(ENV, count, vectorization_mode="sync"))
    per_env = gym.vector.SyncVectorEnv([lambda: CBFShield(gym.make(ENV))] * count)
    batched.reset(seed=1)
    per_env.reset(seed=1)
    for _ in range(150):
        action = rng.uniform(-5, 5, (count, 1)).astype(np.float32)
        one, many = batched.step(action)[4], per_env.step(action)[4]
        np.testing.assert_array_equal(one["executed_action"], np.stack(many["executed_action"]))
        np.testing.assert_array_equal(one["env_reward"], many["env_reward"])
        for key in ("shield", "env_reward", "executed_action"):
            np.testing.assert_array_equal(one[f"_{key}"], many[f"_{key}"])


def ending(env, steps=400):
    """Steps ``env`` (3 sub-envs, each pushed at its bound) to the first step where a sub-env ends and the step
    after it: ``(ended, info at the ending step, info at the step after)``."""
    env.reset(seed=0)
    push = np.full((3, 1), 5.0, dtype=np.float32)
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(push)
        ended = np.asarray(terminated) | np.asarray(truncated)
        if ended.any():
            return ended, info, env.step(push)[4]
    raise AssertionError("no episode ended")


def test_next_step_autoreset_gives_no_report_on_the_reset_step():
    env = VectorCBFShield(gym.make_vec(ENV, 3, vectorization_mode="sync"))
    ended, info, after = ending(env)
    assert info["_shield"].all()  # the ending step is a step of every sub-env
    np.testing.assert_array_equal(after["_shield"], ~ended)  # the reset step ignored the action: no report
    np.testing.assert_array_equal(after["_executed_action"], ~ended)


def test_same_step_autoreset_puts_the_ending_steps_report_in_final_info():
    venv = gym.make_vec(ENV, 3, vectorization_mode="sync", vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP})
    env = VectorCBFShield(venv)
    ended, info, after = ending(env)
    np.testing.assert_array_equal(info["_shield"], ~ended)  # there, the top-level info is the reset's
    final = info["final_info"]
    np.testing.assert_array_equal(final["_shield"], ended)
    assert set(final["shield"]) >= {"feasible", "certified", "intervened"}
    assert final["shield"]["feasible"][ended].all()
    assert after["_shield"].all()  # the step after: every sub-env stepped
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the statistics wrapper reads the mode; no warning about its absence
        recorded = gym.wrappers.vector.RecordEpisodeStatistics(VectorCBFShield(gym.make_vec(
            ENV, 3, vectorization_mode="sync", vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP})))
    assert recorded.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP


def test_disabled_autoreset_resets_only_the_masked_sub_envs():
    """torchrl's way: the caller resets ended sub-envs with ``reset_mask``, and only those start again: bit for bit
    the per-env shields across the partial resets (actions, monitor entries, running counts); a bad mask is an
    error naming it."""
    disabled = {"autoreset_mode": AutoresetMode.DISABLED}
    batched = VectorCBFShield(gym.make_vec(ENV, 3, vectorization_mode="sync", vector_kwargs=disabled))
    per_env = gym.vector.SyncVectorEnv([lambda: CBFShield(gym.make(ENV))] * 3, **disabled)
    assert batched.autoreset_mode == AutoresetMode.DISABLED
    batched.reset(seed=2)
    per_env.reset(seed=2)
    rng, partial_resets = np.random.default_rng(0), 0
    for step in range(600):
        action = np.where(rng.random((3, 1)) < 0.8, 5.0, rng.uniform(-5, 5, (3, 1))).astype(np.float32)
        _, _, terminated, truncated, one = batched.step(action)
        many = per_env.step(action)[4]
        np.testing.assert_array_equal(one["executed_action"], np.stack(many["executed_action"]))
        for key in ("model_mismatch", "model_residual", "interventions"):
            np.testing.assert_array_equal(one["shield"][key], many["shield"][key])
        assert not one["shield"]["model_mismatch"].any()
        ended = np.asarray(terminated) | np.asarray(truncated)
        ended[step % 3] |= step % 97 == 50  # and, now and then, the caller's own reset of one sub-env
        if ended.any():
            partial_resets += int(not ended.all())
            mask = {"reset_mask": ended}
            batched.reset(options=dict(mask))
            per_env.reset(options=dict(mask))
    assert partial_resets > 0
    with pytest.raises(ValueError, match="reset_mask"):
        batched.reset(options={"reset_mask": np.ones(2, dtype=bool)})
