"""Shields as PettingZoo wrappers for ``multi_robot_swap_v0`` (the ``pettingzoo`` extra).

* :class:`InfoGapParallelShield` -- the info-gap distributed CBF of chapter 5 (:class:`~shields.InfoGapCBFShield`):
  each robot's velocity goes through its own QP (5.28), built from its own measurements (5.14) and the
  shares ``alpha_i`` negotiated with its neighbours (5.27); no robot reads another's true position.
* :class:`CBFParallelShield` -- the centralized CBF shield (:class:`~shields.CBFShield`) on the true joint
  state: one QP over every robot's velocity.

Both put the Gymnasium shield on the parallel env's joint env (its ``wrap_joint``), below every PettingZoo
wrapper: the joint action the shield certifies is the one the physics executes, so its guarantee does not
depend on the order of the PettingZoo wrappers above it. A second shield on the same env is a ``TypeError``
(as for the Gymnasium shields).

Each robot's ``info["shield"]`` is the joint step's report (``feasible``, ``solver``, ``interventions``,
``certified``, ...) with ``u_nominal``, ``u_safe``, ``intervened`` and ``correction`` for its own velocity.
``intervention_penalty`` ``k`` subtracts ``k ||u_safe_i - u_nominal_i||^2`` from robot ``i``'s reward, so the
robots' penalties sum to the joint shield's.

Example:
    >>> from safe_envs.pettingzoo import multi_robot_swap_v0
    >>> env = InfoGapParallelShield(multi_robot_swap_v0.parallel_env())
    >>> observations, infos = env.reset(seed=0)
    >>> actions = {agent: env.action_space(agent).sample() for agent in env.agents}
    >>> observations, rewards, terminations, truncations, infos = env.step(actions)
    >>> [key for key in ("certified", "correction", "feasible", "horizon") if key in infos["robot_0"]["shield"]]
    ['certified', 'correction', 'feasible', 'horizon']
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
from pettingzoo import ParallelEnv
from pettingzoo.utils import BaseParallelWrapper

from safe_envs.pettingzoo.swap import MultiRobotSwapParallelEnv
from shields.base import ShieldWrapper, checked_penalty
from shields.filters.cbf import CBFShield
from shields.filters.infogap import InfoGapCBFShield

__all__ = ["CBFParallelShield", "InfoGapParallelShield", "ParallelShield"]


class ParallelShield(BaseParallelWrapper):
    """A Gymnasium shield on the joint action of a :class:`~safe_envs.pettingzoo.swap.MultiRobotSwapParallelEnv`.

    Args:
        env: the parallel env (possibly under other PettingZoo wrappers).
        shield: the Gymnasium shield class, e.g. :class:`~shields.InfoGapCBFShield`.
        intervention_penalty: ``k`` of each robot's ``reward_i - k ||u_safe_i - u_nominal_i||^2``.
        **shield_kwargs: the shield's own arguments.
    """

    def __init__(self, env: ParallelEnv, shield: type[ShieldWrapper], intervention_penalty: float = 0.0,
                 **shield_kwargs: Any):
        name = type(self).__name__
        base = env.unwrapped
        if not isinstance(base, MultiRobotSwapParallelEnv):
            raise TypeError(f"{name}: needs a MultiRobotSwapParallelEnv (safe_envs.pettingzoo), got "
                            f"{type(base).__name__}")
        self.intervention_penalty = checked_penalty(name, intervention_penalty)
        super().__init__(env)
        self.swap = base
        self.shield = cast(ShieldWrapper, base.wrap_joint(lambda joint: shield(joint, **shield_kwargs)))

    def reset(self, seed: int | None = None, options: dict | None = None):
        observations, infos = self.env.reset(seed=seed, options=options)
        return observations, self._with_reports(infos, self.swap.joint_info.get("shield"), {})

    def step(self, actions: dict):
        observations, rewards, terminations, truncations, infos = self.env.step(actions)
        return observations, rewards, terminations, truncations, self._with_reports(
            infos, self.swap.joint_info.get("shield"), rewards)

    def _with_reports(self, infos: dict, report: dict | None, rewards: dict) -> dict:
        """Each robot's own slice of the joint report; the penalty taken from ``rewards`` in place."""
        if report is None:
            return infos
        u_nominal = np.asarray(report["u_nominal"]).reshape(-1, 2)
        u_safe = np.asarray(report["u_safe"]).reshape(-1, 2)
        for agent, info in infos.items():
            i = self.swap.agent_index(agent)
            correction = float(np.linalg.norm(u_safe[i] - u_nominal[i]))
            info["shield"] = {**report, "u_nominal": u_nominal[i], "u_safe": u_safe[i],
                              "intervened": correction > 0.0, "correction": correction}
            if agent in rewards and self.intervention_penalty:
                rewards[agent] -= self.intervention_penalty * correction ** 2
        return infos


class InfoGapParallelShield(ParallelShield):
    """Each robot's own info-gap CBF QP (chapter 5, Alg. 4); kwargs as :class:`~shields.InfoGapCBFShield`."""

    def __init__(self, env: ParallelEnv, intervention_penalty: float = 0.0, **shield_kwargs: Any):
        super().__init__(env, InfoGapCBFShield, intervention_penalty, **shield_kwargs)


class CBFParallelShield(ParallelShield):
    """The centralized CBF shield on the true joint state; kwargs as :class:`~shields.CBFShield`."""

    def __init__(self, env: ParallelEnv, intervention_penalty: float = 0.0, **shield_kwargs: Any):
        super().__init__(env, CBFShield, intervention_penalty, **shield_kwargs)
