"""``multi_robot_swap_v0``: the position swap of §5.4 in PettingZoo's module convention.

``parallel_env(**kwargs)`` is :class:`~safe_envs.pettingzoo.swap.MultiRobotSwapParallelEnv`; ``env(**kwargs)``
is its AEC version (PettingZoo's ``parallel_to_aec``, order enforced). Both take ``MultiRobotSwap-v0``'s
kwargs.

Example:
    >>> from safe_envs.pettingzoo import multi_robot_swap_v0
    >>> env = multi_robot_swap_v0.parallel_env()
    >>> observations, infos = env.reset(seed=0)
    >>> actions = {agent: env.action_space(agent).sample() for agent in env.agents}
    >>> observations, rewards, terminations, truncations, infos = env.step(actions)
    >>> len(rewards), infos["robot_0"]["h"].shape
    (5, (4,))
"""

from __future__ import annotations

from typing import Any

from pettingzoo.utils import OrderEnforcingWrapper, parallel_to_aec

from safe_envs.pettingzoo.swap import MultiRobotSwapParallelEnv

__all__ = ["env", "parallel_env", "raw_env"]


def parallel_env(render_mode: str | None = None, **kwargs: Any) -> MultiRobotSwapParallelEnv:
    """The swap as a ``ParallelEnv``, one agent per robot."""
    return MultiRobotSwapParallelEnv(render_mode=render_mode, **kwargs)


def raw_env(render_mode: str | None = None, **kwargs: Any):
    """The swap as an AEC env (robots act in turn; the joint env steps once all have acted)."""
    return parallel_to_aec(parallel_env(render_mode=render_mode, **kwargs))


def env(render_mode: str | None = None, **kwargs: Any):
    """:func:`raw_env` with PettingZoo's order enforcement."""
    return OrderEnforcingWrapper(raw_env(render_mode=render_mode, **kwargs))
