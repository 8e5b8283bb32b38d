"""A proof that the nonlinear shield always has a safe action: Lipschitz bounds on cells of the state box.

The nonlinear shield (:mod:`shields.filters.nonlinear`) keeps the set ``K`` of states in the model's ``state_bounds``
where every chain stage ``psi_i >= 0``. Its guarantee needs, at every state of ``K``, an admissible action whose
rows

    row_i(x, u) = psi_i(F(x, u)) - (1 - gamma) psi_i(x) >= 0

all hold (then the next state is in ``K`` again, when it stays in ``state_bounds``). A sample of states cannot
show that; Lipschitz bounds can. With

* element-wise bounds ``[J]`` on the step's Jacobian ``dF/dx`` (``ControlAffineModel.step_jacobian_bounds``), at
  every state, admissible ``u`` and ``d``, and
* element-wise bounds ``[dh]`` on each barrier's gradient (``Barrier.gradient_bounds``),

each stage ``psi_i = sum_j coef_ij h(Phi^j(x))`` (``Phi`` the zero-input step) changes by ``g . (x - y)`` with
``g`` in the interval ``sum_j coef_ij [dh] [J]^j`` (the mean-value theorem along the chain; interval arithmetic),
so by at most ``S_i . |x - y|`` with ``S_i`` that interval's magnitude; each row at a fixed action,
``psi_i o F - (1 - gamma) psi_i``, by at most ``R_i . |x - y|`` likewise, and the next state's coordinate ``k`` by
``M_k . |x - y|``, ``M = max(|[J]|)``. Keeping the chain's terms together in one interval keeps their
cancellation (``h o Phi - (1 - gamma) h`` changes far less than either term). On a cell
``|x - c| <= r`` (componentwise) a row then differs from its value at the centre by at most ``R_i . r``, a stage
by at most ``S_i . r`` and the next state's coordinate ``k`` by at most ``M_k . r``. So:

* **the cell misses ``K``** when some stage has ``psi_i(c) + S_i . r < 0``;
* **the cell is proven** when one action ``u``, as executed, has at the centre every row
  ``row_i(c, u) >= R_i . r`` plus the filter's rounding margin (:data:`shields.core.qp.ROUNDING_MARGIN`, taken at the
  largest ``|row_i|`` and ``|target_i|`` the cell allows), and the next state ``F(c, u) +- M . r`` inside
  ``state_bounds``: the same ``u`` then passes the filter's own check at every state of the cell;
* otherwise the cell is halved along the coordinate that contributes most to its bounds, down to
  :data:`MIN_WIDTH` of the box, within :data:`MAX_CELLS` cells.

A cell whose centre lies in ``K`` and where no candidate satisfies the rows even at the centre (and the
shield's own solver, from the action box's centre and corners, finds nothing either) is a counterexample. The
candidates at a centre are the action box's corners and centre and the maximizer of the smallest row's margin
on the rows interpolated between the bounds (one input) or linearized at the centre (an LP, more inputs).

This is Lipschitz-based verification on an adaptive grid, the standard sound way to check a continuous
condition on a box (e.g. Bobiti and Lazar, 2016, for Lyapunov and invariance conditions of nonlinear
discrete-time systems); the grid is the branch-and-bound one.

What is proven: at every state of ``K`` an admissible action satisfies every row by the rounding margin, with
the next state in ``state_bounds``, so ``K`` is viable under the rows. The shield's SQP searches for such an
action at each step; a step where it does not find one is flagged ``feasible=False``, as always.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import linprog

from safe_envs.spec import SafetySpec
from shields.core.tolerances import ROUNDING_MARGIN

__all__ = ["CellProof", "ChainSet", "MAX_CELLS", "MIN_WIDTH", "derivative_bounds", "prove_on_cells"]

MAX_CELLS = 20_000
"""Cells examined before the proof gives up: about 6 s for the pendulum on this project's 2-core machines
(``SafePendulum-v0`` closes in 2,035 at its defaults, 5,371 at gain 2)."""
MIN_WIDTH = 1e-6
"""A cell is not halved below this fraction of the box's width along any coordinate."""
FLOAT_SLACK = 1e-12
"""Relative allowance for the rounding of a value computed at a cell's centre (values are exact to ~1e-16)."""


@dataclass(frozen=True)
class ChainSet:
    """The set the nonlinear shield keeps: states in ``low <= x <= high`` where every chain stage ``psi_i >= 0``.

    ``contains(x)`` evaluates the stages with a filter of the shield's model, the same arithmetic as the shield's
    rows. Give it a filter of its own, as :func:`shields.filters.nonlinear.certify_nonlinear` does: the first call finds
    the chains through ``rows_at``, which resets the filter."""

    filter: Any  # a shields.filters.nonlinear.NonlinearCBFFilter, not the shield's
    barriers: tuple
    low: np.ndarray
    high: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "_bounds", (self.low.tolist(), self.high.tolist()))

    def stages(self, x: Any) -> np.ndarray:
        """Every ``psi_i(x)``, barrier by barrier (the filter's row order)."""
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        layout = self.__dict__.get("_layout")
        if layout is None:  # the chains, once (the filter's rows at the first state asked)
            self.filter.reset()
            _, _, chains = self.filter.rows_at(x, SafetySpec(self.barriers, state=x))
            self.filter.reset()
            layout = (chains, max(chain.degree for chain in chains))
            object.__setattr__(self, "_layout", layout)
        chains, length = layout
        return np.array(self.filter._stage_values(self.barriers, chains, x, length, None, False), dtype=np.float64)

    def contains(self, x: Any) -> bool:
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        return x.shape == self.low.shape and self._in_box(x) and self.holds_at(x, self.stages(x))

    def holds_at(self, x: np.ndarray, stages: np.ndarray) -> bool:
        """Whether ``x``, whose chain stages are ``stages``, lies in the set (plain floats: checked every step)."""
        return self._in_box(x) and (not stages.size or min(stages.tolist()) >= 0)

    def _in_box(self, x: np.ndarray) -> bool:
        return all(lo <= v <= hi for v, lo, hi in zip(x.tolist(), *self.__dict__["_bounds"]))  # NaN fails too


@dataclass(frozen=True)
class CellProof:
    """What :func:`prove_on_cells` found.

    Attributes:
        proven: every cell of the box either misses ``K`` or has one action that holds on all of it.
        cells: cells examined. proven_cells, missed_cells: of those, proven and outside ``K``.
        counterexample: a state of ``K`` where no action was found (``None`` otherwise).
        unsettled: the centre of the first cell that could not be settled at the smallest width or within
            :data:`MAX_CELLS` (``None`` when every cell was settled).
    """

    proven: bool
    cells: int
    proven_cells: int
    missed_cells: int
    counterexample: np.ndarray | None = None
    unsettled: np.ndarray | None = None


def _times(a: tuple, B: tuple) -> tuple:
    """The interval row vector ``a`` (``(low, high)``, each ``(n,)``) times the interval matrix ``B`` (each
    ``(n, n)``): element-wise bounds on ``a B`` (interval arithmetic)."""
    products = np.stack([a[0][:, None] * B[0], a[0][:, None] * B[1], a[1][:, None] * B[0], a[1][:, None] * B[1]])
    return products.min(axis=0).sum(axis=0), products.max(axis=0).sum(axis=0)


def _scaled(a: tuple, k: float) -> tuple:
    return (k * a[0], k * a[1]) if k >= 0 else (k * a[1], k * a[0])


def _sum(a: tuple, b: tuple) -> tuple:
    return a[0] + b[0], a[1] + b[1]


def _magnitude(a: tuple) -> np.ndarray:
    return np.maximum(np.abs(a[0]), np.abs(a[1]))


def derivative_bounds(model: Any, barriers: Sequence[Any], chains: Sequence[Any]) -> tuple[np.ndarray, np.ndarray]:
    """``(S, R)``, ``(rows, n)`` each, in the filter's row order: ``|psi_i(x) - psi_i(y)| <= S_i . |x - y|`` for
    every stage, and ``|row_i(x, u) - row_i(y, u)| <= R_i . |x - y|`` for every row at a fixed action.

    By the mean-value theorem (Clarke's, for a step with clips) each difference is ``g . (x - y)`` with ``g`` in the
    interval product of the barrier's gradient bounds and the step's Jacobian bounds along the chain:
    ``psi_i = sum_j coef_ij h o Phi^j`` has ``g`` in ``sum_j coef_ij [dh] [J]^j``, and ``row_i = psi_i o F - (1 -
    gamma) psi_i`` in that times ``[J]`` minus ``(1 - gamma)`` times it (module docstring)."""
    J = model.step_jacobian_bounds
    n = J[0].shape[0]
    stage_bounds, row_bounds = [], []
    for barrier, chain in zip(barriers, chains):
        gradient = barrier.gradient_bounds
        if gradient[0].shape != (n,):
            raise ValueError(f"Barrier {barrier.name!r}: gradient_bounds must be two ({n},) arrays for this model, "
                             f"got shape {gradient[0].shape}")
        along = [gradient]  # [dh] [J]^j
        for _ in range(chain.degree):
            along.append(_times(along[-1], J))
        for i in range(chain.degree):
            stage = now = (np.zeros(n), np.zeros(n))
            for j in range(i + 1):
                stage = _sum(stage, _scaled(along[j], chain.coef[i, j]))
                now = _sum(now, _scaled(along[j + 1], chain.coef[i, j]))
            stage_bounds.append(_magnitude(stage))
            row_bounds.append(_magnitude(_sum(now, _scaled(stage, -chain.keep))))
    return np.array(stage_bounds), np.array(row_bounds)


class _Cells:
    """The per-cell tests of :func:`prove_on_cells` at one shield (module docstring)."""

    def __init__(self, filter: Any, barriers: tuple, low: np.ndarray, high: np.ndarray):
        self.filter = filter
        self.barriers = barriers
        self.low, self.high = low, high
        model = filter.model
        self.M = _magnitude(model.step_jacobian_bounds)  # |F_k(x) - F_k(y)| <= M_k . |x - y|
        self.vertices = filter._vertices
        qp = filter.qp
        self.u_low, self.u_high = qp.low, qp.high
        corners = [np.array(c) for c in itertools.product(*zip(qp.low, qp.high))]
        self.starts = [0.5 * (qp.low + qp.high)] + corners
        self.starts_executed = [filter._executed(u).astype(np.float64) for u in self.starts]
        centre = 0.5 * (low + high)
        _, _, chains = self._rows(centre)
        self.keep = np.concatenate([np.full(c.degree, c.keep) for c in chains])
        self.S, self.R = derivative_bounds(model, barriers, chains)

    def _rows(self, x: np.ndarray):
        self.filter.reset()
        return self.filter.rows_at(x, SafetySpec(self.barriers, state=x))

    def misses(self, stages: np.ndarray, r: np.ndarray) -> bool:
        """Whether no state of the cell lies in ``K``: some stage is below 0 on all of it."""
        top = stages + self.S @ r
        return bool(np.any(top < -FLOAT_SLACK * (1.0 + np.abs(stages))))

    def margin(self, residuals: Any, x: np.ndarray, u: np.ndarray, rows: np.ndarray, r: np.ndarray) -> float:
        """The smallest margin of the action ``u`` (as executed; ``rows`` its rows at ``x``) over the cell ``x +- r``:
        of every row over ``R_i . r`` and the rounding margin, and of the next state inside ``state_bounds``
        (negative: not proven)."""
        targets = np.asarray(residuals.targets, dtype=np.float64)
        spread = self.R @ r
        rounding = ROUNDING_MARGIN * (1.0 + np.abs(rows) + spread + np.abs(targets) + self.keep * (self.S @ r))
        worst = float(np.min(rows - spread - rounding - FLOAT_SLACK * (1.0 + np.abs(rows))))
        if worst < 0:
            return worst
        reach = self.M @ r
        for vertex in self.vertices:
            nxt = np.asarray(self.filter.model.step(x, u, vertex), dtype=np.float64)
            worst = min(worst, float(np.min(np.minimum(nxt - reach - self.low, self.high - nxt - reach))))
        return worst

    def best(self, residuals: Any, x: np.ndarray, r: np.ndarray) -> tuple[float, float]:
        """The largest margin over the candidate actions on the cell ``x +- r`` (that of the first that proves it,
        else the best), and, when none does, the largest at the centre alone (``r = 0``). The candidates: the
        maximizer of the smallest row margin on the rows interpolated between the action's bounds (one input) or
        linearized at the box's centre (an LP, more inputs), then the box's corners and centre."""
        def rows_of(u: np.ndarray) -> np.ndarray:
            return np.array([float(v.real) for v in residuals(u)])

        spread = self.R @ r
        if self.u_low.size == 1:  # the bounds first (the centre only when they fail)
            tried: list = [(u, rows_of(u)) for u in self.starts_executed[1:]]
            s = _maximin_interval(tried[0][1] - spread, tried[1][1] - spread)
            u = self.u_low + s * (self.u_high - self.u_low)
            tried.append((self.starts_executed[0], None))
        else:
            tried = [(u, rows_of(u)) for u in self.starts_executed]
            u0 = tried[0][0]
            u = _maximin_lp(tried[0][1] - spread, self.filter._jacobian(u0, residuals.arguments), u0,
                            self.u_low, self.u_high)
        if u is not None:
            u = self.filter._executed(np.asarray(u, dtype=np.float64)).astype(np.float64)
            tried.insert(0, (u, rows_of(u)))
        on_cell = at_centre = -math.inf
        zero = np.zeros_like(r)
        for u, rows in tried:
            rows = rows_of(u) if rows is None else rows
            on_cell = max(on_cell, self.margin(residuals, x, u, rows, r))
            if on_cell >= 0:
                return on_cell, on_cell
            at_centre = max(at_centre, self.margin(residuals, x, u, rows, zero))
        return on_cell, at_centre

    def rows(self, x: np.ndarray) -> tuple[Any, np.ndarray]:
        """``(residuals, stages)`` at ``x``: the filter's rows (:class:`shields.filters.nonlinear.StepRows`) and every
        ``psi_i(x)``."""
        residuals, _, _ = self._rows(x)
        return residuals, np.asarray(residuals.stages, dtype=np.float64)

    def solver_fails(self, x: np.ndarray) -> bool:
        """Whether the shield's own solver, from the action box's centre and corners, finds no safe action at
        ``x``."""
        spec = SafetySpec(self.barriers, state=x)
        for u0 in self.starts:
            self.filter.reset()
            if self.filter.certify(x, u0.astype(self.filter.action_dtype), spec)[1]["feasible"]:
                return False
        return True


def _maximin_interval(a: np.ndarray, b: np.ndarray) -> float:
    """The ``s`` in ``[0, 1]`` maximizing ``min_i (a_i + s (b_i - a_i))``: the rows interpolated between the
    action's bounds (a concave piecewise-linear function: its maximum is at an end or a crossing)."""
    slope = b - a
    i, j = np.triu_indices(a.size, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        crossings = (a[j] - a[i]) / (slope[i] - slope[j])
    points = np.concatenate([[0.0, 1.0], crossings[(crossings > 0.0) & (crossings < 1.0)]])
    values = np.min(a[None, :] + points[:, None] * slope[None, :], axis=1)
    return float(points[int(np.argmax(values))])


def _maximin_lp(rows: np.ndarray, J: np.ndarray, u0: np.ndarray, low: np.ndarray, high: np.ndarray):
    """The action maximizing the smallest linearized row ``rows + J (u - u0)`` in the box (HiGHS), or ``None``."""
    m = u0.size
    cost = np.zeros(m + 1)
    cost[-1] = -1.0  # maximize t
    A_ub = np.hstack([-J, np.ones((J.shape[0], 1))])  # t - J u <= rows - J u0
    b_ub = rows - J @ u0
    result = linprog(cost, A_ub=A_ub, b_ub=b_ub, bounds=list(zip(low, high)) + [(None, None)], method="highs")
    return result.x[:m] if result.status == 0 else None


def prove_on_cells(filter: Any, barriers: Sequence[Any], low: Any, high: Any,
                   max_cells: int = MAX_CELLS) -> CellProof:
    """Prove, cell by cell over the box ``low <= x <= high`` (the model's ``state_bounds``), that the shield has an
    action satisfying every row at every state of the set it keeps (module docstring). Needs the model's
    ``step_jacobian_bounds`` and every barrier's ``gradient_bounds``."""
    low = np.asarray(low, dtype=np.float64).reshape(-1)
    high = np.asarray(high, dtype=np.float64).reshape(-1)
    cells = _Cells(filter, tuple(barriers), low, high)
    smallest = MIN_WIDTH * (high - low) / 2
    queue: deque = deque([(0.5 * (low + high), 0.5 * (high - low))])
    examined = proven = missed = 0
    unsettled = None
    while queue:
        if examined >= max_cells:
            unsettled = queue[0][0]
            break
        centre, r = queue.popleft()
        examined += 1
        residuals, stages = cells.rows(centre)
        if cells.misses(stages, r):
            missed += 1
            continue
        on_cell, at_centre = cells.best(residuals, centre, r)
        if on_cell >= 0:
            proven += 1
            continue
        if np.all(stages >= 0) and at_centre < 0 and cells.solver_fails(centre):
            filter.reset()
            return CellProof(False, examined, proven, missed, counterexample=centre)
        weight = (np.max(cells.R, axis=0) + np.max(cells.S, axis=0) + np.max(cells.M, axis=0)) * r
        axis = int(np.argmax(np.where(r > smallest, weight, -math.inf)))
        if r[axis] <= smallest[axis]:  # as small as cells get: the proof cannot close
            unsettled = centre
            break
        half = r.copy()
        half[axis] /= 2
        for sign in (-1.0, 1.0):
            child = centre.copy()
            child[axis] += sign * half[axis]
            queue.append((child, half))
    filter.reset()
    return CellProof(unsettled is None, examined, proven, missed, unsettled=unsettled)
