"""Where a CBF shield's guarantee holds: an exact feasibility certificate for linear plants.

:class:`~shields.CBFShield` keeps ``h >= 0`` only while its QP is feasible. For a
:class:`~safe_envs.spec.LinearModel` with static affine barriers the shield's rows (:mod:`shields.rows`)

    a_i u >= K_i x + q_i        (the discrete-time high-order CBF rows, disturbance taken at its worst)

and the action box ``low <= u <= high`` are jointly linear in ``(x, u)``, so the states at which the QP is
feasible are the projection onto ``x`` of a polyhedron: itself a polyhedron ``F``. This module computes
``F``'s halfspaces exactly by Fourier-Motzkin elimination of the inputs (one input gives one pair of rows per
lower and upper bound on ``u``; more inputs are eliminated one at a time, rows implied by the domain pruned by
an LP) and proves ``K ⊆ F`` for the set ``K`` the shield keeps with one LP per halfspace of ``F`` (HiGHS,
through ``scipy.optimize.linprog``). No vertex of ``K`` is enumerated, so unbounded sets are handled too: an
unbounded LP is a refutation.

The set the shield keeps is the intersection of the chains' sets ``psi_i(x) >= 0`` (``psi_0 = h``) of every
barrier: the rows impose ``psi_i(x+) >= (1 - gamma) psi_i(x)``, so wherever the QP is feasible the next state
is in ``K`` again, for every disturbance within its bound. Hence ``K ⊆ F`` makes ``K`` robustly forward
invariant under the shield: from any state in ``K``, whatever any agent proposes, the executed action keeps the
state in ``K`` at every step.

When ``K ⊄ F`` the certificate is a refutation: a state of ``K`` (the LP's minimizer; for an unbounded
shortfall, a state where it is 1) at which no action in the bounds satisfies the rows, and the rows that
conflict there (the ones Fourier-Motzkin combined into the violated halfspace). Then:

* :func:`invariant_subset` computes a certified robust control-invariant subset of the safe set (an LQR backup's
  maximal robust positively invariant set, proven by the backup action), which :class:`~shields.CBFShield`
  keeps by default instead (``keep="auto"``, :func:`shield_plan`); :func:`certify_set` proves any polytope kept
  that way;
* :func:`certified_gains` reports the common scales of the gains at which ``K`` is certified.

Other barriers: :func:`distance_certificate` (the robots: ``u = 0`` keeps every distance) and
:func:`certify_moving` (moving affine barriers, under the env's :class:`~safe_envs.spec.BarrierMotion`
assumption). The shields without a certificate say why (:func:`no_certificate`).

The rows certified are the shield's rows tightened by its float margin (``float_margin |a|``), so a certified
state has an action the shield finds and executes in float32.

Example:
    >>> import gymnasium as gym, safe_envs
    >>> cert = certify(gym.make("LinearExploration-v0"))
    >>> cert.certified, cert.method
    (True, 'fourier-motzkin+lp')
    >>> cert.contains([0.0, 0.0])
    True
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import daqp
import gymnasium as gym
import numpy as np
import scipy.linalg
from scipy.optimize import linprog
from scipy.spatial import HalfspaceIntersection, QhullError

from safe_envs.base import row_dots
from safe_envs.spec import AffineBarrier, DistanceBarrier, LinearModel, SafetySpec, has_contract, read_contract
from shields import compiled
from shields.gains import barrier_gain, validate_alpha
from shields.rows import CBFRows, robust_zoh, set_rows

__all__ = [
    "Certificate",
    "MovingSubset",
    "Polytope",
    "UncertifiedShieldWarning",
    "barriers_key",
    "batch_plan",
    "box_barriers",
    "certified_gains",
    "certify",
    "certify_linear",
    "certify_robust",
    "certify_moving",
    "certify_set",
    "distance_certificate",
    "halfspaces_hold",
    "invariant_subset",
    "no_certificate",
    "shield_certificate",
    "shield_plan",
]

TOLERANCE = 1e-9
"""Relative slack (``TOLERANCE * (1 + |q|)``) below which an LP's value counts as a violation."""


def halfspaces_hold(A: np.ndarray, bound: np.ndarray, x: np.ndarray) -> bool:
    """Whether ``A x <= bound`` on every row, for one float64 state ``x`` ``(n,)``; ``False`` where a row is NaN.

    ``A x`` is :func:`safe_envs.base.row_dots` (each row's products summed in order for ``n < 8``), not a BLAS
    product, so that its compiled twin (:func:`shields.compiled_loops.halfspaces_hold`, used for ``n < 8``
    whenever numba is installed: about 0.6 against 5–7 µs for the 36 halfspaces of the lane's certified subset)
    rounds alike, and the ``certified`` flag does not depend on whether numba is installed (tested).
    """
    return int(np.count_nonzero(row_dots(A, x) <= bound)) == len(bound)


@functools.cache
def _halfspaces_test(dim: int):
    """:func:`halfspaces_hold`, compiled when numba is installed and ``dim < 8`` (where numpy sums in order)."""
    if dim >= 8 or not compiled.AVAILABLE:
        return halfspaces_hold
    from shields.compiled_loops import halfspaces_hold as compiled_test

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

    def contains(self, x: Any, tol: float = TOLERANCE) -> bool:
        """Whether ``x`` satisfies every halfspace (to ``tol * (1 + |b|)``: ``A x <= b + tol (1 + |b|)``, the right
        side computed once per polytope for the default ``tol``; a shield asks this at every step, through
        :func:`halfspaces_hold`)."""
        if not (type(x) is np.ndarray and x.dtype == np.float64 and x.ndim == 1):
            x = np.asarray(x, dtype=np.float64).reshape(-1)
        shape = self._shape
        if x.shape != shape:
            raise ValueError(f"Polytope.contains: expected a state of shape {shape}, got {x.shape}")
        bound = self._default_bound if tol == TOLERANCE else self.b + tol * (1.0 + np.abs(self.b))
        return _halfspaces_test(shape[0])(self.A, bound, x)

    def contains_batch(self, states: Any, chunk: int = 4096) -> np.ndarray:
        """:meth:`contains` (at the default tolerance) for every row of ``states`` ``(E, n)``, bit for bit: the same
        :func:`~safe_envs.base.row_dots` sums against the same right side: for ``n < 8`` in order, as numpy sums
        them, compiled where numba is installed (:func:`shields.compiled_loops.halfspaces_hold_batch`), else a
        column at a time; for ``n >= 8`` ``chunk`` states at a time. A BLAS product would round otherwise in the
        last bit, so a vector shield's ``certified`` flag could differ from the single shield's at a set's
        boundary."""
        states = np.asarray(states, dtype=np.float64)
        if states.ndim != 2 or states.shape[1] != self.dim:
            raise ValueError(f"Polytope.contains_batch: expected states of shape (E, {self.dim}), got {states.shape}")
        if self.dim < 8 and compiled.AVAILABLE:
            from shields.compiled_loops import halfspaces_hold_batch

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
        return self.b + TOLERANCE * (1.0 + np.abs(self.b))

    def bounds(self, fast: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """The smallest box around the set, ``(low, high)`` (``-inf``/``inf`` where it is unbounded). ``fast``: by
        DAQP first, for the constructions (:func:`_implied`)."""
        n = self.dim
        low, high = np.full(n, -np.inf), np.full(n, np.inf)
        for k in range(n):
            for sign, out in ((1.0, low), (-1.0, high)):
                value = _daqp_max(-sign * np.eye(n)[k], self.A, self.b) if fast else None
                if value is not None:
                    out[k] = -sign * value
                    continue
                result = _lp(sign * np.eye(n)[k], self.A, self.b)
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
        result = _lp(cost, np.hstack([self.A, norms[:, None]]), self.b)
        if result.status != 0 or result.x[-1] < 0:
            raise ValueError("Polytope.chebyshev_centre: the set is empty or unbounded")
        return np.asarray(result.x[:-1])


@dataclass(frozen=True, eq=False)
class MovingSubset:
    """What a shield keeps on moving barriers (:mod:`shields.viable`): for each barrier, by name, a polyhedron over
    ``(x, d)``, the state followed by the barrier's offset."""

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
            instead of its CBF row, :func:`shields.viable.moving_invariant_subset`), ``"zero-action"`` (distance
            barriers whose rows ``u = 0`` always satisfies), ``"lipschitz-cells"`` (a nonlinear plant, proven on
            cells of its state box with bounds on its derivatives, :mod:`shields.cell_proof`), ``"sampled"``
            (a nonlinear plant checked at sampled states: never ``certified``), ``"extreme-action"`` (moving
            barriers with stated approach bounds: the QP proven feasible at each state where one action bound
            raises every barrier, tested per state, :mod:`shields.extreme_action`) or ``"none"`` (no certificate:
            see ``reason``).
        reason: one sentence: what was proven, or why not.
        set: the set certified (``K``): the chains' halfspaces, or the subset's; ``None`` when there is none
            (for ``"(moving)"`` its coordinates are the state followed by the barriers' offsets).
        assumptions: the conditions the guarantee needs (model exact, disturbance within its bound, ...).
        counterexample: a state of ``K`` where no admissible action satisfies the rows (refutations only).
        conflicting_rows: the rows that cannot hold together there.
        gains: the class-K gain of each barrier (1/s), in the shield's barrier order. dt: step (s).
        moving_sets: for ``"invariant-subset (moving)"``, each barrier's set over ``(x, d)`` (:class:`MovingSubset`).
        region: for ``"lipschitz-cells"``, the set proven, which is not a polytope
            (:class:`shields.cell_proof.ChainSet`, with ``contains(x)``).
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
            covered = all(known.get(b.name) == _normal(b) for b in barriers)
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


def _lp(cost: np.ndarray, A_ub: np.ndarray, b_ub: np.ndarray):
    return linprog(cost, A_ub=A_ub, b_ub=b_ub, bounds=[(None, None)] * len(cost), method="highs")


# ---------------------------------------------------------------------------------------------- the rows
@dataclass
class _Rows:
    """``Pu u + Px x >= q``, each row with the indices of the original rows it combines."""

    Px: np.ndarray  # (R, n)
    Pu: np.ndarray  # (R, m)
    q: np.ndarray  # (R,)
    origin: list  # R frozensets of original row indices

    def take(self, keep: np.ndarray) -> _Rows:
        return _Rows(self.Px[keep], self.Pu[keep], self.q[keep], [self.origin[i] for i in np.flatnonzero(keep)])


def _eliminate(rows: _Rows, j: int) -> _Rows:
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
    return _Rows(np.vstack(Px), np.vstack(Pu), np.concatenate(q), origin)


def _prune(rows: _Rows, domain: Polytope, low: np.ndarray, high: np.ndarray) -> _Rows:
    """Drop duplicate rows and rows that hold on the whole domain for every input in the bounds."""
    norm = np.maximum(np.abs(np.hstack([rows.Px, rows.Pu, rows.q[:, None]])).max(axis=1), 1e-300)
    scaled = np.round(np.hstack([rows.Px, rows.Pu, rows.q[:, None]]) / norm[:, None], 12)
    _, first = np.unique(scaled, axis=0, return_index=True)
    unique = np.zeros(len(rows.q), bool)
    unique[first] = True
    rows = rows.take(unique)
    keep = np.ones(len(rows.q), bool)
    for r in range(len(rows.q)):
        result = _lp(rows.Px[r], domain.A, domain.b)
        if result.status != 0:
            continue
        worst_u = np.minimum(rows.Pu[r] * low, rows.Pu[r] * high).sum()
        keep[r] = result.fun + worst_u < rows.q[r] + TOLERANCE * (1.0 + abs(rows.q[r]))
    return rows.take(keep)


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


_CACHE: dict = {}


def _cache_key(model: LinearModel, barriers: Sequence[Any], low, high, gains, margin) -> tuple:
    arrays = (model.A, model.B, model.Ed, np.asarray(model.disturbance_bound), np.asarray(low, float),
              np.asarray(high, float))
    return (tuple(a.tobytes() for a in arrays), model.dt, tuple((b.name, b.c.tobytes(), b.d) for b in barriers),
            tuple(gains), margin)


def certify_linear(model: LinearModel, barriers: Sequence[Any], low: Any, high: Any, alpha: Any = None,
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
    key = _cache_key(model, barriers, low, high, gains, margin)
    if key in _CACHE:
        return _CACHE[key]
    certificate = _certify(model, tuple(barriers), low, high, gains, margin)
    _CACHE[key] = certificate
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
    return _prove(model.dt, np.array(Px).reshape(-1, n), np.array(Pu).reshape(len(q), -1), np.array(q), names, kept,
                  low, high, "fourier-motzkin+lp", dict(gains=gains))




def _prove(dt: float, Px: np.ndarray, Pu: np.ndarray, q: np.ndarray, names: list, kept: Polytope,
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
    rows = _Rows(Px, Pu, q, [frozenset([i]) for i in range(len(q))])
    for j in range(m):
        rows = _eliminate(rows, j)
        if j < m - 1:
            rows = _prune(rows, kept, low, high)
    common: dict[str, Any] = dict(set=kept, assumptions=assumptions, dt=dt, **extra)
    if not _nonempty(kept.A, kept.b):
        return Certificate(False, method, "the set the shield keeps is empty", **common)
    worst: tuple = (0.0, None, -1)
    screened = _screen_pairs(rows, Pu, Px, q, kept) if m == 1 else np.ones(len(rows.q), bool)
    for r in np.flatnonzero(screened):
        result = _lp(rows.Px[r], kept.A, kept.b)
        if result.status in (2, 3):  # unbounded below (HiGHS may say "infeasible or unbounded" on a nonempty set)
            shortfall, x = math.inf, None
        elif result.status == 0:
            shortfall, x = rows.q[r] - result.fun, np.asarray(result.x)
            if shortfall <= TOLERANCE * (1.0 + abs(rows.q[r])):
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
        result = _lp(np.zeros(n), np.vstack([kept.A, rows.Px[r][None]]), np.append(kept.b, rows.q[r] - 1.0))
        x = np.asarray(result.x)
    conflicting = tuple(names[i] for i in sorted(rows.origin[r]))
    reason = (f"at a state of the set the shield keeps, no action in the bounds satisfies the rows (short by "
              f"{shortfall:.3g})" if math.isfinite(shortfall) else
              "the set the shield keeps is unbounded and the QP's shortfall grows without bound along it (the "
              "counterexample is a state where it is 1); bound those states with more barriers (box_barriers)")
    return Certificate(False, method, reason, counterexample=x, conflicting_rows=conflicting,
                       halfspaces_checked=len(rows.q), **common)


def _screen_pairs(rows: _Rows, Pu: np.ndarray, Px: np.ndarray, q: np.ndarray, kept: Polytope) -> np.ndarray:
    """One input: which Fourier-Motzkin rows still need their LP. The row of the pair (lower bound ``l_p(x)``,
    upper bound ``u_n(x)`` on ``u``) holds on the whole set when ``max l_p <= min u_n`` over it, which two LPs per
    original row decide (instead of one per pair)."""
    a = Pu[:, 0]
    extreme = np.full(len(q), np.nan)  # max of l_p over the set for lower rows, min of u_n for upper rows
    for i in np.flatnonzero(a != 0):
        # b_i(x) = (q_i - Px_i x) / a_i: for a_i > 0 its max, for a_i < 0 its min, both at the min of Px_i x
        result = _lp(Px[i], kept.A, kept.b) if np.any(Px[i]) else None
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


ROBUST_ASSUMPTIONS = (
    "the plant's [A, B] lies in the prior's box |[A, B] - [A0, B0]| <= prior_bound (the prior is true)",
    "the env steps that plant by zero-order hold, with no disturbance",
    "the shield's error bound is the data bound (bound='data'): the identifier's box of models stays inside the "
    "prior's, and the rows of any box inside it are implied by the prior box's (rows.robust_zoh), so the "
    "certificate holds at every step of learning",
    "the barriers and the action bounds are the ones certified (static, in the model's units)",
)


def certify_robust(A0: Any, B0: Any, prior_bound: Any, dt: float, barriers: Sequence[Any], low: Any, high: Any,
                   alpha: Any = None, margin: float = 0.0) -> Certificate:
    """Certify the AR-CBF QP (:mod:`shields.arcbf`) over every model of the prior's box, exactly.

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
    if key not in _CACHE:
        _CACHE[key] = _certify_robust(centre, radius, float(dt), tuple(barriers), low, high, gains, margin)
    return _CACHE[key]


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


def _certify_robust(centre: np.ndarray, radius: np.ndarray, dt: float, barriers: tuple, low: np.ndarray,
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
        if shortfall > TOLERANCE * (1.0 + float(np.max(np.abs(r)))) and shortfall > worst[0]:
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
    return float(sigma.max(initial=0.0)), tuple(int(i) for i in np.flatnonzero(sigma > TOLERANCE))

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
        slack = (2.0 * (margin * np.abs(Fk @ model.Bd).sum(axis=1) + TOLERANCE * (1.0 + np.abs(gk)))
                 + CONTRACTION * (1.0 + np.abs(g)))
        gk = gk - slack - (np.abs(Fk @ model.Ed) @ bound if bound.size else 0.0)
        Fk = Fk @ closed
        H.append(Fk.copy())
        k.append(gk.copy())
        if step % 10 == 0 and not _nonempty(np.vstack(H[:-1]), np.concatenate(k[:-1])):
            return None
        # Once one step's rows are implied by the earlier ones, so are every later step's (the set is then
        # invariant). So the test runs every MPI_CHECK_EVERY steps, and when it passes the steps since the last
        # test are tested in order: the first that passes ends the set, the one a test at every step would find.
        if step % MPI_CHECK_EVERY == 0 or step == max_steps:
            if not _step_implied(H, k, step, box):
                continue
            first = next(s for s in range(max(1, step - MPI_CHECK_EVERY + 1), step + 1) if _step_implied(H, k, s, box))
            A, b = np.vstack(H[:first]), np.concatenate(k[:first])
            names_kept = [f"{name}" for name in names] + [f"{name} after {s} steps of the backup controller"
                                                          for s in range(1, first) for name in names]
            return Polytope(A, b, tuple(names_kept)) if _nonempty(A, b) else None
    return None


def _nonempty(A: np.ndarray, b: np.ndarray) -> bool:
    """Whether ``{A x <= b}`` has a point: one DAQP finds and that checks (within :data:`TOLERANCE`), else HiGHS's
    answer."""
    if daqp_argmax(np.zeros(A.shape[1]), A, b) is not None:
        return True
    return bool(_lp(np.zeros(A.shape[1]), A, b).status == 0)


def _step_implied(H: list, k: list, step: int, box: tuple) -> bool:
    """Whether the rows of ``step`` (``H[step] x <= k[step]``) are implied by those of the steps before it."""
    A, b = np.vstack(H[:step]), np.concatenate(k[:step])
    return all(_implied(H[step][j], k[step][j], A, b, box, fast=True) for j in range(len(k[step])))


def _implied(row: np.ndarray, bound: float, A: np.ndarray, b: np.ndarray,
             box: tuple[np.ndarray, np.ndarray] | None = None, fast: bool = False) -> bool:
    """Whether ``{A x <= b}`` implies ``row x <= bound``: without an LP when it holds on ``box``, a box known to
    contain the set (:func:`_box_max`), else by an LP.

    ``fast``: the LP goes to DAQP first (:func:`_daqp_max`), for the constructions, whose sets are proven again
    afterwards by HiGHS; the proofs themselves keep ``fast=False``."""
    tolerance = TOLERANCE * (1 + abs(bound))
    if box is not None and _box_max(row[None], *box)[0] <= bound + tolerance:
        return True
    if fast:
        value = _daqp_max(row, A, b)
        if value is not None:
            return value <= bound + tolerance
    elif box is not None and _dual_certificate(row, bound + tolerance, A, b, box):
        return True
    result = _lp(-row, A, b)
    return bool(result.status == 0 and -result.fun <= bound + tolerance)


def _dual_certificate(row: np.ndarray, bound: float, A: np.ndarray, b: np.ndarray,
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
    _, multipliers, exitflag = _daqp_lp(row, A, b)
    if exitflag != 1:
        return False
    active = multipliers > 0.0  # none active: row is 0 or unbounded above, and _implied's box test has decided
    if not np.any(active):
        return False
    refined = np.linalg.lstsq(A[active].T, row, rcond=None)[0]
    for y in (refined, multipliers[active]):  # the least-squares multipliers, else DAQP's own (residual ~1e-6)
        if np.all(y >= 0.0) and b[active] @ y + np.abs(row - A[active].T @ y) @ reach <= bound:
            return True
    return False


def _daqp_max(row: np.ndarray, A: np.ndarray, b: np.ndarray) -> float | None:
    """``max row x`` over ``{A x <= b}`` by DAQP (:func:`daqp_argmax`), or ``None`` (then HiGHS decides)."""
    x = daqp_argmax(row, A, b)
    return None if x is None else float(row @ x)


def daqp_argmax(row: np.ndarray, A: np.ndarray, b: np.ndarray, low: np.ndarray | None = None,
                high: np.ndarray | None = None) -> np.ndarray | None:
    """A maximizer of ``row z`` over ``{A z <= b}`` (and ``low <= z <= high``, ``±1e30`` for none) by DAQP, an
    active-set method with a zero Hessian: its answer is a vertex, about 25 times faster than HiGHS through
    scipy on these sizes. ``None`` when it reports no optimum, or one outside the set by more than
    :data:`TOLERANCE` (the caller then asks HiGHS, which also decides emptiness and unboundedness)."""
    z, _, exitflag = _daqp_lp(row, A, b, low, high)
    if exitflag != 1 or not np.all(np.isfinite(z)) or np.any(A @ z - b > TOLERANCE * (1.0 + np.abs(b))):
        return None
    if low is not None and (np.any(z < low - TOLERANCE) or np.any(z > cast(np.ndarray, high) + TOLERANCE)):
        return None
    return z


def _daqp_lp(row: np.ndarray, A: np.ndarray, b: np.ndarray, low: np.ndarray | None = None,
             high: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """DAQP on ``max row z`` over ``{A z <= b}`` (and ``low <= z <= high``): ``(z, multipliers, exitflag)``, the
    multipliers of the bounds (if any) first, then of the rows; unchecked (:func:`daqp_argmax` checks)."""
    n = A.shape[1]
    rows_low = np.full(len(b), -1e30)
    upper = b if high is None else np.concatenate([high, b])
    lower = rows_low if low is None else np.concatenate([low, rows_low])
    z, _, exitflag, info = daqp.solve(np.zeros((n, n)), -row, A, upper, lower, np.zeros(len(upper), dtype=np.int32))
    return np.asarray(z), np.asarray(info["lam"]), int(exitflag)


def _box_max(rows: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """``max rows x`` over the box ``low <= x <= high``, per row (``inf`` where the box is unbounded along it)."""
    with np.errstate(invalid="ignore"):
        return np.where(rows > 0, rows * high, np.where(rows < 0, rows * low, 0.0)).sum(axis=1)


def _irredundant(polytope: Polytope) -> Polytope:
    """``polytope`` without the halfspaces the others imply. The halfspaces that are slack on the whole of the set's
    bounding box (``2 n`` LPs) are never active on the set, so they go at once, together (a halfspace strictly
    slack on a convex set is implied by the others); the rest take one LP each."""
    low, high = polytope.bounds(fast=True)
    slack = _box_max(polytope.A, low, high) < polytope.b - TOLERANCE * (1.0 + np.abs(polytope.b))
    keep = ~slack
    for r in np.flatnonzero(keep):
        keep[r] = False
        keep[r] = not _implied(polytope.A[r], polytope.b[r], polytope.A[keep], polytope.b[keep], fast=True)
    return Polytope(polytope.A[keep], polytope.b[keep], tuple(n for n, k in zip(polytope.names, keep) if k))


def _normalized_radius(polytope: Polytope, scale: np.ndarray) -> float:
    try:
        return float(np.min((polytope.b - polytope.A @ polytope.chebyshev_centre())
                            / np.linalg.norm(polytope.A * scale, axis=1)))
    except ValueError:
        return 0.0


def invariant_subset(model: LinearModel, barriers: Sequence[Any], low: Any, high: Any, margin: float = 0.0,
                     weights: Sequence[float] = LQR_WEIGHTS, max_steps: int = 500) -> Certificate:
    """A certified subset of the safe set when the whole of it is not: a robust control-invariant polytope.

    For each weight ``s`` of ``weights`` a backup controller ``u = -K x`` (discrete LQR with ``Q = I + s sum c c'``
    over the barriers' normals, ``R = I``) is computed, and the maximal robust positively invariant set of its
    closed loop within the safe set and the action bounds (:func:`_robust_mpi`). The largest of them (by its
    inscribed ball, in the coordinates scaled by their bounding boxes) is kept. From any state in it some action
    (``-K x``) keeps the next state in it for every disturbance, so a shield that imposes "the next state is in
    the set" (:func:`shields.rows.set_rows`) has a feasible QP there and keeps the state in it. That is checked
    again, independently of the construction, by the same Fourier-Motzkin + LP proof as :func:`certify_linear`,
    on the shield's rows tightened by ``margin``.
    """
    low = np.asarray(low, dtype=np.float64).reshape(-1)
    high = np.asarray(high, dtype=np.float64).reshape(-1)
    key = ("invariant-subset", _cache_key(model, barriers, low, high, tuple(weights), margin), max_steps)
    if key in _CACHE:
        return _CACHE[key]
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
    weight, gain, best = max(candidates, key=lambda c: _normalized_radius(c[2], scale))
    certificate = _prove_by_witness(model, _irredundant(best), gain, low, high, margin, weight)
    _CACHE[key] = certificate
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
        if not _implied(lhs[j], rhs[j], polytope.A, polytope.b, box):
            result = _lp(-lhs[j], polytope.A, polytope.b)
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
    (:func:`shields.rows.set_rows`): is there an admissible action at every state of it?"""
    low = np.asarray(low, dtype=np.float64).reshape(-1)
    high = np.asarray(high, dtype=np.float64).reshape(-1)
    a, K, q = set_rows(model, polytope.A, polytope.b)
    q = q + margin * np.abs(a).sum(axis=1)
    names = [f"next state in: {name}" for name in polytope.names]
    return _prove(model.dt, -K, a, q, names, polytope, low, high, method, dict(backup_weight=backup_weight))


KEEP_MODES = ("auto", "barriers", "subset")


def shield_plan(env: Any, model: Any, low: Any, high: Any, alpha: Any, margin: float, keep: Any = "auto",
                reader: str = "CBFShield") -> tuple[Certificate, Polytope | MovingSubset | None]:
    """:func:`_plan`, with the certified barriers recorded in the certificate (``barrier_key``), so that a step
    whose barriers differ from them is not reported certified (:meth:`Certificate.covers`)."""
    certificate, invariant_set = _plan(env, model, low, high, alpha, margin, keep, reader)
    if certificate.method == "none":
        return certificate, invariant_set
    if certificate.method.endswith("(moving)"):
        motions = tuple(read_contract(env, "barrier_motion", reader))
        key: tuple | None = tuple((m.name, _normal(m)) for m in motions)
    elif isinstance(env, (list, tuple)):
        key = barriers_key(env)
    else:
        key = barriers_key(tuple(read_contract(env, "barriers", reader))) if has_contract(env, "barriers") else None
    return dataclasses.replace(certificate, barrier_key=key), invariant_set


def _plan(env: Any, model: Any, low: Any, high: Any, alpha: Any, margin: float, keep: Any = "auto",
          reader: str = "CBFShield") -> tuple[Certificate, Polytope | MovingSubset | None]:
    """What a CBF shield keeps, and its certificate: ``(certificate, invariant_set)``.

    ``keep``: ``"barriers"`` imposes the env's barriers' (high-order) CBF rows; ``"subset"`` the certified
    invariant subset of :func:`invariant_subset` (static barriers) or
    :func:`shields.viable.moving_invariant_subset` (moving barriers with a ``barrier_motion`` and an
    ``operating_box``), ``ValueError`` if none is found; ``"auto"`` the barriers' rows when their certificate
    holds, else the subset when one is certified, else the barriers' rows (the shield then warns); a
    :class:`Polytope` keeps that set (one-step rows), certified by :func:`certify_set`. ``invariant_set`` is
    ``None`` when the barriers' rows are used, a :class:`MovingSubset` for moving barriers.
    """
    if isinstance(keep, Polytope):
        return certify_set(model, keep, low, high, margin), keep
    if keep not in KEEP_MODES:
        raise ValueError(f"{reader}: keep must be one of {KEEP_MODES} or a shields.certificate.Polytope, got {keep!r}")
    chain = shield_certificate(env, model, low, high, alpha, margin, reader) if keep != "subset" else None
    if chain is not None and (keep == "barriers" or chain.certified or
                              chain.method not in ("fourier-motzkin+lp", "fourier-motzkin+lp (moving)")):
        return chain, None
    barriers = tuple(env) if isinstance(env, (list, tuple)) else (
        tuple(read_contract(env, "barriers", reader)) if has_contract(env, "barriers") else ())
    motions = () if barriers or isinstance(env, (list, tuple)) else tuple(
        read_contract(env, "barrier_motion", reader, required=False) or ())
    if barriers and all(getattr(b, "affine", False) and b.d_next is None for b in barriers) and \
            isinstance(model, LinearModel):
        subset = invariant_subset(model, barriers, low, high, margin)
        if subset.certified:
            return subset, subset.set
    elif motions and isinstance(model, LinearModel):
        from shields.viable import moving_invariant_subset  # viable builds on this module

        box = read_contract(env, "operating_box", reader, required=False)
        subset = (no_certificate("the env gives no operating_box of states to bound the moving barriers' viable sets")
                  if box is None else moving_invariant_subset(model, motions, low, high, box, margin))
        if subset.certified:
            return subset, subset.moving_sets
    else:
        subset = no_certificate("an invariant subset needs affine barriers (static, or moving with a barrier_motion) "
                                "and a LinearModel")
    if keep == "subset":
        raise ValueError(f"{reader}: keep='subset' but no certified invariant subset was found: {subset.reason}")
    return cast(Certificate, chain), None


MOVING_ASSUMPTIONS = (
    "the env steps exactly this LinearModel by zero-order hold",
    "every disturbance stays within the model's disturbance_bound",
    "each moving barrier's offset changes at a rate within its BarrierMotion bounds over every step",
    "a barrier that starts to apply does so at a state where it is >= 0",
)


def certify_moving(model: LinearModel, motions: Sequence[Any], low: Any, high: Any, alpha: Any = None,
                   margin: float = 0.0) -> Certificate:
    """Certify the CBF-QP of moving affine barriers ``h_b = c_b.x + d_b`` under their :class:`BarrierMotion`.

    The offsets join the state, ``z = (x, d_1, ..., d_k)``. The shield's row of barrier ``b`` reads
    ``a u >= K x + f_d d_b + f_next d_b' + robust`` with the forecast ``d_b'``; with ``d_b' - d_b`` anywhere in
    ``[rate_low, rate_high] dt`` its worst case is a static row in ``z``, and an action that meets the worst case
    meets the forecast one. So :func:`certify_linear`'s proof, in ``z``, over the set ``{h_b >= 0 for all b}``
    (every barrier at once: any subset of them then has a feasible QP too), certifies the shield under the
    motion assumption; a refutation is a state ``x`` and offsets ``d`` where no admissible action is safe.
    """
    if not isinstance(model, LinearModel):
        return no_certificate(f"the model is a {type(model).__name__}, not a LinearModel")
    validate_alpha(alpha, "certify")
    low = np.asarray(low, dtype=np.float64).reshape(-1)
    high = np.asarray(high, dtype=np.float64).reshape(-1)
    n, k = model.state_dim, len(motions)
    builder = CBFRows(model, None)
    Px, Pu, q, names, set_A, set_b, set_names = [], [], [], [], [], [], []
    gains = []
    for index, motion in enumerate(motions):
        gain = barrier_gain(alpha, index, motion)
        gains.append(gain)
        template = AffineBarrier(motion.name, c=motion.c, d=0.0, d_next=0.0)
        chain = builder.affine_chain(template, gain)
        if chain.degree > 1:
            return no_certificate(f"moving barrier {motion.name!r} has relative degree {chain.degree}: the shield "
                                  "refuses it")
        step = np.array([motion.rate_low, motion.rate_high]) * model.dt
        offset = np.zeros(k)
        offset[index] = 1.0
        Pu.append(chain.a[0])
        Px.append(np.concatenate([-chain.K[0], -(chain.f_d[0] + chain.f_next[0]) * offset]))
        q.append(float(np.max(chain.f_next[0] * step)) + chain.robust[0] + margin * float(np.abs(chain.a[0]).sum()))
        names.append(f"CBF row of {motion.name} (offset moving at {motion.rate_low:g} to {motion.rate_high:g}/s)")
        set_A.append(np.concatenate([-motion.c, -offset]))
        set_b.append(0.0)
        set_names.append(f"{motion.name} >= 0")
    kept = Polytope(np.array(set_A).reshape(-1, n + k), np.array(set_b), tuple(set_names))
    return _prove(model.dt, np.array(Px).reshape(-1, n + k), np.array(Pu).reshape(len(q), -1), np.array(q), names,
                  kept, low, high, "fourier-motzkin+lp (moving)", dict(gains=tuple(gains)), MOVING_ASSUMPTIONS)


def distance_certificate(model: LinearModel, barriers: Sequence[DistanceBarrier], low: Any,
                         high: Any) -> Certificate:
    """The robots' argument (chapter 5) as a certificate: ``u = 0`` satisfies every distance row.

    With ``x+ = x + Bd u`` on the positions (no drift, no disturbance), ``u = 0`` leaves every distance
    unchanged, so ``h(x+) = h(x) >= (1 - gamma) h(x)`` whenever ``h(x) >= 0``: the QP is feasible on the whole
    safe set if ``0`` is an admissible action.
    """
    low = np.asarray(low, dtype=np.float64).reshape(-1)
    high = np.asarray(high, dtype=np.float64).reshape(-1)
    assumptions = ("the env steps exactly this LinearModel by zero-order hold",
                   "the shield sees the true positions")
    if not np.all((low <= 0) & (high >= 0)):
        return no_certificate("u = 0 is not an admissible action")
    if np.any(model.Ad != np.eye(model.state_dim)):
        return no_certificate("the positions drift (Ad != I): u = 0 does not hold them")
    if np.any(np.asarray(model.disturbance_bound) > 0) and np.any(model.Ed):
        return no_certificate("a disturbance moves the positions: u = 0 does not hold them")
    return Certificate(True, "zero-action",
                       f"u = 0 keeps every one of the {len(barriers)} distances, so every row holds on the safe set",
                       assumptions=assumptions, dt=model.dt)


def shield_certificate(env: Any, model: Any, low: Any, high: Any, alpha: Any, margin: float,
                       reader: str = "CBFShield") -> Certificate:
    """The certificate of a CBF shield with this ``model``, bounds, gains and float margin on ``env``'s static
    ``barriers`` (a gymnasium env, or a list of sub-envs' barriers for the vector shields)."""
    if isinstance(env, (list, tuple)):
        barriers = env
    elif has_contract(env, "barriers"):
        barriers = tuple(read_contract(env, "barriers", reader))
    elif read_contract(env, "barrier_motion", reader, required=False):
        return certify_moving(model, tuple(read_contract(env, "barrier_motion", reader)), low, high, alpha, margin)
    else:
        return no_certificate("the env's barriers are not static (no `barriers` before reset): they move with the "
                              "world, and a certificate needs bounds on the other agents' motion (the env "
                              "contract's `barrier_motion`)")
    if barriers and all(isinstance(b, DistanceBarrier) for b in barriers):
        return distance_certificate(model, barriers, low, high)
    return certify_linear(model, barriers, low, high, alpha=alpha, margin=margin)


def barriers_key(barriers: Sequence[Any]) -> tuple:
    """The barriers by value (names, normals, offsets, distances), to tell whether a step's are the certified."""
    return tuple((b.name, repr(vars(b))) for b in barriers)


def _normal(barrier: Any) -> bytes | None:
    c = getattr(barrier, "c", None)
    return None if c is None else np.asarray(c, dtype=np.float64).tobytes()


@dataclass(frozen=True)
class _MovingContract:
    """The contract entries the sub-envs of a vector env share for moving barriers (:func:`batch_plan`)."""

    barrier_motion: tuple
    operating_box: tuple | None


def _shared_moving_contract(get_attr: Any) -> _MovingContract | None:
    """The sub-envs' ``barrier_motion`` and ``operating_box`` when every sub-env has the same, else ``None``."""
    try:
        motions = [tuple(m) for m in get_attr("barrier_motion")]
    except (AttributeError, TypeError):
        return None
    try:
        boxes = list(get_attr("operating_box"))
    except (AttributeError, TypeError):
        boxes = [None] * len(motions)
    if not motions or not motions[0]:
        return None
    key = [tuple((m.name, _normal(m), m.rate_low, m.rate_high) for m in sub) for sub in motions]
    box_key = [None if box is None else tuple(np.asarray(b, dtype=np.float64).tobytes() for b in box)
               for box in boxes]
    if any(k != key[0] for k in key[1:]) or any(k != box_key[0] for k in box_key[1:]):
        return None
    return _MovingContract(motions[0], boxes[0])


def batch_plan(get_attr: Any, model: Any, low: Any, high: Any, alpha: Any, margin: float, keep: Any = "auto",
               reader: str = "VectorCBFShield") -> tuple[Certificate, Polytope | MovingSubset | None]:
    """:func:`shield_plan` for a batched shield (``get_attr`` is the vector env's): on the sub-envs' static
    barriers, when they share them; on their moving barriers' ``barrier_motion`` and ``operating_box``, when
    they share those."""
    try:
        barrier_sets = list(get_attr("barriers"))
    except (AttributeError, TypeError):
        moving = _shared_moving_contract(get_attr)
        if moving is not None:
            return shield_plan(moving, model, low, high, alpha, margin, keep, reader)
        if keep == "subset" or isinstance(keep, Polytope):
            return shield_plan((), model, low, high, alpha, margin, keep, reader)
        return no_certificate("the sub-envs' barriers are not static (no `barriers` before reset)"), None
    first = tuple(barrier_sets[0]) if barrier_sets else ()
    if any(barriers_key(b) != barriers_key(first) for b in barrier_sets[1:]):
        return no_certificate("the sub-envs' barriers differ"), None
    return shield_plan(first, model, low, high, alpha, margin, keep, reader)


def certify(env: gym.Env, alpha: Any = None, keep: Any = "auto", margin: float | None = None) -> Certificate:
    """The certificate :class:`~shields.CBFShield` computes on ``env`` (``model``, static ``barriers``, bounds).

    Args:
        env: an env with the contract's ``model`` and ``barriers`` (static: readable before reset).
        alpha: the shield's gains (default: each barrier's own).
        keep: what the shield keeps (:func:`shield_plan`): ``"auto"``, ``"barriers"``, ``"subset"`` or a set.
        margin: the float margin certified (default: the shield's, two ulps of the action dtype).
    """
    from shields.base import ShieldWrapper, float_margin  # base imports this module
    from shields.nonlinear import certify_nonlinear, needs_nonlinear_filter

    space = ShieldWrapper.check_env(env, "certify").model_space
    low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
    model = read_contract(env, "model", "certify")
    static = tuple(read_contract(env, "barriers", "certify", required=False) or ())
    if needs_nonlinear_filter(model, static):
        return certify_nonlinear(model, static, low, high, alpha=alpha)
    if margin is None:
        margin = float_margin(space.dtype, low, high)
    return shield_plan(env, model, low, high, alpha, margin, keep, reader="certify")[0]


def certified_gains(env: gym.Env, scales: Sequence[float] = tuple(np.geomspace(0.125, 8.0, 13)),
                    alpha: Any = None) -> list[tuple[float, Certificate]]:
    """:func:`certify` with every barrier's gain multiplied by each of ``scales``: ``[(scale, certificate)]``."""
    barriers = tuple(read_contract(env, "barriers", "certified_gains"))
    base = [barrier_gain(alpha, i, b) for i, b in enumerate(barriers)]
    return [(float(scale), certify(env, alpha=[g * scale for g in base], keep="barriers")) for scale in scales]
