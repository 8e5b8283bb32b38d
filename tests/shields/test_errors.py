"""One exception root: every typed error of the shields is a ShieldError and keeps its built-in base."""

import gymnasium as gym
import numpy as np
import pytest

import safe_envs  # noqa: F401
from shields import InvalidActionError, ShieldError, VectorCBFShield
from shields.registry import ShieldNotApplicableError, check_applicable


def test_typed_errors_share_the_root_and_keep_their_builtin_bases():
    for error in (InvalidActionError, ShieldNotApplicableError):
        assert issubclass(error, ShieldError) and issubclass(error, ValueError)


def test_a_shield_not_applicable_is_a_shield_error():
    with pytest.raises(ShieldError, match="does not apply"):
        check_applicable("cbf", gym.make("Pendulum-v1"))


def test_the_vector_shield_raises_the_same_error_for_a_bad_action():
    envs = VectorCBFShield(gym.make_vec("LinearExploration-v0", 2, vectorization_mode="vector_entry_point"))
    envs.reset(seed=0)
    with pytest.raises(InvalidActionError, match="VectorCBFShield: actions must be finite"):
        envs.step(np.full((2, 1), np.nan, dtype=np.float32))
