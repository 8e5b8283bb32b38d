"""``NativeVecEnv``: a native vector env (:mod:`safe_envs.vector`) as an SB3 ``VecEnv`` (needs the ``sb3`` extra).

SB3 resets a sub-env in the step that ends its episode and hands back the last observation as
``info["terminal_observation"]``: gymnasium's ``SAME_STEP`` autoreset mode, which this adapter asks of the vector
env. Each sub-env's ``info`` is a dict, as SB3's ``DummyVecEnv`` gives it: the step's ``h``, ``cost``,
``violation``, ``t``, ``diverged`` (those of the ending step where the episode ended), with
``terminal_observation`` and ``TimeLimit.truncated`` where it ended. With the same seeds it is
``DummyVecEnv([gym.make(id)] * n)`` bit for bit (tested), in one numpy pass.

Example:
    >>> venv = make_native_vec_env("LinearExploration-v0", n_envs=8, seed=0)
    >>> venv.num_envs, venv.reset().shape
    (8, (8, 2))
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnv, VecMonitor

import safe_envs  # noqa: F401 - registers the ids and their vector entry points

__all__ = ["NativeVecEnv", "make_native_vec_env"]


class NativeVecEnv(VecEnv):
    """A gymnasium vector env in ``SAME_STEP`` autoreset mode as an SB3 ``VecEnv`` (module docstring)."""

    def __init__(self, vector_env: Any):
        if vector_env.metadata.get("autoreset_mode") != AutoresetMode.SAME_STEP:
            raise ValueError("NativeVecEnv needs a vector env in gymnasium's SAME_STEP autoreset mode (SB3 resets in "
                             f"the step that ends an episode), got {vector_env.metadata.get('autoreset_mode')}")
        self.vector_env = vector_env
        super().__init__(vector_env.num_envs, vector_env.single_observation_space, vector_env.single_action_space)
        self._actions: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        seeds = None if all(seed is None for seed in self._seeds) else list(self._seeds)
        observations, infos = self.vector_env.reset(seed=seeds)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = self._per_env(infos)
        return observations

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("NativeVecEnv.step_wait called before step_async")
        actions, self._actions = self._actions, None
        observations, rewards, terminations, truncations, infos = self.vector_env.step(
            actions.reshape((self.num_envs, *self.action_space.shape)))
        dones = np.asarray(terminations, dtype=bool) | np.asarray(truncations, dtype=bool)
        info_list = self._per_env(infos)
        if dones.any():
            final = self._per_env(infos["final_info"])
            for i in np.flatnonzero(dones):
                info_list[i] = final[i]
                info_list[i]["terminal_observation"] = infos["final_obs"][i]
                info_list[i]["TimeLimit.truncated"] = bool(truncations[i] and not terminations[i])
        return observations, np.asarray(rewards, dtype=np.float32), dones, info_list

    def _per_env(self, infos: dict) -> list[dict]:
        """Sub-env ``i``'s ``{key: infos[key][i]}``, each key's array iterated once (the same values and types as
        indexing it per sub-env)."""
        keys = [key for key in infos if not key.startswith("_") and key not in ("final_obs", "final_info")]
        if not keys:
            return [{} for _ in range(self.num_envs)]
        return [dict(zip(keys, values)) for values in zip(*(infos[key] for key in keys))]

    def close(self) -> None:
        self.vector_env.close()

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        values = self.vector_env.get_attr(attr_name)
        return [values[i] for i in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        raise AttributeError("NativeVecEnv: the sub-envs are one numpy pass; set attributes on the vector env")

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        raise AttributeError(f"NativeVecEnv: the sub-envs are one numpy pass and have no methods to call "
                             f"({method_name!r}); call the vector env's")

    def env_is_wrapped(self, wrapper_class: type, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]


def make_native_vec_env(env_id: str, n_envs: int, seed: int | None = None, monitor: bool = True,
                        **env_kwargs: Any) -> VecEnv:
    """``env_id``'s native vector env for SB3: :class:`NativeVecEnv`, seeded ``seed + i`` like SB3's
    ``make_vec_env``, in a ``VecMonitor`` (episode returns and lengths for SB3's logger) unless ``monitor=False``."""
    vector_env = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="vector_entry_point",
                              autoreset_mode=AutoresetMode.SAME_STEP, **env_kwargs)
    venv: VecEnv = NativeVecEnv(vector_env)
    if seed is not None:
        venv.seed(seed)
    return VecMonitor(venv) if monitor else venv
