"""Safety shields: wrappers that minimally modify any agent's action so the env stays safe.

* :class:`CBFShield` -- the discrete-time (high-order) ZCBF-QP on a known linear model (§3.3.1, §4.2.2).
* :class:`BarrierCost` -- the barrier-augmented reward of chapter 2, (2.10).
* :class:`ShieldLoggerCallback` -- logs interventions, infeasibility and violations to SB3's logger.
"""

from shields.barrier_cost import BarrierCost, barrier_cost
from shields.cbf import CBFFilter, CBFShield, relative_degree
from shields.qp import ProjectionQP

__all__ = [
    "BarrierCost",
    "CBFFilter",
    "CBFShield",
    "ProjectionQP",
    "ShieldLoggerCallback",
    "barrier_cost",
    "relative_degree",
]


def __getattr__(name):
    """Import ``ShieldLoggerCallback`` lazily: it needs stable-baselines3, the shields do not."""
    if name == "ShieldLoggerCallback":
        from shields.callbacks import ShieldLoggerCallback

        return ShieldLoggerCallback
    raise AttributeError(f"module 'shields' has no attribute {name!r}")
