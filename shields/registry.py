"""Shields by name, as the command line and the experiment runner select them.

``make_shield("cbf", env)`` wraps ``env`` in :class:`~shields.CBFShield`; ``"barrier-cost"`` in
:class:`~shields.BarrierCost` (reward shaping of chapter 2, (2.10), not a filter); ``"none"`` returns the env
unchanged. :func:`check_applicable` tells, without building anything, why a shield cannot protect an env, and
:func:`default_shield` names the first filter that can.
``"arcbf"`` is :class:`~shields.ARCBFShield`, which learns the plant from the env's ``model_prior`` on;
``"infogap"`` is :class:`~shields.InfoGapCBFShield` (multi-agent envs with distance barriers and measurements).
``"lzcbf"`` is :class:`~shields.LZCBFShield` (envs that sense external agents, ``.safety.agents``).
``"safety-layer"`` is :class:`~shields.SafetyLayerShield` (Dalal et al. 2018: no model, learned rows, pretrained on
5,000 random steps at construction; it certifies nothing).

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

from safe_envs.spec import ControlAffineModel, LinearModel, has_contract, read_contract
from shields.core.errors import ShieldError
from shields.core.types import SHIELD_MODES
from shields.filters.arcbf import ARCBFShield
from shields.filters.barrier_cost import BarrierCost
from shields.filters.cbf import CBFShield
from shields.filters.infogap import InfoGapCBFShield
from shields.filters.lzcbf import LZCBFShield
from shields.filters.safety_layer import SafetyLayerShield

__all__ = ["SHIELDS", "SHIELD_MODES", "ShieldNotApplicableError", "ShieldEntry", "check_applicable", "default_shield",
           "make_shield"]

"""What a learner trains on under a shield (:mod:`shields.integrations.training_modes`, ``safeshield compare
--shield-mode``)."""


class ShieldNotApplicableError(ShieldError, ValueError):
    """The named shield cannot protect this env (it lacks what the shield reads), or the name is unknown."""


Check = tuple  # (holds(env) -> bool, reason(env class name, env) -> str)

SAFETY: Check = (lambda env: has_contract(env, "safety"),
                 lambda name, env: f"{name} exposes no .safety (barriers); see safe_envs.spec")
LINEAR_MODEL: Check = (lambda env: isinstance(read_contract(env, "model", "", required=False), LinearModel),
                       lambda name, env: f"{name} has no .model of type safe_envs.spec.LinearModel")
KNOWN_MODEL: Check = (lambda env: isinstance(read_contract(env, "model", "", required=False),
                                             (LinearModel, ControlAffineModel)),
                      lambda name, env: f"{name} has no .model (a safe_envs.spec.LinearModel or ControlAffineModel)")
BOX_ACTIONS: Check = (lambda env: isinstance(env.action_space, gym.spaces.Box),
                      lambda name, env: f"the action space is {env.action_space}, not a Box")
FORECASTS: Check = (lambda env: read_contract(env, "forecasts_barriers", "", required=False) is not False,
                    lambda name, env: f"{name}'s barriers move without a forecast of their next offset")
MODEL_PRIOR: Check = (lambda env: read_contract(env, "model_prior", "", required=False) is not None,
                      lambda name, env: f"{name} offers no .model_prior (a guess and error bound to learn from)")
DISTANCES: Check = (lambda env: any(hasattr(b, "distance")
                                    for b in read_contract(env, "barriers", "", required=False) or ()),
                    lambda name, env: f"{name} has no pairwise distance barriers (a multi-agent env)")
SENSED_AGENTS: Check = (lambda env: read_contract(env, "x_min", "", required=False) is not None,
                        lambda name, env: f"{name} senses no external agents (no .x_min, no .safety.agents)")


def _requirement(*checks: Check) -> Callable[[gym.Env], str | None]:
    """A shield's requirement: the reason of the first check that fails, in order, else ``None``."""

    def requirement(env: gym.Env) -> str | None:
        for holds, reason in checks:
            if not holds(env):
                return reason(type(env.unwrapped).__name__, env)
        return None

    return requirement


@dataclass(frozen=True)
class ShieldEntry:
    """A shield by name: how to build it and what it needs from the env.

    Attributes:
        wrap: ``wrap(env, **kwargs) -> env``.
        requirement: ``requirement(env) -> None`` when the shield applies, else the reason it does not.
        filters_actions: whether the shield changes the executed action (``barrier-cost`` only shapes reward).
        summary: one line for ``--help``.
        certifies: whether its reports can claim a guarantee (``safety-layer``'s never do, so
            :func:`default_shield` never picks it).
    """

    wrap: Callable[..., gym.Env]
    requirement: Callable[[gym.Env], str | None]
    filters_actions: bool
    summary: str
    certifies: bool = True


SHIELDS: dict[str, ShieldEntry] = {
    "none": ShieldEntry(lambda env, **kwargs: env, lambda env: None, False, "no shield: the agent's action is applied"),
    "cbf": ShieldEntry(CBFShield, _requirement(SAFETY, KNOWN_MODEL, BOX_ACTIONS, FORECASTS), True,
                       "CBFShield: discrete-time CBF-QP on the env's known (linear or control-affine) model"),
    "arcbf": ShieldEntry(ARCBFShield, _requirement(SAFETY, MODEL_PRIOR, BOX_ACTIONS), True,
                         "ARCBFShield: AR-CBF that learns the unknown linear plant from the env's model_prior"),
    "lzcbf": ShieldEntry(LZCBFShield, _requirement(SAFETY, LINEAR_MODEL, BOX_ACTIONS, SENSED_AGENTS), True,
                         "LZCBFShield: L-ZCBF that learns the other agents' dynamics from what the ego senses"),
    "infogap": ShieldEntry(InfoGapCBFShield, _requirement(SAFETY, DISTANCES), True,
                           "InfoGapCBFShield: distributed multi-agent CBF, info-gap split of alpha_ij (5.27)"),
    "barrier-cost": ShieldEntry(BarrierCost, _requirement(SAFETY), False,
                                "BarrierCost: reward minus the barrier cost (2.10); actions unchanged"),
    "safety-layer": ShieldEntry(lambda env, **kwargs: SafetyLayerShield(env, **{"pretrain_steps": 5_000, **kwargs}),
                                _requirement(SAFETY, BOX_ACTIONS), True,
                                "SafetyLayerShield: Dalal et al.'s learned safety layer, no model, pretrained on 5,000 "
                                "random steps; certifies nothing", certifies=False),
}


def _env_name(env: gym.Env) -> str:
    """The env's registered id, else its class name (for error messages)."""
    return env.spec.id if env.spec is not None else type(env.unwrapped).__name__


def check_applicable(name: str, env: gym.Env) -> None:
    """Raise :class:`ShieldNotApplicableError` when shield ``name`` is unknown or cannot protect ``env``."""
    entry = SHIELDS.get(name)
    if entry is None:
        raise ShieldNotApplicableError(f"unknown shield {name!r}; choose one of {', '.join(SHIELDS)}")
    reason = entry.requirement(env)
    if reason is not None:
        raise ShieldNotApplicableError(f"shield {name!r} does not apply to {_env_name(env)}: {reason}")


def default_shield(env: gym.Env) -> str:
    """The first shield of :data:`SHIELDS` that filters actions and applies to ``env`` (``"cbf"`` where the env has a
    known model with forecast barriers; ``"lzcbf"`` on ``HighwayIntersection-v0``, whose barriers move unforecast);
    :class:`ShieldNotApplicableError` with every filter's reason when none does.

    Example:
        >>> import gymnasium as gym, safe_envs
        >>> default_shield(gym.make("LaneKeeping-v0")), default_shield(gym.make("MultiRobotSwap-v0"))
        ('cbf', 'cbf')
    """
    reasons = {}
    for name, entry in SHIELDS.items():
        if not entry.filters_actions or not entry.certifies:
            continue
        reason = entry.requirement(env)
        if reason is None:
            return name
        reasons[name] = reason
    raise ShieldNotApplicableError(f"no shield applies to {_env_name(env)}: " +
                                   "; ".join(f"{name}: {reason}" for name, reason in reasons.items()))


def make_shield(name: str, env: gym.Env, **kwargs) -> gym.Env:
    """Wrap ``env`` in the shield called ``name`` (keyword arguments go to its constructor)."""
    check_applicable(name, env)
    return SHIELDS[name].wrap(env, **kwargs)
