"""Class-K gains ``alpha`` (1/s) of the CBF conditions (3.5)/(4.7)/(5.3): how a shield chooses them per barrier.

A shield's ``alpha`` is a number for every barrier, a sequence (one per barrier, in the spec's order) or a dict
by barrier name; ``None`` uses each barrier's own ``alpha`` (the thesis' tables, set by the env), else
:data:`DEFAULT_ALPHA`.

Example:
    >>> from safe_envs.spec import AffineBarrier
    >>> import numpy as np
    >>> wall = AffineBarrier("x <= 1", c=np.array([-1.0]), d=1.0, alpha=2.0)
    >>> barrier_gain(None, 0, wall), barrier_gain({"x <= 1": 0.5}, 0, wall), barrier_gain(3.0, 0, wall)
    (2.0, 0.5, 3.0)
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np

from safe_envs.validation import is_positive
from shields.core.types import Gains

__all__ = ["DEFAULT_ALPHA", "barrier_gain", "validate_alpha"]

DEFAULT_ALPHA = 1.0
"""Class-K gain (1/s) used when neither the shield's ``alpha`` nor the barrier suggests one."""


def validate_alpha(alpha: Gains, owner: str = "CBFShield") -> None:
    """Raise ``ValueError`` unless ``alpha`` is ``None``, a gain, a sequence or a dict of gains, all finite ``> 0``."""
    values: list = []
    if isinstance(alpha, dict):
        values = list(alpha.values())
    elif isinstance(alpha, (list, tuple, np.ndarray)):
        values = list(alpha)
    elif alpha is not None:
        values = [alpha]
    for value in values:
        if not is_positive(value):
            raise ValueError(f"{owner}: alpha must be finite numbers > 0 (1/s), got {alpha!r}")


def barrier_gain(alpha: Gains, index: int, barrier: Any) -> float:
    """Class-K gain (1/s) of the ``index``-th barrier: from ``alpha`` (number, sequence or dict by name), else
    the barrier's own ``alpha``, else :data:`DEFAULT_ALPHA`."""
    if isinstance(alpha, dict):
        if barrier.name in alpha:
            return float(alpha[barrier.name])
    elif isinstance(alpha, (list, tuple, np.ndarray)):
        if index >= len(alpha):
            raise ValueError(f"CBFShield: {len(alpha)} gains given for at least {index + 1} barriers")
        return float(alpha[index])
    elif alpha is not None:
        return float(cast(float, alpha))
    own = getattr(barrier, "alpha", None)
    return float(own) if own is not None else DEFAULT_ALPHA
