"""The shields' exceptions: one root, :class:`ShieldError`, under which every typed error of :mod:`shields`
derives, each keeping the built-in base it had, so ``except ValueError`` still catches what it caught.

Example:
    >>> import gymnasium as gym, numpy as np, safe_envs
    >>> from shields import CBFShield, InvalidActionError, ShieldError
    >>> env = CBFShield(gym.make("LinearExploration-v0"))
    >>> _ = env.reset(seed=0)
    >>> try:
    ...     env.step(np.array([np.nan], dtype=np.float32))
    ... except ShieldError as error:
    ...     print(type(error).__name__, isinstance(error, ValueError))
    InvalidActionError True
"""

from __future__ import annotations

__all__ = ["InvalidActionError", "ShieldError"]


class ShieldError(Exception):
    """The root of the shields' typed errors (catch it to catch any of them)."""


class InvalidActionError(ShieldError, ValueError):
    """An action a shield cannot certify: NaN or infinite, or of the wrong shape (the message names the shield
    and the action)."""
