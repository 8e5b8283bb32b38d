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
* :class:`ShieldLoggerCallback` -- logs interventions, infeasibility and violations to SB3's logger.

Every shield is :class:`ShieldWrapper` around an :class:`ActionFilter` (:mod:`shields.base`) and reports a
:class:`ShieldReport` in ``info["shield"]``; what each reads of an env is declared in :mod:`safe_envs.spec`.
"""

from shields.arcbf import ARCBFFilter, ARCBFShield
from shields.barrier_cost import BarrierCost, barrier_cost
from shields.base import REPORT_KEYS, ActionFilter, InfoReport, ShieldReport, ShieldWrapper
from shields.cbf import CBFFilter, CBFShield
from shields.identifier import ExperienceReplayIdentifier
from shields.infogap import InfoGapCBFShield, InfoGapFilter
from shields.lzcbf import LZCBFFilter, LZCBFShield, SafetyAwareIdentifier
from shields.qp import ProjectionQP
from shields.rows import CBFRows, relative_degree
from shields.vec_cbf import BatchCBFFilter, VectorCBFShield

__all__ = [
    "REPORT_KEYS",
    "ARCBFFilter",
    "ActionFilter",
    "ARCBFShield",
    "BarrierCost",
    "BatchCBFFilter",
    "CBFFilter",
    "CBFRows",
    "CBFShield",
    "ExperienceReplayIdentifier",
    "InfoGapCBFShield",
    "InfoGapFilter",
    "InfoReport",
    "LZCBFFilter",
    "LZCBFShield",
    "ProjectionQP",
    "SafetyAwareIdentifier",
    "ShieldLoggerCallback",
    "ShieldReport",
    "ShieldWrapper",
    "TorchCBFFilter",
    "VecCBFShield",
    "VectorCBFShield",
    "barrier_cost",
    "relative_degree",
]


def __getattr__(name):
    """Import the SB3 and torch parts lazily: they need stable-baselines3 or torch, the shields do not."""
    if name == "ShieldLoggerCallback":
        from shields.callbacks import ShieldLoggerCallback

        return ShieldLoggerCallback
    if name == "VecCBFShield":
        from shields.vec_sb3 import VecCBFShield

        return VecCBFShield
    if name == "TorchCBFFilter":
        from shields.torch_filter import TorchCBFFilter

        return TorchCBFFilter
    raise AttributeError(f"module 'shields' has no attribute {name!r}")
