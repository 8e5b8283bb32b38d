"""Every public filter checks its inputs as its shield does: "works without an env" never means "trusts them"."""

import warnings

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from shields import ARCBFShield, CBFShield, InfoGapCBFShield, InvalidActionError, LZCBFShield

CASES = [("LinearExploration-v0", {}, CBFShield), ("LinearExploration-v0", {}, ARCBFShield),
         ("UrbanCrossing-v0", {"scenario": 1}, LZCBFShield), ("MultiRobotSwap-v0", {}, InfoGapCBFShield),
         ("SafePendulum-v0", {}, CBFShield)]


@pytest.mark.parametrize("env_id, kwargs, shield", CASES, ids=[f"{c[2].__name__}-{c[0]}" for c in CASES])
def test_a_bare_filter_refuses_what_its_shield_refuses(env_id, kwargs, shield):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = shield(gym.make(env_id, **kwargs))
    env.reset(seed=0)
    spec = env.get_wrapper_attr("safety")
    size = int(np.prod(env.action_space.shape))
    name = type(env.filter).__name__
    good = np.zeros(size)
    env.filter.certify(spec.state, good, spec)  # accepted
    with pytest.raises(InvalidActionError, match=f"{name}: action must be finite"):
        env.filter.certify(spec.state, np.full(size, np.nan), spec)
    with pytest.raises(InvalidActionError, match=f"{name}: action must have shape"):
        env.filter.certify(spec.state, np.zeros(size + 1), spec)
    far = np.full(size, 1e6)
    u_safe, report = env.filter.certify(spec.state, far, spec)
    assert np.all(report["u_nominal"] <= env.action_space.high)  # clipped into the bounds first, as the shield does
