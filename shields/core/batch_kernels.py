"""The one-input batched CBF kernel: every sub-env's interval clip in a few whole-batch passes, numpy or torch.

With one input the rows ``a_j u >= b_j`` of affine barriers (:class:`~shields.core.rows.StackedRows`) are an interval
per sub-env, and the projection QP's solution is the nominal action clipped into it
(:func:`shields.core.qp.clip_to_interval`).
:class:`IntervalKernel` does that for ``E`` sub-envs at once, in the ``(M, E)`` layout (rows by sub-env, sub-envs
along the fast axis, so every reduction over rows is elementwise):

1. ``B = K X^T + f_d d + f_next d_next + robust``: one matrix product (static offsets, read as a stride-0 array
   from the native vector envs, are folded into a constant column).
2. **Verification thresholds** ``q_j = (B_j + m |B_j| + m (1 + |a_j| U)) / a_j`` with ``U = max(|low|, |high|)``
   and ``m = ROUNDING_MARGIN + 8 eps``: ``u >= max_{a_j>0} q_j`` and ``u <= min_{a_j<0} q_j`` imply every row
   ``a_j u - B_j >= ROUNDING_MARGIN (1 + |a_j u| + |B_j|)`` (:func:`shields.core.qp.holds`' test) in exact
   arithmetic: ``|a_j u| <= |a_j| U`` inside the bounds, and the 8 extra ulps cover the four roundings of
   ``q_j`` itself (each at most ``eps |q_j a_j|``). After this pass every check is a comparison of two
   ``E``-vectors.
3. A nominal action inside ``[lo, hi]`` passes unchanged (``solver == "none"``). One within ``1e-12`` of it,
   in the band where the conservative test and :func:`~shields.core.qp.holds` can disagree, is checked on its rows
   as the per-env filter checks it, the rows recomputed bit for bit as the per-env filter's. The others are
   clipped into the interval tightened by the float margin ``ulp`` (:func:`shields.base.float_margin`),
   rounded to the action dtype and checked again: the *executed* action is what is verified.
4. Sub-envs with an empty interval, a zero row ``0 u >= b`` that does not hold with the margin, or an executed
   action that fails the check are returned as ``pending``: the caller sends them through the per-env filter
   (DAQP, slack QP, backup action).

The rows are a matrix product here, where the per-env filter accumulates ``K x`` column by column, so ``B``
can differ from the per-env rows in the last bit, and the clip interval is the thresholds' (tighter than the
per-env ``(b_j + ulp |a_j|) / a_j`` by ``m (1 + |a_j| U + |B_j|) / |a_j|``, about 1e-13 relative). A clipped
float64 action can therefore differ from the per-env one by that much; a float32 action is the per-env one
except when an end lies that close to a float32 rounding boundary. Which sub-envs pass unchanged is the per-env
filter's decision exactly (step 3). The tests compare actions to 1e-9 and solver names exactly.

:class:`TorchIntervalKernel` runs the same passes on torch tensors (``device=``), for training loops whose
states and actions already live on an accelerator; it is tested on CPU torch against the numpy kernel.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from shields.core.rows import CBFRows, StackedRows
from shields.core.tolerances import NEAR_BAND, ROUNDING_MARGIN, THRESHOLD_MARGIN

__all__ = ["IntervalKernel", "KernelResult", "TorchIntervalKernel"]



PASSED, CLIPPED, PENDING = 0, 1, 2
"""Codes of :attr:`KernelResult.code`: passed unchanged, clipped in closed form, left for the per-env filter."""


class KernelResult:
    """What a kernel returns for ``E`` sub-envs (arrays of the kernel's library).

    Attributes:
        executed: ``(E,)`` the executed actions, float64 (values of the action dtype).
        code: ``(E,)`` int8, :data:`PASSED`, :data:`CLIPPED` or :data:`PENDING`.
        min_residual: ``(E,)`` ``min_j a_j u - B_j`` at the executed action.
        rounded, correction, clipped, pending: the executed actions in the action dtype, ``|executed - u|``, and
            the indices of the sub-envs with code :data:`CLIPPED` and :data:`PENDING`, where the kernel gives them
            (the compiled one, :mod:`shields.core.compiled`); ``None`` where the caller derives them.
    """

    __slots__ = ("clipped", "code", "correction", "executed", "min_residual", "pending", "rounded")

    def __init__(self, executed, code, min_residual):
        self.executed, self.code, self.min_residual = executed, code, min_residual
        self.rounded = self.correction = self.clipped = self.pending = None


class IntervalKernel:
    """The module's kernel in numpy for one :class:`~shields.core.rows.StackedRows` of one input.

    Args:
        stack: the stacked rows (``stack.a`` of shape ``(M, 1)``).
        low, high: the action bounds (floats of the action dtype).
        ulp: the float margin of the action dtype (:func:`shields.base.float_margin`).
        dtype: the action dtype.
    """

    def __init__(self, stack: StackedRows, low: float, high: float, ulp: float, dtype: Any):
        if stack.a.shape[1] != 1:
            raise ValueError(f"IntervalKernel: one input only, the rows have {stack.a.shape[1]}")
        a = stack.a[:, 0]
        order = np.concatenate([np.flatnonzero(a > 0), np.flatnonzero(a < 0), np.flatnonzero(a == 0)])
        self.stack, self.order = stack, order
        self.positive = int(np.count_nonzero(a > 0))
        self.negative = int(np.count_nonzero(a < 0))
        self.zero = len(a) - self.positive - self.negative
        self.a = a[order][:, None]
        self.K = np.ascontiguousarray(stack.K[order])
        self.f_d, self.f_next = stack.f_d[order][:, None], stack.f_next[order][:, None]
        self.robust, self.owner = stack.robust[order][:, None], stack.owner[order]
        self.low, self.high, self.ulp = float(low), float(high), float(ulp)
        bound = max(abs(self.low), abs(self.high))
        self.threshold_constant = THRESHOLD_MARGIN * (1.0 + np.abs(self.a) * bound)
        self.divisor = np.where(self.a == 0, 1.0, self.a)
        self.dtype = np.dtype(dtype)
        self._static: tuple | None = None  # (d row, d_next row, constant column) of the last static offsets

    # ------------------------------------------------------------------ the rows
    def offsets(self, states: np.ndarray, d: np.ndarray, d_next: np.ndarray) -> np.ndarray:
        """``B`` ``(M, E)`` in the kernel's row order, for states ``(E, n)`` and offsets ``(E, nb)``."""
        Kx = self.K @ states.T
        if d.strides[0] == 0 and d_next.strides[0] == 0:  # the same offsets for every sub-env
            return Kx + self._constant(d[0], d_next[0])
        return Kx + (self.f_d * d.T[self.owner] + self.f_next * d_next.T[self.owner] + self.robust)

    def _constant(self, d: np.ndarray, d_next: np.ndarray) -> np.ndarray:
        static = self._static
        if static is None or not (np.array_equal(static[0], d) and np.array_equal(static[1], d_next)):
            column = self.f_d * d[self.owner][:, None] + self.f_next * d_next[self.owner][:, None] + self.robust
            static = self._static = (d.copy(), d_next.copy(), column)
        return static[2]

    # ------------------------------------------------------------------ certifying
    def certify(self, states: np.ndarray, u: np.ndarray, d: np.ndarray, d_next: np.ndarray) -> KernelResult:
        """Certify the actions ``u`` ``(E,)`` (float64 values of the action dtype, inside the bounds)."""
        B = self.offsets(states, d, d_next)
        q = np.abs(B)  # the thresholds, built in place: (B + m |B| + m (1 + |a| U)) / a
        q *= THRESHOLD_MARGIN
        q += B
        q += self.threshold_constant
        q /= self.divisor
        p, n, count = self.positive, self.positive + self.negative, len(u)
        lo = q[:p].max(axis=0) if p else np.full(count, -np.inf)
        hi = q[p:n].min(axis=0) if n > p else np.full(count, np.inf)
        lo_checked, hi_checked = np.maximum(lo, self.low), np.minimum(hi, self.high)
        zero_ok = (q[n:] <= 0.0).all(axis=0) if self.zero else None  # 0 u >= B_j + margin: B_j must be < 0
        passing = u >= lo_checked
        passing &= u <= hi_checked
        if zero_ok is not None:
            passing &= zero_ok
        if not passing.all():
            near = ~passing & (u >= lo_checked - NEAR_BAND * (1.0 + np.abs(lo_checked))) & \
                (u <= hi_checked + NEAR_BAND * (1.0 + np.abs(hi_checked)))
            if near.any():
                passing |= self._holds_rowwise(u, states, d, d_next, near)
        lo += self.ulp  # the interval tightened by the float margin, then the bounds
        hi -= self.ulp
        np.maximum(lo, self.low, out=lo)
        np.minimum(hi, self.high, out=hi)
        executed = np.minimum(np.maximum(u, lo, out=lo), hi, out=hi).astype(self.dtype).astype(np.float64)
        np.copyto(executed, u, where=passing)
        verified = executed >= lo_checked
        verified &= executed <= hi_checked
        if zero_ok is not None:
            verified &= zero_ok
        verified |= passing
        code = (~passing).view(np.int8) + (~verified).view(np.int8)  # PASSED 0, CLIPPED 1, PENDING 2
        if len(B):
            residual = executed * self.a
            residual -= B
            min_residual = residual.min(axis=0)
        else:
            min_residual = np.full(count, np.inf)
        return KernelResult(executed, code, min_residual)

    def _holds_rowwise(self, u, states, d, d_next, near: np.ndarray) -> np.ndarray:
        """:func:`shields.core.qp.holds` for the sub-envs ``near`` (a mask), on rows computed as the per-env filter
        computes them (:meth:`shields.core.rows.CBFRows.offsets`, bit for bit); ``False`` elsewhere."""
        index = np.flatnonzero(near)
        rows = CBFRows.offsets(self.stack, states[index], d[index], d_next[index])  # (k, M), the stack's order
        au = u[index, None] * self.stack.a[:, 0]
        ok = np.all(au - rows >= ROUNDING_MARGIN * (1.0 + np.abs(au) + np.abs(rows)), axis=1)
        ok &= (u[index] >= self.low) & (u[index] <= self.high)
        holds = np.zeros(len(u), dtype=bool)
        holds[index] = ok
        return holds


class TorchIntervalKernel(IntervalKernel):
    """:class:`IntervalKernel` on torch tensors of ``device`` (float64 throughout; the executed action is rounded
    to the action dtype's torch counterpart). ``certify`` takes and returns tensors on ``device``. Its near band
    (step 3) is checked on its own rows, so there it may clip what the per-env filter passes (by ``ulp``)."""

    def __init__(self, stack: StackedRows, low: float, high: float, ulp: float, dtype: Any, device: Any = "cpu"):
        import torch

        super().__init__(stack, low, high, ulp, dtype)
        self.torch = torch
        self.device = torch.device(device)
        self.round_dtype = {np.dtype(np.float32): torch.float32, np.dtype(np.float64): torch.float64,
                            np.dtype(np.float16): torch.float16}.get(self.dtype)
        if self.round_dtype is None:
            raise TypeError(f"TorchIntervalKernel: no torch dtype for the action dtype {self.dtype}")

        def tensor(array):
            return torch.as_tensor(np.ascontiguousarray(array), dtype=torch.float64, device=self.device)

        self.a_t, self.K_t = tensor(self.a), tensor(self.K)
        self.f_d_t, self.f_next_t, self.robust_t = tensor(self.f_d), tensor(self.f_next), tensor(self.robust)
        self.owner_t = torch.as_tensor(self.owner, dtype=torch.long, device=self.device)
        self.constant_t, self.divisor_t = tensor(self.threshold_constant), tensor(self.divisor)

    def offsets(self, states, d, d_next):
        return self.K_t @ states.T + (self.f_d_t * d.T[self.owner_t] + self.f_next_t * d_next.T[self.owner_t]
                                      + self.robust_t)

    def certify(self, states, u, d, d_next) -> KernelResult:
        torch = self.torch
        B = self.offsets(states, d, d_next)
        q = (B + THRESHOLD_MARGIN * B.abs() + self.constant_t) / self.divisor_t
        p, n = self.positive, self.positive + self.negative
        count = u.shape[0]
        lo = q[:p].amax(dim=0) if p else torch.full((count,), -np.inf, dtype=torch.float64, device=self.device)
        hi = q[p:n].amin(dim=0) if n > p else torch.full((count,), np.inf, dtype=torch.float64, device=self.device)
        lo_checked, hi_checked = lo.clamp(min=self.low), hi.clamp(max=self.high)
        passing = (u >= lo_checked) & (u <= hi_checked)
        zero_ok = (q[n:] <= 0.0).all(dim=0) if self.zero else None
        if zero_ok is not None:
            passing &= zero_ok
        near = ~passing & (u >= lo_checked - NEAR_BAND * (1.0 + lo_checked.abs())) & \
            (u <= hi_checked + NEAR_BAND * (1.0 + hi_checked.abs()))
        if bool(near.any()):
            au = self.a_t * u
            rowwise = ((au - B >= ROUNDING_MARGIN * (1.0 + au.abs() + B.abs())).all(dim=0)
                       & (u >= self.low) & (u <= self.high))
            passing |= near & rowwise
        executed = torch.minimum(torch.maximum(u, (lo + self.ulp).clamp(min=self.low)),
                                 (hi - self.ulp).clamp(max=self.high))
        executed = executed.to(self.round_dtype).to(torch.float64)
        executed = torch.where(passing, u, executed)
        verified = (executed >= lo_checked) & (executed <= hi_checked)
        if zero_ok is not None:
            verified &= zero_ok
        code = torch.where(passing, PASSED, torch.where(verified, CLIPPED, PENDING)).to(torch.int8)
        min_residual = ((executed * self.a_t - B).amin(dim=0) if B.shape[0] else
                        torch.full((count,), np.inf, dtype=torch.float64, device=self.device))
        return KernelResult(executed, code, min_residual)
