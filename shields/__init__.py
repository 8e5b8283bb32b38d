"""Safety shields: wrappers that minimally modify any agent's action so the env stays safe.

* :class:`CBFShield` -- the discrete-time (high-order) ZCBF-QP on a known linear model (§3.3.1, §4.2.2).
* :class:`ARCBFShield` -- the adaptive robustified CBF of §3.4: safe while it learns an unknown linear plant
  with :class:`ExperienceReplayIdentifier` (3.15)-(3.27).
* :class:`LZCBFShield` -- the learning-enabled ZCBF of §4.3 for other agents of unknown behaviour, with one
  :class:`SafetyAwareIdentifier` (4.22)-(4.31) per risky agent.
* :class:`InfoGapCBFShield` -- the distributed multi-agent ZCBF of §5.3 with the info-gap split (5.27).
* :class:`VecCBFShield`, :class:`VectorCBFShield` -- the same for SB3 / gymnasium vector envs, certifying all
  sub-envs in one vectorized call (:class:`BatchCBFFilter`).
* :class:`TorchCBFFilter` -- the one-input batched certification on torch tensors (``device=``), for training
  loops on a GPU.
* :class:`BarrierCost` -- the barrier-augmented reward of chapter 2, (2.10).
* :class:`SafetyLayerShield` -- the model-free safety layer of Dalal et al. (2018), a baseline: learned rows, no
  guarantee (``certified`` is always ``False``).
* :class:`ShieldLoggerCallback` -- logs interventions, infeasibility and violations to SB3's logger.
* :func:`certify`, :func:`certified_gains` -- where a CBF shield's guarantee holds (:class:`Certificate`).

Every shield is :class:`ShieldWrapper` around an :class:`ActionFilter` (:mod:`shields.base`) and reports a
:class:`ShieldReport` in ``info["shield"]``; what each reads of an env is declared in :mod:`safe_envs.spec`.

The package is in layers, each importing only those before it: :mod:`shields.core` (gains, rows, QP, kernels,
tolerances), :mod:`shields.certificate` (the proofs and the sets they keep), :mod:`shields.base` and
:mod:`shields.transforms` (the wrapper), :mod:`shields.filters` (one module per shield), :mod:`shields.registry`
(the shields by name), :mod:`shields.vector` (batched shields, torch) and :mod:`shields.integrations` (SB3,
PettingZoo). Every name below is imported on first use, so ``import shields`` loads neither SB3 nor torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_MODULES = {
    "REPORT_KEYS": "shields.base",
    "ActionFilter": "shields.base",
    "InfoReport": "shields.base",
    "ShieldReport": "shields.base",
    "ShieldWrapper": "shields.base",
    "Certificate": "shields.certificate",
    "Polytope": "shields.certificate",
    "UncertifiedShieldWarning": "shields.certificate",
    "InvalidActionError": "shields.core.errors",
    "ShieldError": "shields.core.errors",
    "ModelMismatchWarning": "shields.monitor",
    "ProjectionQP": "shields.core.qp",
    "CBFRows": "shields.core.rows",
    "relative_degree": "shields.core.rows",
    "ARCBFFilter": "shields.filters.arcbf",
    "ARCBFShield": "shields.filters.arcbf",
    "BarrierCost": "shields.filters.barrier_cost",
    "barrier_cost": "shields.filters.barrier_cost",
    "CBFFilter": "shields.filters.cbf",
    "CBFShield": "shields.filters.cbf",
    "certified_gains": "shields.filters.cbf",
    "certify": "shields.filters.cbf",
    "ExperienceReplayIdentifier": "shields.filters.identifier",
    "InfoGapCBFShield": "shields.filters.infogap",
    "InfoGapFilter": "shields.filters.infogap",
    "LZCBFFilter": "shields.filters.lzcbf",
    "LZCBFShield": "shields.filters.lzcbf",
    "SafetyAwareIdentifier": "shields.filters.lzcbf",
    "NotFittedError": "shields.filters.safety_layer",
    "SafetyLayerFilter": "shields.filters.safety_layer",
    "SafetyLayerShield": "shields.filters.safety_layer",
    "BatchCBFFilter": "shields.vector.batch_cbf",
    "VectorCBFShield": "shields.vector.batch_cbf",
    "TorchCBFFilter": "shields.vector.torch_filter",
    "ShieldLoggerCallback": "shields.integrations.callbacks",
    "VecCBFShield": "shields.integrations.sb3_vec_env",
}
"""Each public name -> the module that defines it (torch and SB3 load only with the names that need them)."""

__all__ = [
    "ARCBFFilter",
    "ARCBFShield",
    "ActionFilter",
    "BarrierCost",
    "BatchCBFFilter",
    "CBFFilter",
    "CBFRows",
    "CBFShield",
    "Certificate",
    "ExperienceReplayIdentifier",
    "InfoGapCBFShield",
    "InfoGapFilter",
    "InfoReport",
    "InvalidActionError",
    "LZCBFFilter",
    "LZCBFShield",
    "ModelMismatchWarning",
    "Polytope",
    "ProjectionQP",
    "REPORT_KEYS",
    "NotFittedError",
    "SafetyAwareIdentifier",
    "SafetyLayerFilter",
    "SafetyLayerShield",
    "ShieldError",
    "ShieldLoggerCallback",
    "ShieldReport",
    "ShieldWrapper",
    "TorchCBFFilter",
    "UncertifiedShieldWarning",
    "VecCBFShield",
    "VectorCBFShield",
    "barrier_cost",
    "certified_gains",
    "certify",
    "relative_degree",
]

if TYPE_CHECKING:  # the real classes, for type checkers and IDEs
    from shields.base import REPORT_KEYS, ActionFilter, InfoReport, ShieldReport, ShieldWrapper
    from shields.certificate import Certificate, Polytope, UncertifiedShieldWarning
    from shields.core.errors import InvalidActionError, ShieldError
    from shields.core.qp import ProjectionQP
    from shields.core.rows import CBFRows, relative_degree
    from shields.filters.arcbf import ARCBFFilter, ARCBFShield
    from shields.filters.barrier_cost import BarrierCost, barrier_cost
    from shields.filters.cbf import CBFFilter, CBFShield, certified_gains, certify
    from shields.filters.identifier import ExperienceReplayIdentifier
    from shields.filters.infogap import InfoGapCBFShield, InfoGapFilter
    from shields.filters.lzcbf import LZCBFFilter, LZCBFShield, SafetyAwareIdentifier
    from shields.filters.safety_layer import NotFittedError, SafetyLayerFilter, SafetyLayerShield
    from shields.integrations.callbacks import ShieldLoggerCallback
    from shields.integrations.sb3_vec_env import VecCBFShield
    from shields.monitor import ModelMismatchWarning
    from shields.vector.batch_cbf import BatchCBFFilter, VectorCBFShield
    from shields.vector.torch_filter import TorchCBFFilter


def __getattr__(name: str) -> Any:
    """Import a public name's module on first use, and keep the name (later lookups skip this function)."""
    module = _MODULES.get(name)
    if module is None:
        raise AttributeError(f"module 'shields' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_MODULES))
