"""``SharedPolicyVecEnv``: a PettingZoo ``ParallelEnv`` as an SB3 ``VecEnv``, one sub-env per agent.

Parameter sharing: one SB3 policy acts for every agent, each agent being one "sub-env" of the vector env,
so PPO's rollouts hold every agent's experience. It needs what the swap provides: every agent has the same
spaces, and the agents start and end together. When the episode ends, every sub-env reports ``done`` with
its ``terminal_observation`` and ``TimeLimit.truncated``, and the parallel env is reset (SB3's autoreset).

This is the usual adapter for parameter-shared training of PettingZoo envs (SuperSuit's
``pettingzoo_env_to_vec_env_v1`` does the same for ``ParallelEnv``s); it is written here so that the
``pettingzoo`` extra does not need SuperSuit.

Example:
    >>> from safe_envs.pettingzoo import multi_robot_swap_v0
    >>> venv = SharedPolicyVecEnv(multi_robot_swap_v0.parallel_env(n_agents=3))
    >>> venv.num_envs, venv.reset().shape
    (3, (3, 9))
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pettingzoo import ParallelEnv
from stable_baselines3.common.vec_env import VecEnv

__all__ = ["SharedPolicyVecEnv"]


class SharedPolicyVecEnv(VecEnv):
    """Every agent of ``env`` as one sub-env of an SB3 ``VecEnv`` (see module docstring)."""

    def __init__(self, env: ParallelEnv):
        agents = list(env.possible_agents)
        first = (env.observation_space(agents[0]), env.action_space(agents[0]))
        if any((env.observation_space(a), env.action_space(a)) != first for a in agents):
            raise TypeError("SharedPolicyVecEnv: every agent must have the same observation and action space "
                            "(one policy acts for all)")
        self.env, self.agents = env, agents
        super().__init__(len(agents), env.observation_space(agents[0]), env.action_space(agents[0]))
        self._actions: np.ndarray | None = None

    def reset(self):
        observations, infos = self.env.reset(seed=self._seeds[0], options=self._options[0] or None)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [infos.get(a, {}) for a in self.agents]
        return self._stack(observations)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("SharedPolicyVecEnv.step_wait called before step_async")
        actions = {agent: self._actions[k] for k, agent in enumerate(self.agents)}
        self._actions = None
        observations, rewards, terminations, truncations, infos = self.env.step(actions)
        if set(observations) != set(self.agents):
            raise ValueError("SharedPolicyVecEnv: the agents must act and finish together, but this step "
                             f"returned observations for {sorted(observations)}")
        done = np.array([terminations[a] or truncations[a] for a in self.agents])
        if done.any() != done.all():
            raise ValueError("SharedPolicyVecEnv: the agents must finish together")
        obs = self._stack(observations)
        info_list: list[dict[str, Any]] = [dict(infos[a]) for a in self.agents]
        if done.all():
            for k, agent in enumerate(self.agents):
                info_list[k]["terminal_observation"] = obs[k]
                info_list[k]["TimeLimit.truncated"] = bool(truncations[agent] and not terminations[agent])
            obs = self.reset()
        rewards_array = np.array([rewards[a] for a in self.agents], dtype=np.float32)
        return obs, rewards_array, done, info_list

    def close(self) -> None:
        self.env.close()

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(self.env, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        raise AttributeError("SharedPolicyVecEnv: the agents share one env; set attributes on it directly")

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        method = getattr(self.env, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def _stack(self, observations: dict) -> np.ndarray:
        return np.stack([observations[a] for a in self.agents])
