"""The env contract in one import: every record a shield or an agent reads of an environment.

The records live in modules of their own -- :mod:`safe_envs.barriers`, :mod:`safe_envs.external` (other agents and
measurements), :mod:`safe_envs.safety` (:class:`SafetySpec`), :mod:`safe_envs.models` -- and what an env exposes,
and how a shield finds it, in :mod:`safe_envs.contract`; this module re-exports them all, the stable API between
environments and shields (DESIGN.md, "The environments").

Barriers are of two kinds:

* :class:`AffineBarrier` ``h(x) = c.x + d``: the box of chapter 3 (3.38), the lane of chapter 2, the
  headway of chapter 4 (4.39). A barrier whose offset moves with the world (the headway to another
  vehicle) carries ``d_next``, its offset at the next sample, when the env knows it.
* :class:`DistanceBarrier` ``h(x) = ||P_i x - P_j x|| - D``: the pairwise distance of chapter 5 (5.7).
  It is convex in ``x``, so its linearization is a global lower bound -- which is what makes a
  discrete-time CBF condition built on it exact (see ``shields.filters.cbf``).
* :class:`Barrier` ``h(x)`` or ``h(x, t)``: any smooth function, its gradient given or differentiated
  (:mod:`safe_envs.autodiff`); shielded by evaluating it on the model's own step (:mod:`shields.filters.nonlinear`).

Models are of two kinds: :class:`LinearModel` (exact zero-order hold) and :class:`ControlAffineModel`
``x' = f(x) + g(x) u (+ E d)``, stepped by its own integrator (RK4 sub-steps by default, or the env's).

Changing these classes' fields or meaning is a breaking change and bumps the package's major version.

Example:
    >>> import numpy as np
    >>> from safe_envs.spec import AffineBarrier, SafetySpec
    >>> upper = AffineBarrier("x1 <= 1", c=np.array([-1.0, 0.0]), d=1.0)
    >>> spec = SafetySpec(barriers=(upper,), state=np.array([0.25, 0.0]))
    >>> spec.values()
    array([0.75])
"""

from safe_envs.barriers import AffineBarrier, Barrier, BarrierMotion, DistanceBarrier
from safe_envs.contract import (
    CONTRACT,
    EnvContractError,
    ForecastsBarriers,
    HasBarrierMotion,
    HasCost,
    HasModel,
    HasModelPrior,
    HasOperatingBox,
    HasSafety,
    HasStaticBarriers,
    HasStepPeriod,
    KeepsBarriersAtBounds,
    MeasuresAgents,
    SensesAgents,
    contract_provider,
    has_contract,
    read_contract,
)
from safe_envs.external import ExternalAgent, RelativeMeasurements
from safe_envs.models import ControlAffineModel, LinearModel, ModelPrior, QuadraticCost, zoh_discretize
from safe_envs.safety import SafetySpec

__all__ = [
    "AffineBarrier",
    "Barrier",
    "BarrierMotion",
    "CONTRACT",
    "ControlAffineModel",
    "DistanceBarrier",
    "EnvContractError",
    "ExternalAgent",
    "ForecastsBarriers",
    "HasBarrierMotion",
    "HasCost",
    "HasModel",
    "HasModelPrior",
    "HasOperatingBox",
    "HasSafety",
    "HasStaticBarriers",
    "HasStepPeriod",
    "KeepsBarriersAtBounds",
    "LinearModel",
    "MeasuresAgents",
    "ModelPrior",
    "QuadraticCost",
    "RelativeMeasurements",
    "SafetySpec",
    "SensesAgents",
    "contract_provider",
    "has_contract",
    "read_contract",
    "zoh_discretize",
]
