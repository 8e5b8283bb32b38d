"""The linear proof: the CBF-QP of static affine barriers on a LinearModel is feasible on the set it keeps
(Fourier-Motzkin elimination of the inputs, one LP per halfspace)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from safe_envs.spec import AffineBarrier, LinearModel
from shields.certificate._cache import CACHE
from shields.certificate._lp import (
    Rows,
    eliminate,
    nonempty,
    solve_lp,
)
from shields.certificate.types import (
    Certificate,
    Polytope,
    no_certificate,
)
from shields.core.gains import barrier_gain, validate_alpha
from shields.core.rows import CBFRows
from shields.core.tolerances import LP_TOLERANCE
from shields.core.types import Gains


# ---------------------------------------------------------------------------------------------- certify
def box_barriers(low: Any, high: Any, names: Sequence[str] | None = None,
                 alpha: float | None = None) -> tuple[AffineBarrier, ...]:
    """The faces of the box ``low <= x <= high`` as affine barriers (infinite sides are skipped), for an env
    whose safe set leaves some states unbounded (the shield keeps them, and the certificate can then hold)."""
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    if (low.shape != high.shape or low.ndim != 1 or np.any(np.isnan(low)) or np.any(np.isnan(high))
            or np.any(low >= high)):
        raise ValueError(f"box_barriers: need 1-D low < high of one shape, got {low!r} and {high!r}")
    labels = list(names) if names is not None else [f"x{k + 1}" for k in range(low.size)]
    barriers = []
    for k in range(low.size):
        unit = np.eye(low.size)[k]
        if np.isfinite(high[k]):
            barriers.append(AffineBarrier(f"{labels[k]} <= {high[k]:g}", c=-unit, d=high[k], alpha=alpha))
        if np.isfinite(low[k]):
            barriers.append(AffineBarrier(f"{labels[k]} >= {low[k]:g}", c=unit, d=-low[k], alpha=alpha))
    return tuple(barriers)


def certificate_key(model: LinearModel, barriers: Sequence[Any], low, high, gains, margin) -> tuple:
    arrays = (model.A, model.B, model.Ed, np.asarray(model.disturbance_bound), np.asarray(low, float),
              np.asarray(high, float))
    return (tuple(a.tobytes() for a in arrays), model.dt, tuple((b.name, b.c.tobytes(), b.d) for b in barriers),
            tuple(gains), margin)


def certify_linear(model: LinearModel, barriers: Sequence[Any], low: Any, high: Any, alpha: Gains = None,
                   margin: float = 0.0) -> Certificate:
    """Certify the CBF-QP of ``model`` with static affine ``barriers`` and the action box ``[low, high]``.

    Args:
        model: the known plant.
        barriers: static :class:`~safe_envs.spec.AffineBarrier` s (include :func:`box_barriers` for an
            box of states the safe set leaves unbounded).
        low, high: the action bounds, in the model's units.
        alpha: the shield's class-K gain(s), as for :class:`~shields.CBFShield`.
        margin: the shield's float margin: each row ``a u >= b`` is certified as ``a u >= b + margin |a|``.

    Returns:
        The :class:`Certificate` (cached by model, barriers, bounds, gains, ``dt`` and margin).
    """
    if not isinstance(model, LinearModel):
        return no_certificate(f"the model is a {type(model).__name__}, not a LinearModel")
    validate_alpha(alpha, "certify")
    for barrier in barriers:
        if not getattr(barrier, "affine", False):
            return no_certificate(f"barrier {barrier.name!r} is not affine: only affine barriers are certified "
                                  "exactly (distance barriers: distance_certificate)")
        if barrier.d_next is not None:
            return no_certificate(f"barrier {barrier.name!r} moves with the world: its certificate needs "
                                  "bounds on the other agents' motion")
    low = np.asarray(low, dtype=np.float64).reshape(-1)
    high = np.asarray(high, dtype=np.float64).reshape(-1)
    if low.shape != (model.action_dim,) or high.shape != low.shape or np.any(low > high):
        raise ValueError(f"certify: action bounds must be {model.action_dim} pairs low <= high, got {low}, {high}")
    gains = tuple(barrier_gain(alpha, i, b) for i, b in enumerate(barriers))
    key = certificate_key(model, barriers, low, high, gains, margin)
    if key in CACHE:
        return CACHE[key]
    certificate = _certify(model, tuple(barriers), low, high, gains, margin)
    CACHE[key] = certificate
    return certificate


ASSUMPTIONS = (
    "the env steps exactly this LinearModel by zero-order hold",
    "every disturbance stays within the model's disturbance_bound",
    "the barriers and the action bounds are the ones certified (static, in the model's units)",
)


def _certify(model: LinearModel, barriers: tuple, low: np.ndarray, high: np.ndarray, gains: tuple,
             margin: float) -> Certificate:
    n = model.state_dim
    builder = CBFRows(model, list(gains))
    Px, Pu, q, names, set_A, set_b, set_names = [], [], [], [], [], [], []
    for barrier, gain in zip(barriers, gains):
        chain = builder.affine_chain(barrier, gain)
        for i in range(chain.degree):
            stage = barrier.name if i == 0 else f"{barrier.name} (chain stage {i})"
            Pu.append(chain.a[i])
            Px.append(-chain.K[i])
            q.append((chain.f_d[i] + chain.f_next[i]) * barrier.d + chain.robust[i]
                     + margin * float(np.abs(chain.a[i]).sum()))
            names.append(f"CBF row of {stage}")
            set_A.append(-chain.psi_c[i])
            set_b.append(chain.psi_d[i] * barrier.d)
            set_names.append(f"psi_{i} of {barrier.name} >= 0")
    kept = Polytope(np.array(set_A).reshape(-1, n), np.array(set_b), tuple(set_names))
    return prove_rows(model.dt, np.array(Px).reshape(-1, n), np.array(Pu).reshape(len(q), -1), np.array(q), names, kept,
                  low, high, "fourier-motzkin+lp", dict(gains=gains))




def prove_rows(dt: float, Px: np.ndarray, Pu: np.ndarray, q: np.ndarray, names: list, kept: Polytope,
           low: np.ndarray, high: np.ndarray, method: str, extra: dict,
           assumptions: tuple = ASSUMPTIONS) -> Certificate:
    """Whether the rows ``Pu u + Px x >= q`` and ``low <= u <= high`` have a solution at every state of ``kept``
    (``x`` of ``kept``'s dimension, ``u`` of the bounds')."""
    n, m = kept.dim, len(low)
    units = np.eye(m)
    Pu = np.vstack([Pu.reshape(-1, m), units, -units])
    Px = np.vstack([Px.reshape(-1, n), np.zeros((2 * m, n))])
    q = np.concatenate([q, low, -high])
    names = list(names) + [f"u{k + 1} >= {low[k]:g}" for k in range(m)] + [f"u{k + 1} <= {high[k]:g}" for k in range(m)]
    rows = Rows(Px, Pu, q, [frozenset([i]) for i in range(len(q))])
    for j in range(m):
        rows = eliminate(rows, j)
        if j < m - 1:
            rows = prune(rows, kept, low, high)
    common: dict[str, Any] = dict(set=kept, assumptions=assumptions, dt=dt, **extra)
    if not nonempty(kept.A, kept.b):
        return Certificate(False, method, "the set the shield keeps is empty", **common)
    worst: tuple = (0.0, None, -1)
    screened = _screen_pairs(rows, Pu, Px, q, kept) if m == 1 else np.ones(len(rows.q), bool)
    for r in np.flatnonzero(screened):
        result = solve_lp(rows.Px[r], kept.A, kept.b)
        if result.status in (2, 3):  # unbounded below (HiGHS may say "infeasible or unbounded" on a nonempty set)
            shortfall, x = math.inf, None
        elif result.status == 0:
            shortfall, x = rows.q[r] - result.fun, np.asarray(result.x)
            if shortfall <= LP_TOLERANCE * (1.0 + abs(rows.q[r])):
                continue
        else:
            raise RuntimeError(f"certify: the LP solver failed ({result.message})")
        if shortfall > worst[0]:
            worst = (shortfall, x, r)
    if worst[2] < 0:
        return Certificate(True, method,
                           f"the QP is feasible at every state of the set the shield keeps ({len(rows.q)} "
                           f"halfspaces of the feasible set checked)", halfspaces_checked=len(rows.q), **common)
    shortfall, x, r = worst
    if x is None:  # a concrete state one unit of shortfall beyond feasibility
        result = solve_lp(np.zeros(n), np.vstack([kept.A, rows.Px[r][None]]), np.append(kept.b, rows.q[r] - 1.0))
        x = np.asarray(result.x)
    conflicting = tuple(names[i] for i in sorted(rows.origin[r]))
    reason = (f"at a state of the set the shield keeps, no action in the bounds satisfies the rows (short by "
              f"{shortfall:.3g})" if math.isfinite(shortfall) else
              "the set the shield keeps is unbounded and the QP's shortfall grows without bound along it (the "
              "counterexample is a state where it is 1); bound those states with more barriers (box_barriers)")
    return Certificate(False, method, reason, counterexample=x, conflicting_rows=conflicting,
                       halfspaces_checked=len(rows.q), **common)


def _screen_pairs(rows: Rows, Pu: np.ndarray, Px: np.ndarray, q: np.ndarray, kept: Polytope) -> np.ndarray:
    """One input: which Fourier-Motzkin rows still need their LP. The row of the pair (lower bound ``l_p(x)``,
    upper bound ``u_n(x)`` on ``u``) holds on the whole set when ``max l_p <= min u_n`` over it, which two LPs per
    original row decide (instead of one per pair)."""
    a = Pu[:, 0]
    extreme = np.full(len(q), np.nan)  # max of l_p over the set for lower rows, min of u_n for upper rows
    for i in np.flatnonzero(a != 0):
        # b_i(x) = (q_i - Px_i x) / a_i: for a_i > 0 its max, for a_i < 0 its min, both at the min of Px_i x
        result = solve_lp(Px[i], kept.A, kept.b) if np.any(Px[i]) else None
        if result is None:
            extreme[i] = q[i] / a[i]
        elif result.status == 0:
            extreme[i] = (q[i] - result.fun) / a[i]
    need = np.ones(len(rows.q), bool)
    for r, origin in enumerate(rows.origin):
        if len(origin) != 2:
            continue
        lower, upper = sorted(origin, key=lambda i: -a[i])
        if np.isfinite(extreme[lower]) and np.isfinite(extreme[upper]) and extreme[lower] <= extreme[upper]:
            need[r] = False
    return need


def prune(rows: Rows, domain: Polytope, low: np.ndarray, high: np.ndarray) -> Rows:
    """Drop duplicate rows and rows that hold on the whole domain for every input in the bounds."""
    norm = np.maximum(np.abs(np.hstack([rows.Px, rows.Pu, rows.q[:, None]])).max(axis=1), 1e-300)
    scaled = np.round(np.hstack([rows.Px, rows.Pu, rows.q[:, None]]) / norm[:, None], 12)
    _, first = np.unique(scaled, axis=0, return_index=True)
    unique = np.zeros(len(rows.q), bool)
    unique[first] = True
    rows = rows.take(unique)
    keep = np.ones(len(rows.q), bool)
    for r in range(len(rows.q)):
        result = solve_lp(rows.Px[r], domain.A, domain.b)
        if result.status != 0:
            continue
        worst_u = np.minimum(rows.Pu[r] * low, rows.Pu[r] * high).sum()
        keep[r] = result.fun + worst_u < rows.q[r] + LP_TOLERANCE * (1.0 + abs(rows.q[r]))
    return rows.take(keep)
