"""The shield contract (shields.base) and the env contract (safe_envs.spec): one report, one lookup."""

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from safe_envs import AffineBarrier, LinearModel, SafetySpec
from safe_envs.spec import EnvContractError, contract_provider
from shields import (
    REPORT_KEYS,
    ARCBFShield,
    BarrierCost,
    CBFShield,
    InfoGapCBFShield,
    LZCBFShield,
    ShieldWrapper,
    VecCBFShield,
    VectorCBFShield,
)
from shields.filters.cbf import CBFFilter


class BareCart(gym.Env):
    """A cart ``x'' = u`` that knows nothing of safety: no ``.safety``, no ``.model``, no ``dt``."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
        self._plant = LinearModel(A=[[0, 1], [0, 0]], B=[[0], [1]], dt=0.05)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.zeros(2)
        return self.x.astype(np.float32), {}

    def step(self, action):
        self.x = self._plant.step(self.x, np.asarray(action, dtype=np.float64))
        return self.x.astype(np.float32), 0.0, False, False, {"h": np.array([1.0 - self.x[0]])}


class CartSafety(gym.Wrapper):
    """A user's wrapper that supplies ``.safety`` and ``.model`` for an env the user does not own."""

    def __init__(self, env):
        super().__init__(env)
        self.model = LinearModel(A=[[0, 1], [0, 0]], B=[[0], [1]], dt=0.05)

    @property
    def safety(self):
        wall = AffineBarrier("x <= 1", c=np.array([-1.0, 0.0]), d=1.0, alpha=2.0)
        return SafetySpec(barriers=(wall,), state=self.env.unwrapped.x)


def test_a_wrapper_can_supply_safety_and_model_and_the_shield_holds_the_wall():
    worst = {}
    for shielded in (False, True):
        env = CartSafety(BareCart())
        env = CBFShield(env) if shielded else env
        env.reset(seed=0)
        worst[shielded] = min(env.step(np.array([2.0], dtype=np.float32))[4]["h"][0] for _ in range(200))
    assert worst[False] < 0 <= worst[True]  # full throttle crosses the wall bare, never through the shield


def test_missing_contract_attributes_are_errors_naming_them():
    with pytest.raises(EnvContractError, match=r"CBFShield: BareCart has no \.safety"):
        CBFShield(BareCart())
    with pytest.raises(EnvContractError, match=r"BarrierCost: BareCart has no \.dt"):
        BarrierCost(BareCart())  # no silent dt = 1 s
    with pytest.raises(EnvContractError, match=r"ARCBFShield: BareCart has no \.dt"):
        ARCBFShield(CartSafety(BareCart()), A0=np.zeros((2, 2)), B0=np.ones((2, 1)), prior_bound=1.0)
    with pytest.raises(KeyError, match="not an attribute of the env contract"):
        contract_provider(BareCart(), "params", "test")


def test_lookup_does_not_evaluate_properties_before_reset():
    env = gym.make("LaneKeeping-v0")  # its .safety raises before reset
    assert contract_provider(env, "safety", "test") is env.unwrapped
    CBFShield(env)  # constructing a shield reads nothing that needs a reset


def _first_report(env, action):
    env.reset(seed=0)
    return env.step(action)[4]["shield"]


def test_every_shield_reports_the_same_keys():
    reports = {
        "cbf": _first_report(CBFShield(gym.make("LinearExploration-v0")), np.array([5.0], dtype=np.float32)),
        "arcbf": _first_report(ARCBFShield(gym.make("LinearExploration-v0")), np.array([5.0], dtype=np.float32)),
        "lzcbf": _first_report(LZCBFShield(gym.make("UrbanCrossing-v0")), np.array([4.0], dtype=np.float32)),
        "infogap": _first_report(InfoGapCBFShield(gym.make("MultiRobotSwap-v0")), np.ones(10, dtype=np.float32)),
        "wrapper": _first_report(ShieldWrapper(gym.make("LinearExploration-v0"), CBFFilter(
            gym.make("LinearExploration-v0").unwrapped.model, -5.0 * np.ones(1), 5.0 * np.ones(1))),
            np.array([5.0], dtype=np.float32)),
    }
    vector = VectorCBFShield(gym.vector.SyncVectorEnv([lambda: gym.make("LinearExploration-v0")] * 3))
    vector.reset(seed=0)
    reports["vector"] = {key: value[0] for key, value in
                         vector.step(np.full((3, 1), 5.0, dtype=np.float32))[4]["shield"].items()}
    from stable_baselines3.common.env_util import make_vec_env

    sb3 = VecCBFShield(make_vec_env("LinearExploration-v0", n_envs=3))
    sb3.reset()
    reports["sb3"] = sb3.step(np.full((3, 1), 5.0, dtype=np.float32))[3][0]["shield"]
    for name, report in reports.items():
        assert set(REPORT_KEYS) <= set(report), f"{name} lacks {set(REPORT_KEYS) - set(report)}"
        assert np.isfinite(report["min_residual"]) and report["min_residual"] >= -1e-9, name
