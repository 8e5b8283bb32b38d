"""The shields' modes as ``Literal`` types and the few aliases their signatures share.

Each ``Literal`` is the one source of its mode's names: the runtime tuple a shield checks user input against
(``SOLVERS``, ``KERNELS``, ``KEEP_MODES``, ``ALLOCATIONS``, ``SHIELD_MODES``) is read from it with
``typing.get_args``, so the two cannot disagree.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Literal, TypeAlias, get_args

import numpy as np

__all__ = ["ALLOCATIONS", "KEEP_MODES", "KERNELS", "SHIELD_MODES", "SOLVERS", "Allocation", "Bounds", "Gains",
           "KeepMode", "Kernel", "ShieldMode", "Solver"]

Solver = Literal["auto", "closed-form", "daqp", "osqp"]
"""How the projection QP is solved (:class:`shields.core.qp.ProjectionQP`)."""
SOLVERS: tuple[Solver, ...] = get_args(Solver)

Kernel = Literal["auto", "numba", "numpy"]
"""Which implementation runs the one- and two-input closed forms (:mod:`shields.core.compiled`)."""
KERNELS: tuple[Kernel, ...] = get_args(Kernel)

KeepMode = Literal["auto", "barriers", "subset"]
"""What a CBF or AR-CBF shield keeps: the barriers' rows, a certified subset, or the first that is certified."""
KEEP_MODES: tuple[KeepMode, ...] = get_args(KeepMode)

Allocation = Literal["info-gap", "equal", "worst-case"]
"""How the info-gap shield splits each pair's gain between the two robots (5.27)."""
ALLOCATIONS: tuple[Allocation, ...] = get_args(Allocation)

ShieldMode = Literal["proposed", "executed", "penalty"]
"""What a learner trains on under a shield (:mod:`shields.integrations.training_modes`)."""
SHIELD_MODES: tuple[ShieldMode, ...] = get_args(ShieldMode)

Gains: TypeAlias = "float | Sequence[float] | Mapping[str, float] | np.ndarray | None"
"""Class-K gains (1/s): one for every barrier, one per barrier in order, one per barrier name, or ``None`` (each
barrier's own, else 1)."""

Bounds: TypeAlias = "tuple[np.ndarray, np.ndarray]"
"""``(low, high)``: element-wise bounds, float64 arrays of one shape."""
