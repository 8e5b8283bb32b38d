"""The thesis' controllers and learners, each with SB3's ``predict`` signature.

Now: :class:`LQR`, the nominal controller. Later issues add Algorithms 1-4.
"""

from agents.lqr import LQR

__all__ = ["LQR"]
