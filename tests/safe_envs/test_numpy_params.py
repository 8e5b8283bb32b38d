"""Every env takes numpy scalars, 0-d arrays and arrays wherever it takes floats and tuples, with the same result."""

import dataclasses
import inspect
import warnings

import gymnasium as gym
import numpy as np
import pytest

import safe_envs


def numeric_params(env_id):
    """``{name: default}`` of the env's numeric parameters (floats, ints, tuples of them; not bools or strings)."""
    entry = gym.spec(env_id).entry_point
    cls = gym.envs.registration.load_env_creator(entry) if isinstance(entry, str) else entry
    env = gym.make(env_id)
    params = getattr(env.unwrapped, "params", None)
    if dataclasses.is_dataclass(params):
        defaults = {f.name: getattr(params, f.name) for f in dataclasses.fields(params)}
    else:
        defaults = {name: p.default for name, p in inspect.signature(cls).parameters.items()
                    if p.default is not inspect.Parameter.empty}
    env.close()

    def numeric(value):
        if isinstance(value, bool):
            return False
        if isinstance(value, (int, float)):
            return True
        return isinstance(value, tuple) and len(value) > 0 and all(numeric(v) for v in value)

    return {name: value for name, value in defaults.items() if numeric(value)}


def first_steps(env_id, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(env_id, **kwargs)
        obs, _ = env.reset(seed=0)
        trace = [obs]
        for _ in range(3):
            obs, reward, _, _, info = env.step(np.zeros(env.action_space.shape, dtype=env.action_space.dtype))
            trace += [obs, np.atleast_1d(reward), np.asarray(info["h"], dtype=np.float64)]
        env.close()
    return trace


CASES = [(env_id, name, value) for env_id in safe_envs.ENVIRONMENTS if env_id != "HighwayIntersection-v0"
         for name, value in numeric_params(env_id).items()]


@pytest.mark.parametrize("env_id, name, value", CASES, ids=[f"{e}-{n}" for e, n, _ in CASES])
def test_a_numpy_value_is_the_same_parameter(env_id, name, value):
    plain = first_steps(env_id, **{name: value})
    kinds = (np.asarray(value), np.asarray(value)[()] if np.ndim(value) == 0 else np.asarray(value, dtype=np.float64))
    for numpy_value in kinds:  # a 0-d array and a numpy scalar (numbers), or an array of the default's type
        got = first_steps(env_id, **{name: numpy_value})
        assert len(got) == len(plain) and all(np.array_equal(a, b) for a, b in zip(got, plain)), (name, numpy_value)


@pytest.mark.slow
def test_the_highway_takes_numpy_values_too():
    for name, value in numeric_params("HighwayIntersection-v0").items():
        numpy_trace = first_steps("HighwayIntersection-v0", **{name: np.asarray(value)})
        plain = first_steps("HighwayIntersection-v0", **{name: value})
        assert all(np.array_equal(a, b) for a, b in zip(numpy_trace, plain)), name


def test_a_bad_numpy_value_is_named():
    with pytest.raises(ValueError, match="u_max must be a finite number > 0"):
        gym.make("LinearExploration-v0", u_max=np.array(-1.0))
    with pytest.raises(ValueError, match="box must be 3 half-widths"):
        gym.make("LinearExploration-v0", A=np.eye(3), B=np.ones((3, 1)))
