"""The numba loops behind :mod:`shields.core.compiled` (imported only when numba is installed).

Each is the numpy kernel's arithmetic, operation for operation, in one loop over the sub-envs; the docstrings of
:mod:`shields.core.compiled` and of each function say where they differ. ``error_model="numpy"``: a division by zero
gives inf or NaN, as in numpy, with no check per division; ``cache=True``: compiled once per machine.
"""

from __future__ import annotations

import numba
import numpy as np

from shields.core.tolerances import CANDIDATE_TOL, FEASIBILITY_TOL, NEAR_BAND, ROUNDING_MARGIN, THRESHOLD_MARGIN

__all__ = ["halfspaces_hold", "halfspaces_hold_batch", "interval_loop", "projection_loop", "scalar_certify",
           "two_input_loop"]


def compile(function):
    """``numba.njit`` with the on-disk cache, or without it where there is no writable place for one (numba
    then compiles in each process)."""
    try:
        return numba.njit(cache=True, nogil=True, error_model="numpy")(function)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return numba.njit(nogil=True, error_model="numpy")(function)


@compile
def interval_loop(table, owner, counts, states, u, d, d_next, scalars, outputs, rounded, code, indices):
    """The loop of :meth:`CompiledIntervalKernel.certify`.

    ``table`` ``(M, n + 6)``: per row (the kernel's order: ``a > 0``, ``a < 0``, ``a == 0``) the columns of ``K``,
    then ``f_d``, ``f_next``, ``robust``, ``a``, the thresholds' constant and divisor. ``counts``: the positive
    and the nonzero rows, and whether the offsets are static (row 0 of ``d`` for every sub-env). ``scalars``:
    ``low``, ``high``, ``ulp``, and 1.0 to round to float32. Writes ``outputs`` ``(3, E)``: ``executed``
    (float64; in the action dtype ``rounded``), ``min_residual`` and ``correction`` (``|executed - u|``); ``code``;
    and ``indices`` ``(2, E)``: the clipped and the pending sub-envs at the front of each row. Returns ``(clipped,
    pending)``, their numbers.

    In three passes, each sub-env's arithmetic unchanged: every row's ``B_j`` and threshold for all sub-envs
    (:func:`interval_rows`), the interval of each sub-env (:func:`interval_bounds`), then the decisions per
    sub-env and the residuals. The first two are loops over the sub-envs without branches, which the compiler
    turns into vector instructions: about half the time of one loop doing it all per sub-env.

    A row that is not a number (a NaN state or offset) leaves its sub-env pending, as the numpy kernel does, where
    its NaN spreads through ``max`` and fails every comparison: ``max`` here would skip it.
    """
    rows = table.shape[0]
    n = table.shape[1] - 6
    count = u.shape[0]
    low, high, ulp, to_float32 = scalars[0], scalars[1], scalars[2], scalars[3] != 0.0
    executed, min_residual, correction = outputs[0], outputs[1], outputs[2]
    clipped_at, pending_at = indices[0], indices[1]
    B = np.empty((rows, count))
    thresholds = np.empty((rows, count))
    interval_rows(table, owner, states, d, d_next, counts[2] != 0, B, thresholds)
    lower, upper, zero_ok, number = interval_bounds(thresholds, counts[0], counts[1])
    clipped, pending = 0, 0
    for e in range(count):
        lo, hi = lower[e], upper[e]
        lo_checked = max(lo, low)
        hi_checked = min(hi, high)
        x = u[e]
        passing = (lo_checked <= x) & (x <= hi_checked) & zero_ok[e] & number[e]
        if not passing and number[e] and lo_checked - NEAR_BAND * (1.0 + abs(lo_checked)) <= x <= \
                hi_checked + NEAR_BAND * (1.0 + abs(hi_checked)) and low <= x <= high:
            passing = True  # shields.core.qp.holds on the per-env filter's rows, which B is bit for bit
            for j in range(rows):
                au = x * table[j, n + 3]
                if not au - B[j, e] >= ROUNDING_MARGIN * (1.0 + abs(au) + abs(B[j, e])):
                    passing = False
        if passing:
            value = x
            code[e] = 0
        else:
            value = min(max(x, max(lo + ulp, low)), min(hi - ulp, high))
            if to_float32:
                value = float(np.float32(value))
            verified = (lo_checked <= value) & (value <= hi_checked) & zero_ok[e] & number[e]
            clipped, pending = settle(verified, e, code, clipped_at, clipped, pending_at, pending)
        executed[e] = value
        correction[e] = abs(value - x)
        rounded[e] = value
        min_residual[e] = np.inf
    for j in range(rows):  # the smallest residual, the rows in order, as the per-sub-env loop took them
        a_j = table[j, n + 3]
        B_j = B[j]
        for e in range(count):
            min_residual[e] = min(min_residual[e], executed[e] * a_j - B_j[e])
    for e in range(count):
        if not number[e]:
            min_residual[e] = np.nan
    return clipped, pending


@compile
def interval_rows(table, owner, states, d, d_next, static, B, thresholds):
    """Every row's ``B_j`` (:func:`row_offset`'s operations, in its order) and verification threshold ``(|B_j|
    THRESHOLD_MARGIN + B_j + constant_j) / divisor_j`` for all sub-envs: ``B`` and ``thresholds`` ``(M, E)``. The
    states and offsets are laid out by column first, so each operation is one loop over the sub-envs."""
    rows = table.shape[0]
    n = table.shape[1] - 6
    count = states.shape[0]
    columns = np.empty((n, count))
    for e in range(count):
        for k in range(n):
            columns[k, e] = states[e, k]
    barriers = d.shape[1]
    offsets = np.empty((barriers, count))
    offsets_next = np.empty((barriers, count))
    for e in range(count):
        o = 0 if static else e
        for w in range(barriers):
            offsets[w, e] = d[o, w]
            offsets_next[w, e] = d_next[o, w]
    for j in range(rows):
        B_j = B[j]
        x_0, K_0 = columns[0], table[j, 0]
        for e in range(count):
            B_j[e] = x_0[e] * K_0
        for k in range(1, n):
            x_k, K_k = columns[k], table[j, k]
            for e in range(count):
                B_j[e] = B_j[e] + x_k[e] * K_k
        d_j, d_next_j = offsets[owner[j]], offsets_next[owner[j]]
        f_d, f_next, robust = table[j, n], table[j, n + 1], table[j, n + 2]
        constant, divisor = table[j, n + 4], table[j, n + 5]
        threshold_j = thresholds[j]
        for e in range(count):
            value = B_j[e] + f_d * d_j[e]
            value = value + f_next * d_next_j[e]
            value = value + robust
            B_j[e] = value
            threshold = abs(value) * THRESHOLD_MARGIN
            threshold = threshold + value
            threshold = threshold + constant
            threshold_j[e] = threshold / divisor


@compile
def interval_bounds(thresholds, positive, nonzero):
    """Each sub-env's interval from its thresholds ``(M, E)``: ``lo`` the max over the positive rows, ``hi`` the
    min over the negative ones (the rows in order, Python's ``max``/``min``), whether every zero row's threshold is
    ``<= 0``, and whether every threshold is a number."""
    count = thresholds.shape[1]
    lower = np.full(count, -np.inf)
    upper = np.full(count, np.inf)
    zero_ok = np.ones(count, dtype=np.bool_)
    number = np.ones(count, dtype=np.bool_)
    for j in range(thresholds.shape[0]):
        threshold_j = thresholds[j]
        for e in range(count):
            number[e] = number[e] & (threshold_j[e] == threshold_j[e])
        if j < positive:
            for e in range(count):
                lower[e] = max(lower[e], threshold_j[e])
        elif j < nonzero:
            for e in range(count):
                upper[e] = min(upper[e], threshold_j[e])
        else:
            for e in range(count):
                zero_ok[e] = zero_ok[e] & (threshold_j[e] <= 0.0)
    return lower, upper, zero_ok, number


@compile
def two_input_loop(a, table, owner, static, states, u, d, d_next, scalars, executed, rounded, min_residual,
                    correction, code, projected_at, pending_at):
    """The loop of :meth:`CompiledTwoInputKernel.certify`.

    ``a`` ``(M, 2)`` the rows' normals; ``table`` ``(M, n + 3)`` the columns of ``K``, then ``f_d``, ``f_next``,
    ``robust``. ``scalars``: ``low`` (2), ``high`` (2), ``ulp``, and 1.0 to round to float32. Writes
    ``executed`` ``(E, 2)`` (float64, and in the action dtype ``rounded``), ``min_residual``, ``correction``
    (``||executed - u||``), ``code``, ``projected_at`` and ``pending_at`` as :func:`interval_loop` does, the
    projected sub-envs in place of the clipped ones. Returns ``(projected, pending)``, their numbers.
    """
    rows = a.shape[0]
    n = table.shape[1] - 3
    count = u.shape[0]
    low0, low1, high0, high1, ulp, to_float32 = (scalars[0], scalars[1], scalars[2], scalars[3], scalars[4],
                                                 scalars[5] != 0.0)
    reach = max(max(abs(low0), abs(high0)), max(abs(low1), abs(high1)))
    total = rows + 4  # the rows, then the bounds as rows: u0 >= low0, -u0 >= -high0, u1 >= low1, -u1 >= -high1
    G = np.zeros((total, 2))
    for j in range(rows):
        G[j, 0], G[j, 1] = a[j, 0], a[j, 1]
    G[rows, 0], G[rows + 1, 0], G[rows + 2, 1], G[rows + 3, 1] = 1.0, -1.0, 1.0, -1.0
    norm2 = np.empty(total)
    for r in range(total):
        norm2[r] = G[r, 0] * G[r, 0] + G[r, 1] * G[r, 1]
    B = np.empty(rows)
    offsets = np.empty(total)
    tolerance = np.empty(total)
    projected, pending = 0, 0
    for e in range(count):
        o = 0 if static else e
        for j in range(rows):
            B[j] = row_offset(table, j, n, states[e], d[o], d_next[o], owner)
        u0, u1 = u[e, 0], u[e, 1]
        passing = holds2(u0, u1, a, B, low0, low1, high0, high1)
        if passing:
            x0, x1 = u0, u1
            code[e] = 0
        else:
            for j in range(rows):  # tightened by the float margin, as the per-env filter solves it
                offsets[j] = B[j] + ulp * (abs(a[j, 0]) + abs(a[j, 1]))
            offsets[rows], offsets[rows + 1], offsets[rows + 2], offsets[rows + 3] = low0, -high0, low1, -high1
            for r in range(total):
                tolerance[r] = CANDIDATE_TOL * (1.0 + abs(offsets[r]) + (abs(G[r, 0]) + abs(G[r, 1])) * reach)
            solved, p0, p1 = nearest_candidate(u0, u1, G, offsets, norm2, tolerance)
            x0, x1 = p0, p1
            if to_float32:
                x0, x1 = float(np.float32(x0)), float(np.float32(x1))
            x0, x1 = min(max(x0, low0), high0), min(max(x1, low1), high1)
            verified = solved and holds2(x0, x1, a, B, low0, low1, high0, high1)
            projected, pending = settle(verified, e, code, projected_at, projected, pending_at, pending)
        smallest = np.inf
        for j in range(rows):
            smallest = min(smallest, x0 * a[j, 0] + x1 * a[j, 1] - B[j])
        executed[e, 0], executed[e, 1] = x0, x1
        rounded[e, 0], rounded[e, 1] = x0, x1
        min_residual[e] = smallest
        correction[e] = np.sqrt((x0 - u0) ** 2 + (x1 - u1) ** 2)
    return projected, pending


@compile
def row_offset(table, j, n, x, d, d_next, owner):
    """Row ``j``'s ``b`` as :meth:`shields.core.rows.CBFRows.offsets` computes it, bit for bit: ``K x`` column by column
    (``table[j, :n]``), then ``+ f_d d + f_next d_next + robust`` left to right (``table[j, n:n + 3]``) with the
    offsets of the row's barrier ``owner[j]``."""
    value = x[0] * table[j, 0]
    for k in range(1, n):
        value = value + x[k] * table[j, k]
    value = value + table[j, n] * d[owner[j]]
    value = value + table[j, n + 1] * d_next[owner[j]]
    return value + table[j, n + 2]


@compile
def settle(verified, e, code, corrected_at, corrected, pending_at, pending):
    """A corrected sub-env ``e``'s code (1 when its executed action verified, else 2: left pending) and its place
    in the list of either; returns the two lists' new lengths."""
    if verified:
        code[e] = 1
        corrected_at[corrected] = e
        return corrected + 1, pending
    code[e] = 2
    pending_at[pending] = e
    return corrected, pending + 1


@compile
def holds2(u0, u1, a, B, low0, low1, high0, high1):
    """:func:`shields.core.qp.holds` for two inputs (the bounds, every row with the rounding margin); ``False`` on
    NaN."""
    if not (low0 <= u0 <= high0 and low1 <= u1 <= high1):
        return False
    for j in range(a.shape[0]):
        size = 1.0 + (abs(a[j, 0]) * abs(u0) + abs(a[j, 1]) * abs(u1)) + abs(B[j])
        if not (u0 * a[j, 0] + u1 * a[j, 1]) - B[j] >= ROUNDING_MARGIN * size:
            return False
    return True


@compile
def nearest_candidate(u0, u1, G, offsets, norm2, tolerance):
    """:func:`shields.core.projection.project_two_inputs` for one problem: ``(solved, u0, u1)``."""
    total = G.shape[0]
    if candidate_feasible(u0, u1, G, offsets, tolerance):
        return True, u0, u1
    best, b0, b1 = np.inf, u0, u1
    for r in range(total):  # one active row: the projection onto its line
        if norm2[r] > 0.0:
            step = (offsets[r] - (G[r, 0] * u0 + G[r, 1] * u1)) / norm2[r]
            c0, c1 = u0 + step * G[r, 0], u1 + step * G[r, 1]
            distance = (c0 - u0) ** 2 + (c1 - u1) ** 2
            if distance < best and candidate_feasible(c0, c1, G, offsets, tolerance):
                best, b0, b1 = distance, c0, c1
    for r in range(total):  # two active rows with independent normals: their lines' intersection
        for s in range(r + 1, total):
            det = G[r, 0] * G[s, 1] - G[r, 1] * G[s, 0]
            if not abs(det) > 1e-12 * np.sqrt(norm2[r] * norm2[s]):
                continue
            c0 = (offsets[r] * G[s, 1] - offsets[s] * G[r, 1]) / det
            c1 = (G[r, 0] * offsets[s] - G[s, 0] * offsets[r]) / det
            distance = (c0 - u0) ** 2 + (c1 - u1) ** 2
            if distance < best and candidate_feasible(c0, c1, G, offsets, tolerance):
                best, b0, b1 = distance, c0, c1
    return best < np.inf, b0, b1


@compile
def candidate_feasible(c0, c1, G, offsets, tolerance):
    for r in range(G.shape[0]):
        if not c0 * G[r, 0] + c1 * G[r, 1] - offsets[r] >= -tolerance[r]:
            return False
    return True


@compile
def scalar_certify(table, owner, x, d, d_next, u0, low, high, low_exec, high_exec, ulp, to_float32):
    """:meth:`shields.filters.cbf.CBFFilter._certify_scalar` compiled, operation for operation (so bit for bit): one
    state's rows, the nominal's check, :func:`shields.core.qp.clip_to_interval` on the rows tightened by ``ulp``, the
    rounding, the clip to the executed bounds and the check of the executed action.

    ``table`` ``(M, n + 4)``: ``K``, ``f_d``, ``f_next``, ``robust``, ``a`` (the stack's order). Python's
    ``max(a, b)`` is ``b if b > a else a`` and ``min(a, b)`` is ``b if b < a else a``; they are written out, so
    NaN goes where it goes in the Python path. Returns ``(status, u_exec, min_residual)``: status 0 passed
    unchanged, 1 clipped, -1 for the general path (an empty interval, a zero row that cannot hold, an executed
    action that fails the check).
    """
    rows = table.shape[0]
    n = table.shape[1] - 4
    B = np.empty(rows)
    for j in range(rows):
        B[j] = row_offset(table, j, n, x, d, d_next, owner)
    status = 0
    u_exec = u0
    if not (low <= u0 <= high) or not scalar_holds(table, B, u0, n):
        lo, hi = low, high
        for j in range(rows):
            a_j = table[j, n + 3]
            b_j = B[j] + ulp * abs(a_j)
            if a_j > 0.0:
                ratio = b_j / a_j
                lo = ratio if ratio > lo else lo
            elif a_j < 0.0:
                ratio = b_j / a_j
                hi = ratio if ratio < hi else hi
            elif b_j > FEASIBILITY_TOL * (1.0 + abs(b_j)):
                return -1, u0, np.inf
        if lo > hi:
            return -1, u0, np.inf
        clipped = lo if lo > u0 else u0
        clipped = hi if hi < clipped else clipped
        executed = float(np.float32(clipped)) if to_float32 else clipped
        executed = low_exec if low_exec > executed else executed
        executed = high_exec if high_exec < executed else executed
        if not scalar_holds(table, B, executed, n):
            return -1, u0, np.inf
        status, u_exec = 1, executed
    smallest = np.inf
    for j in range(rows):
        residual = table[j, n + 3] * u_exec - B[j]
        smallest = residual if residual < smallest else smallest
    return status, u_exec, smallest


@compile
def scalar_holds(table, B, u, n):
    """Every row ``a u - b >= ROUNDING_MARGIN (1 + |a u| + |b|)`` (``False`` on NaN)."""
    for j in range(B.shape[0]):
        au = table[j, n + 3] * u
        if not au - B[j] >= ROUNDING_MARGIN * (1.0 + abs(au) + abs(B[j])):
            return False
    return True


@compile
def projection_loop(u_nom, G, b, low, high, u, solved):
    """:func:`shields.core.projection.project_two_inputs` as a loop over the ``Q`` problems: ``G`` ``(Q, R, 2)``, ``b``
    ``(Q, R)``, ``low``/``high`` ``(Q, 2)``; writes ``u`` ``(Q, 2)`` and ``solved`` ``(Q,)``. The same candidates,
    tolerances and order of comparison (the first nearest feasible candidate)."""
    count, rows = b.shape
    total = rows + 4
    normals = np.empty((total, 2))
    offsets = np.empty(total)
    norm2 = np.empty(total)
    tolerance = np.empty(total)
    for q in range(count):
        low0, low1, high0, high1 = low[q, 0], low[q, 1], high[q, 0], high[q, 1]
        reach = max(max(abs(low0), abs(high0)), max(abs(low1), abs(high1)))
        for r in range(rows):
            normals[r, 0], normals[r, 1], offsets[r] = G[q, r, 0], G[q, r, 1], b[q, r]
        normals[rows, 0], normals[rows, 1], offsets[rows] = 1.0, 0.0, low0
        normals[rows + 1, 0], normals[rows + 1, 1], offsets[rows + 1] = -1.0, 0.0, -high0
        normals[rows + 2, 0], normals[rows + 2, 1], offsets[rows + 2] = 0.0, 1.0, low1
        normals[rows + 3, 0], normals[rows + 3, 1], offsets[rows + 3] = 0.0, -1.0, -high1
        for r in range(total):
            norm2[r] = normals[r, 0] * normals[r, 0] + normals[r, 1] * normals[r, 1]
            tolerance[r] = CANDIDATE_TOL * (1.0 + abs(offsets[r]) + (abs(normals[r, 0]) + abs(normals[r, 1])) * reach)
        found, u[q, 0], u[q, 1] = nearest_candidate(u_nom[q, 0], u_nom[q, 1], normals, offsets, norm2, tolerance)
        solved[q] = found


@compile
def halfspaces_hold(A, bound, x):
    """:func:`shields.certificate.halfspaces_hold` compiled: ``A x <= bound`` row by row, each row's products
    summed in order, as numpy sums fewer than 8 (so bit for bit for ``n < 8``); ``False`` on NaN."""
    n = x.shape[0]
    for i in range(A.shape[0]):
        value = A[i, 0] * x[0] if n else 0.0
        for k in range(1, n):
            value = value + A[i, k] * x[k]
        if not value <= bound[i]:
            return False
    return True


@compile
def halfspaces_hold_batch(A, bound, states, inside):
    """:func:`halfspaces_hold` for every row of ``states`` ``(E, n)``, into ``inside`` ``(E,)``: the same sums in
    the same order (the vector shields' certified flag, bit for bit the single shield's)."""
    for e in range(states.shape[0]):
        inside[e] = halfspaces_hold(A, bound, states[e])
