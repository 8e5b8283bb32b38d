"""A certified subset for the AR-CBF: a robust control-invariant polytope of the prior's one-step model.

:func:`shields.certificate.certify_robust` asks whether the AR-CBF's rows have a solution at every state of
the box the shield keeps, for every model of the prior's box. When they do not (``LinearExploration-v0`` at
Table 3.1's prior), this module looks for a smaller set that is certified.

The model. For every plant in the prior's box, the next state of the ZOH step lies in

    x+ in Ad x + Bd u + [-e, e],   e = Dx |x| + Du |u|

(``rows.robust_zoh``, the bound the AR-CBF's rows (3.39) are built on). "The next state is in ``{F x <= g}``
for every such plant" is ``F (Ad x + Bd u) + |F| (Dx |x| + Du |u|) <= g``, which is convex in ``(x, u)``: with
``t >= |x|`` and ``s >= |u|`` lifted (their coefficients are non-negative, so the lift is exact) it is a
polyhedron in ``(x, u, t, s)``. Its projection onto ``x`` is the robust pre-set ``Pre(S)``.

The iteration (Blanchini & Miani 2015, §5.4, with the contraction of their λ-contractive sets):
``S_0`` is the set the barriers bound, and ``S_(k+1) = S_k ∩ Pre(λ S_k)`` with ``λ =``
:data:`CONTRACTION_FACTOR`. ``Pre`` is computed exactly, by the convex-hull method of projection (Lassez &
Lassez 1992): support LPs in the lifted polyhedron, one per facet of the hull of the points found so far,
until every facet is confirmed. After each step the set is tested, independently of its construction, by
:func:`shields.certificate.certify_robust`'s vertex proof on the rows "the next state is in ``S_k``" (the
AR-CBF's rows with ``γ = 1``). The first set that passes is the certified subset.

When none exists. The model is positively homogeneous: ``Pre_∞(μ S) = μ Pre_∞(S)`` for ``μ > 0``, with
``Pre_∞`` the pre-set for unbounded inputs. Run ``S_(k+1) = S_k ∩ Pre_∞(S_k)`` from ``S_0``, the barriers' set.
Once some ``S_k`` lies in ``μ S_0`` with ``μ < 1`` (0 inside it), ``S_(k+i) ⊆ μ S_i`` for every ``i``, so the
iterates shrink to the origin. Every robust control-invariant subset of ``S_0`` lies in every ``S_k``, for any
input bound, hence there is none with an interior: no shield with these rows (which bound every model of the
box by the same element-wise spread) can be certified on any set, and the certificate says so. The search
and this proof take a step each in turn (at most :data:`COLLAPSE_STEPS` for the proof), under one budget of
support LPs (:data:`LP_BUDGET`); the search ends when its own iteration fails.

Needs the origin inside the barriers' set and ``u = 0`` admissible (the equilibrium of every model of the
box); the projection runs qhull in ``n`` dimensions, so it is meant for the small plants of chapter 3.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, cast

import numpy as np
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, QhullError

from safe_envs.spec import AffineBarrier
from shields.certificate._cache import CACHE
from shields.certificate._lp import daqp_argmax, solve_lp
from shields.certificate.robust import certify_robust_box, prior_box
from shields.certificate.types import Certificate, Polytope, barriers_key, no_certificate
from shields.core.rows import robust_zoh
from shields.core.tolerances import LP_TOLERANCE

__all__ = ["COLLAPSE_STEPS", "CONTRACTION_FACTOR", "MAX_DIMENSION", "METHOD", "robust_invariant_subset",
           "subset_barriers"]

METHOD = "invariant-subset (robust)"
CONTRACTION_FACTOR = 0.98
"""``λ`` of the iteration: each step asks for a next state in ``λ S_k``, so that a set ``S`` with
``S ⊆ Pre(S)`` is reached in finitely many steps (without it the iteration converges only in the limit)."""
COLLAPSE_STEPS = 30
"""Steps of the unbounded-input iteration tried for the proof that no invariant set exists (one per step of the
search, in turn with it)."""
MAX_STEPS = 100
"""Steps of the bounded iteration before giving up."""
MAX_FACETS = 200
"""A set with more facets than this ends the search (the projection's cost grows with them)."""
LP_BUDGET = 10_000
"""Support LPs the search's projections may take, for the search and the proof together (about 1 s for a plane
here; a count, not a time, so that the result is the same on every machine; the certificate is cached per
process)."""
MAX_DIMENSION = 3
"""Largest state dimension searched: qhull's hulls, and the facets of the pre-sets, grow fast beyond it."""
_SHRUNK = 1e-6
"""``μ < 1 - _SHRUNK`` counts as a strict shrink (the LPs' own accuracy is about 1e-9)."""


def subset_barriers(polytope: Polytope) -> tuple[AffineBarrier, ...]:
    """The halfspaces ``A x <= b`` of ``polytope`` as barriers ``h = b - A x`` with gain ``inf`` (``γ = 1``: the
    AR-CBF row of each reads "the next state is in the halfspace", for every model of the box)."""
    return tuple(AffineBarrier(f"subset {name}", c=-row, d=float(offset), alpha=math.inf)
                 for name, row, offset in zip(polytope.names, polytope.A, polytope.b))


def robust_invariant_subset(A0: Any, B0: Any, prior_bound: Any, dt: float, barriers: Sequence[Any], low: Any,
                            high: Any, margin: float = 0.0, contraction: float = CONTRACTION_FACTOR,
                            max_steps: int = MAX_STEPS, lp_budget: int = LP_BUDGET) -> Certificate:
    """A robust control-invariant subset of the barriers' set for every model of the prior's box (module
    docstring), certified by the AR-CBF's own vertex proof; or a certificate that says why there is none.

    Args:
        A0, B0, prior_bound: the prior (:class:`~safe_envs.spec.ModelPrior`'s fields).
        dt: the sampling period (s).
        barriers: static affine barriers bounding a polytope with the origin inside.
        low, high: the action bounds, in the model's units (``u = 0`` inside them).
        margin: the shield's float margin per unit of ``|a| + |b|``.
        contraction: ``λ`` in ``(0, 1]``.
        max_steps, lp_budget: when to give up (steps of the iteration, support LPs of the projections).

    Returns:
        A :class:`~shields.certificate.Certificate` of method :data:`METHOD`. When certified, ``set`` is the
        subset; a shield keeps it with the rows of :func:`subset_barriers`.
    """
    if not 0.0 < contraction <= 1.0:
        raise ValueError(f"robust_invariant_subset: contraction must be in (0, 1], got {contraction!r}")
    centre, radius, low, high = prior_box(A0, B0, prior_bound, low, high, "robust_invariant_subset")
    key = ("robust-subset", centre.tobytes(), radius.tobytes(), float(dt), low.tobytes(), high.tobytes(),
           tuple((b.name, np.asarray(b.c).tobytes(), b.d) for b in barriers), margin, contraction, max_steps)
    if key not in CACHE:
        CACHE[key] = _search(centre, radius, float(dt), tuple(barriers), low, high, margin, contraction, max_steps,
                              lp_budget)
    return CACHE[key]


def _search(centre, radius, dt, barriers, low, high, margin, contraction, max_steps, lp_budget) -> Certificate:
    n = centre.shape[0]
    for barrier in barriers:
        if not getattr(barrier, "affine", False) or barrier.d_next is not None:
            return _none(f"barrier {barrier.name!r} is not a static affine barrier")
    if n > MAX_DIMENSION:
        return _none(f"the search projects with qhull, for plants of at most {MAX_DIMENSION} states (this has {n})")
    F = -np.array([np.asarray(b.c, dtype=np.float64) for b in barriers]).reshape(-1, n)
    g = np.array([b.d for b in barriers], dtype=np.float64)
    if np.any(g <= 0.0):
        return _none("the origin is not inside the barriers' set (the search scales sets about it)")
    if np.any(low > 0.0) or np.any(high < 0.0):
        return _none("u = 0 is not admissible (the search needs the equilibrium x = 0, u = 0)")
    Ad, Bd, Dx, Du = robust_zoh(centre, radius, dt)
    step = _RobustStep(Ad, Bd, Dx, Du, lp_budget)
    # the search and the proof that none exists, a step of each in turn: whichever ends first decides (the proof
    # stops after COLLAPSE_STEPS, or when its sets grow past the caps)
    unbounded, bounded = _UnboundedIteration(step, F, g), _Contraction(step, F, g, low, high, contraction)
    proof_failed = None
    for k in range(1, max_steps + 1):
        if proof_failed is None and k <= COLLAPSE_STEPS:
            proof_failed = unbounded.step()
            if unbounded.proven:
                return _none(cast(str, proof_failed))
        found = bounded.step()
        if isinstance(found, str):
            return _none(found)
        subset = Polytope(*found, tuple(_halfspace(row, offset) for row, offset in zip(*found)))
        if not step.invariant_at_vertices(subset, low, high):  # a quick screen; the proof below decides
            continue
        proof = certify_robust_box(centre, radius, dt, subset_barriers(subset), low, high, (math.inf,) * len(subset.b),
                                margin)
        if proof.certified:
            return dataclasses.replace(
                proof, method=METHOD, set=subset, barrier_key=barriers_key(barriers), halfspaces_checked=len(subset.b),
                reason=f"a robust control-invariant subset ({len(subset.b)} facets, {k} steps of the robust pre-set "
                       f"iteration with λ = {contraction:g}): {proof.reason}, for every model of the prior's box")
    return _none(f"the robust pre-set iteration did not reach an invariant set within {max_steps} steps")


class _Contraction:
    """``S <- S ∩ Pre(λ S)`` (module docstring), a step at a time."""

    def __init__(self, step: _RobustStep, F: np.ndarray, g: np.ndarray, low: np.ndarray, high: np.ndarray,
                 contraction: float):
        self.robust, self.F, self.g, self.low, self.high, self.contraction = step, F, g, low, high, contraction
        self.steps = 0

    def step(self) -> tuple[np.ndarray, np.ndarray] | str:
        """The next set ``(F, g)``, or why there is none."""
        self.steps += 1
        projected = self.robust.pre(self.F, self.g, self.contraction * self.g, self.low, self.high)
        if isinstance(projected, str):
            return f"the robust pre-set iteration {projected} at step {self.steps}: no subset found"
        self.F, self.g = projected
        return projected


def _halfspace(row: np.ndarray, offset: float) -> str:
    """``"0.95 x1 - 0.31 x2 <= 0.98"``."""
    terms = " + ".join(f"{a:.3g} x{i + 1}" for i, a in enumerate(row) if abs(a) > 1e-12)
    return f"{terms.replace('+ -', '- ')} <= {offset:.3g}"


def _none(reason: str) -> Certificate:
    return dataclasses.replace(no_certificate(f"no robust invariant subset: {reason}"), method=METHOD)


class _UnboundedIteration:
    """``S <- S ∩ Pre_inf(S)`` from the barriers' set, with unbounded inputs, a step at a time: the proof that no
    robust control-invariant set with an interior exists (module docstring), once ``S_k`` lies in ``μ S_0``
    with ``μ < 1`` (then ``S_(k+i) ⊆ μ S_i`` for every ``i``, by homogeneity)."""

    def __init__(self, step: _RobustStep, F: np.ndarray, g: np.ndarray):
        self.robust, self.F, self.g, self.steps = step, F, g, 0
        self.F0, self.g0 = F, g
        self.proven = False

    def step(self) -> str | None:
        """``None`` while nothing is decided; else the proof (``proven``), or why the iteration stopped."""
        self.steps += 1
        free = np.full(self.robust.m, np.inf)
        projected = self.robust.pre(self.F, self.g, self.g, -free, free)
        if isinstance(projected, str):
            self.proven = projected.startswith(("became empty", "became flat"))
            return (f"the pre-set iteration with unbounded inputs {projected} at step {self.steps}" +
                    (": no set with an interior is kept by the robust rows (3.39) of the prior's box" if self.proven
                     else ": no subset found"))
        self.F, self.g = projected
        shrink = max(_support_value(self.F, self.g, row) / offset for row, offset in zip(self.F0, self.g0))
        if shrink < 1.0 - _SHRUNK:
            self.proven = True
            return (f"with unbounded inputs, the robust pre-set iteration maps the barriers' set into {shrink:.4g} "
                    f"times itself in {self.steps} steps, so it shrinks to the origin: no set with an interior is "
                    f"kept by the robust rows (3.39) of the prior's box, whatever the action bound")
        return None


def _support_value(F: np.ndarray, g: np.ndarray, direction: np.ndarray) -> float:
    """``max direction.x`` over ``F x <= g`` (HiGHS: the proof that none exists rests on it)."""
    result = solve_lp(-direction, F, g)
    if result.status != 0:
        raise RuntimeError(f"robust_invariant_subset: the LP solver failed ({result.message})")
    return float(-result.fun)


class _RobustStep:
    """The prior's one-step model ``x+ in Ad x + Bd u + [-e, e]``, ``e = Dx |x| + Du |u|``, and its pre-set."""

    def __init__(self, Ad: np.ndarray, Bd: np.ndarray, Dx: np.ndarray, Du: np.ndarray, lps: int = LP_BUDGET):
        self.Ad, self.Bd, self.Dx, self.Du = Ad, Bd, Dx, Du
        self.n, self.m = Bd.shape
        self.lps_left = lps  # support LPs the projections may still take

    def invariant_at_vertices(self, polytope: Polytope, low: np.ndarray, high: np.ndarray) -> bool:
        """Whether at every vertex of ``polytope`` some admissible action puts every next state in it, by DAQP
        (a screen before the proof: an answer it gets wrong costs a step, never a certificate)."""
        F, g = polytope.A, polytope.b
        m = self.m
        try:
            vertices = polytope.vertices()
        except (ValueError, QhullError):
            return False
        # z = (u, s), s >= |u|:  F Bd u + |F| Du s <= g - F Ad x - |F| Dx |x|
        A = np.vstack([np.hstack([F @ self.Bd, np.abs(F) @ self.Du]),
                       np.hstack([np.eye(m), -np.eye(m)]), np.hstack([-np.eye(m), -np.eye(m)])])
        z_low = np.concatenate([low, np.zeros(m)])
        z_high = np.concatenate([high, np.maximum(np.abs(low), np.abs(high))])
        rhs = np.zeros(len(g) + 2 * m)
        for x in vertices:
            rhs[:len(g)] = g - F @ (self.Ad @ x) - np.abs(F) @ (self.Dx @ np.abs(x))
            if daqp_argmax(np.zeros(2 * m), A, rhs, z_low, z_high) is None:
                return False
        return True

    def pre(self, F: np.ndarray, g: np.ndarray, target: np.ndarray, low: np.ndarray, high: np.ndarray):
        """``{F x <= g} ∩ Pre({F x <= target})`` as ``(F', g')`` (irredundant), or a string: why there is none (no
        interior, more than :data:`MAX_FACETS` facets, past the LP budget)."""
        n, m = self.n, self.m
        k = len(g)
        eye, zeros = np.eye(n), np.zeros
        # z = (x, u, t, s) with t >= |x|, s >= |u|
        A = np.vstack([
            np.hstack([F @ self.Ad, F @ self.Bd, np.abs(F) @ self.Dx, np.abs(F) @ self.Du]),
            np.hstack([eye, zeros((n, m)), -eye, zeros((n, m))]),
            np.hstack([-eye, zeros((n, m)), -eye, zeros((n, m))]),
            np.hstack([zeros((m, n)), np.eye(m), zeros((m, n)), -np.eye(m)]),
            np.hstack([zeros((m, n)), -np.eye(m), zeros((m, n)), -np.eye(m)]),
            np.hstack([F, zeros((k, 2 * m + n))]),
        ])
        b = np.concatenate([target, zeros(2 * n + 2 * m), g])
        bounds = ([(None, None)] * n + [(None if math.isinf(lo) else lo, None if math.isinf(hi) else hi)
                                        for lo, hi in zip(low, high)] + [(0.0, None)] * (n + m))
        projected, used = _project(A, b, n, bounds, self.lps_left)
        self.lps_left -= used
        return projected


def _project(A: np.ndarray, b: np.ndarray, n: int, bounds: list, lps: int | float = math.inf):
    """The projection of ``{z : A z <= b}`` (within ``bounds``) onto its first ``n`` coordinates, by the
    convex-hull method, and the support LPs it took: ``(F, g)``, or a string when it is empty or flat (its width
    along some direction is 0), has more than :data:`MAX_FACETS` facets, or needs more than ``lps`` LPs.

    Each support LP goes to DAQP (an active-set method: its answer is a vertex, like the simplex's, and about 25
    times faster than HiGHS through scipy on these sizes). An answer that is not optimal (its exit flag) or that
    leaves the polyhedron by more than :data:`~shields.core.tolerances.LP_TOLERANCE` is solved again by HiGHS, which
    also decides emptiness."""
    taken = [0]
    size = A.shape[1]
    low = np.array([-1e30 if lo is None else lo for lo, _ in bounds])
    high = np.array([1e30 if hi is None else hi for _, hi in bounds])

    def support(direction: np.ndarray) -> np.ndarray | None:
        taken[0] += 1
        cost = np.concatenate([direction, np.zeros(size - n)])
        z = daqp_argmax(cost, A, b, low, high)
        if z is not None:
            return z[:n]
        result = linprog(-cost, A_ub=A, b_ub=b, bounds=bounds, method="highs")
        if result.status == 2:
            return None
        if result.status != 0:
            raise RuntimeError(f"robust_invariant_subset: the LP solver failed ({result.message})")
        return np.asarray(result.x[:n])

    return _hull_method(support, n, lps, taken), taken[0]


def _hull_method(support, n: int, lps: int | float, taken: list):
    points: list[np.ndarray] = []
    for direction in np.vstack([np.eye(n), -np.eye(n)]):
        point = support(direction)
        if point is None:
            return "became empty"
        points.append(point)
    # until the points span n dimensions: the support points along the normal of their affine hull, or the
    # proof that the set is flat (no width along that normal)
    for _ in range(n + 1):
        cloud = np.array(points)
        scale = 1.0 + float(np.max(np.abs(cloud)))
        _, singular, directions = np.linalg.svd(cloud - cloud.mean(axis=0))
        if np.sum(singular > 1e-7 * scale) == n:
            break
        normal = directions[-1]
        far, near = support(normal), support(-normal)
        if far is None or near is None or float(normal @ (far - near)) <= 1e-7 * scale:
            return "became flat (no interior)"
        points += [far, near]
    if n == 1:
        values = sorted(float(point[0]) for point in points)
        return np.array([[1.0], [-1.0]]), np.array([values[-1], -values[0]])
    confirmed: set = set()
    while True:
        if taken[0] > lps:
            return "ran out of its budget of support LPs (LP_BUDGET)"
        try:
            hull = ConvexHull(np.unique(np.round(np.array(points), 12), axis=0))
        except (QhullError, ValueError):
            return "failed numerically (qhull)"
        facets = np.unique(np.round(hull.equations, 9), axis=0)  # the triangles of one facet are one row
        if len(facets) > MAX_FACETS:
            return f"grew past {MAX_FACETS} facets"
        added = False
        for equation in facets:
            if tuple(equation) in confirmed:
                continue
            point = support(equation[:n])
            if point is None:
                return "became empty"
            if equation[:n] @ point + equation[n] > LP_TOLERANCE * (1.0 + abs(equation[n])):
                points.append(point)
                added = True
            else:
                confirmed.add(tuple(equation))
        if not added:
            return facets[:, :n], -facets[:, n]
