"""The thesis' controllers and learners, each with SB3's ``predict`` signature.

* :class:`LQR`, the nominal controller.
* :class:`SafeOffPolicyRL`, Algorithm 1 (chapter 2), with :class:`SafeBehaviour` for its data.
"""

from agents.lqr import LQR
from agents.safe_off_policy import InsufficientDataError, NotConvergedError, SafeBehaviour, SafeOffPolicyRL

__all__ = ["LQR", "InsufficientDataError", "NotConvergedError", "SafeBehaviour", "SafeOffPolicyRL"]
