"""Batched CBF shields for vector envs: one vectorized certification for all sub-envs per step.

:class:`BatchCBFFilter` certifies ``E`` actions at once and returns exactly what ``E`` calls of
:meth:`CBFFilter.certify <shields.filters.cbf.CBFFilter.certify>` would (tested to 1e-9 on every env; the rows come from
the same stacked chains, so the actions differ at most by the rounding of a batched matrix product):

* the constraint rows of affine barriers are built for all sub-envs in one pass (the chains of
  :class:`~shields.core.rows.CBFRows` are shared); convex barriers (robot distances) are built per sub-env;
* sub-envs whose nominal action already satisfies every row pass through unchanged (one vectorized check);
* one input: the rows reduce to an interval per sub-env and the QP's solution is a clip -- vectorized over
  all sub-envs (:mod:`shields.core.batch_kernels`), with the same tightening and a check of the executed (rounded)
  action;
* two inputs: the sub-envs whose action needs a correction solve their QPs at once by active-set enumeration
  (:mod:`shields.core.projection`, exact), each executed action verified;
* more inputs, or a sub-env the vectorized paths cannot certify (conflicting rows): that sub-env goes through
  the per-env filter (DAQP, then the slack QP, then the backup action), so nothing is ever passed
  unverified. Only the sub-envs that need a correction pay for a QP.

:class:`~shields.integrations.sb3_vec_env.VecCBFShield` wraps an SB3 ``VecEnv`` (``DummyVecEnv`` or ``SubprocVecEnv``),
:class:`VectorCBFShield` a ``gymnasium.vector`` env. Both read each sub-env's ``model`` (at construction) and
``safety`` (barriers
and true state, one ``get_attr`` call per step), and put the report (:class:`~shields.base.ShieldReport`'s
keys) in ``infos[i]["shield"]`` (SB3) or ``info["shield"]`` as arrays (gymnasium). Every sub-env must share
one :class:`~safe_envs.spec.LinearModel`.

Example:
    >>> import gymnasium as gym, numpy as np, safe_envs
    >>> venv = VectorCBFShield(gym.make_vec("LinearExploration-v0", num_envs=4, vectorization_mode="sync"))
    >>> obs, info = venv.reset(seed=0)
    >>> obs, rewards, terminations, truncations, info = venv.step(np.full((4, 1), 5.0, dtype=np.float32))
    >>> info["shield"]["feasible"].tolist(), info["shield"]["certified"].tolist()
    ([True, True, True, True], [True, True, True, True])
"""

from __future__ import annotations

import copy
import functools
import time
from collections.abc import Sequence
from typing import cast

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

from safe_envs.spec import DistanceBarrier, LinearModel, SafetySpec
from safe_envs.validation import ActionCheck
from shields.base import BatchShieldReport, float_margin, warn_uncertified
from shields.certificate import Certificate, batch_plan, no_certificate
from shields.core import compiled
from shields.core.batch_kernels import CLIPPED, PENDING, IntervalKernel
from shields.core.errors import InvalidActionError
from shields.core.projection import project_two_inputs
from shields.core.rows import SetRows
from shields.core.tolerances import ROUNDING_MARGIN
from shields.core.types import Kernel, Solver
from shields.filters.cbf import CBFFilter
from shields.monitor import BatchMonitor
from shields.transforms import map_margin, require_unwrapped_actions, vector_base

__all__ = ["BatchCBFFilter", "NativeBarriers", "VectorCBFShield", "batch_filter"]


SOLVER_CODES = np.array(["none", "closed-form", "pending"], dtype=object)
"""``report["solver"]`` of the vectorized paths by :mod:`shields.core.batch_kernels` code; sub-envs left pending are
answered by the per-env filter and get its solver's name."""

PASS_MARGIN = 1e-9
"""What a batched check asks beyond the rounding margin before it passes an action the per-env filter would pass
(relative to the size of the row's terms): far more than the last-bit rounding between batched and per-state
products, far less than any tolerance a QP works to."""

SMALL_BATCH = 2
"""Up to this many sub-envs, the per-env filter is called in a loop (numpy's per-call cost dominates)."""


def _filled(count: int, value: bool | float) -> np.ndarray:
    """``np.full(count, value)`` (bool or float64) at half its cost: ``np.full`` is written in Python."""
    array = np.empty(count, dtype=bool if isinstance(value, bool) else np.float64)
    array.fill(value)
    return array


@functools.cache
def _solver_names(solved_by: str) -> np.ndarray:
    """:data:`SOLVER_CODES` with ``solved_by`` as the name of the code ``CLIPPED``, for ``take``."""
    names = SOLVER_CODES.copy()
    names[CLIPPED] = solved_by
    return names


class SubsetView(Sequence):
    """``items[indices[j]]`` for ``j < len(indices)``, read on demand (a subset of barrier sets, not copied)."""

    def __init__(self, items, indices):
        self.items, self.indices = items, indices

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, j):
        if not 0 <= j < len(self.indices):
            raise IndexError(j)
        return self.items[int(self.indices[j])]


class BuiltOnDemand(Sequence):
    """Sub-env ``e``'s barriers, ``env.safety_of(e).barriers``, built when read (a native vector env's)."""

    def __init__(self, env):
        self.env = env

    def __len__(self) -> int:
        return self.env.num_envs

    def __getitem__(self, e):
        if not 0 <= e < self.env.num_envs:
            raise IndexError(e)
        return self.env.safety_of(int(e)).barriers


def _layouts(barrier_sets) -> list | None:
    """The sub-envs grouped by their barriers' names (index arrays), when there are at least two groups (else
    ``None``: one layout that :meth:`BatchCBFFilter.gather` could not stack is for the per-env filter)."""
    groups: dict = {}
    for e, barriers in enumerate(barrier_sets):
        groups.setdefault(tuple(b.name for b in barriers), []).append(e)
    return [np.array(group) for group in groups.values()] if len(groups) > 1 else None


class BatchCBFFilter:
    """``certify_batch(states, actions, barrier_sets)``: :class:`~shields.filters.cbf.CBFFilter` for ``E`` sub-envs at
    once.

    The work splits in two: :meth:`gather` reads the sub-envs' barrier objects into arrays (Python, linear in
    ``E``), and :meth:`certify_affine` certifies from arrays alone (numpy over the batch). Benchmarks time both.

    Args:
        filter: the per-env filter whose rules (model, bounds, gains, solver, fallbacks) are applied.
    """

    def __init__(self, filter: CBFFilter, kernel: Kernel = "auto"):
        self._compiled = compiled.compiles(kernel, filter.action_dtype, "BatchCBFFilter")
        self.filter = filter
        self.kernel_choice = kernel
        self._filters: dict = {}  # sub-env index -> its own per-env filter (own warm starts), made on first use
        self._none = np.zeros(0, dtype=object)  # the cached solver names of an all-passing step
        self._kernels: dict = {}  # id(stack) -> (stack, its IntervalKernel)
        self._two_input_kernels: dict = {}  # id(stack) -> (stack, its CompiledTwoInputKernel)
        self._index_map: np.ndarray | None = None  # batch row -> sub-env index, while certifying a subset
        self.low = filter.qp.low
        self.high = filter.qp.high
        self.action_check: ActionCheck | None = None  # set by the vector wrappers

    def kernel(self, stack) -> IntervalKernel:
        """The one-input kernel of ``stack`` (made once per stack)."""
        kernel = self._kernels.get(id(stack))
        if kernel is None or kernel[0] is not stack:
            arguments = (stack, self.low[0], self.high[0], self.filter._ulp, self.filter.action_dtype)
            made = compiled.CompiledIntervalKernel(*arguments) if self._compiled else IntervalKernel(*arguments)
            kernel = self._kernels[id(stack)] = (stack, made)
        return kernel[1]

    def two_input_kernel(self, stack) -> compiled.CompiledTwoInputKernel:
        """The compiled two-input kernel of ``stack`` (made once per stack)."""
        kernel = self._two_input_kernels.get(id(stack))
        if kernel is None or kernel[0] is not stack:
            made = compiled.CompiledTwoInputKernel(stack, self.low, self.high, self.filter._ulp,
                                                   self.filter.action_dtype)
            kernel = self._two_input_kernels[id(stack)] = (stack, made)
        return kernel[1]

    def reset(self) -> None:
        self.filter.reset()
        for filter in self._filters.values():
            filter.reset()

    def reset_envs(self, indices) -> None:
        """Forget the warm starts of the sub-envs ``indices`` (they start a new episode)."""
        for e in np.asarray(indices, dtype=int).reshape(-1):
            if int(e) in self._filters:
                self._filters[int(e)].reset()

    def filter_for(self, e: int) -> CBFFilter:
        """Sub-env ``e``'s per-env filter: the rules of :attr:`filter`, its own solver state."""
        filter = self._filters.get(int(e))
        if filter is None:
            filter = self._filters[int(e)] = copy.deepcopy(self.filter)
            filter.reset()
        return filter

    # ------------------------------------------------------------------ reading the barriers
    def gather(self, barrier_sets):
        """``(stack, d, d_next)`` when every sub-env has the same affine barriers (names and normals), else ``None``.

        ``d``, ``d_next``: the barriers' current and next offsets, ``(E, n_barriers)``.
        """
        first = barrier_sets[0]
        stack = self.filter.stacked(first)
        if stack is None:
            return None
        names = [b.name for b in first]
        normals = np.array([b.c for b in first])
        count = len(first)
        flat = [b for barriers in barrier_sets for b in barriers]
        if len(flat) != count * len(barrier_sets) or [b.name for b in flat] != names * len(barrier_sets):
            return None
        if not np.array_equal(np.array([b.c for b in flat]).reshape((len(barrier_sets),) + normals.shape),
                              np.broadcast_to(normals, (len(barrier_sets),) + normals.shape)):
            return None
        d = np.array([b.d for b in flat], dtype=np.float64).reshape(len(barrier_sets), count)
        d_next = np.array([b.offset_next for b in flat], dtype=np.float64).reshape(len(barrier_sets), count)
        return stack, d, d_next

    # ------------------------------------------------------------------ certifying
    def certify_batch(self, states, actions, barrier_sets, skip=None, arrays=None):
        """Safe actions ``(E, m)`` of the filter's dtype and a report of arrays (keys of ``info["shield"]``).

        ``actions`` must already be finite and inside the bounds (the wrappers clip them, as ``CBFShield``).
        ``skip`` (a boolean mask) marks sub-envs whose action the vector env ignores this step (next-step
        autoreset): they are not certified, their action passes with ``solver == "reset"``. ``arrays``:
        ``(stack, d, d_next)`` already read (a native vector env's), in place of :meth:`gather`.
        """
        if skip is not None and np.any(skip):
            return self._certify_skipping(states, actions, barrier_sets, np.asarray(skip, dtype=bool), arrays)
        start = time.perf_counter()
        states = np.asarray(states, dtype=np.float64)
        actions = np.asarray(actions, dtype=np.float64)
        gathered = arrays if arrays is not None else None if len(actions) <= SMALL_BATCH else \
            self.gather(barrier_sets)
        if gathered is None:
            layouts = None if len(actions) <= SMALL_BATCH else _layouts(barrier_sets)
            if layouts is not None:  # barrier sets that differ by sub-env (barriers that come and go): by layout
                return self._certify_subsets(states, actions, barrier_sets, [(group, None) for group in layouts],
                                             "none")
            return self._per_env(states, actions, barrier_sets, np.arange(len(actions)), start)
        stack, d, d_next = gathered
        return self.certify_affine(states, actions, stack, d, d_next, barrier_sets=barrier_sets, start=start)

    def certify_groups(self, states, actions, groups, barrier_sets, skip=None):
        """:meth:`certify_batch` from a native vector env's ``barrier_groups()``: ``[(barriers, indices, d,
        d_next)]``, the sub-envs ``indices`` sharing the layout ``barriers`` (names, normals, gains) with offsets
        ``d``, ``d_next`` ``(len(indices), nb)``. ``barrier_sets[e]`` (a sequence that may build them on demand) is
        read only for a sub-env the vectorized path leaves to the per-env filter."""
        subsets = []
        for barriers, indices, d, d_next in groups:
            chosen = np.ones(len(indices), dtype=bool) if skip is None else ~np.asarray(skip, dtype=bool)[indices]
            stack = self.filter.stacked(barriers)
            if np.any(chosen):
                subsets.append((indices[chosen], None if stack is None else (stack, d[chosen], d_next[chosen])))
        return self._certify_subsets(states, actions, barrier_sets, subsets, "reset")

    def certify_distances(self, states, actions, barriers, barrier_sets, skip=None):
        """:meth:`certify_batch` for sub-envs that share static distance barriers (the robots).

        Every sub-env's distance rows are built at once (:meth:`CBFRows.distance_slacks
        <shields.core.rows.CBFRows.distance_slacks>`). A sub-env whose nominal action, in the bounds, satisfies each
        row that the per-env filter could build with :data:`PASS_MARGIN` more than the rounding margin passes it
        unchanged: the per-env filter would pass it too, whatever the batched products' rounding. Its
        ``min_residual`` is over the rows the per-env filter builds, up to rounding. The others go to the per-env
        filter, their barriers read from ``barrier_sets`` only then."""
        start = time.perf_counter()
        states = np.asarray(states, dtype=np.float64)
        dtype = self.filter.action_dtype
        u_nom = np.asarray(actions, dtype=dtype).astype(np.float64)
        skip = np.zeros(len(states), dtype=bool) if skip is None else np.asarray(skip, dtype=bool)
        slack, size, kept, checked, blind = self.filter.rows.distance_slacks(states, u_nom, barriers)
        inside = np.all((u_nom >= self.low) & (u_nom <= self.high), axis=1)
        clear = (slack >= (ROUNDING_MARGIN + PASS_MARGIN) * size) & ~blind
        passing = inside & np.all(clear | ~checked, axis=1) & ~skip
        pending = np.flatnonzero(~passing & ~skip)
        u_exec, report = self._per_env(states, u_nom, barrier_sets, pending, start)
        report["min_residual"][passing] = np.min(np.where(kept, slack, np.inf), axis=1, initial=np.inf)[passing]
        report["solver"][skip] = "reset"
        return u_exec, report

    def _certify_skipping(self, states, actions, barrier_sets, skip, arrays=None):
        keep = np.flatnonzero(~skip)
        kept_arrays = None if arrays is None else (arrays[0], arrays[1][keep], arrays[2][keep])
        return self._certify_subsets(states, actions, barrier_sets, [(keep, kept_arrays)] if len(keep) else [],
                                     "reset")

    def _certify_subsets(self, states, actions, barrier_sets, subsets, unlisted: str):
        """Certify each subset ``(indices, arrays or None)`` of sub-envs as a batch of its own and merge the
        reports; a sub-env in no subset passes its action with ``solver == unlisted``."""
        dtype = self.filter.action_dtype
        u_nom = np.asarray(actions, dtype=dtype).astype(np.float64)
        u_exec = u_nom.astype(dtype)
        count = len(u_nom)
        report: BatchShieldReport = {
            "u_nominal": u_nom, "u_safe": u_exec.astype(np.float64), "intervened": np.zeros(count, dtype=bool),
            "correction": np.zeros(count), "feasible": np.ones(count, dtype=bool),
            "solver": np.full(count, unlisted, dtype=object), "solve_time_s": np.zeros(count),
            "min_residual": np.full(count, np.inf),
        }
        outer = self._index_map
        for keep, kept_arrays in subsets:
            self._index_map = keep if outer is None else outer[keep]  # batch row -> sub-env, through both levels
            try:
                kept_exec, kept = self.certify_batch(np.asarray(states)[keep], np.asarray(actions)[keep],
                                                     SubsetView(barrier_sets, keep), arrays=kept_arrays)
            finally:
                self._index_map = outer
            u_exec[keep] = kept_exec
            for key, values in kept.items():
                report[key][keep] = values  # type: ignore[literal-required]
        return u_exec, report

    def certify_affine(self, states, actions, stack, d, d_next, barrier_sets=None, start=None):
        """Certify from arrays: states ``(E, n)``, actions ``(E, m)``, the stacked rows and the offsets ``(E, nb)``.

        Sub-envs the vectorized path cannot certify go to the per-env filter, which needs ``barrier_sets``.
        """
        start = time.perf_counter() if start is None else start
        filter = self.filter
        rows = filter.rows
        dtype = filter.action_dtype
        u_nom = np.asarray(actions, dtype=dtype).astype(np.float64)
        if stack.a.shape[1] == 1 and filter.qp.solver in ("auto", "closed-form"):
            return self._certify_interval(states, u_nom, stack, d, d_next, barrier_sets, start)
        if stack.a.shape[1] == 2 and filter.qp.solver == "auto" and self._compiled:
            return self._certify_with_kernel(self.two_input_kernel(stack), states, u_nom, d, d_next, barrier_sets,
                                          start, "active-set")
        u_exec = u_nom.astype(dtype)
        inside = np.all((u_nom >= self.low) & (u_nom <= self.high), axis=1)
        b = rows.offsets(stack, states, d, d_next)
        size = 1.0 + np.abs(u_nom) @ np.abs(stack.a).T + np.abs(b)
        passing = inside & np.all(u_nom @ stack.a.T - b >= ROUNDING_MARGIN * size, axis=1)
        pending = np.flatnonzero(~passing)
        solver = SOLVER_CODES[np.zeros(len(u_nom), dtype=np.int8)]
        if len(pending) and stack.a.shape[1] == 2 and filter.qp.solver == "auto":
            pending = self._project_pending(u_nom, stack.a, b, pending, u_exec, solver)

        def residuals(u_safe):
            return np.min(u_safe @ stack.a.T - b, axis=1)
        if len(pending) and barrier_sets is None:
            raise ValueError("certify_affine: some sub-envs need the per-env filter; pass barrier_sets")
        return self._per_env(states, u_nom, barrier_sets, pending, start, u_exec, solver,
                             residuals if len(stack.owner) else None)

    def _project_pending(self, u_nom, a, b, pending, u_exec, solver) -> np.ndarray:
        """Two inputs: the pending sub-envs' QPs at once (:func:`shields.core.projection.project_two_inputs`) on the
        rows tightened by the float margin, as the per-env filter solves them; each executed action verified on the
        untightened rows with the rounding margin. Returns the sub-envs still pending (conflicting rows, or an
        executed action that fails the check): the per-env filter's slack QP answers those."""
        dtype = self.filter.action_dtype
        rows_b = b[pending]
        tightened = rows_b + self.filter._ulp * np.abs(a).sum(axis=1)
        u, solved = project_two_inputs(u_nom[pending], np.broadcast_to(a, (len(pending),) + a.shape), tightened,
                                       self.low, self.high, kernel="numpy")  # the numpy path, uncompiled throughout
        executed = np.clip(u.astype(dtype), self.low.astype(dtype), self.high.astype(dtype)).astype(np.float64)
        size = 1.0 + np.abs(executed) @ np.abs(a).T + np.abs(rows_b)
        verified = solved & np.all(executed @ a.T - rows_b >= ROUNDING_MARGIN * size, axis=1)
        verified &= np.all((executed >= self.low) & (executed <= self.high), axis=1)
        done = pending[verified]
        u_exec[done] = executed[verified].astype(dtype)
        solver[done] = "active-set"
        return pending[~verified]

    def _certify_interval(self, states, u_nom, stack, d, d_next, barrier_sets, start):
        """One input: :class:`~shields.core.batch_kernels.IntervalKernel` (or its compiled twin), the report built from
        its arrays, the sub-envs it leaves pending through the per-env filter."""
        return self._certify_with_kernel(self.kernel(stack), states, u_nom, d, d_next, barrier_sets, start,
                                      "closed-form")

    def _certify_with_kernel(self, kernel, states, u_nom, d, d_next, barrier_sets, start, solved_by: str):
        """A kernel's answer (numpy or compiled) as the batch's actions and report: ``solved_by`` names the
        corrected sub-envs' solver, the per-env filter answers the pending ones."""
        dtype = self.filter.action_dtype
        one_input = u_nom.shape[1] == 1
        result = kernel.certify(np.asarray(states, dtype=np.float64), u_nom[:, 0] if one_input else u_nom,
                                np.asarray(d, dtype=np.float64), np.asarray(d_next, dtype=np.float64))
        count = len(u_nom)
        u_safe = result.executed[:, None] if one_input else result.executed
        rounded = None if result.rounded is None else result.rounded[:, None] if one_input else result.rounded
        u_exec = u_safe.astype(dtype) if rounded is None else rounded
        feasible = _filled(count, True)
        min_residual = result.min_residual
        clipped = np.flatnonzero(result.code == CLIPPED) if result.clipped is None else result.clipped
        pending = np.flatnonzero(result.code == PENDING) if result.pending is None else result.pending
        if 4 * len(clipped) > count:  # many corrected: one gather of the names is cheaper than assigning them
            solver = _solver_names(solved_by).take(result.code)
        else:
            solver = self._all_passed(count)
            solver[clipped] = solved_by
        if len(pending):
            if barrier_sets is None:
                raise ValueError("certify_affine: some sub-envs need the per-env filter; pass barrier_sets")
            self._answer_pending(states, u_nom, barrier_sets, pending, u_exec, feasible, solver, min_residual)
            u_safe[pending] = u_exec[pending].astype(np.float64)
        if result.correction is None:
            correction = np.abs(u_safe[:, 0] - u_nom[:, 0])
        else:
            correction = result.correction
            if len(pending):
                correction[pending] = np.linalg.norm(u_safe[pending] - u_nom[pending], axis=1)
        batch: BatchShieldReport = {
            "u_nominal": u_nom, "u_safe": u_safe, "intervened": correction > 0.0, "correction": correction,
            "feasible": feasible, "solver": solver,
            "solve_time_s": _filled(count, (time.perf_counter() - start) / max(count, 1)),
            "min_residual": min_residual,
        }
        return u_exec, batch

    def _answer_pending(self, states, u_nom, barrier_sets, pending, u_exec, feasible, solver, min_residual) -> None:
        """The per-env filter (DAQP, the slack QP, the backup action) for the sub-envs ``pending``, its answers
        written into the batch's arrays: nothing passes unverified."""
        for e in pending:
            sub_env = int(e) if self._index_map is None else int(self._index_map[e])
            u, report = self.filter_for(sub_env).certify_checked(states[e], u_nom[e],
                                                                 SafetySpec(barrier_sets[e], states[e]))
            u_exec[e] = u
            feasible[e] = report["feasible"]
            solver[e] = report["solver"]
            min_residual[e] = report["min_residual"]

    def _all_passed(self, count: int) -> np.ndarray:
        """``report["solver"]`` when every sub-env passed: a copy of a cached array of ``"none"``."""
        if len(self._none) != count:
            self._none = np.full(count, "none", dtype=object)
        return self._none.copy()

    def _per_env(self, states, u_nom, barrier_sets, pending, start, u_exec=None, solver=None, residuals=None):
        filter = self.filter
        if u_exec is None:
            u_nom = np.asarray(u_nom, dtype=filter.action_dtype).astype(np.float64)
            u_exec = u_nom.astype(filter.action_dtype)
        solver = np.full(len(u_nom), "none", dtype=object) if solver is None else solver
        feasible = np.ones(len(u_nom), dtype=bool)
        min_residual = np.full(len(u_nom), np.inf)
        self._answer_pending(states, u_nom, barrier_sets, pending, u_exec, feasible, solver, min_residual)
        u_safe = u_exec.astype(np.float64)
        if residuals is not None:  # the stacked rows: every sub-env's residual in one pass
            min_residual = residuals(u_safe)
        difference = u_safe - u_nom
        correction = np.abs(difference[:, 0]) if difference.shape[1] == 1 else np.linalg.norm(difference, axis=1)
        batch: BatchShieldReport = {
            "u_nominal": u_nom,
            "u_safe": u_safe,
            "intervened": correction > 0.0,
            "correction": correction,
            "feasible": feasible,
            "solver": solver,
            "solve_time_s": np.full(len(u_nom), (time.perf_counter() - start) / max(len(u_nom), 1)),
            "min_residual": min_residual,
        }
        return u_exec, batch


def _shared_model(models) -> LinearModel:
    first = models[0]
    if not isinstance(first, LinearModel):
        raise TypeError(f"a batched CBF shield needs a safe_envs.spec.LinearModel, got {type(first).__name__}; for a "
                        f"nonlinear model shield each sub-env, e.g. make_vec_env(lambda: CBFShield(gym.make(...)))")
    for model in models[1:]:
        same = isinstance(model, LinearModel) and all(
            np.array_equal(getattr(model, name), getattr(first, name)) for name in ("A", "B", "Ad", "Bd")
        ) and model.dt == first.dt
        if not same:
            raise ValueError("a batched CBF shield needs every sub-env to share one model (A, B, dt)")
    return first


def batch_filter(models, space: gym.spaces.Box, alpha, solver, slack_weight, backup_action, get_attr=None,
                 keep="auto", name: str = "VectorCBFShield",
                 kernel: Kernel = "auto") -> tuple[BatchCBFFilter, Certificate]:
    """The batched filter of the vector shields and its certificate (:func:`shields.certificate.batch_plan` on the
    sub-envs' static barriers, read through ``get_attr``)."""
    low = space.low.reshape(-1).astype(np.float64)
    high = space.high.reshape(-1).astype(np.float64)
    model = _shared_model(models)
    if get_attr is None:
        certificate, invariant_set = no_certificate("no sub-env barriers were given"), None
    else:
        certificate, invariant_set = batch_plan(get_attr, model, low, high, alpha,
                                                max(float_margin(space.dtype, low, high),
                                                    map_margin([space.dtype], low, high)), keep, name)
    backup = None if backup_action is None else np.asarray(backup_action).reshape(-1)
    filter = CBFFilter(model, low, high, alpha=alpha, solver=solver, slack_weight=slack_weight,
                       backup_action=backup, action_dtype=space.dtype, invariant_set=invariant_set, kernel=kernel)
    if isinstance(filter.rows, SetRows):
        filter.rows.certified = certificate
    warn_uncertified(name, certificate)
    return BatchCBFFilter(filter, kernel), certificate


class NativeBarriers:
    """What a batched shield reads from a native vector env (:mod:`safe_envs.vector`): the states and the
    barriers as arrays, no :class:`~safe_envs.spec.SafetySpec` per sub-env. Static affine barriers come as
    ``barrier_offsets``; barriers that come and go (the urban crossing's) as ``barrier_groups()``, one entry per
    layout, and a sub-env's own barriers are built only when the per-env filter must answer it.

    :meth:`of` gives ``None`` for any other env (the shields then read ``get_attr("safety")``).
    """

    def __init__(self, core, batch: BatchCBFFilter, stack=None, distances: bool = False):
        self.core, self.batch, self.stack, self.distances = core, batch, stack, distances
        self._static_sets = None if stack is None and not distances else [core.barriers] * core.num_envs

    @classmethod
    def of(cls, env, batch: BatchCBFFilter) -> NativeBarriers | None:
        core = getattr(env, "unwrapped", None)
        if core is None or not hasattr(core, "states"):
            return None
        if hasattr(core, "barrier_groups"):
            return cls(core, batch)
        barriers = tuple(getattr(core, "barriers", ()))
        if barriers and all(isinstance(b, DistanceBarrier) for b in barriers):
            return cls(core, batch, distances=True)
        if not hasattr(core, "barrier_offsets"):
            return None
        stack = batch.filter.stacked(barriers)
        return None if stack is None else cls(core, batch, stack)

    def certify(self, actions, skip, certificate: Certificate):
        """``(u_safe, report, certified)`` for this step's ``actions`` (``skip``: as in ``certify_batch``)."""
        core, batch = self.core, self.batch
        states = core.states.copy()
        if self.distances:  # the robots: far-apart sub-envs pass, the per-env filter answers the others
            u_safe, report = batch.certify_distances(states, actions, core.barriers, self._static_sets, skip)
            return u_safe, report, certificate.holds_shared(states, core.barriers)
        if self.stack is not None:
            offsets = core.barrier_offsets
            u_safe, report = batch.certify_batch(states, actions, self._static_sets, skip=skip,
                                                 arrays=(self.stack, offsets, offsets))
            return u_safe, report, certificate.holds_shared(states, core.barriers)
        groups = core.barrier_groups()
        u_safe, report = batch.certify_groups(states, actions, groups, BuiltOnDemand(core), skip)
        certified = certificate.holds_groups(states, groups)
        if certified is None:  # a certificate judged on each sub-env's spec
            certified = certificate.holds_batch(states, core.get_attr("safety"))
        return u_safe, report, certified


class VectorCBFShield(gym.vector.VectorWrapper):
    """The CBF shield for a ``gymnasium.vector`` env; ``info["shield"]`` holds arrays over the sub-envs.

    A ``gymnasium.vector.VectorWrapper``: every attribute of the vector env is forwarded (``metadata`` with its
    ``autoreset_mode``, ``render``, the spaces), so gymnasium's vector wrappers go above it
    (``RecordEpisodeStatistics``, ``RescaleAction``: the agent's actions are then mapped into the env's units
    before the shield certifies them). Observation and reward wrappers may go below it; a vector action wrapper
    below it is a ``TypeError`` naming it (:func:`shields.transforms.vector_base`).

    The info follows gymnasium's vector convention: ``info["shield"]`` (a dict of arrays, one entry per sub-env,
    :class:`~shields.CBFShield`'s keys) with the mask ``info["_shield"]``, and ``env_reward`` and
    ``executed_action`` with theirs, as the per-env shield gives them. A sub-env that is reset at the step
    (next-step autoreset: it ignores the action) has no report: its mask is ``False``. Under same-step autoreset
    the report of an ending sub-env describes the step that ended it, so it goes in ``info["final_info"]`` (with
    ``final_info["_shield"]``) beside that step's other infos, and its top-level mask is ``False`` (the
    top-level info there is the reset's).

    Args:
        env: the vector env (every sub-env exposing ``safety`` and a shared linear ``model``).
        alpha, solver, slack_weight, backup_action, keep: as for :class:`~shields.CBFShield`.
        kernel: the batched kernels, ``"auto"`` (compiled when numba is installed), ``"numba"`` or ``"numpy"``
            (:data:`shields.core.compiled.KERNELS`).
    """

    replaces_actions = True  # another shield above this one would refuse it (its certified action is replaced)

    def __init__(self, env, alpha=None, solver: Solver = "auto", slack_weight: float = 1e6, backup_action=None,
                 keep="auto", kernel: Kernel = "auto"):
        super().__init__(env)
        self._base = base = vector_base(env, "VectorCBFShield")
        space = env.single_action_space
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"VectorCBFShield needs a Box action space, got {space}")
        require_unwrapped_actions(space, [sub.action_space for sub in base.get_attr("unwrapped")], "VectorCBFShield")
        self.batch, self.certificate = batch_filter(list(base.get_attr("model")), space, alpha, solver, slack_weight,
                                                    backup_action, base.get_attr, keep, "VectorCBFShield", kernel)
        self.action_check = ActionCheck("VectorCBFShield", space, InvalidActionError)
        self.interventions = np.zeros(env.num_envs, dtype=np.int64)
        self.infeasible_steps = np.zeros(env.num_envs, dtype=np.int64)
        self._autoreset = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        self._next_step_autoreset = self._autoreset == AutoresetMode.NEXT_STEP
        self._resetting = np.zeros(env.num_envs, dtype=bool)  # sub-envs the vector env resets at this step
        self._native = NativeBarriers.of(env, self.batch)
        self.monitor = BatchMonitor(base.get_attr("model")[0], env.num_envs)

    @property
    def autoreset_mode(self) -> AutoresetMode:
        """The vector env's autoreset mode (read by torchrl's ``GymWrapper``, which gymnasium's wrappers do not
        forward as an attribute)."""
        return self._autoreset

    def get_attr(self, name: str):
        """The vector env's ``get_attr`` (each sub-env's attribute ``name``), through the wrappers below."""
        return self._base.get_attr(name)

    def call(self, name: str, *args, **kwargs):
        """The vector env's ``call`` (each sub-env's method ``name``), through the wrappers below."""
        return self._base.call(name, *args, **kwargs)

    def reset(self, *, seed=None, options=None):
        """Reset every sub-env, or (``options["reset_mask"]``, the ``DISABLED`` autoreset mode's partial reset, as
        torchrl does it) only those of the mask: their filter state and monitor start again, the others' carry on."""
        mask = None if options is None else options.get("reset_mask")
        if mask is None:
            self.batch.reset()
            self.monitor.reset()
            self._resetting[:] = False
        else:
            mask = np.asarray(mask)
            if mask.dtype != bool or mask.shape != (self.num_envs,):
                raise ValueError(f"VectorCBFShield.reset: options['reset_mask'] must be a bool array of shape "
                                 f"({self.num_envs},), got {mask.dtype} {mask.shape}")
            chosen = np.flatnonzero(mask)
            self.batch.reset_envs(chosen)
            self.monitor.reset(chosen)
            self._resetting[chosen] = False
        return self.env.reset(seed=seed, options=options)

    def step(self, actions):
        skip = self._resetting.copy()
        if np.any(skip):  # next-step autoreset: these sub-envs ignore the action and start a new episode
            self.batch.reset_envs(np.flatnonzero(skip))
            self.monitor.reset(np.flatnonzero(skip))
        u = self.action_check.batch(actions)
        if self._native is not None:  # a native vector env: states and barriers as arrays, no Python objects
            states = self._native.core.states.copy()
            u_safe, report, certified = self._native.certify(u, skip, self.certificate)
        else:
            specs = self._base.get_attr("safety")
            states = np.stack([spec.state for spec in specs])
            u_safe, report = self.batch.certify_batch(states, u, [spec.barriers for spec in specs], skip=skip)
            certified = self.certificate.holds_batch(states, specs)
        space = cast(gym.spaces.Box, self.env.single_action_space)
        executed = u_safe.reshape((len(u_safe), *space.shape))
        obs, rewards, terminations, truncations, info = self.env.step(executed)
        ended = np.asarray(terminations, dtype=bool) | np.asarray(truncations, dtype=bool)
        if self._next_step_autoreset:
            self._resetting = ended
        same_step = self._autoreset == AutoresetMode.SAME_STEP
        # a transition of the model: not a reset step, and (same-step autoreset) not an ending one, whose next
        # state is already the reset's
        moved = ~skip if not same_step else ~ended
        after = (self._native.core.states if self._native is not None
                 else np.stack([spec.state for spec in self._base.get_attr("safety")]))
        residuals, mismatches, certified = self.monitor.update(states, u_safe, after, moved, certified)
        self.interventions += report["intervened"]
        self.infeasible_steps += ~report["feasible"]
        shield = {**report, "interventions": self.interventions.copy(),
                  "infeasible_steps": self.infeasible_steps.copy(), "certified": certified,
                  "model_residual": residuals, "model_mismatch": mismatches,
                  "model_mismatches": self.monitor.counts.copy()}
        stepped = ~skip  # the sub-envs that took the action (a next-step reset ignores it)
        return obs, rewards, terminations, truncations, self._info(info, shield, rewards, executed, stepped, ended,
                                                                   same_step)

    @staticmethod
    def _info(info: dict, shield: dict, rewards, executed, stepped, ended, same_step: bool) -> dict:
        """``info`` with the shield's entries in gymnasium's vector convention (class docstring)."""
        info = dict(info)
        entries = {"shield": shield, "env_reward": np.asarray(rewards, dtype=np.float64).copy(),
                   "executed_action": executed}
        top = stepped & ~ended if same_step else stepped
        for key, value in entries.items():
            if key == "env_reward" and key in info:
                continue  # an inner layer's own (the env's reward before any penalty), as CBFShield keeps it
            info[key], info[f"_{key}"] = value, top.copy()
        if same_step and ended.any():  # the ending step's entries, beside its other infos
            final = dict(info.get("final_info", {}))
            for key, value in entries.items():
                final[key] = value
                final[f"_{key}"] = ended.copy()
            info["final_info"] = final
            info["_final_info"] = np.asarray(info.get("_final_info", ended), dtype=bool) | ended
        return info
