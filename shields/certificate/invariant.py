"""The invariant subset: a certified robust control-invariant polytope of the safe set (an LQR backup's
maximal robust positively invariant set), and the proof of any polytope kept."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.linalg

from safe_envs.spec import LinearModel
from shields.certificate._cache import CACHE
from shields.certificate._lp import implied, nonempty, solve_lp, step_implied
from shields.certificate.linear import ASSUMPTIONS, certificate_key, prove_rows
from shields.certificate.types import (
    Certificate,
    Polytope,
    irredundant,
    no_certificate,
    normalized_radius,
)
from shields.core.rows import set_rows
from shields.core.tolerances import LP_TOLERANCE

CONTRACTION = 1e-6
"""Relative slack (``CONTRACTION * (1 + |g|)``) of every row of :func:`invariant_subset`'s set at the backup action."""

LQR_WEIGHTS = (0.3, 1.0, 3.0, 10.0, 30.0)
"""Weights ``s`` of the backup controllers tried by :func:`invariant_subset`: LQR with ``Q = I + s sum c c'``."""


def _backup_gain(model: LinearModel, normals: np.ndarray, weight: float) -> np.ndarray | None:
    Q = np.eye(model.state_dim) + weight * normals.T @ normals
    R = np.eye(model.action_dim)
    try:
        P = scipy.linalg.solve_discrete_are(model.Ad, model.Bd, Q, R)
    except (np.linalg.LinAlgError, ValueError):
        return None
    return np.linalg.solve(R + model.Bd.T @ P @ model.Bd, model.Bd.T @ P @ model.Ad)


MPI_CHECK_EVERY = 8
"""Steps of :func:`_robust_mpi` between its termination tests (after the first few)."""


def _robust_mpi(model: LinearModel, gain: np.ndarray, F: np.ndarray, g: np.ndarray, names: list,
                max_steps: int, margin: float) -> Polytope | None:
    """The maximal robust positively invariant set of ``x+ = (Ad - Bd gain) x + Ed w`` in ``{F x <= g}``
    (Kolmanovsky & Gilbert 1998): the rows ``F A_cl^k x <= g - sum_(i<k) (|F A_cl^i Ed| w_bar + eps)`` up to the
    first ``k`` whose rows the others imply; ``None`` if empty or not reached in ``max_steps``. The extra
    ``eps`` per step (:data:`CONTRACTION`, the shield's float ``margin`` times the row's ``|a|`` and the proof's
    tolerance) leaves the backup action that much slack in every row of "the next state is in the set"."""
    closed = model.Ad - model.Bd @ gain
    bound = np.asarray(model.disturbance_bound)
    H, k = [F], [g]
    Fk, gk = F.copy(), g.copy()
    # contains every later set (each is inside this one): a row that holds on it needs no LP
    box = Polytope(F, g, tuple(names)).bounds(fast=True)
    for step in range(1, max_steps + 1):
        # the slack the backup action leaves in the row F A_cl^(k-1): the shield's float margin and the proof's
        # tolerance, twice over, plus the contraction
        slack = (2.0 * (margin * np.abs(Fk @ model.Bd).sum(axis=1) + LP_TOLERANCE * (1.0 + np.abs(gk)))
                 + CONTRACTION * (1.0 + np.abs(g)))
        gk = gk - slack - (np.abs(Fk @ model.Ed) @ bound if bound.size else 0.0)
        Fk = Fk @ closed
        H.append(Fk.copy())
        k.append(gk.copy())
        if step % 10 == 0 and not nonempty(np.vstack(H[:-1]), np.concatenate(k[:-1])):
            return None
        # Once one step's rows are implied by the earlier ones, so are every later step's (the set is then
        # invariant). So the test runs every MPI_CHECK_EVERY steps, and when it passes the steps since the last
        # test are tested in order: the first that passes ends the set, the one a test at every step would find.
        if step % MPI_CHECK_EVERY == 0 or step == max_steps:
            if not step_implied(H, k, step, box):
                continue
            first = next(s for s in range(max(1, step - MPI_CHECK_EVERY + 1), step + 1) if step_implied(H, k, s, box))
            A, b = np.vstack(H[:first]), np.concatenate(k[:first])
            names_kept = [f"{name}" for name in names] + [f"{name} after {s} steps of the backup controller"
                                                          for s in range(1, first) for name in names]
            return Polytope(A, b, tuple(names_kept)) if nonempty(A, b) else None
    return None


def invariant_subset(model: LinearModel, barriers: Sequence[Any], low: Any, high: Any, margin: float = 0.0,
                     weights: Sequence[float] = LQR_WEIGHTS, max_steps: int = 500) -> Certificate:
    """A certified subset of the safe set when the whole of it is not: a robust control-invariant polytope.

    For each weight ``s`` of ``weights`` a backup controller ``u = -K x`` (discrete LQR with ``Q = I + s sum c c'``
    over the barriers' normals, ``R = I``) is computed, and the maximal robust positively invariant set of its
    closed loop within the safe set and the action bounds (:func:`_robust_mpi`). The largest of them (by its
    inscribed ball, in the coordinates scaled by their bounding boxes) is kept. From any state in it some action
    (``-K x``) keeps the next state in it for every disturbance, so a shield that imposes "the next state is in
    the set" (:func:`shields.core.rows.set_rows`) has a feasible QP there and keeps the state in it. That is checked
    again, independently of the construction, by the same Fourier-Motzkin + LP proof as :func:`certify_linear`,
    on the shield's rows tightened by ``margin``.
    """
    low = np.asarray(low, dtype=np.float64).reshape(-1)
    high = np.asarray(high, dtype=np.float64).reshape(-1)
    key = ("invariant-subset", certificate_key(model, barriers, low, high, tuple(weights), margin), max_steps)
    if key in CACHE:
        return CACHE[key]
    normals = np.array([b.c for b in barriers])
    F_safe = -normals
    g_safe = np.array([b.d for b in barriers])
    candidates = []
    for weight in weights:
        gain = _backup_gain(model, normals, weight)
        if gain is None:
            continue
        F = np.vstack([F_safe, -gain, gain])
        g = np.concatenate([g_safe, high, -low])
        names = [b.name for b in barriers] + [f"backup u{k + 1} <= {h:g}" for k, h in enumerate(high)] + \
            [f"backup u{k + 1} >= {lo:g}" for k, lo in enumerate(low)]
        polytope = _robust_mpi(model, gain, F, g, names, max_steps, margin)

        if polytope is not None:
            candidates.append((weight, gain, polytope))
    if not candidates:
        return no_certificate("no backup controller tried has a nonempty robust invariant set in the safe set")
    extents = np.array([np.subtract(*reversed(p.bounds(fast=True))) for _, _, p in candidates])
    scale = np.max(np.where(np.isfinite(extents), extents, 0.0), axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    weight, gain, best = max(candidates, key=lambda c: normalized_radius(c[2], scale))
    certificate = _prove_by_witness(model, irredundant(best), gain, low, high, margin, weight)
    CACHE[key] = certificate
    return certificate


def _prove_by_witness(model: LinearModel, polytope: Polytope, gain: np.ndarray, low: np.ndarray, high: np.ndarray,
                      margin: float, weight: float) -> Certificate:
    """The QP of "the next state is in ``polytope``" is feasible at every state of it if the backup action
    ``u = -gain x`` is admissible there and satisfies every (tightened) row: one LP per row and per bound."""
    a, K, q = set_rows(model, polytope.A, polytope.b)
    # row j at u = -gain x:  a_j (-gain x) >= K_j x + q_j + margin |a_j|  <=>  (K_j + a_j gain) x <= -q_j - margin |a_j|
    lhs = np.vstack([K + a @ gain, -gain, gain])
    rhs = np.concatenate([-q - margin * np.abs(a).sum(axis=1), high, -low])
    names = [f"next state in: {name}" for name in polytope.names] + \
        [f"u{k + 1} <= {h:g}" for k, h in enumerate(high)] + [f"u{k + 1} >= {lo:g}" for k, lo in enumerate(low)]
    common: dict[str, Any] = dict(set=polytope, assumptions=ASSUMPTIONS, dt=model.dt, backup_weight=weight,
                                  halfspaces_checked=len(rhs))
    box = polytope.bounds()
    for j in range(len(rhs)):
        if not implied(lhs[j], rhs[j], polytope.A, polytope.b, box):
            result = solve_lp(-lhs[j], polytope.A, polytope.b)
            x = np.asarray(result.x) if result.status == 0 else None
            return Certificate(False, "invariant-subset", "the backup action fails a row of the set it was built for",
                               counterexample=x, conflicting_rows=(names[j],), **common)
    return Certificate(True, "invariant-subset",
                       f"the backup controller u = -K x (LQR, weight {weight:g}) is admissible and keeps the next "
                       f"state in the set at every state of it, for every disturbance ({len(rhs)} LPs): the QP is "
                       "feasible there and the shield keeps the state in it", **common)


def certify_set(model: LinearModel, polytope: Polytope, low: Any, high: Any, margin: float = 0.0,
                method: str = "invariant-set", backup_weight: float | None = None) -> Certificate:
    """Certify a shield that keeps ``polytope`` by the one-step rows "the next state is in it"
    (:func:`shields.core.rows.set_rows`): is there an admissible action at every state of it?"""
    low = np.asarray(low, dtype=np.float64).reshape(-1)
    high = np.asarray(high, dtype=np.float64).reshape(-1)
    a, K, q = set_rows(model, polytope.A, polytope.b)
    q = q + margin * np.abs(a).sum(axis=1)
    names = [f"next state in: {name}" for name in polytope.names]
    return prove_rows(model.dt, -K, a, q, names, polytope, low, high, method, dict(backup_weight=backup_weight))
