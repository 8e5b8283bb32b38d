"""The certificate's types: the polytopes a shield keeps, the certificate and its warning."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, TypeAlias, cast

import numpy as np
from scipy.spatial import HalfspaceIntersection

from safe_envs.base import row_dots
from safe_envs.spec import DistanceBarrier, SafetySpec
from shields.certificate._lp import box_max, daqp_max, implied, solve_lp
from shields.core import compiled
from shields.core.tolerances import LP_TOLERANCE
from shields.core.types import KeepMode


def halfspaces_hold(A: np.ndarray, bound: np.ndarray, x: np.ndarray) -> bool:
    """Whether ``A x <= bound`` on every row, for one float64 state ``x`` ``(n,)``; ``False`` where a row is NaN.

    ``A x`` is :func:`safe_envs.base.row_dots` (each row's products summed in order for ``n < 8``), not a BLAS
    product, so that its compiled twin (:func:`shields.core._compiled_loops.halfspaces_hold`, used for ``n < 8``
    whenever numba is installed) rounds alike, and the ``certified`` flag does not depend on whether numba is installed
    (tested).
    """
    return int(np.count_nonzero(row_dots(A, x) <= bound)) == len(bound)


@functools.cache
def halfspaces_test(dim: int):
    """:func:`halfspaces_hold`, compiled when numba is installed and ``dim < 8`` (where numpy sums in order)."""
    if dim >= 8 or not compiled.AVAILABLE:
        return halfspaces_hold
    from shields.core._compiled_loops import halfspaces_hold as compiled_test

    return compiled_test


class UncertifiedShieldWarning(UserWarning):
    """A shield whose QP is not proven feasible on the set it keeps (the warning names the counterexample)."""


@dataclass(frozen=True, eq=False)
class Polytope:
    """The polyhedron ``{x : A x <= b}``, each row named."""

    A: np.ndarray  # (k, n)
    b: np.ndarray  # (k,)
    names: tuple[str, ...]

    @property
    def dim(self) -> int:
        return self.A.shape[1]

    def contains(self, x: Any, tol: float = LP_TOLERANCE) -> bool:
        """Whether ``x`` satisfies every halfspace (to ``tol * (1 + |b|)``: ``A x <= b + tol (1 + |b|)``, the right
        side computed once per polytope for the default ``tol``; a shield asks this at every step, through
        :func:`halfspaces_hold`)."""
        if not (type(x) is np.ndarray and x.dtype == np.float64 and x.ndim == 1):
            x = np.asarray(x, dtype=np.float64).reshape(-1)
        shape = self._shape
        if x.shape != shape:
            raise ValueError(f"Polytope.contains: expected a state of shape {shape}, got {x.shape}")
        bound = self._default_bound if tol == LP_TOLERANCE else self.b + tol * (1.0 + np.abs(self.b))
        return halfspaces_test(shape[0])(self.A, bound, x)

    def contains_batch(self, states: Any, chunk: int = 4096) -> np.ndarray:
        """:meth:`contains` (at the default tolerance) for every row of ``states`` ``(E, n)``, bit for bit: the same
        :func:`~safe_envs.base.row_dots` sums against the same right side: for ``n < 8`` in order, as numpy sums
        them, compiled where numba is installed (:func:`shields.core._compiled_loops.halfspaces_hold_batch`), else a
        column at a time; for ``n >= 8`` ``chunk`` states at a time. A BLAS product would round otherwise in the
        last bit, so a vector shield's ``certified`` flag could differ from the single shield's at a set's
        boundary."""
        states = np.asarray(states, dtype=np.float64)
        if states.ndim != 2 or states.shape[1] != self.dim:
            raise ValueError(f"Polytope.contains_batch: expected states of shape (E, {self.dim}), got {states.shape}")
        if self.dim < 8 and compiled.AVAILABLE:
            from shields.core._compiled_loops import halfspaces_hold_batch

            inside = np.empty(len(states), dtype=bool)
            halfspaces_hold_batch(self.A, self._default_bound, np.ascontiguousarray(states), inside)
            return inside
        if self.dim < 8:  # numpy sums fewer than 8 terms in order: the same sums, a column at a time
            dots = states[:, :1] * self.A[:, 0]
            for k in range(1, self.dim):
                dots += states[:, k : k + 1] * self.A[:, k]
            return np.all(dots <= self._default_bound, axis=1)
        inside = np.empty(len(states), dtype=bool)
        for start in range(0, len(states), chunk):
            part = states[start : start + chunk]
            np.all(row_dots(self.A, part) <= self._default_bound, axis=1, out=inside[start : start + chunk])
        return inside

    @functools.cached_property
    def _shape(self) -> tuple[int]:
        return (self.dim,)

    @functools.cached_property
    def _default_bound(self) -> np.ndarray:
        return self.b + LP_TOLERANCE * (1.0 + np.abs(self.b))

    def bounds(self, fast: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """The smallest box around the set, ``(low, high)`` (``-inf``/``inf`` where it is unbounded). ``fast``: by
        DAQP first, for the constructions (:func:`implied`)."""
        n = self.dim
        low, high = np.full(n, -np.inf), np.full(n, np.inf)
        for k in range(n):
            for sign, out in ((1.0, low), (-1.0, high)):
                value = daqp_max(-sign * np.eye(n)[k], self.A, self.b) if fast else None
                if value is not None:
                    out[k] = -sign * value
                    continue
                result = solve_lp(sign * np.eye(n)[k], self.A, self.b)
                if result.status == 0:
                    out[k] = sign * result.fun
        return low, high

    def sample(self, rng: np.random.Generator, count: int, burn_in: int = 20) -> np.ndarray:
        """``count`` states spread over the set (hit-and-run from its Chebyshev centre); it must be bounded."""
        low, high = self.bounds()
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            raise ValueError("Polytope.sample: the set is unbounded; intersect it with a box first")
        x = self.chebyshev_centre()
        samples = []
        for step in range(burn_in + count):
            direction = rng.normal(size=self.dim)
            direction /= np.linalg.norm(direction)
            slack, rate = self.b - self.A @ x, self.A @ direction
            with np.errstate(divide="ignore"):
                limits = slack / rate
            upper = np.min(limits[rate > 0], initial=np.inf)
            lower = np.max(limits[rate < 0], initial=-np.inf)
            x = x + rng.uniform(lower, upper) * direction
            if step >= burn_in:
                samples.append(x.copy())
        return np.array(samples)

    def vertices(self) -> np.ndarray:
        """The set's vertices ``(V, n)`` (qhull's halfspace intersection from the Chebyshev centre); ``ValueError``
        if the set is empty, unbounded or has no interior."""
        centre = self.chebyshev_centre()
        if float(np.min(self.b - self.A @ centre)) <= 1e-12 * (1.0 + float(np.max(np.abs(self.b)))):
            raise ValueError("Polytope.vertices: the set has no interior")
        if self.dim == 1:  # an interval (qhull needs two dimensions)
            low, high = self.bounds()
            return np.array([low, high])
        keep = np.linalg.norm(self.A, axis=1) > 0
        halfspaces = np.hstack([self.A[keep], -self.b[keep, None]])
        points = HalfspaceIntersection(halfspaces, centre).intersections
        scale = 1.0 + float(np.max(np.abs(points)))
        _, first = np.unique(np.round(points / scale, 10), axis=0, return_index=True)
        return points[np.sort(first)]

    def chebyshev_centre(self) -> np.ndarray:
        """The centre of the largest ball inside the set (``ValueError`` if the set is empty or unbounded)."""
        norms = np.linalg.norm(self.A, axis=1)
        cost = np.zeros(self.dim + 1)
        cost[-1] = -1.0
        result = solve_lp(cost, np.hstack([self.A, norms[:, None]]), self.b)
        if result.status != 0 or result.x[-1] < 0:
            raise ValueError("Polytope.chebyshev_centre: the set is empty or unbounded")
        return np.asarray(result.x[:-1])


Keep: TypeAlias = "KeepMode | Polytope"
"""What a CBF shield keeps: a keep mode, or a polytope (one-step rows)."""


@dataclass(frozen=True, eq=False)
class MovingSubset:
    """What a shield keeps on moving barriers (:mod:`shields.certificate.viable`): for each barrier, by name, a
    polyhedron over ``(x, d)``, the state followed by the barrier's offset."""

    sets: tuple[tuple[str, Polytope], ...]
    _by_name: dict = field(init=False, repr=False)

    def __post_init__(self):
        object.__setattr__(self, "_by_name", dict(self.sets))

    def polytope(self, name: str) -> Polytope | None:
        return self._by_name.get(name)

    def polytope_for(self, barrier: Any) -> Polytope | None:
        """The set that keeps ``barrier`` (looked up by its name)."""
        return self.polytope(barrier.name)

    def contains(self, state: Any, barriers: Sequence[Any]) -> bool:
        """Whether every barrier of a step, at its offset, has ``(state, d)`` in its set (``False`` for a barrier
        the subset has no set for)."""
        x = np.asarray(state, dtype=np.float64).reshape(-1)
        for barrier in barriers:
            polytope = self.polytope_for(barrier)
            if polytope is None or not polytope.contains(np.append(x, barrier.d)):
                return False
        return True

    def contains_batch(self, states: np.ndarray, barriers: Sequence[Any], d: np.ndarray) -> np.ndarray:
        """:meth:`contains` for ``(E, n)`` states sharing the layout ``barriers``, their offsets ``d`` ``(E, nb)``
        given as an array (a native vector env's ``barrier_groups()``): no barrier objects per state."""
        inside = np.ones(len(states), dtype=bool)
        for k, barrier in enumerate(barriers):
            polytope = self.polytope_for(barrier)
            if polytope is None:
                return np.zeros(len(states), dtype=bool)
            points = np.column_stack([states, d[:, k]])
            inside &= (points @ polytope.A.T <= polytope._default_bound).all(axis=1)
        return inside


@dataclass(frozen=True, eq=False)
class Certificate:
    """Whether a shield's QP is feasible at every state of the set it keeps, and what was assumed.

    Attributes:
        certified: ``True`` when proven.
        method: ``"fourier-motzkin+lp"`` (exact, linear plants), ``"fourier-motzkin+lp (moving)"`` (the same
            in the state and the moving offsets, under their motion bounds), ``"invariant-subset"`` (a certified
            subset the shield keeps instead, :func:`invariant_subset`), ``"invariant-set"`` (a given polytope,
            :func:`certify_set`), ``"invariant-subset (moving)"`` (each moving barrier's viable set, kept
            instead of its CBF row, :func:`shields.certificate.viable.moving_invariant_subset`), ``"zero-action"``
            (distance barriers whose rows ``u = 0`` always satisfies), ``"lipschitz-cells"`` (a nonlinear plant, proven
            on
            cells of its state box with bounds on its derivatives, :mod:`shields.certificate.cell_proof`), ``"sampled"``
            (a nonlinear plant checked at sampled states: never ``certified``), ``"extreme-action"`` (moving
            barriers with stated approach bounds: the QP proven feasible at each state where one action bound
            raises every barrier, tested per state, :mod:`shields.certificate.extreme_action`) or ``"none"`` (no
            certificate: see ``reason``).
        reason: one sentence: what was proven, or why not.
        set: the set certified (``K``): the chains' halfspaces, or the subset's; ``None`` when there is none
            (for ``"(moving)"`` its coordinates are the state followed by the barriers' offsets).
        assumptions: the conditions the guarantee needs (model exact, disturbance within its bound, ...).
        counterexample: a state of ``K`` where no admissible action satisfies the rows (refutations only).
        conflicting_rows: the rows that cannot hold together there.
        gains: the class-K gain of each barrier (1/s), in the shield's barrier order. dt: step (s).
        moving_sets: for ``"invariant-subset (moving)"``, each barrier's set over ``(x, d)`` (:class:`MovingSubset`).
        region: for ``"lipschitz-cells"``, the set proven, which is not a polytope
            (:class:`shields.certificate.cell_proof.ChainSet`, with ``contains(x)``).
        per_state: for ``"extreme-action"``, the test of a state and its spec (``holds(state, spec)``): the set
            certified depends on the agents sensed, so there is no fixed one (``contains`` is ``False``).
    """

    certified: bool
    method: str
    reason: str
    set: Polytope | None = None
    assumptions: tuple[str, ...] = ()
    counterexample: np.ndarray | None = None
    conflicting_rows: tuple[str, ...] = ()
    gains: tuple[float, ...] = ()
    dt: float | None = None
    halfspaces_checked: int = field(default=0)
    backup_weight: float | None = None
    barrier_key: tuple | None = None  # what was certified (set by shield_plan): the barriers, by value
    moving_sets: MovingSubset | None = None
    region: Any = None
    per_state: Any = None
    _covered: tuple | None = field(default=None, init=False, repr=False)  # (last barriers tuple, covers it)

    def covers(self, barriers: Sequence[Any]) -> bool:
        """Whether ``barriers`` (a step's) are the ones certified: the same names, normals and (static) offsets;
        for moving barriers, each one of the certified motions. ``True`` when nothing was recorded."""
        if self.barrier_key is None:
            return True
        if self._covered is not None and self._covered[0] is barriers:
            return self._covered[1]
        if self.method.endswith("(moving)"):
            known = dict(self.barrier_key)
            covered = all(known.get(b.name) == barrier_normal(b) for b in barriers)
        else:
            covered = barriers_key(barriers) == self.barrier_key
        object.__setattr__(self, "_covered", (barriers, covered))
        return covered

    def contains(self, x: Any) -> bool:
        """Whether ``x`` lies in the certified set (``False`` when nothing is certified)."""
        if self.region is not None:
            return bool(self.certified and self.region.contains(x))
        return bool(self.certified and self.set is not None and self.set.contains(x))

    def holds(self, state: Any, spec: Any = None) -> bool:
        """Whether the guarantee holds from ``state`` on: certified, and ``state`` in the certified set (the safe
        set of ``spec`` for the zero-action certificate, which has no polytope)."""
        if not self.certified or (spec is not None and not self.covers(spec.barriers)):
            return False
        if self.per_state is not None:
            return spec is not None and bool(self.per_state.holds(state, spec))
        if self.moving_sets is not None:
            return spec is not None and self.moving_sets.contains(state, spec.barriers)
        if self.region is not None:
            return self.region.contains(state)
        if self.set is not None and not self.method.endswith("(moving)"):
            return self.set.contains(state)
        return spec is not None and all(value >= 0.0 for value in spec.values(state).tolist())  # (NaN fails)

    def holds_batch(self, states: np.ndarray, specs: Sequence[Any]) -> np.ndarray:
        """:meth:`holds` for ``(E, n)`` states and their specs."""
        if not self.certified:
            return np.zeros(len(states), dtype=bool)
        if self.set is not None and not self.method.endswith("(moving)"):
            return self._inside(states) & np.array([self.covers(spec.barriers) for spec in specs], dtype=bool)
        return np.array([self.holds(x, spec) for x, spec in zip(states, specs)], dtype=bool)

    def holds_groups(self, states: np.ndarray, groups: Sequence[Any]) -> np.ndarray | None:
        """:meth:`holds_batch` from a native vector env's ``barrier_groups()`` (``[(barriers, indices, d,
        d_next)]``) for the moving barriers' viable sets, read as arrays; ``None`` for any other certificate
        (the caller then builds the specs for :meth:`holds_batch`)."""
        sets = self.moving_sets
        certified = np.zeros(len(states), dtype=bool)
        if not self.certified:
            return certified
        if sets is None:
            return None
        for barriers, indices, d, _ in groups:
            if self.covers(barriers):  # names and normals: a layout's placeholder offsets are not compared
                certified[indices] = sets.contains_batch(states[indices], barriers, d)
        return certified

    def holds_shared(self, states: np.ndarray, barriers: Sequence[Any]) -> np.ndarray:
        """:meth:`holds_batch` when every sub-env has the same static ``barriers`` (a native vector env).

        A certificate that judges each state with the agents its env senses (the extreme-action test, the
        moving barriers' viable sets) cannot be judged from barriers alone: ``TypeError``, use :meth:`holds_batch`.
        """
        if self.per_state is not None or self.moving_sets is not None:
            raise TypeError(f"Certificate.holds_shared: a {self.method!r} certificate judges each state with the "
                            "agents its env senses; call holds_batch(states, specs) with each sub-env's spec")
        if not self.certified or not self.covers(barriers):
            return np.zeros(len(states), dtype=bool)
        if self.set is not None and not self.method.endswith("(moving)"):
            return self._inside(states)
        if self.region is not None:
            return np.array([self.region.contains(x) for x in states], dtype=bool)
        spec = SafetySpec(tuple(barriers))
        states = np.asarray(states, dtype=np.float64)
        if len(barriers) > 1 and all(isinstance(b, DistanceBarrier) for b in barriers):  # all sub-envs at once
            return np.all(spec.values(states) >= 0, axis=1)
        return np.array([bool(np.all(spec.values(x) >= 0)) for x in states])

    def _inside(self, states: np.ndarray) -> np.ndarray:
        return cast(Polytope, self.set).contains_batch(states)

    def summary(self) -> str:
        """A few lines for a terminal."""
        lines = [("CERTIFIED" if self.certified else "NOT CERTIFIED") + f" ({self.method}): {self.reason}"]
        if self.set is not None and self.set.A.shape[0]:
            lines.append(f"  set: {self.set.A.shape[0]} halfspaces in {self.set.dim} states "
                         f"({', '.join(self.set.names[:6])}{', ...' if len(self.set.names) > 6 else ''})")
        if self.counterexample is not None:
            lines.append(f"  counterexample state: {np.array2string(self.counterexample, precision=4)}")
            lines.append(f"  conflicting rows: {'; '.join(self.conflicting_rows)}")
        if self.gains:
            lines.append(f"  gains (1/s): {', '.join(f'{g:g}' for g in self.gains)}; dt = {self.dt:g} s")
        lines.extend(f"  assumes: {a}" for a in self.assumptions)
        return "\n".join(lines)


def no_certificate(reason: str) -> Certificate:
    """The certificate of a shield that has none, with the reason."""
    return Certificate(certified=False, method="none", reason=reason)


def irredundant(polytope: Polytope) -> Polytope:
    """``polytope`` without the halfspaces the others imply. The halfspaces that are slack on the whole of the set's
    bounding box (``2 n`` LPs) are never active on the set, so they go at once, together (a halfspace strictly
    slack on a convex set is implied by the others); the rest take one LP each."""
    low, high = polytope.bounds(fast=True)
    slack = box_max(polytope.A, low, high) < polytope.b - LP_TOLERANCE * (1.0 + np.abs(polytope.b))
    keep = ~slack
    for r in np.flatnonzero(keep):
        keep[r] = False
        keep[r] = not implied(polytope.A[r], polytope.b[r], polytope.A[keep], polytope.b[keep], fast=True)
    return Polytope(polytope.A[keep], polytope.b[keep], tuple(n for n, k in zip(polytope.names, keep) if k))


def normalized_radius(polytope: Polytope, scale: np.ndarray) -> float:
    try:
        return float(np.min((polytope.b - polytope.A @ polytope.chebyshev_centre())
                            / np.linalg.norm(polytope.A * scale, axis=1)))
    except ValueError:
        return 0.0


def barriers_key(barriers: Sequence[Any]) -> tuple:
    """The barriers by value (names, normals, offsets, distances), to tell whether a step's are the certified."""
    return tuple((b.name, repr(vars(b))) for b in barriers)


def barrier_normal(barrier: Any) -> bytes | None:
    c = getattr(barrier, "c", None)
    return None if c is None else np.asarray(c, dtype=np.float64).tobytes()
