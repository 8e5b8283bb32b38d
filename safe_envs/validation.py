"""Checks of user input shared by the envs, the shields and the agents: numbers and actions.

Every check raises ``ValueError`` naming the owner, the argument and the bad value (no ``assert``: ``python -O``
strips it).

Example:
    >>> import gymnasium as gym
    >>> check = ActionCheck("CBFShield", gym.spaces.Box(-1.0, 1.0, shape=(2,)))
    >>> check([0.5, 3.0]).tolist()
    [0.5, 1.0]
    >>> check([float("nan"), 0.0])
    Traceback (most recent call last):
    ...
    ValueError: CBFShield: action must be finite, got [nan, 0.0]
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["ActionCheck", "all_finite", "as_vector", "clip_into", "derivative_bounds", "is_positive", "number",
           "require_finite", "require_hashable_key", "require_positive"]


def clip_into(values: np.ndarray, low: Any, high: Any) -> np.ndarray:
    """``np.clip(values, low, high)``, element for element (the maximum with ``low``, then the minimum with ``high``,
    as numpy's ``clip`` computes it; NaN stays NaN), without ``clip``'s argument handling: the envs and shields
    clip at every step."""
    return np.minimum(np.maximum(values, low), high)


def all_finite(array: np.ndarray) -> bool:
    """``bool(np.all(np.isfinite(array)))`` for a float array; for a few entries in plain floats, which skips numpy's
    reduction machinery (the envs build and validate barriers and agents at every step, and the shields every
    action)."""
    if array.size <= 32:
        return all(map(math.isfinite, array.ravel().tolist()))
    return bool(np.isfinite(array).all())


def number(value: Any) -> Any:
    """A numpy scalar or 0-d array as its Python number; anything else unchanged (the envs' parameters take numpy
    values wherever they take numbers)."""
    if isinstance(value, np.generic) or (isinstance(value, np.ndarray) and value.ndim == 0):
        return value.item()
    return value


def is_positive(value: Any) -> bool:
    """Whether ``value`` is a real number (not a bool; a numpy scalar or 0-d array counts), finite and ``> 0``."""
    value = number(value)
    return bool(isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)
                and math.isfinite(value) and value > 0)


def require_positive(owner: str, name: str, value: Any, unit: str = "") -> None:
    """Raise ``ValueError`` naming ``owner`` and ``name`` unless ``value`` is a finite number ``> 0``."""
    if not is_positive(value):
        suffix = f" ({unit})" if unit else ""
        raise ValueError(f"{owner}: {name} must be a finite number > 0{suffix}, got {value!r}")


def require_finite(owner: str, name: str, value: Any) -> None:
    """Raise ``ValueError`` naming ``owner`` and ``name`` unless every entry of ``value`` is finite."""
    if not np.all(np.isfinite(np.asarray(value, dtype=np.float64))):
        raise ValueError(f"{owner}: {name} must be finite, got {value!r}")


class ActionCheck:
    """The action checks for one ``Box`` space: finite, of the space's size, clipped into its bounds.

    ``check(action)`` returns the action as a flat float64 array; :meth:`batch` does the same for
    ``(n_envs, size)`` actions. A NaN, an inf or a wrong size raises ``ValueError`` naming ``owner`` and
    showing the action. Clipping is the documented behaviour: SB3 policies propose out-of-bounds actions.
    """

    def __init__(self, owner: str, space: gym.spaces.Box, error: type[ValueError] = ValueError):
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"{owner} needs a Box action space, got {space}")
        self.owner = owner
        self.error = error  # what a bad action raises: a ValueError, or a subclass the caller names
        self.shape = space.shape
        self.size = int(np.prod(space.shape))
        self.low = space.low.reshape(-1).astype(np.float64)
        self.high = space.high.reshape(-1).astype(np.float64)
        self._scalar = self.size == 1
        self._low_scalar = float(self.low[0]) if self.size else 0.0
        self._high_scalar = float(self.high[0]) if self.size else 0.0

    def __call__(self, action: Any) -> np.ndarray:
        if self._scalar and isinstance(action, np.ndarray) and action.size == 1:  # the fast path of one input
            value = float(action.item())
            if not math.isfinite(value):
                raise self.error(f"{self.owner}: action must be finite, got {action!r}")
            return np.array([min(max(value, self._low_scalar), self._high_scalar)])
        u = np.asarray(action, dtype=np.float64)
        if u.size != self.size:
            raise self.error(f"{self.owner}: action must have shape {self.shape}, got shape {u.shape}: {action!r}")
        if not all_finite(u):
            raise self.error(f"{self.owner}: action must be finite, got {action!r}")
        return clip_into(u.reshape(-1), self.low, self.high)

    def batch(self, actions: Any) -> np.ndarray:
        """``(n_envs, size)`` float64 actions, each checked and clipped as by ``check(action)``."""
        u = np.asarray(actions, dtype=np.float64)
        count = u.shape[0] if u.ndim else 0
        if u.size != count * self.size:
            raise self.error(f"{self.owner}: actions must have shape (n_envs, {self.size}), got {np.shape(actions)}")
        u = u.reshape(count, self.size)
        if not all_finite(u):
            raise self.error(f"{self.owner}: actions must be finite, got {actions!r}")
        return np.clip(u, self.low, self.high)


def as_vector(name: str, value, length: int | None = None) -> np.ndarray:
    """A read-only float64 copy of ``value`` (the spec's records are immutable, so shields may cache by them)."""
    array = np.array(value, dtype=np.float64)
    if array.ndim != 1 or (length is not None and array.shape[0] != length):
        want = f"shape ({length},)" if length is not None else "a 1-D array"
        raise ValueError(f"{name} must be {want}, got shape {array.shape}")
    if not all_finite(array):
        raise ValueError(f"{name} must be finite, got {array}")
    array.setflags(write=False)
    return array


def derivative_bounds(name: str, value: Any, ndim: int) -> tuple[np.ndarray, np.ndarray]:
    """Element-wise bounds ``(low, high)`` on a derivative: two finite arrays of ``ndim`` dimensions and one shape,
    ``low <= high`` (read-only)."""
    try:
        low, high = (np.array(v, dtype=np.float64) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (low, high) of arrays of numbers, got {value!r}") from None
    if (low.shape != high.shape or low.ndim != ndim or not low.size or not np.all(np.isfinite(low))
            or not np.all(np.isfinite(high)) or np.any(low > high)):
        shape = "(n,)" if ndim == 1 else "(n, n)"
        raise ValueError(f"{name} must be (low, high), two finite {shape} arrays with low <= high, got {value!r}")
    for bound in (low, high):
        bound.setflags(write=False)
    return low, high



def require_hashable_key(owner: str, key: Any) -> None:
    """Raise ``TypeError`` unless ``key`` is hashable (``None`` is)."""
    try:
        hash(key)
    except TypeError:
        raise TypeError(f"{owner}: key must be hashable (a tuple of numbers and strings, say), got "
                        f"{type(key).__name__}") from None
