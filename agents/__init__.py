"""The thesis' controllers and learners, each with SB3's ``predict`` signature.

* :class:`LQR`, the nominal controller.
* :class:`SafeOffPolicyRL`, Algorithm 1 (chapter 2), with :class:`SafeBehaviour` for its data.
* :class:`SafeStableOffPolicyRL`, Algorithm 2 (chapter 3): AR-CBF-shielded data, off-policy iteration (3.36).
* :class:`BarrierCertifiedController`, Algorithm 3 (chapter 4): LQR nominal through the L-ZCBF shield.
* :class:`InfoGapSwarmController`, Algorithm 4 (chapter 5): LQR nominals through the info-gap shield.
"""

from agents.barrier_certified import BarrierCertifiedController
from agents.info_gap_swarm import InfoGapSwarmController
from agents.lqr import LQR
from agents.safe_off_policy import InsufficientDataError, NotConvergedError, SafeBehaviour, SafeOffPolicyRL
from agents.safe_stable_off_policy import SafeStableOffPolicyRL

__all__ = ["BarrierCertifiedController", "InfoGapSwarmController", "LQR", "InsufficientDataError", "NotConvergedError",
           "SafeBehaviour", "SafeOffPolicyRL", "SafeStableOffPolicyRL"]
