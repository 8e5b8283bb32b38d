"""Shields by name, as the command line and the experiment runner select them.

``make_shield("cbf", env)`` wraps ``env`` in :class:`~shields.CBFShield`; ``"barrier-cost"`` in
:class:`~shields.BarrierCost` (reward shaping of chapter 2, (2.10), not a filter); ``"none"`` returns the env
unchanged. :func:`check_applicable` tells, without building anything, why a shield cannot protect an env.
``"arcbf"`` is :class:`~shields.ARCBFShield`, which learns the plant from the env's ``model_prior`` on;
``"infogap"`` is :class:`~shields.InfoGapCBFShield` (multi-agent envs with distance barriers and measurements).
``"lzcbf"`` is :class:`~shields.LZCBFShield` (envs that sense external agents, ``.safety.agents``).

Example:
    >>> import gymnasium as gym, safe_envs
    >>> env = make_shield("cbf", gym.make("LaneKeeping-v0"))
    >>> type(env).__name__
    'CBFShield'
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym

from safe_envs.spec import LinearModel, has_contract, read_contract
from shields.arcbf import ARCBFShield
from shields.barrier_cost import BarrierCost
from shields.cbf import CBFShield
from shields.infogap import InfoGapCBFShield
from shields.lzcbf import LZCBFShield

__all__ = ["SHIELDS", "ShieldNotApplicableError", "ShieldEntry", "check_applicable", "make_shield"]


class ShieldNotApplicableError(ValueError):
    """The named shield cannot protect this env (it lacks what the shield reads), or the name is unknown."""


def _needs_safety(env: gym.Env) -> str | None:
    if not has_contract(env, "safety"):
        return f"{type(env.unwrapped).__name__} exposes no .safety (barriers); see safe_envs.spec"
    return None


def _needs_linear_model(env: gym.Env) -> str | None:
    missing = _needs_safety(env)
    if missing:
        return missing
    if not isinstance(read_contract(env, "model", "", required=False), LinearModel):
        return f"{type(env.unwrapped).__name__} has no .model of type safe_envs.spec.LinearModel"
    if not isinstance(env.action_space, gym.spaces.Box):
        return f"the action space is {env.action_space}, not a Box"
    return None


def _needs_forecast_barriers(env: gym.Env) -> str | None:
    missing = _needs_linear_model(env)
    if missing:
        return missing
    if read_contract(env, "forecasts_barriers", "", required=False) is False:
        return f"{type(env.unwrapped).__name__}'s barriers move without a forecast of their next offset"
    return None


def _needs_model_prior(env: gym.Env) -> str | None:
    missing = _needs_safety(env)
    if missing:
        return missing
    if read_contract(env, "model_prior", "", required=False) is None:
        return f"{type(env.unwrapped).__name__} offers no .model_prior (a guess and error bound to learn from)"
    if not isinstance(env.action_space, gym.spaces.Box):
        return f"the action space is {env.action_space}, not a Box"
    return None


def _needs_distance_barriers(env: gym.Env) -> str | None:
    missing = _needs_safety(env)
    if missing:
        return missing
    if not any(hasattr(b, "distance") for b in read_contract(env, "barriers", "", required=False) or ()):
        return f"{type(env.unwrapped).__name__} has no pairwise distance barriers (a multi-agent env)"
    return None


def _needs_sensed_agents(env: gym.Env) -> str | None:
    missing = _needs_linear_model(env)
    if missing:
        return missing
    if read_contract(env, "x_min", "", required=False) is None:
        return f"{type(env.unwrapped).__name__} senses no external agents (no .x_min, no .safety.agents)"
    return None


@dataclass(frozen=True)
class ShieldEntry:
    """A shield by name: how to build it and what it needs from the env.

    Attributes:
        wrap: ``wrap(env, **kwargs) -> env``.
        requirement: ``requirement(env) -> None`` when the shield applies, else the reason it does not.
        filters_actions: whether the shield changes the executed action (``barrier-cost`` only shapes reward).
        summary: one line for ``--help``.
    """

    wrap: Callable[..., gym.Env]
    requirement: Callable[[gym.Env], str | None]
    filters_actions: bool
    summary: str


SHIELDS: dict[str, ShieldEntry] = {
    "none": ShieldEntry(lambda env, **kwargs: env, lambda env: None, False, "no shield: the agent's action is applied"),
    "cbf": ShieldEntry(CBFShield, _needs_forecast_barriers, True,
                       "CBFShield: discrete-time CBF-QP on the env's known linear model"),
    "arcbf": ShieldEntry(ARCBFShield, _needs_model_prior, True,
                         "ARCBFShield: AR-CBF that learns the unknown linear plant from the env's model_prior"),
    "lzcbf": ShieldEntry(LZCBFShield, _needs_sensed_agents, True,
                         "LZCBFShield: L-ZCBF that learns the other agents' dynamics from what the ego senses"),
    "infogap": ShieldEntry(InfoGapCBFShield, _needs_distance_barriers, True,
                           "InfoGapCBFShield: distributed multi-agent CBF, info-gap split of alpha_ij (5.27)"),
    "barrier-cost": ShieldEntry(BarrierCost, _needs_safety, False,
                                "BarrierCost: reward minus the barrier cost (2.10); actions unchanged"),
}


def check_applicable(name: str, env: gym.Env) -> None:
    """Raise :class:`ShieldNotApplicableError` when shield ``name`` is unknown or cannot protect ``env``."""
    entry = SHIELDS.get(name)
    if entry is None:
        raise ShieldNotApplicableError(f"unknown shield {name!r}; choose one of {', '.join(SHIELDS)}")
    reason = entry.requirement(env)
    if reason is not None:
        env_id = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
        raise ShieldNotApplicableError(f"shield {name!r} does not apply to {env_id}: {reason}")


def make_shield(name: str, env: gym.Env, **kwargs) -> gym.Env:
    """Wrap ``env`` in the shield called ``name`` (keyword arguments go to its constructor)."""
    check_applicable(name, env)
    return SHIELDS[name].wrap(env, **kwargs)
