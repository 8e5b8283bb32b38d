"""Action wrappers below a shield: affine ones are composed (the certified action is the executed one), others
are refused at construction. Each safety count stands beside the same wrapped env without the shield."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import ClipAction, RescaleAction, TransformAction

import safe_envs  # noqa: F401
from shields import ARCBFShield, CBFShield, InfoGapCBFShield, LZCBFShield, VectorCBFShield

EPISODES = 5


def rescaled(env_id, **kwargs):
    return RescaleAction(gym.make(env_id, **kwargs), -1.0, 1.0)


CASES = [
    ("LinearExploration-v0", {}, CBFShield),
    ("LinearExploration-v0", {}, ARCBFShield),
    ("LaneKeeping-v0", {"terminate_on_violation": False}, CBFShield),
    ("UrbanCrossing-v0", {"scenario": 1, "terminate_on_violation": False}, LZCBFShield),
]


def bang_bang_violations(env, seed):
    """Violating steps of one episode of a bang-bang agent (full scale, random sign each step)."""
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    count, infeasible = 0, 0
    for _ in range(200):
        action = np.sign(rng.uniform(-1, 1, env.action_space.shape)).astype(env.action_space.dtype)
        _, _, terminated, truncated, info = env.step(action)
        count += int(info["violation"])
        infeasible += int(not info.get("shield", {"feasible": True})["feasible"])
        if terminated or truncated:
            break
    return count, infeasible


@pytest.mark.parametrize("env_id, kwargs, shield", CASES, ids=lambda c: getattr(c, "__name__", str(c)))
def test_rescaled_actions_are_certified_as_executed(env_id, kwargs, shield):
    bare = [bang_bang_violations(rescaled(env_id, **kwargs), seed)[0] for seed in range(EPISODES)]
    shielded = [bang_bang_violations(shield(rescaled(env_id, **kwargs)), seed) for seed in range(EPISODES)]
    assert sum(bare) > 0  # the adversary breaks the unshielded env
    assert sum(v for v, _ in shielded) == 0 and sum(i for _, i in shielded) == 0, shielded


def test_the_executed_action_is_the_reported_one():
    env = CBFShield(ClipAction(RescaleAction(gym.make("LinearExploration-v0"), -1.0, 1.0)))
    env.reset(seed=0)
    base = env.unwrapped
    for action in (1.0, -1.0, 0.3, 1.0):
        x = base.safety.state.copy()
        info = env.step(np.array([action], dtype=np.float32))[4]
        u = info["shield"]["u_safe"]
        np.testing.assert_array_equal(base.safety.state, base.model.step(x, u))  # u_safe, in volts of the model
        assert np.all(np.abs(u) <= 5.0) and info["shield"]["feasible"]


def test_a_non_affine_action_wrapper_below_the_shield_is_refused():
    cubic = TransformAction(gym.make("LinearExploration-v0"), lambda a: 5.0 * a ** 3, gym.spaces.Box(-1, 1, (1,)))
    with pytest.raises(TypeError, match=r"TransformAction below the shield .* Put the shield below it"):
        CBFShield(cubic)
    with pytest.raises(TypeError, match="cannot work through action wrappers"):
        InfoGapCBFShield(RescaleAction(gym.make("MultiRobotSwap-v0"), -1.0, 1.0))


def test_batched_shields_refuse_sub_envs_that_rescale_their_actions():
    vector = gym.vector.SyncVectorEnv([lambda: rescaled("LinearExploration-v0")] * 2)
    with pytest.raises(TypeError, match="sub-env 0 changes the action below the shield"):
        VectorCBFShield(vector)


@pytest.mark.parametrize("env_id, kwargs, shield", CASES[:2] + CASES[3:],
                         ids=lambda c: getattr(c, "__name__", str(c)))
def test_sb3_trains_on_a_rescaled_env_under_each_shield_without_a_violation(env_id, kwargs, shield):
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    class Count(BaseCallback):
        violations = 0

        def _on_step(self):
            Count.violations += sum(int(info["violation"]) for info in self.locals["infos"])
            return True

    env = shield(rescaled(env_id, **kwargs))
    PPO("MlpPolicy", env, n_steps=128, batch_size=64, n_epochs=1, seed=0, device="cpu").learn(256, callback=Count())
    assert Count.violations == 0


def test_a_shield_below_another_shield_is_refused():
    """The outer shield would certify an action the inner one then replaces: refused at construction."""
    from shields import LZCBFShield

    inner = CBFShield(gym.make("UrbanCrossing-v0"))
    with pytest.raises(TypeError, match="CBFShield below this shield replaces the action"):
        LZCBFShield(inner)
    with pytest.raises(TypeError, match="replaces the action"):
        CBFShield(gym.wrappers.TimeLimit(CBFShield(gym.make("LinearExploration-v0")), 10))
