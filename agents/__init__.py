"""The thesis' controllers and learners, each with SB3's ``predict`` signature.

* :class:`LQR`, the nominal controller.
* :class:`SafeOffPolicyRL`, Algorithm 1 (chapter 2), with :class:`SafeBehaviour` for its data.
* :class:`SafeStableOffPolicyRL`, Algorithm 2 (chapter 3): AR-CBF-shielded data, off-policy iteration (3.36).
* :class:`BarrierCertifiedController`, Algorithm 3 (chapter 4): LQR nominal through the L-ZCBF shield.
* :class:`InfoGapSwarmController`, Algorithm 4 (chapter 5): LQR nominals through the info-gap shield.
* :class:`PPOLagrangian` and :class:`SACLagrangian`, the constrained-RL baselines (Ray et al. 2019; PID: Stooke et
  al. 2020; Ha et al. 2020), loaded on first use (they need SB3 and torch).
"""

from agents.barrier_certified import BarrierCertifiedController
from agents.info_gap_swarm import InfoGapSwarmController
from agents.lqr import LQR
from agents.safe_off_policy import InsufficientDataError, NotConvergedError, SafeBehaviour, SafeOffPolicyRL
from agents.safe_stable_off_policy import SafeStableOffPolicyRL

__all__ = ["BarrierCertifiedController", "InfoGapSwarmController", "LQR", "InsufficientDataError", "NotConvergedError",
           "PPOLagrangian", "SACLagrangian", "SafeBehaviour", "SafeOffPolicyRL", "SafeStableOffPolicyRL"]

_LAZY = {"PPOLagrangian": "agents.lagrangian", "LagrangeMultiplier": "agents.lagrangian",
         "SACLagrangian": "agents.sac_lagrangian"}


def __getattr__(name: str):
    """The names that need SB3 and torch, imported on first use (``import agents`` loads neither)."""
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'agents' has no attribute {name!r}")
