"""The batched kernels compiled with numba (the ``fast`` extra): one pass over the sub-envs, no temporaries.

:class:`CompiledIntervalKernel` is :class:`~shields.core.batch_kernels.IntervalKernel` (one input) as a single loop
over the sub-envs: for each, its rows ``B_j``, the verification thresholds, the interval, the clip, the rounding
to the action dtype and the check of the executed action, all in registers. It makes the same decisions with the
same arithmetic (the thresholds of :mod:`shields.core.batch_kernels`' step 2, the near band of its step 3, the codes
``PASSED``, ``CLIPPED``, ``PENDING``), with one difference that makes it closer to the per-env filter: ``B_j``
is accumulated as :meth:`shields.core.rows.CBFRows.offsets` accumulates it (``K x`` column by column, then the
offsets left to right), so its rows are the per-env filter's bit for bit, where the numpy kernel's matrix
product can differ in the last bit.

:class:`CompiledTwoInputKernel` certifies two inputs the way ``BatchCBFFilter.certify_affine`` does in numpy:
the rows, the check of the nominal action (:func:`shields.core.qp.holds`), for the others the exact active-set QP of
:func:`shields.core.projection.project_two_inputs` on the rows tightened by the float margin, the rounding, and the
check of the executed action, per sub-env in one loop (:mod:`shields.core._compiled_loops`).

numba is optional. :data:`AVAILABLE` says whether it is importable; without it the numpy kernels run, which make
the same decisions (tested against each other). The first call in a process compiles each kernel (about a second)
unless numba's on-disk cache holds it (``cache=True``: next to this file, or in the user's cache directory
when this one is read-only).
"""

from __future__ import annotations

import importlib.util
from typing import Any

import numpy as np

from shields.core.batch_kernels import IntervalKernel, KernelResult
from shields.core.rows import StackedRows
from shields.core.types import KERNELS, Kernel

__all__ = ["AVAILABLE", "KERNELS", "CompiledIntervalKernel", "CompiledTwoInputKernel", "compiles"]

AVAILABLE = importlib.util.find_spec("numba") is not None
"""Whether numba is installed (``pip install "safe-cbf-shields[fast]"``)."""

ROUNDED_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))
"""The action dtypes the compiled kernels round to; any other runs the numpy kernels."""

"""The ``kernel=`` choices of the CBF filters: ``"numba"`` the compiled kernels, ``"numpy"`` the uncompiled ones
(numpy, or plain Python floats for the single filter's closed form), ``"auto"`` the compiled ones when numba is
installed. Both make the same decisions (tested)."""


def compiles(kernel: Kernel, dtype: Any, name: str) -> bool:
    """Whether ``kernel`` runs the compiled kernels for actions of ``dtype``.

    Raises:
        ValueError: ``kernel`` is not one of :data:`KERNELS`.
        ImportError: ``kernel="numba"`` without numba installed.
    """
    if kernel not in KERNELS:
        raise ValueError(f"{name}: kernel={kernel!r}; choose one of {KERNELS}")
    if kernel == "numba" and not AVAILABLE:
        raise ImportError(f'{name}(kernel="numba") needs numba: pip install "safe-cbf-shields[fast]"')
    return kernel != "numpy" and AVAILABLE and np.dtype(dtype) in ROUNDED_DTYPES


def _arrays(*arrays) -> list:
    """Contiguous float64 copies where needed (no copy of an array that already is one)."""
    return [np.ascontiguousarray(array, dtype=np.float64) for array in arrays]


def _static_offsets(d: np.ndarray, d_next: np.ndarray, count: int) -> tuple:
    """``(static, d, d_next)``: a native vector env's stride-0 offsets (the same for every sub-env) as row 0."""
    static = d.strides[0] == 0 and d_next.strides[0] == 0 and count > 0
    return (True, d[:1], d_next[:1]) if static else (False, d, d_next)


class CompiledIntervalKernel(IntervalKernel):
    """:class:`~shields.core.batch_kernels.IntervalKernel` with :meth:`certify` compiled (module docstring).

    Raises:
        ImportError: numba is not installed.
        TypeError: the action dtype is neither float32 nor float64 (the numpy kernel handles the others).
    """

    def __init__(self, stack: StackedRows, low: float, high: float, ulp: float, dtype: Any):
        if not AVAILABLE:
            raise ImportError('CompiledIntervalKernel needs numba: pip install "safe-cbf-shields[fast]"')
        super().__init__(stack, low, high, ulp, dtype)
        if self.dtype not in ROUNDED_DTYPES:
            raise TypeError(f"CompiledIntervalKernel: action dtype {self.dtype}; float32 and float64 only")
        self.table = np.ascontiguousarray(np.hstack([self.K, self.f_d, self.f_next, self.robust, self.a,
                                                     self.threshold_constant, self.divisor]), dtype=np.float64)
        self.owner64 = np.ascontiguousarray(self.owner, dtype=np.int64)
        self.scalars = np.array([self.low, self.high, self.ulp, float(self.dtype == np.float32)])
        self.counts = [np.array([self.positive, self.positive + self.negative, static], dtype=np.int64)
                       for static in (0, 1)]
        from shields.core._compiled_loops import interval_loop

        self._loop = interval_loop

    def certify(self, states: np.ndarray, u: np.ndarray, d: np.ndarray, d_next: np.ndarray) -> KernelResult:
        """As :meth:`IntervalKernel.certify <shields.core.batch_kernels.IntervalKernel.certify>`; the result also holds
        the executed actions in the action dtype (``rounded``) and the clipped and pending sub-envs' indices."""
        count = len(u)
        static, d, d_next = _static_offsets(d, d_next, count)
        outputs = np.empty((3, count))  # executed, min_residual, correction
        rounded, code = np.empty(count, dtype=self.dtype), np.empty(count, dtype=np.int8)
        indices = np.empty((2, count), dtype=np.int64)
        clipped, pending = self._loop(self.table, self.owner64, self.counts[static], *_arrays(states, u, d, d_next),
                                      self.scalars, outputs, rounded, code, indices)
        result = KernelResult(outputs[0], code, outputs[1])
        result.rounded, result.correction = rounded, outputs[2]
        result.clipped, result.pending = indices[0, :clipped], indices[1, :pending]
        return result


class CompiledTwoInputKernel:
    """Two inputs, compiled (module docstring): ``certify(states, u, d, d_next)`` for ``E`` sub-envs.

    Args:
        stack: the stacked rows (``stack.a`` of shape ``(M, 2)``).
        low, high: ``(2,)`` the action bounds (values of the action dtype).
        ulp: the float margin of the action dtype (:func:`shields.base.float_margin`).
        dtype: the action dtype, float32 or float64.

    Raises:
        ImportError: numba is not installed.
        ValueError: the rows are not of two inputs.
        TypeError: the action dtype is neither float32 nor float64.
    """

    def __init__(self, stack: StackedRows, low, high, ulp: float, dtype: Any):
        if not AVAILABLE:
            raise ImportError('CompiledTwoInputKernel needs numba: pip install "safe-cbf-shields[fast]"')
        if stack.a.shape[1] != 2:
            raise ValueError(f"CompiledTwoInputKernel: two inputs only, the rows have {stack.a.shape[1]}")
        self.dtype = np.dtype(dtype)
        if self.dtype not in ROUNDED_DTYPES:
            raise TypeError(f"CompiledTwoInputKernel: action dtype {self.dtype}; float32 and float64 only")
        self.stack = stack
        self.a = np.ascontiguousarray(stack.a, dtype=np.float64)
        self.table = np.ascontiguousarray(np.column_stack([stack.K, stack.f_d, stack.f_next, stack.robust]),
                                          dtype=np.float64)
        self.owner = np.ascontiguousarray(stack.owner, dtype=np.int64)
        low, high = np.asarray(low, dtype=np.float64).reshape(2), np.asarray(high, dtype=np.float64).reshape(2)
        self.scalars = np.array([low[0], low[1], high[0], high[1], float(ulp), float(self.dtype == np.float32)])
        from shields.core._compiled_loops import two_input_loop

        self._loop = two_input_loop

    def certify(self, states: np.ndarray, u: np.ndarray, d: np.ndarray, d_next: np.ndarray) -> KernelResult:
        """``u`` ``(E, 2)`` float64 values of the action dtype. The result's ``executed`` and ``rounded`` are
        ``(E, 2)``; its code :data:`~shields.core.batch_kernels.CLIPPED` marks the projected sub-envs, listed in
        ``clipped``."""
        count = len(u)
        static, d, d_next = _static_offsets(d, d_next, count)
        executed, rounded = np.empty((count, 2)), np.empty((count, 2), dtype=self.dtype)
        min_residual, correction = np.empty(count), np.empty(count)
        code, indices = np.empty(count, dtype=np.int8), np.empty((2, count), dtype=np.int64)
        projected, pending = self._loop(self.a, self.table, self.owner, static, *_arrays(states, u, d, d_next),
                                        self.scalars, executed, rounded, min_residual, correction, code, indices[0],
                                        indices[1])
        result = KernelResult(executed, code, min_residual)
        result.rounded, result.correction = rounded, correction
        result.clipped, result.pending = indices[0, :projected], indices[1, :pending]
        return result
