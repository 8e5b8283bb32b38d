"""PettingZoo versions of the package's multi-agent envs (the ``pettingzoo`` extra).

``multi_robot_swap_v0`` serves ``MultiRobotSwap-v0`` (§5.4) as a PettingZoo ``ParallelEnv`` with one agent
per robot; :class:`MultiRobotSwapParallelEnv` is the class behind it. The shields for it are in
:mod:`shields.integrations.pettingzoo`, and :class:`~safe_envs.pettingzoo.shared_policy.SharedPolicyVecEnv` (needs the
``sb3`` extra) trains one parameter-shared SB3 policy on it.

Example:
    >>> from safe_envs.pettingzoo import multi_robot_swap_v0
    >>> env = multi_robot_swap_v0.parallel_env(n_agents=3)
    >>> observations, infos = env.reset(seed=0)
    >>> env.agents, observations["robot_0"].shape
    (['robot_0', 'robot_1', 'robot_2'], (9,))
"""

from __future__ import annotations

try:
    import pettingzoo  # noqa: F401
except ImportError as error:  # pragma: no cover - the extra is part of the test extra
    raise ImportError(
        "safe_envs.pettingzoo needs PettingZoo: pip install 'safe-cbf-shields[pettingzoo]'"
    ) from error

from safe_envs.pettingzoo import multi_robot_swap_v0
from safe_envs.pettingzoo.swap import MultiRobotSwapParallelEnv

__all__ = ["MultiRobotSwapParallelEnv", "multi_robot_swap_v0"]
