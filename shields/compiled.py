"""The batched kernels compiled with numba (the ``fast`` extra): one pass over the sub-envs, no temporaries.

:class:`CompiledIntervalKernel` is :class:`~shields.batch_kernels.IntervalKernel` (one input) as a single loop
over the sub-envs: for each, its rows ``B_j``, the verification thresholds, the interval, the clip, the rounding
to the action dtype and the check of the executed action, all in registers. It makes the same decisions with the
same arithmetic (the thresholds of :mod:`shields.batch_kernels`' step 2, the near band of its step 3, the codes
``PASSED``, ``CLIPPED``, ``PENDING``), with one difference that makes it closer to the per-env filter: ``B_j``
is accumulated as :meth:`shields.rows.CBFRows.offsets` accumulates it (``K x`` column by column, then the
offsets left to right), so its rows are the per-env filter's bit for bit, where the numpy kernel's matrix
product can differ in the last bit.

:func:`two_input_projection` is :func:`shields.projection.project_two_inputs` (the exact active-set QP for two
inputs) as a loop over the problems.

numba is optional. :data:`AVAILABLE` says whether it is importable; without it the numpy kernels run, which make
the same decisions (tested against each other). The first call in a process compiles each kernel (about a second)
unless numba's on-disk cache holds it (``cache=True``: next to this file, or in the user's cache directory
when this one is read-only).
"""

from __future__ import annotations

import importlib.util
from typing import Any

import numpy as np

from shields.batch_kernels import NEAR_BAND, THRESHOLD_MARGIN, IntervalKernel, KernelResult
from shields.qp import ROUNDING_MARGIN
from shields.rows import StackedRows

__all__ = ["AVAILABLE", "CompiledIntervalKernel"]

AVAILABLE = importlib.util.find_spec("numba") is not None
"""Whether numba is installed (``pip install "safe-cbf-shields[fast]"``)."""

ROUNDED_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))
"""The action dtypes the compiled kernel rounds to; any other runs the numpy kernel."""

_compiled: dict = {}


def _jit(name: str):
    """The compiled function ``name`` (compiled on first use, so importing this module never needs numba)."""
    function = _compiled.get(name)
    if function is None:
        import numba

        function = _compiled[name] = numba.njit(cache=True, nogil=True, error_model="numpy")(_SOURCES[name])
    return function


def _interval_loop(table, owner, counts, states, u, d, d_next, scalars, executed, min_residual, correction, rounded,
                   code, order):
    """The loop of :meth:`CompiledIntervalKernel.certify`.

    ``table`` ``(M, n + 6)``: per row (the kernel's order: ``a > 0``, ``a < 0``, ``a == 0``) the columns of ``K``,
    then ``f_d``, ``f_next``, ``robust``, ``a``, the thresholds' constant and divisor. ``counts``: the positive
    and the nonzero rows, and whether the offsets are static (row 0 of ``d`` for every sub-env). ``scalars``:
    ``low``, ``high``, ``ulp``, and 1.0 to round to float32. Writes ``executed`` (float64, and in the action
    dtype ``rounded``), ``min_residual``, ``correction`` (``|executed - u|``), ``code``, and ``order``: the clipped
    sub-envs from the front, the pending ones from the back. Returns ``(clipped, pending)``, their numbers.

    A row that is not a number (a NaN state or offset) leaves its sub-env pending, as the numpy kernel does, where
    its NaN spreads through ``max`` and fails every comparison: ``max`` here would skip it.
    """
    rows = table.shape[0]
    n = table.shape[1] - 6
    positive, nonzero, static = counts[0], counts[1], counts[2] != 0
    low, high, ulp, to_float32 = scalars[0], scalars[1], scalars[2], scalars[3] != 0.0
    B = np.empty(rows)
    clipped, pending = 0, 0
    for e in range(u.shape[0]):
        o = 0 if static else e
        lo, hi, zero_ok, number = -np.inf, np.inf, True, True
        for j in range(rows):
            value = states[e, 0] * table[j, 0]
            for k in range(1, n):
                value = value + states[e, k] * table[j, k]
            value = value + table[j, n] * d[o, owner[j]]
            value = value + table[j, n + 1] * d_next[o, owner[j]]
            value = value + table[j, n + 2]
            B[j] = value
            threshold = abs(value) * THRESHOLD_MARGIN
            threshold = threshold + value
            threshold = threshold + table[j, n + 4]
            threshold = threshold / table[j, n + 5]
            number = number and threshold == threshold
            if j < positive:
                lo = max(lo, threshold)
            elif j < nonzero:
                hi = min(hi, threshold)
            elif not threshold <= 0.0:
                zero_ok = False
        lo_checked = max(lo, low)
        hi_checked = min(hi, high)
        x = u[e]
        passing = lo_checked <= x <= hi_checked and zero_ok and number
        if not passing and number and lo_checked - NEAR_BAND * (1.0 + abs(lo_checked)) <= x <= \
                hi_checked + NEAR_BAND * (1.0 + abs(hi_checked)) and low <= x <= high:
            passing = True  # shields.qp.holds on the per-env filter's rows, which B is bit for bit
            for j in range(rows):
                au = x * table[j, n + 3]
                if not au - B[j] >= ROUNDING_MARGIN * (1.0 + abs(au) + abs(B[j])):
                    passing = False
        if passing:
            value = x
            code[e] = 0
        else:
            value = min(max(x, max(lo + ulp, low)), min(hi - ulp, high))
            if to_float32:
                value = float(np.float32(value))
            if lo_checked <= value <= hi_checked and zero_ok and number:
                code[e] = 1
                order[clipped] = e
                clipped += 1
            else:
                code[e] = 2
                pending += 1
                order[u.shape[0] - pending] = e
        smallest = np.inf
        for j in range(rows):
            smallest = min(smallest, value * table[j, n + 3] - B[j])
        executed[e] = value
        min_residual[e] = smallest if number else np.nan
        correction[e] = abs(value - x)
        rounded[e] = value
    return clipped, pending


_SOURCES = {"interval": _interval_loop}


class CompiledIntervalKernel(IntervalKernel):
    """:class:`~shields.batch_kernels.IntervalKernel` with :meth:`certify` compiled (module docstring).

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
        self._loop = _jit("interval")

    def certify(self, states: np.ndarray, u: np.ndarray, d: np.ndarray, d_next: np.ndarray) -> KernelResult:
        """As :meth:`IntervalKernel.certify <shields.batch_kernels.IntervalKernel.certify>`; the result also holds
        the executed actions in the action dtype (``rounded``) and the clipped and pending sub-envs' indices."""
        count = len(u)
        static = d.strides[0] == 0 and d_next.strides[0] == 0 and count > 0
        if static:  # the same offsets for every sub-env (a native vector env's stride-0 arrays): read row 0
            d, d_next = d[:1], d_next[:1]
        outputs = np.empty((3, count))  # executed, min_residual, correction
        rounded, code, order = np.empty(count, dtype=self.dtype), np.empty(count, dtype=np.int8), \
            np.empty(count, dtype=np.int64)
        clipped, pending = self._loop(self.table, self.owner64, self.counts[static],
                                      np.ascontiguousarray(states, dtype=np.float64),
                                      np.ascontiguousarray(u, dtype=np.float64),
                                      np.ascontiguousarray(d, dtype=np.float64),
                                      np.ascontiguousarray(d_next, dtype=np.float64), self.scalars, outputs[0],
                                      outputs[1], outputs[2], rounded, code, order)
        result = KernelResult(outputs[0], code, outputs[1])
        result.rounded, result.correction = rounded, outputs[2]
        result.clipped, result.pending = order[:clipped], order[count - pending:]
        return result
