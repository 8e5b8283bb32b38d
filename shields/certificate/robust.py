"""The robust proof: the AR-CBF QP feasible for every model of the prior's box (chapter 3.4)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.optimize import linprog
from scipy.spatial import QhullError

from shields.certificate._cache import CACHE
from shields.certificate.types import (
    Certificate,
    Polytope,
    barriers_key,
    no_certificate,
)
from shields.core.gains import barrier_gain, validate_alpha
from shields.core.rows import robust_zoh
from shields.core.tolerances import LP_TOLERANCE
from shields.core.types import Gains

ROBUST_ASSUMPTIONS = (
    "the plant's [A, B] lies in the prior's box |[A, B] - [A0, B0]| <= prior_bound (the prior is true)",
    "the env steps that plant by zero-order hold, with no disturbance",
    "the shield's error bound is the data bound (bound='data'): the identifier's box of models stays inside the "
    "prior's, and the rows of any box inside it are implied by the prior box's (rows.robust_zoh), so the "
    "certificate holds at every step of learning",
    "the barriers and the action bounds are the ones certified (static, in the model's units)",
)


def certify_robust(A0: Any, B0: Any, prior_bound: Any, dt: float, barriers: Sequence[Any], low: Any, high: Any,
                   alpha: Gains = None, margin: float = 0.0) -> Certificate:
    """Certify the AR-CBF QP (:mod:`shields.filters.arcbf`) over every model of the prior's box, exactly.

    The rows ``a u - b |u| >= r(x)`` have ``b >= 0`` and ``r`` convex in ``x`` (``r`` holds ``|c| Dx |x|``), so
    the states and actions that meet them form a convex set, and so does its projection, the states where the
    QP is feasible. The QP is therefore feasible on the whole polytope the shield keeps iff it is feasible at
    its vertices: one LP per vertex (in ``(u, t)`` with ``t >= |u|``; a slack LP names the rows that conflict
    where it is not). The rows are built on the prior's box (centre ``[A0, B0]``, radius ``prior_bound``); the
    data bound's boxes lie inside it, so the certificate covers the whole run (:data:`ROBUST_ASSUMPTIONS`).
    Static affine barriers of relative degree 1 only (what the AR-CBF accepts), bounding a polytope.

    Args:
        A0, B0, prior_bound: the prior (:class:`~safe_envs.spec.ModelPrior`'s fields).
        dt: the sampling period (s).
        barriers: static affine barriers.
        low, high: the action bounds, in the model's units.
        alpha: the shield's class-K gain(s).
        margin: the shield's float margin per unit of ``|a| + |b|``.
    """
    centre, radius, low, high = prior_box(A0, B0, prior_bound, low, high, "certify_robust")
    validate_alpha(alpha, "certify")
    for barrier in barriers:
        if not getattr(barrier, "affine", False) or barrier.d_next is not None:
            return no_certificate(f"barrier {barrier.name!r} is not a static affine barrier: the AR-CBF "
                                  "certificate covers static affine barriers only")
    gains = tuple(barrier_gain(alpha, i, b) for i, b in enumerate(barriers))
    key = ("robust", centre.tobytes(), radius.tobytes(), float(dt), low.tobytes(), high.tobytes(),
           tuple((b.name, b.c.tobytes(), b.d) for b in barriers), gains, margin)
    if key not in CACHE:
        CACHE[key] = certify_robust_box(centre, radius, float(dt), tuple(barriers), low, high, gains, margin)
    return CACHE[key]


def prior_box(A0: Any, B0: Any, prior_bound: Any, low: Any, high: Any, reader: str) -> tuple:
    """``(centre, radius, low, high)`` as float arrays: the prior's box of models ``[A0, B0] ± prior_bound``
    (``n x (n + m)``) and the action bounds, checked (``ValueError`` naming ``reader``)."""
    centre = np.hstack([np.atleast_2d(np.asarray(A0, dtype=np.float64)),
                        np.asarray(B0, dtype=np.float64).reshape(np.atleast_2d(A0).shape[0], -1)])
    m = centre.shape[1] - centre.shape[0]
    radius = np.broadcast_to(np.asarray(prior_bound, dtype=np.float64), centre.shape)
    low = np.asarray(low, dtype=np.float64).reshape(-1)
    high = np.asarray(high, dtype=np.float64).reshape(-1)
    if low.shape != (m,) or high.shape != low.shape or np.any(low > high):
        raise ValueError(f"{reader}: action bounds must be {m} pairs low <= high, got {low}, {high}")
    return centre, radius, low, high


def certify_robust_box(centre: np.ndarray, radius: np.ndarray, dt: float, barriers: tuple, low: np.ndarray,
                    high: np.ndarray, gains: tuple, margin: float) -> Certificate:
    n = centre.shape[0]
    Ad, Bd, Dx, Du = robust_zoh(centre, radius, dt)
    C = np.array([np.asarray(b.c, dtype=np.float64) for b in barriers]).reshape(-1, n)
    d = np.array([b.d for b in barriers], dtype=np.float64)
    keep = np.exp(-np.array(gains) * dt)
    a, b_t = C @ Bd, np.abs(C) @ Du
    kept = Polytope(-C, d, tuple(f"{b.name} >= 0" for b in barriers))
    common: dict[str, Any] = dict(set=kept, assumptions=ROBUST_ASSUMPTIONS, dt=dt, gains=gains,
                                  barrier_key=barriers_key(barriers))
    try:
        vertices = kept.vertices()
    except (ValueError, QhullError) as error:
        return Certificate(False, ROBUST_METHOD, f"the set the shield keeps is not a bounded polytope with an "
                           f"interior ({error}); bound it with more barriers (box_barriers)", **common)
    worst: tuple = (0.0, None, ())
    for x in vertices:
        r = (keep * (C @ x + d) - C @ (Ad @ x) - d + np.abs(C) @ (Dx @ np.abs(x))
             + margin * (np.abs(a).sum(axis=1) + b_t.sum(axis=1)))
        shortfall, rows = _robust_shortfall(a, b_t, r, low, high)
        if shortfall > LP_TOLERANCE * (1.0 + float(np.max(np.abs(r)))) and shortfall > worst[0]:
            worst = (shortfall, x, rows)
    if worst[1] is None:
        return Certificate(True, ROBUST_METHOD,
                           f"the robust QP is feasible at every vertex of the set the shield keeps ({len(vertices)}), "
                           f"hence on all of it: its feasible states form a convex set", **common)
    shortfall, x, rows = worst
    conflicting = tuple(f"AR-CBF row of {barriers[i].name}" for i in rows)
    return Certificate(False, ROBUST_METHOD, f"at a vertex of the set the shield keeps, no action in the bounds "
                       f"satisfies the robust rows (short by {shortfall:.3g})", counterexample=np.asarray(x),
                       conflicting_rows=conflicting, **common)


ROBUST_METHOD = "vertices+lp (robust)"


def _robust_shortfall(a: np.ndarray, b_t: np.ndarray, r: np.ndarray, low: np.ndarray, high: np.ndarray):
    """``(largest row slack, rows that need it)`` of the LP ``min sum(sigma)`` s.t. ``a u - b_t t + sigma >= r``,
    ``t >= |u|``, ``u`` in the bounds, ``sigma >= 0``: 0 when the robust rows have a solution."""
    k, m = a.shape
    cost = np.concatenate([np.zeros(2 * m), np.ones(k)])  # z = (u, t, sigma)
    A_ub = np.vstack([np.hstack([-a, b_t, -np.eye(k)]),
                      np.hstack([np.eye(m), -np.eye(m), np.zeros((m, k))]),
                      np.hstack([-np.eye(m), -np.eye(m), np.zeros((m, k))])])
    b_ub = np.concatenate([-r, np.zeros(2 * m)])
    reach = np.maximum(np.abs(low), np.abs(high))
    bounds = list(zip(low, high)) + [(0.0, float(v)) for v in reach] + [(0.0, None)] * k
    result = linprog(cost, A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs")
    if result.status != 0:
        raise RuntimeError(f"certify_robust: the LP solver failed ({result.message})")
    sigma = np.asarray(result.x[2 * m:])
    return float(sigma.max(initial=0.0)), tuple(int(i) for i in np.flatnonzero(sigma > LP_TOLERANCE))
