"""The shield's projection QP and the exact paths that solve it.

Every shield solves

    u* = argmin ||u - u_nom||^2   s.t.   G u >= b,   low <= u <= high

(the CBF-QP (3.5)/(4.7)/(5.3) with action bounds) by the fastest exact path that applies:

* ``"closed-form"`` -- one input: the rows reduce to an interval and ``u*`` is a clip; several inputs with
  a single violated row: the half-space projection, accepted only if it satisfies every other row and
  the bounds (then it is the QP's minimizer by the KKT conditions);
* ``"daqp"`` -- the dual active-set solver DAQP for small dense QPs, at a primal tolerance of 1e-11;
* ``"osqp"`` -- OSQP, set up once per constraint shape, updated and warm-started each step, at tight
  tolerances (1e-9) with polishing off (OSQP 1.x prints from C when polishing finds no active set).

``"auto"`` picks closed form, then DAQP. Whatever the path, :class:`ProjectionQP` re-checks the answer
against the rows (never trusts a solver's status) and, when no verified solution exists, solves the
slack QP ``min ||u - u_nom||^2 + w s^2, G u + s >= b, s >= 0`` for the least-violating action.

Example:
    >>> import numpy as np
    >>> qp = ProjectionQP(low=np.array([-1.0]), high=np.array([1.0]))
    >>> u, status = qp.solve(np.array([0.9]), G=np.array([[-1.0]]), b=np.array([-0.5]))
    >>> float(u[0]), status.feasible, status.solver
    (0.5, True, 'closed-form')
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import daqp
import numpy as np
import osqp
import scipy.sparse

from safe_envs.validation import all_finite
from shields.core.tolerances import DAQP_PRIMAL_TOL, FEASIBILITY_TOL, ROUNDING_MARGIN
from shields.core.types import SOLVERS, Solver

__all__ = ["ProjectionQP", "QPStatus", "SOLVERS", "clip_to_interval", "holds", "satisfies"]



@dataclass
class QPStatus:
    """What a solve did: the path, whether a verified feasible solution was found, the worst residual."""

    solver: str
    feasible: bool
    min_residual: float




def holds(u: np.ndarray, G: np.ndarray, b: np.ndarray, low: np.ndarray, high: np.ndarray) -> bool:
    """Whether ``u`` lies in the bounds and every row holds with the rounding margin (:data:`ROUNDING_MARGIN`)."""
    if (u < low).any() or (u > high).any():
        return False
    if not len(b):
        return True
    Gu = G.dot(u)  # ndarray.dot: the BLAS product of @ without its ufunc dispatch
    return bool((Gu - b >= ROUNDING_MARGIN * (1.0 + np.abs(G).dot(np.abs(u)) + np.abs(b))).all())


def satisfies(u: np.ndarray, G: np.ndarray, b: np.ndarray, low: np.ndarray, high: np.ndarray) -> bool:
    """Whether ``u`` satisfies ``G u >= b`` (to :data:`FEASIBILITY_TOL`) and lies in the bounds exactly."""
    if (u < low).any() or (u > high).any():
        return False
    if not len(b):
        return True
    return bool((G @ u - b >= -FEASIBILITY_TOL * (1.0 + np.abs(b))).all())


def clip_to_interval(u_nom: float, a: list, b: list, low: float, high: float):
    """The one-input QP's solution: ``u_nom`` clipped into ``{u : a_i u >= b_i, low <= u <= high}``, or ``None``.

    ``None`` when the interval is empty or a row reads ``0 u >= b_i > 0``. Plain floats: numpy is slower here.
    """
    lo, hi = low, high
    for a_i, b_i in zip(a, b):
        if a_i > 0.0:
            lo = max(lo, b_i / a_i)
        elif a_i < 0.0:
            hi = min(hi, b_i / a_i)
        elif b_i > FEASIBILITY_TOL * (1.0 + abs(b_i)):
            return None
    if lo > hi:
        return None
    return min(max(u_nom, lo), hi)


class ProjectionQP:
    """Solver of ``min ||u - u_nom||^2, G u >= b, low <= u <= high`` (see module docstring).

    Args:
        low, high: action bounds, shape ``(m,)``.
        solver: one of :data:`SOLVERS`.
        slack_weight: weight ``w`` of the squared slack in the least-violating QP.
        backup_action: applied when even the slack QP fails; default zeros clipped to the bounds.
    """

    def __init__(self, low, high, solver: Solver = "auto", slack_weight: float = 1e6, backup_action=None):
        if solver not in SOLVERS:
            raise ValueError(f"ProjectionQP: solver must be one of {SOLVERS}, got {solver!r}")
        if not slack_weight > 0:
            raise ValueError(f"ProjectionQP: slack_weight must be > 0, got {slack_weight!r}")
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        if self.low.shape != self.high.shape or np.any(self.low > self.high):
            raise ValueError(f"ProjectionQP: need low <= high of one shape, got {self.low} and {self.high}")
        self.solver = solver
        backup = np.zeros_like(self.low) if backup_action is None else np.asarray(backup_action, dtype=np.float64)
        if backup.shape != self.low.shape or not np.all(np.isfinite(backup)):
            raise ValueError(f"ProjectionQP: backup_action must be finite of shape {self.low.shape}, "
                             f"got {backup_action!r}")
        self.backup_action = np.clip(backup, self.low, self.high)
        self.slack_weight = float(slack_weight)
        self._osqp: Any | None = None  # osqp.OSQP once set up
        self._osqp_rows = -1
        self._identity = np.eye(self.low.shape[0])
        self._daqp_buffers: dict = {}  # rows -> (upper, lower, sense), reused every step
        self._typed_bounds: dict = {}  # dtype -> (low, high) in that dtype

    def bounds_in(self, dtype: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` rounded to ``dtype`` (computed once per dtype: the executed action is clipped into them
        at every step)."""
        key = np.dtype(dtype)
        bounds = self._typed_bounds.get(key)
        if bounds is None:
            bounds = self._typed_bounds[key] = (self.low.astype(key), self.high.astype(key))
        return bounds

    @property
    def action_dim(self) -> int:
        return self.low.shape[0]

    def reset(self) -> None:
        """Forget warm starts, so that results do not depend on history."""
        self._osqp = None
        self._osqp_rows = -1

    # ------------------------------------------------------------------ the paths
    def solve(self, u_nom: np.ndarray, G: np.ndarray, b: np.ndarray):
        """Return ``(u, QPStatus)``; ``u`` always finite and in the bounds."""
        u_nom = np.asarray(u_nom, dtype=np.float64)
        if self.solver in ("auto", "closed-form"):
            u = self._closed_form(u_nom, G, b)
            if u is not None:
                return self._verified(u, G, b, "closed-form")
            if self.solver == "closed-form" and self.action_dim == 1:
                return self._slack(u_nom, G, b)
        paths = ("osqp", "daqp") if self.solver == "osqp" else ("daqp",)
        for name in paths:  # an unverified OSQP answer is retried with the exact active-set solver
            u = self._solve_osqp(u_nom, G, b) if name == "osqp" else self._solve_daqp(u_nom, G, b)
            if u is not None:
                u = np.clip(u, self.low, self.high)
                if satisfies(u, G, b, self.low, self.high):
                    return self._verified(u, G, b, name)
        return self._slack(u_nom, G, b)

    def _verified(self, u, G, b, name):
        residual = float(np.min(G @ u - b)) if len(b) else np.inf
        return u, QPStatus(solver=name, feasible=True, min_residual=residual)

    def _closed_form(self, u_nom, G, b):
        """Interval clip (one input) or single half-space projection; ``None`` when it does not apply."""
        if len(b) == 0:
            return np.clip(u_nom, self.low, self.high)
        if self.action_dim == 1:
            return self._interval(float(u_nom[0]), G[:, 0], b)
        residual = G @ u_nom - b
        violated = np.flatnonzero(residual < 0)
        if len(violated) > 1:
            return None
        inside = bool((u_nom >= self.low).all() and (u_nom <= self.high).all())
        if len(violated) == 0 and inside:
            return u_nom.copy()
        if not inside:
            return None
        row = G[violated[0]]
        norm2 = float(row @ row)
        if norm2 == 0.0:
            return None
        u = u_nom - residual[violated[0]] / norm2 * row
        return u if satisfies(u, G, b, self.low, self.high) else None

    def _interval(self, u_nom: float, a: np.ndarray, b: np.ndarray):
        """One input: ``a_i u >= b_i`` for all rows is an interval; the clip of ``u_nom`` into it."""
        u = clip_to_interval(u_nom, a.tolist(), b.tolist(), float(self.low[0]), float(self.high[0]))
        return None if u is None else np.array([u])

    def _solve_daqp(self, u_nom, G, b):
        m = self.action_dim
        rows = len(b)
        A = np.ascontiguousarray(G, dtype=np.float64) if rows else np.zeros((0, m))
        buffers = self._daqp_buffers.get(rows)
        if buffers is None:
            upper = np.concatenate([self.high, np.full(rows, 1e30)])
            lower = np.concatenate([self.low, np.zeros(rows)])
            buffers = self._daqp_buffers[rows] = (upper, lower, np.zeros(m + rows, dtype=np.int32))
        upper, lower, sense = buffers
        lower[m:] = b
        sense[:] = 0  # daqp marks active constraints in sense; start every solve cold (no history)
        x, _, exitflag, _ = daqp.solve(self._identity, -u_nom, A, upper, lower, sense, primal_tol=DAQP_PRIMAL_TOL)
        if exitflag != 1 or not all_finite(x):
            return None
        return np.asarray(x, dtype=np.float64)

    def _solve_osqp(self, u_nom, G, b):
        m, rows = self.action_dim, len(b)
        # A dense pattern (explicit zeros kept) so that updates never change the sparsity structure.
        dense = np.vstack([np.eye(m), G]) if rows else np.eye(m)
        lower = np.concatenate([self.low, b])
        upper = np.concatenate([self.high, np.full(rows, np.inf)])
        data = dense.T.reshape(-1)
        if self._osqp is None or self._osqp_rows != rows:
            indices = np.tile(np.arange(m + rows), m)
            indptr = np.arange(0, (m + rows) * m + 1, m + rows)
            A = scipy.sparse.csc_matrix((data, indices, indptr), shape=(m + rows, m))
            self._osqp = osqp.OSQP()
            self._osqp.setup(
                scipy.sparse.identity(m, format="csc") * 2.0,
                -2.0 * u_nom,
                A,
                lower,
                upper,
                verbose=False,
                eps_abs=1e-9,
                eps_rel=1e-9,
                max_iter=20000,
                polishing=False,
                warm_starting=True,
            )
            self._osqp_rows = rows
        else:
            self._osqp.update(q=-2.0 * u_nom, l=lower, u=upper, Ax=data)
        result = self._osqp.solve()
        if result.info.status != "solved" or not np.all(np.isfinite(result.x)):
            return None
        return np.asarray(result.x, dtype=np.float64)

    def _slack(self, u_nom, G, b):
        """Least-violating action: ``min ||u - u_nom||^2 + w s^2, G u + s >= b, s >= 0`` (DAQP)."""
        m, rows = self.action_dim, len(b)
        H = np.eye(m + 1)
        H[m, m] = self.slack_weight
        f = np.concatenate([-u_nom, [0.0]])
        A = np.hstack([G, np.ones((rows, 1))])
        upper = np.concatenate([self.high, [1e30], np.full(rows, 1e30)])
        lower = np.concatenate([self.low, [0.0], b])
        sense = np.zeros(m + 1 + rows, dtype=np.int32)
        x, _, exitflag, _ = daqp.solve(H, f, A, upper, lower, sense, primal_tol=DAQP_PRIMAL_TOL)
        if exitflag == 1 and all_finite(x):
            u = np.clip(np.asarray(x[:m], dtype=np.float64), self.low, self.high)
            solver = "slack"
        else:
            u = self.backup_action.copy()
            solver = "backup"
        residual = float(np.min(G @ u - b)) if rows else np.inf
        feasible = satisfies(u, G, b, self.low, self.high)
        return u, QPStatus(solver=solver, feasible=feasible, min_residual=residual)
