"""The env contract: everything a shield or an agent reads of an environment, and nothing else.

This module is the stable API between environments and shields (DESIGN.md, "The environments").
An environment, ours or a user's, exposes the attributes of :data:`CONTRACT`, each declared by a
``typing.Protocol`` below (a shield needs only the ones its docstring lists):

==========================  =========================  ========================================================
attribute                   protocol                   what it is
==========================  =========================  ========================================================
``safety``                  :class:`HasSafety`         :class:`SafetySpec` of the *current* step: the barriers
                                                       ``h_i(x) >= 0`` (safe), the true state ``x`` they take,
                                                       the sensed agents and the agents' measurements
``model``                   :class:`HasModel`          the known plant, a :class:`LinearModel` or a
                                                       :class:`ControlAffineModel`
``model_prior``             :class:`HasModelPrior`     a guess of an unknown plant and its error bound
``dt``                      :class:`HasStepPeriod`     the step period (s)
``barriers``                :class:`HasStaticBarriers` the barriers, readable before ``reset`` (envs whose
                                                       safe set does not move)
``x_min``                   :class:`SensesAgents`      lateral distance (m) below which a sensed agent is risky
``measurement_error_bounds``  :class:`MeasuresAgents`  each agent's known measurement error bound (m)
``cost``                    :class:`HasCost`           the quadratic running cost the reward integrates
``forecasts_barriers``      :class:`ForecastsBarriers` ``False`` when moving barriers carry no ``d_next``
``barrier_motion``          :class:`HasBarrierMotion`  how fast each moving barrier's offset may change
``operating_box``           :class:`HasOperatingBox`   ``(low, high)``: the box of states (``inf`` where
                                                       unbounded) a certified subset may be bounded by
``model_error``             :class:`HasModelError`     ``model_error(x, u)``: how far the env's step may
                                                       depart from its ``model``'s, per state component
==========================  =========================  ========================================================

and ``extreme_action_keeps_barriers`` (:class:`KeepsBarriersAtBounds`): ``True`` when the bound of the action that
raises a sensed agent's barrier keeps it from falling.

The action bounds are the env's ``action_space`` (a ``gymnasium.spaces.Box``).

Shields find these attributes with :func:`contract_provider`: the outermost layer of the wrapper stack that
defines the name, the order of gymnasium's ``get_wrapper_attr``, so that a user's wrapper can supply
``.safety`` and ``.model`` for an env the user does not own. Unlike ``get_wrapper_attr`` it never evaluates a
property to find it (``safety`` is defined only after ``reset``). A missing attribute raises
:class:`EnvContractError` naming it.

"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from safe_envs.models import ControlAffineModel, LinearModel, ModelPrior, QuadraticCost
from safe_envs.safety import SafetySpec


class HasSafety(Protocol):
    """``safety``: the :class:`SafetySpec` of the current step (defined after ``reset``)."""

    @property
    def safety(self) -> SafetySpec: ...


class HasModel(Protocol):
    """``model``: the known plant."""

    @property
    def model(self) -> LinearModel | ControlAffineModel: ...


class HasModelPrior(Protocol):
    """``model_prior``: what is known of an unknown linear plant before any data."""

    @property
    def model_prior(self) -> ModelPrior: ...


class HasStepPeriod(Protocol):
    """``dt``: the period (s) at which the env is stepped, the action held in between."""

    @property
    def dt(self) -> float: ...


class HasStaticBarriers(Protocol):
    """``barriers``: the env's barriers, readable before ``reset`` (for envs whose safe set does not move)."""

    @property
    def barriers(self) -> tuple: ...


class SensesAgents(Protocol):
    """``x_min``: the lateral distance (m) below which an agent of ``safety.agents`` is risky (§4.5.2)."""

    @property
    def x_min(self) -> float: ...


class MeasuresAgents(Protocol):
    """``measurement_error_bounds``: ``(N,)`` known bounds (m) of each agent's measurement error (5.14)."""

    @property
    def measurement_error_bounds(self) -> np.ndarray: ...


class ForecastsBarriers(Protocol):
    """``forecasts_barriers``: ``False`` when barriers move with the world but carry no ``d_next`` (the env does
    not know where the others go next). A shield that needs the next offset (``CBFShield``) refuses such an env;
    an env that does not say is taken to give ``d_next`` for every barrier that moves."""

    @property
    def forecasts_barriers(self) -> bool: ...


class HasBarrierMotion(Protocol):
    """``barrier_motion``: a :class:`BarrierMotion` for every moving barrier the env can list (readable before
    ``reset``): the assumption under which a shield's feasibility can be certified for them."""

    @property
    def barrier_motion(self) -> tuple: ...


class HasOperatingBox(Protocol):
    """``operating_box``: ``(low, high)``, arrays of the state's size (``-inf``/``inf`` where unbounded): the states
    the env is meant to be driven in (a speed range, say). A certificate for moving barriers bounds its viable
    sets by it (:mod:`shields.certificate.viable`), and a shield that keeps such a set keeps the state in the box
    too."""

    @property
    def operating_box(self) -> tuple: ...


class KeepsBarriersAtBounds(Protocol):
    """``extreme_action_keeps_barriers``: ``True`` when the env promises, for every sensed agent
    (:class:`ExternalAgent`) that carries an ``approach_bound``: at the bound of the action that raises its barrier
    in the model (``u_i = high_i`` where ``(c B_d)_i > 0``, ``low_i`` where it is ``< 0``), its barrier does not
    fall over the step as the env steps, ``l(x^+, z^+) >= l(x, z)``, for every motion of the agent within the bound;
    and its ``row_margin`` line is exact at that action. :mod:`shields.certificate.extreme_action` certifies the
    L-ZCBF's QP on it (``HighwayIntersection-v0``)."""

    @property
    def extreme_action_keeps_barriers(self) -> bool: ...


class HasModelError(Protocol):
    """``model_error(x, u)``: ``(n,)`` half-widths (>= 0, the state's units) by which the env's next state may depart
    from its ``model``'s prediction from ``x`` under ``u``, beyond the model's disturbance bound: the modelling
    error the env's own row margins carry (``HighwayIntersection-v0``: highway-env stops the ego at ``v = 0``
    where the double integrator reverses, and its arc length along the route is a projection). The model monitor
    (:mod:`shields.monitor`) allows it; an env without it states that its model is exact."""

    def model_error(self, x: np.ndarray, u: np.ndarray) -> np.ndarray: ...


class HasCost(Protocol):
    """``cost``: the :class:`QuadraticCost` the env's reward integrates."""

    @property
    def cost(self) -> QuadraticCost: ...


CONTRACT: dict = {
    "safety": (HasSafety, "the barriers and the true state of the current step, a SafetySpec"),
    "model": (HasModel, "the known plant, a LinearModel or a ControlAffineModel"),
    "model_prior": (HasModelPrior, "a guess of the plant and its error bound, a ModelPrior"),
    "dt": (HasStepPeriod, "the step period in seconds"),
    "barriers": (HasStaticBarriers, "the barriers, readable before reset"),
    "x_min": (SensesAgents, "the lateral distance below which a sensed agent is risky, in m"),
    "measurement_error_bounds": (MeasuresAgents, "each agent's measurement error bound, in m"),
    "cost": (HasCost, "the quadratic running cost of the reward, a QuadraticCost"),
    "forecasts_barriers": (ForecastsBarriers, "whether moving barriers carry their next offset d_next"),
    "barrier_motion": (HasBarrierMotion, "how fast each moving barrier's offset may change, a BarrierMotion each"),
    "operating_box": (HasOperatingBox, "the box (low, high) of states a certified subset may be bounded by"),
    "model_error": (HasModelError, "how far the env's step may depart from its model's, per state component"),
    "extreme_action_keeps_barriers": (KeepsBarriersAtBounds, "whether the action bound that raises a sensed "
                                                             "agent's barrier keeps it from falling"),
}
"""The attributes an env may offer a shield or an agent: name -> (protocol, meaning)."""


class EnvContractError(TypeError):
    """An env (with its wrappers) lacks an attribute of :data:`CONTRACT` that a shield or an agent reads."""


def _defines(layer: Any, name: str) -> bool:
    return name in vars(layer) or hasattr(type(layer), name)


def contract_provider(env: Any, name: str, reader: str) -> Any:
    """The outermost layer of ``env``'s wrapper stack that defines contract attribute ``name``.

    ``reader`` names the shield or agent for the error. Raises :class:`EnvContractError` when no layer does.

    Example:
        >>> import gymnasium as gym, safe_envs
        >>> env = gym.make("LinearExploration-v0")
        >>> contract_provider(env, "model", "CBFShield") is env.unwrapped
        True
    """
    if name not in CONTRACT:
        raise KeyError(f"{name!r} is not an attribute of the env contract; known: {sorted(CONTRACT)}")
    layer = env
    while True:
        if _defines(layer, name):
            return layer
        inner = vars(layer).get("env")
        if inner is None or inner is layer:
            break
        layer = inner
    base = getattr(env, "unwrapped", env)
    raise EnvContractError(
        f"{reader}: {type(base).__name__} has no .{name} ({CONTRACT[name][1]}); see safe_envs.spec"
    )


def read_contract(env: Any, name: str, reader: str, required: bool = True) -> Any:
    """The value of contract attribute ``name`` (see :func:`contract_provider`).

    With ``required`` a missing attribute or a ``None`` value raises :class:`EnvContractError`; without it
    both give ``None``, for a caller that raises its own, more specific error.
    """
    base = getattr(env, "unwrapped", env)
    try:
        value = getattr(contract_provider(env, name, reader), name)
    except (EnvContractError, AttributeError) as error:  # absent, or a property that says it is absent
        if not required:
            return None
        raise EnvContractError(f"{reader}: {type(base).__name__} has no .{name} ({CONTRACT[name][1]}): "
                               f"{error}") from error
    if value is None and required:
        raise EnvContractError(f"{reader}: {type(base).__name__}.{name} is None ({CONTRACT[name][1]})")
    return value


def has_contract(env: Any, name: str) -> bool:
    """Whether some layer of ``env`` defines ``name`` (without evaluating it)."""
    try:
        contract_provider(env, name, "")
    except EnvContractError:
        return False
    return True
