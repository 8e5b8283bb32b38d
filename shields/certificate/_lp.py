"""The linear-programming helpers of the proofs (private): Fourier-Motzkin rows, LPs by HiGHS and DAQP,
implication and redundancy tests."""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import daqp
import numpy as np
from scipy.optimize import linprog

from shields.core.tolerances import LP_TOLERANCE


def solve_lp(cost: np.ndarray, A_ub: np.ndarray, b_ub: np.ndarray):
    return linprog(cost, A_ub=A_ub, b_ub=b_ub, bounds=[(None, None)] * len(cost), method="highs")


# ---------------------------------------------------------------------------------------------- the rows
@dataclass
class Rows:
    """``Pu u + Px x >= q``, each row with the indices of the original rows it combines."""

    Px: np.ndarray  # (R, n)
    Pu: np.ndarray  # (R, m)
    q: np.ndarray  # (R,)
    origin: list  # R frozensets of original row indices

    def take(self, keep: np.ndarray) -> Rows:
        return Rows(self.Px[keep], self.Pu[keep], self.q[keep], [self.origin[i] for i in np.flatnonzero(keep)])


def eliminate(rows: Rows, j: int) -> Rows:
    """Fourier-Motzkin elimination of input ``j``: every positive combination of a lower and an upper bound."""
    col = rows.Pu[:, j]
    scale = np.maximum(np.abs(rows.Pu).max(axis=1), np.abs(rows.Px).max(axis=1, initial=0.0))
    zero = np.abs(col) <= 1e-12 * np.maximum(scale, 1e-300)
    pos, neg = np.flatnonzero(~zero & (col > 0)), np.flatnonzero(~zero & (col < 0))
    kept = rows.take(zero)
    kept.Pu[:, j] = 0.0
    Px, Pu, q, origin = [kept.Px], [kept.Pu], [kept.q], list(kept.origin)
    if len(pos) and len(neg):
        wp, wn = 1.0 / col[pos], 1.0 / -col[neg]
        Px.append((rows.Px[pos] * wp[:, None])[:, None, :] + (rows.Px[neg] * wn[:, None])[None, :, :])
        Pu.append((rows.Pu[pos] * wp[:, None])[:, None, :] + (rows.Pu[neg] * wn[:, None])[None, :, :])
        q.append((rows.q[pos] * wp)[:, None] + (rows.q[neg] * wn)[None, :])
        Px[-1] = Px[-1].reshape(-1, rows.Px.shape[1])
        Pu[-1] = Pu[-1].reshape(-1, rows.Pu.shape[1])
        Pu[-1][:, j] = 0.0
        q[-1] = q[-1].reshape(-1)
        origin.extend(rows.origin[p] | rows.origin[n] for p in pos for n in neg)
    return Rows(np.vstack(Px), np.vstack(Pu), np.concatenate(q), origin)




def nonempty(A: np.ndarray, b: np.ndarray) -> bool:
    """Whether ``{A x <= b}`` has a point: one DAQP finds and that checks (within :data:`LP_TOLERANCE`), else HiGHS's
    answer."""
    if daqp_argmax(np.zeros(A.shape[1]), A, b) is not None:
        return True
    return bool(solve_lp(np.zeros(A.shape[1]), A, b).status == 0)


def step_implied(H: list, k: list, step: int, box: tuple) -> bool:
    """Whether the rows of ``step`` (``H[step] x <= k[step]``) are implied by those of the steps before it."""
    A, b = np.vstack(H[:step]), np.concatenate(k[:step])
    return all(implied(H[step][j], k[step][j], A, b, box, fast=True) for j in range(len(k[step])))


def implied(row: np.ndarray, bound: float, A: np.ndarray, b: np.ndarray,
             box: tuple[np.ndarray, np.ndarray] | None = None, fast: bool = False) -> bool:
    """Whether ``{A x <= b}`` implies ``row x <= bound``: without an LP when it holds on ``box``, a box known to
    contain the set (:func:`box_max`), else by an LP.

    ``fast``: the LP goes to DAQP first (:func:`daqp_max`), for the constructions, whose sets are proven again
    afterwards by HiGHS; the proofs themselves keep ``fast=False``."""
    tolerance = LP_TOLERANCE * (1 + abs(bound))
    if box is not None and box_max(row[None], *box)[0] <= bound + tolerance:
        return True
    if fast:
        value = daqp_max(row, A, b)
        if value is not None:
            return value <= bound + tolerance
    elif box is not None and dual_certificate(row, bound + tolerance, A, b, box):
        return True
    result = solve_lp(-row, A, b)
    return bool(result.status == 0 and -result.fun <= bound + tolerance)


def dual_certificate(row: np.ndarray, bound: float, A: np.ndarray, b: np.ndarray,
                      box: tuple[np.ndarray, np.ndarray]) -> bool:
    """Whether multipliers prove that ``{A x <= b}`` (inside ``box``) implies ``row x <= bound``: ``y >= 0`` on the
    rows DAQP finds active at the maximizer of ``row x``, solved from ``A_S' y = row`` by least squares, with
    ``b_S' y`` plus the residual's worst case over the box within ``bound``. Farkas' lemma: for every ``x`` of the
    set, ``row x = y' A_S x + e x <= y' b_S + |e|' max(|low|, |high|)``. Where the least-squares ``y`` has a
    negative entry (fewer active rows than states), DAQP's own multipliers are tried, whose residual ``e`` is
    about 1e-6. The check is numpy's arithmetic on the multipliers, so the proof rests on no solver's status;
    ``False`` (HiGHS then decides) when DAQP finds no optimum, neither ``y`` passes (an implication tighter than
    the residual allows) or the box is unbounded."""
    reach = np.maximum(np.abs(box[0]), np.abs(box[1]))
    if not np.all(np.isfinite(reach)):
        return False
    _, multipliers, exitflag = daqp_lp(row, A, b)
    if exitflag != 1:
        return False
    active = multipliers > 0.0  # none active: row is 0 or unbounded above, and implied's box test has decided
    if not np.any(active):
        return False
    refined = np.linalg.lstsq(A[active].T, row, rcond=None)[0]
    for y in (refined, multipliers[active]):  # the least-squares multipliers, else DAQP's own (residual ~1e-6)
        if np.all(y >= 0.0) and b[active] @ y + np.abs(row - A[active].T @ y) @ reach <= bound:
            return True
    return False


def daqp_max(row: np.ndarray, A: np.ndarray, b: np.ndarray) -> float | None:
    """``max row x`` over ``{A x <= b}`` by DAQP (:func:`daqp_argmax`), or ``None`` (then HiGHS decides)."""
    x = daqp_argmax(row, A, b)
    return None if x is None else float(row @ x)


def daqp_argmax(row: np.ndarray, A: np.ndarray, b: np.ndarray, low: np.ndarray | None = None,
                high: np.ndarray | None = None) -> np.ndarray | None:
    """A maximizer of ``row z`` over ``{A z <= b}`` (and ``low <= z <= high``, ``±1e30`` for none) by DAQP, an
    active-set method with a zero Hessian: its answer is a vertex, about 25 times faster than HiGHS through
    scipy on these sizes. ``None`` when it reports no optimum, or one outside the set by more than
    :data:`LP_TOLERANCE` (the caller then asks HiGHS, which also decides emptiness and unboundedness)."""
    z, _, exitflag = daqp_lp(row, A, b, low, high)
    if exitflag != 1 or not np.all(np.isfinite(z)) or np.any(A @ z - b > LP_TOLERANCE * (1.0 + np.abs(b))):
        return None
    if low is not None and (np.any(z < low - LP_TOLERANCE) or np.any(z > cast(np.ndarray, high) + LP_TOLERANCE)):
        return None
    return z


def daqp_lp(row: np.ndarray, A: np.ndarray, b: np.ndarray, low: np.ndarray | None = None,
             high: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """DAQP on ``max row z`` over ``{A z <= b}`` (and ``low <= z <= high``): ``(z, multipliers, exitflag)``, the
    multipliers of the bounds (if any) first, then of the rows; unchecked (:func:`daqp_argmax` checks)."""
    n = A.shape[1]
    rows_low = np.full(len(b), -1e30)
    upper = b if high is None else np.concatenate([high, b])
    lower = rows_low if low is None else np.concatenate([low, rows_low])
    z, _, exitflag, info = daqp.solve(np.zeros((n, n)), -row, A, upper, lower, np.zeros(len(upper), dtype=np.int32))
    return np.asarray(z), np.asarray(info["lam"]), int(exitflag)


def box_max(rows: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """``max rows x`` over the box ``low <= x <= high``, per row (``inf`` where the box is unbounded along it)."""
    with np.errstate(invalid="ignore"):
        return np.where(rows > 0, rows * high, np.where(rows < 0, rows * low, 0.0)).sum(axis=1)




