"""``BarrierCertifiedController``: Algorithm 3 of chapter 4 as an agent -- LQR toward the destination through L-ZCBF.

The nominal is the LQR of the ego's model toward its destination (Remark 4.11; ``Q = I``, ``R = 1`` of Table 4.1),
and :class:`shields.LZCBFShield` is the guardian block of Fig. 4.2: it learns the risky agents and corrects the
nominal minimally. :meth:`BarrierCertifiedController.rollout` runs an episode and records what Figs. 4.4-4.10
plot.

Example:
    >>> import gymnasium as gym, safe_envs
    >>> controller = BarrierCertifiedController(gym.make("UrbanCrossing-v0"))
    >>> run = controller.rollout(seed=0)                                 # doctest: +SKIP
    >>> run.crashed                                                      # doctest: +SKIP
    False
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from agents.lqr import LQR
from safe_envs.spec import contract_provider
from shields.filters.lzcbf import LZCBFShield

__all__ = ["BarrierCertifiedController", "CrossingRun", "TABLE_4_1_WEIGHTS"]

TABLE_4_1_WEIGHTS = {2: -0.2, 3: 0.1}
"""Initial identifier weights of Table 4.1, by agent id (vehicle 2, vehicle 3)."""


@dataclass
class CrossingRun:
    """One episode: time (s), ego state ``(T + 1, 2)``, other agents' ``[x, y]`` ``(T + 1, 3, 2)``, headways
    ``(T + 1, 2)`` (``info["h"]``), per step the identifiers' weights and set errors by agent id."""

    t: np.ndarray
    ego: np.ndarray
    agents: np.ndarray
    headways: np.ndarray
    weights: dict
    set_errors: dict
    crashed: bool
    infeasible_steps: int

    @property
    def min_headway(self) -> float:
        return float(np.min(self.headways[np.isfinite(self.headways)]))


def _shield_in(env) -> LZCBFShield | None:
    """The L-ZCBF shield somewhere in ``env``'s wrapper stack, if any."""
    layer = env
    while isinstance(layer, gym.Wrapper):
        if isinstance(layer, LZCBFShield):
            return layer
        layer = layer.env
    return None


class BarrierCertifiedController:
    """Algorithm 3: LQR nominal, L-ZCBF guardian (see module docstring).

    Args:
        env: ``UrbanCrossing-v0`` or any env :class:`shields.LZCBFShield` accepts (wrapped unless a layer of it
            already is one).
        W0: initial identifier weights (default Table 4.1's).
        shield: ``False`` runs the LQR alone (Fig. 4.5b).
        shield_kwargs: more keyword arguments for the shield.
    """

    def __init__(self, env, W0=None, shield: bool = True, shield_kwargs: dict | None = None):
        self.lqr = LQR.from_env(env)
        self.shielded = bool(shield)
        self.shield = _shield_in(env)
        if shield and self.shield is None:
            env = self.shield = LZCBFShield(env, W0=TABLE_4_1_WEIGHTS if W0 is None else W0, **(shield_kwargs or {}))
        self.env = env

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3-style ``predict``: the LQR nominal (the shield corrects it when the env is stepped)."""
        return self.lqr.predict(observation)

    def rollout(self, seed: int = 0) -> CrossingRun:
        """One episode through the shield (or without it); stops on a crash or at the time limit."""
        obs, info = self.env.reset(seed=seed)
        source = contract_provider(self.env, "safety", "BarrierCertifiedController")
        t, ego, others, headways = [0.0], [source.safety.state.copy()], [info["agent_states"]], [info["h"]]
        weights: dict = {}
        errors: dict = {}
        crashed = False
        while True:
            action, _ = self.predict(obs)
            obs, _, terminated, truncated, info = self.env.step(action)
            t.append(info["t"])
            ego.append(source.safety.state.copy())
            others.append(info["agent_states"])
            headways.append(info["h"])
            for agent_id, report in info.get("shield", {}).get("agents", {}).items():
                weights.setdefault(agent_id, []).append((info["t"], float(report["W"].ravel()[0])))
                errors.setdefault(agent_id, []).append((info["t"], report["set_error"]))
            crashed |= bool(info["violation"])
            if terminated or truncated:
                break
        return CrossingRun(t=np.array(t), ego=np.array(ego), agents=np.array(others), headways=np.array(headways),
                           weights={k: np.array(v) for k, v in weights.items()},
                           set_errors={k: np.array(v) for k, v in errors.items()}, crashed=crashed,
                           infeasible_steps=self.shield.infeasible_steps if self.shield is not None else 0)
