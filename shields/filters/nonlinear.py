"""The CBF shield on a nonlinear plant: barriers of any smooth form, checked on the model's own step.

For a :class:`~safe_envs.spec.ControlAffineModel` (``x' = f(x) + g(x) u``, stepped by ``F(x, u)``: RK4 sub-steps
or the env's own integrator) the discrete-time CBF condition of :mod:`shields.core.rows`,

    psi_i(F(x, u), t + dt) >= (1 - gamma) psi_i(x, t),      gamma = 1 - exp(-alpha dt),   i = 0 .. r-1,

is no longer linear in ``u``. The high-order chain is the same as the linear one with the zero-input step
``Phi(x) = F(x, 0)`` in place of ``Ad x``: ``psi_0 = h``, ``psi_i(x, t) = psi_(i-1)(Phi(x), t + dt) - (1 - gamma)
psi_(i-1)(x, t)``, so each ``psi_i`` is a fixed combination of ``h`` along the drift trajectory
``x, Phi(x), Phi(Phi(x)), ...`` and needs nothing but ``h`` and ``F``. The relative degree ``r`` comes from the
Lie derivatives (``L_g L_f^(k-1) h``, the first that is not zero, at the first state the shield sees and a few
around it), as the continuous-time high-order CBF (Xiao & Belta 2019) defines it; the rows are the sampled
chain, exact at the samples (between them ``h`` may dip slightly under the held action: docs/nonlinear.md).

**How an action is certified** (sequential quadratic programming, every answer checked on ``F`` itself):

1. the agent's action, as executed (rounded to the action dtype), passes unchanged when every row holds on the
   model's one-step prediction, by the rounding margin (after a corrected step, one complex-step evaluation
   comes first: when its real part shows a row violated by more than 1e-9, the action cannot pass and that
   evaluation's derivative starts step 2);
2. otherwise the rows are linearized in ``u`` at the agent's action (their Jacobian by the complex step,
   :mod:`safe_envs.autodiff`), tightened by :data:`CURVATURE_MARGIN`, the projection QP of :mod:`shields.core.qp` is
   solved on them, and its answer, as executed, is checked on ``F``;
3. where a row still fails, it is tightened by its shortfall and linearized again at the new candidate (for one
   input by the secant through the two evaluations already made, else by the complex step again), up to
   ``max_iterations`` rounds in all (``iterations`` reports how many ran);
4. where the linearized rows have no solution in the bounds, feasibility is restored from the backup action (when
   it meets the rows) by bisecting the segment toward the agent's action (:meth:`NonlinearCBFFilter._toward`);
5. every action found to meet the rows is refined (:meth:`NonlinearCBFFilter._refine`): projections of the
   agent's action on the rows linearized at it, backtracked until they meet the rows and come nearer, so the
   correction is a local minimum of ``|u - u_nom|`` on the rows. An action that fails the check is never
   reported feasible: the shield then executes the best candidate it found (the largest smallest row, or the
   backup's) and flags the step.

So ``feasible=True`` means: on the model's own step, from this state, the executed action satisfies every row.
The guarantee ``h >= 0`` at every step then holds for an env that steps ``F`` (the same function, in the same
floating-point operations), from a state where every ``psi_i >= 0``, while the steps stay feasible.

**With a disturbance** ``E d``, ``|d| <= w_bar``, every row is checked at each vertex of the disturbance box
(``2^p`` one-step predictions) and the smallest taken. That is the worst case when the rows are concave in ``d``
(affine, for instance, when ``d`` enters an integrator chain and ``h`` is affine); the certificate lists it as an
assumption.

**Certificates** (:func:`certify_nonlinear`): a driftless plant stepped by RK4, or by an integrator declared
``exact_rest``, with static barriers has the zero-action certificate (``u = 0`` leaves the state where it is, so
every row holds on the safe set: exact).
A model that bounds its step's Jacobian (``step_jacobian_bounds``), with barriers that bound their gradients,
gets a proof on cells of its ``state_bounds`` (:mod:`shields.certificate.cell_proof`): certified, or a counterexample.
Otherwise the shield's own solver is run from many states drawn in the model's ``state_bounds`` inside the set
the chains keep; the certificate reports what it found (a counterexample state, with a warning, or none), and
is *not* ``certified``: a sample is not a proof.

**The rows' derivative in ``u``** is the complex step, checked once against central differences (see
:mod:`safe_envs.autodiff`). The check is made at the action box's centre, with a step above the action dtype's
rounding: an env's integrator may clip and round the action (Pendulum-v1 does both), and at a bound the clip
makes a difference one-sided.

Example:
    >>> import numpy as np
    >>> from safe_envs.spec import Barrier, ControlAffineModel, SafetySpec
    >>> pendulum = ControlAffineModel(f=lambda x: np.array([x[1], 15.0 * np.sin(x[0])]),
    ...                               g=lambda x: np.array([[0.0], [3.0]]), dt=0.05, state_dim=2)
    >>> upper = Barrier("theta <= 0.5", h=lambda x: 0.5 - x[0])
    >>> shield = NonlinearCBFFilter(pendulum, low=[-2.0], high=[2.0], alpha=2.0)
    >>> x = np.array([0.3, 0.2])  # inside the chain's set: theta_dot <= about alpha (0.5 - theta)
    >>> u, report = shield.certify(x, np.array([2.0], dtype=np.float32), SafetySpec((upper,), state=x))
    >>> report["feasible"], bool(u[0] < 0)
    (True, True)
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from safe_envs.autodiff import COMPLEX_STEP, Derivative, central_differences
from safe_envs.spec import AffineBarrier, Barrier, ControlAffineModel, DistanceBarrier, SafetySpec
from safe_envs.validation import clip_into
from shields.base import FilterInputCheck, ShieldReport, float_margin, make_report
from shields.certificate._cache import CELL_PROOFS
from shields.certificate.cell_proof import MAX_CELLS, CellProof, ChainSet, prove_on_cells
from shields.certificate.declarations import check_declared_derivatives
from shields.certificate.types import Certificate, no_certificate
from shields.core.gains import barrier_gain, validate_alpha
from shields.core.qp import ProjectionQP, clip_to_interval
from shields.core.tolerances import ROUNDING_MARGIN
from shields.core.types import Gains, Solver
from shields.filters.between_samples import BetweenSamples
from shields.transforms import ActionTransform

__all__ = ["NONLINEAR_ASSUMPTIONS", "NonlinearCBFFilter", "certify_nonlinear", "lie_relative_degree",
           "needs_nonlinear_filter"]

MAX_ITERATIONS = 8
"""Linearize-solve-check rounds of a step (the search for an action meeting the rows, then its refinement)."""
SEGMENT_BISECTIONS = 20
"""Bisections of the segment from the backup action toward the agent's when no linearization reached the rows: the
boundary point is then within ``2^-20`` of the segment's length."""
BACKTRACKS = 6
"""Halvings of a refinement step before it is given up (the rows curve between the linearization and the step)."""
REFINE_GAIN = 1e-6
"""A refinement stops once a step brings the action nearer the agent's by less than this (times ``1 + distance``,
in action units)..."""
REFINE_STEP = 1e-4
"""... or moves it by less than this (action units): the next step of the superlinear iteration would be far
smaller."""
LINEAR_ENOUGH = 1e-5
"""A feasible answer is refined only where the rows there differ from the linearization that gave it by more than
this (times ``1 + max |target|``, units of ``h``): where they agree, the rows are straight along the step, and the
answer is the nearest on them to first order."""

CURVATURE_MARGIN = 1e-6
"""The rows linearized at the agent's action are tightened by this (times ``1 + |target|``, in units of ``h``): the
rows' curvature between that action and the answer then seldom needs a second round (on the pendulum under
+-2 N m the first round fell short by at most 7.2e-8 in 680 of 2000 steps without it). It costs the agent at most
that much of ``h``."""
CLEAR_VIOLATION = 1e-9
"""A row whose complex-step value is below ``-CLEAR_VIOLATION (1 + |target|)`` is violated beyond any rounding of
the real evaluation (the two agree to about 1e-16 relative), so the agent's action cannot pass."""
DEGREE_TOL = 1e-7
"""A Lie derivative ``L_g L_f^(k-1) h`` below this (relative to its terms) counts as zero."""
DEGREE_PROBES = 4
"""States around the first one at which the relative degree is also tested (a degree-1 barrier can have
``L_g h = 0`` at isolated states, e.g. a unicycle driving tangent to an obstacle)."""

NONLINEAR_ASSUMPTIONS = (
    "the env steps exactly the model's step function F (the same integrator and floating-point operations)",
    "the shield sees the true state",
    "the episode starts where every chain stage psi_i >= 0",
)


def needs_nonlinear_filter(model: Any, barriers: Sequence[Any] = ()) -> bool:
    """Whether a CBF shield on ``model`` with these (static) ``barriers`` needs this module: a nonlinear model, or
    a :class:`~safe_envs.spec.Barrier` of any smooth form."""
    return isinstance(model, ControlAffineModel) or any(isinstance(b, Barrier) for b in barriers)


# ---------------------------------------------------------------------------------------------- barriers
def _raw_value(barrier: Any, x: np.ndarray, t: float | None, next_sample: bool):
    """``h`` at ``x`` without casting to float (complex input stays complex, for the complex step); ``next_sample``
    reads a moving affine barrier's ``d_next``."""
    if isinstance(barrier, Barrier):
        return barrier.h(x, barrier._time(t)) if barrier.time_varying else barrier.h(x)
    if isinstance(barrier, AffineBarrier):
        return barrier.c @ x + (barrier.offset_next if next_sample else barrier.d)
    if isinstance(barrier, DistanceBarrier):
        delta = x[list(barrier.i)] - x[list(barrier.j)]
        return np.sqrt(delta @ delta) - barrier.distance
    raise TypeError(f"CBFShield: barrier {getattr(barrier, 'name', barrier)!r} is a {type(barrier).__name__}; "
                    "give an AffineBarrier, a DistanceBarrier or a safe_envs.spec.Barrier")


def _gradient(barrier: Any, x: np.ndarray, t: float | None) -> np.ndarray:
    if isinstance(barrier, Barrier):
        return barrier.gradient(x, t)
    return np.asarray(barrier.gradient(x), dtype=np.float64)


def lie_relative_degree(model: Any, barrier: Any, x: np.ndarray, t: float | None = None) -> int | None:
    """The relative degree of ``barrier`` on ``model`` at ``x``: the first ``k`` with ``L_g L_f^(k-1) h(x) != 0``
    (to :data:`DEGREE_TOL`), ``None`` when the input reaches none of the first ``n`` derivatives.

    ``L_f^k h`` is built by recursion, ``L_f^k h = grad(L_f^(k-1) h) . f``, the first gradient from the barrier
    (given or the complex step), the later ones by central differences of the previous Lie derivative.
    """
    x = np.asarray(x, dtype=np.float64)
    driftless = getattr(model, "driftless", False)

    def lie(k: int):
        if k == 0:
            return lambda z: _gradient(barrier, z, t)
        inner = lie(k - 1)
        return lambda z: central_differences(lambda w: inner(w) @ np.asarray(model.f(w)), z).reshape(-1)

    for k in range(model.state_dim):
        grad = lie(k)(x)
        G = np.asarray(model.g(x), dtype=np.float64).reshape(model.state_dim, -1)
        scale = 1.0 + float(np.abs(grad) @ np.abs(G).sum(axis=1))
        if np.max(np.abs(grad @ G)) > DEGREE_TOL * scale:
            return k + 1
        if driftless:  # L_f h = 0: nothing more reaches the input
            return None
    return None


@dataclass(frozen=True)
class _Chain:
    """One barrier's rows: row ``i`` is ``sum_j coef[i, j] h(y_j) - keep * sum_j coef[i, j] h(x_j)`` with ``y_j``
    the drift trajectory from the next state and ``x_j`` the one from the current state."""

    degree: int
    keep: float  # 1 - gamma
    coef: np.ndarray  # (r, r), lower triangular: psi_i = sum_j coef[i, j] h(Phi^j(.))
    rows: tuple = ()  # coef's rows up to the diagonal, as floats (the per-step arithmetic reads these)


def _chain(degree: int, keep: float) -> _Chain:
    coef = np.zeros((degree, degree))
    coef[0, 0] = 1.0
    for i in range(1, degree):  # psi_i = S psi_(i-1) - keep psi_(i-1), S the shift along the drift
        coef[i, 1:] += coef[i - 1, :-1]
        coef[i] -= keep * coef[i - 1]
    return _Chain(degree, keep, coef, tuple(tuple(coef[i, : i + 1].tolist()) for i in range(degree)))


class StepRows:
    """The rows at one state: ``rows(u)`` is every row's value at ``u`` (plain numbers; complex under the complex
    step), ``targets`` the rows' right-hand sides ``(1 - gamma) psi_i(x)``, ``stages`` the ``psi_i(x)``.
    (A plain class with slots, since one is made every step.)"""

    __slots__ = ("owner", "arguments", "stages")

    def __init__(self, owner: Any, arguments: tuple, stages: np.ndarray):
        self.owner = owner  # the NonlinearCBFFilter
        self.arguments = arguments  # (state, t, barriers, chains, targets, length)
        self.stages = stages

    @property
    def targets(self) -> list:
        return self.arguments[4]

    def __call__(self, u: np.ndarray) -> list:
        return self.owner._residuals(u, *self.arguments)


def _gap(a: np.ndarray, b: np.ndarray) -> float:
    """``|a - b|`` (Euclidean) in plain floats: the actions have a few entries, and this runs every refinement."""
    return math.sqrt(sum((x - y) * (x - y) for x, y in zip(a.tolist(), b.tolist())))


def _largest(a: np.ndarray) -> float:
    """``max |a_i|`` in plain floats."""
    return max(abs(x) for x in a.tolist())


def _difference_step(action_dtype: np.dtype) -> float:
    """The relative step of the rows' central differences in ``u``: far above the action dtype's rounding, which an
    env's integrator may apply to the action (Pendulum-v1 casts it to float32, whose spacing at 5 N m would be
    4.8e-7: at the default 1e-6 step a difference is then off by 8%, and the complex step's first-call check
    fails against it). At ``2e4`` float32 epsilons (2.4e-3) the rounding moves a difference by under 2e-5
    relative; a float64 action keeps the default 1e-6. (The filter also caps it at a quarter of the action box,
    and makes the check at the box's centre: on a bound, the env's clip of the action makes a difference
    one-sided.)"""
    return min(max(1e-6, 2e4 * float(np.finfo(action_dtype).eps)), 1e-2)


# ---------------------------------------------------------------------------------------------- the filter
class NonlinearCBFFilter:
    """The CBF filter of the module docstring: ``certify(state, action, spec) -> (safe_action, report)``.

    Args:
        model: a :class:`~safe_envs.spec.ControlAffineModel` (or a :class:`~safe_envs.spec.LinearModel`, for
            :class:`~safe_envs.spec.Barrier` s of any form on a linear plant).
        low, high: action bounds (model units).
        alpha: class-K gain(s) (1/s), as :class:`shields.CBFFilter`'s.
        solver, slack_weight, backup_action: the projection QP's (:mod:`shields.core.qp`).
        action_dtype: dtype the action is executed in (rows are checked on the rounded action).
        max_iterations: linearize-solve-check rounds before a step is flagged infeasible.
        between_samples, rate_bound: keep ``h >= 0`` along the whole step, under a declared bound on ``|dh/dt|``
            (:mod:`shields.filters.between_samples`); default ``None``: at the samples.

    Its report adds ``iterations`` (the rounds used: 0 when the agent's action passed), and with
    ``between_samples`` ``rate_bound_ok`` (the executed step kept the declared rate bound).
    """

    learns = False
    executor: ActionTransform | None = None
    """Set by the shield when action wrappers lie below it (:mod:`shields.transforms`)."""
    region_certificate: Certificate | None = None
    """Set by the shield when its certificate is a proven ``region`` (``"lipschitz-cells"``): each step's report then
    says whether the state is in it (``certified``), from the stages the step computes anyway."""
    rest_certificate: Certificate | None = None
    """Set by the shield when its certificate is ``"zero-action"`` (it holds on the safe set): each step's report
    then says whether the state is in the safe set, from the stages the step computes anyway when every barrier
    has relative degree 1 (the stages are then the barriers' values, exactly ``Barrier.value``'s)."""

    def __init__(self, model: Any, low, high, alpha=None, solver: Solver = "auto", slack_weight: float = 1e6,
                 backup_action=None, action_dtype=np.float32, max_iterations: int = MAX_ITERATIONS,
                 between_samples: int | None = None, rate_bound=None):
        for name in ("step", "g", "dt", "state_dim", "action_dim"):
            if not hasattr(model, name):
                raise TypeError(f"CBFShield: the model needs .{name} (a safe_envs.spec.ControlAffineModel or "
                                f"LinearModel), got {type(model).__name__}")
        if not (isinstance(max_iterations, int) and max_iterations >= 1):
            raise ValueError(f"CBFShield: max_iterations must be an int >= 1, got {max_iterations!r}")
        validate_alpha(alpha)
        self.between = BetweenSamples.make(model, between_samples, rate_bound)
        self.model = model
        self.alpha = alpha
        self.max_iterations = max_iterations
        self._inputs = FilterInputCheck("NonlinearCBFFilter", low, high)
        self.qp = ProjectionQP(np.asarray(low, dtype=np.float64).reshape(-1),
                               np.asarray(high, dtype=np.float64).reshape(-1), solver=solver,
                               slack_weight=slack_weight, backup_action=backup_action)
        if self.qp.action_dim != model.action_dim:
            raise ValueError(f"CBFShield: the action space has {self.qp.action_dim} inputs, the model "
                             f"{model.action_dim}")
        self.action_dtype = np.dtype(action_dtype)
        self._ulp = float_margin(self.action_dtype, self.qp.low, self.qp.high)
        self._low_exec = self.qp.low.astype(self.action_dtype)
        self._high_exec = self.qp.high.astype(self.action_dtype)
        self._zero = np.zeros(model.action_dim)
        bound = np.asarray(getattr(model, "disturbance_bound", np.zeros(0)), dtype=np.float64).reshape(-1)
        E = np.asarray(getattr(model, "E", np.zeros((model.state_dim, 0))))
        corners = itertools.product((-1.0, 1.0), repeat=bound.size)
        self._vertices: list = ([None] if not bound.size or not np.any(bound) or not np.any(E) else
                                [np.array(signs) * bound for signs in corners])
        self._chains: dict = {}
        self._degrees: dict = {}
        centre = 0.5 * (self.qp.low + self.qp.high)
        self._check_point = self._executed(centre).astype(np.float64)
        room = float(np.min((self.qp.high - self.qp.low) / (4.0 * (1.0 + np.abs(centre)))))
        self._derivative = Derivative(self._residuals, "the CBF rows through the model's step",
                                      relative_step=min(_difference_step(self.action_dtype), room))
        self._predicted: tuple | None = None  # (t, barriers, the executed action's next state, its chain values)
        self._last_step: tuple | None = None  # (u, F(x, u), psi_i(F(x, u))) of the last real evaluation
        self._layout: tuple | None = None  # (spec's barriers, the rows' barriers, chains, keep, length), last step
        self._corrected_last = False  # the last step's action was corrected (the next is likely corrected too)
        self._stages = np.zeros(0)  # the chain stages at the last step's state

    def reset(self) -> None:
        """Forget solver warm starts and the last prediction."""
        self.qp.reset()
        if self.between is not None:
            self.between.warned = False  # one RateBoundWarning per episode
        self._predicted = None
        self._corrected_last = False

    def observe(self, state: Any, action: np.ndarray, next_spec: SafetySpec) -> None:
        """Nothing to learn: the model is known."""

    @property
    def derivative_method(self) -> str:
        """How the rows' Jacobian in ``u`` is taken: ``"complex-step"`` or ``"central-differences"``."""
        return self._derivative.method

    # ------------------------------------------------------------------ rows
    def degree(self, barrier: Any, state: np.ndarray, t: float | None) -> int:
        """The relative degree of ``barrier`` (given, or from the Lie derivatives at ``state`` and around it)."""
        if isinstance(barrier, Barrier) and barrier.relative_degree is not None:
            return barrier.relative_degree
        key = (type(barrier).__name__, barrier.name)
        degree = self._degrees.get(key)
        if degree is None:
            rng = np.random.default_rng(0)
            probes = [state] + [state + 0.05 * (1.0 + np.abs(state)) * rng.standard_normal(state.size)
                                for _ in range(DEGREE_PROBES)]
            found = [d for d in (lie_relative_degree(self.model, barrier, p, t) for p in probes) if d is not None]
            if not found:
                raise ValueError(f"CBFShield: barrier {barrier.name!r} cannot be influenced by the input (no Lie "
                                 f"derivative L_g L_f^k h is nonzero near {state.tolist()})")
            degree = self._degrees[key] = min(found)
        return degree

    def chain(self, index: int, barrier: Any, state: np.ndarray, t: float | None) -> _Chain:
        gain = barrier_gain(self.alpha, index, barrier)
        degree = self.degree(barrier, state, t)
        if isinstance(barrier, AffineBarrier) and barrier.d_next is not None and degree > 1:
            raise ValueError(f"CBFShield: barrier {barrier.name!r} moves (d_next is given) and has relative degree "
                             f"{degree}; its high-order chain would need the offset {degree} steps ahead")
        key = (degree, gain)
        chain = self._chains.get(key)
        if chain is None:
            chain = self._chains[key] = _chain(degree, math.exp(-gain * float(self.model.dt)))
        return chain

    def _stage_values(self, barriers, chains, first: np.ndarray, length: int, t, next_sample: bool) -> list:
        """``psi_i`` of every barrier, in row order, along the drift trajectory from ``first`` (plain numbers:
        complex ones under the complex step)."""
        states = [first]
        for _ in range(length - 1):
            states.append(self.model.step(states[-1], self._zero))
        dt = float(self.model.dt)
        values: list = []
        for barrier, chain in zip(barriers, chains):
            if type(barrier) is Barrier and not barrier.time_varying:  # the common case, without _raw_value's dispatch
                h = [barrier.h(states[j]) for j in range(chain.degree)]
            else:
                h = [_raw_value(barrier, states[j], None if t is None else t + j * dt, next_sample and j == 0)
                     for j in range(chain.degree)]
            if chain.degree == 1:
                values.append(h[0])
            else:
                for row in chain.rows:
                    total = row[0] * h[0]
                    for j in range(1, len(row)):
                        total = total + row[j] * h[j]
                    values.append(total)
        return values

    def _residuals(self, u: np.ndarray, state: np.ndarray, t: float | None, barriers, chains, targets: list,
                   length: int) -> list:
        """Every row's ``psi_i(F(x, u)) - (1 - gamma) psi_i(x)`` (and, with ``between_samples``, every tightened
        barrier at the points inside the step), the worst over the disturbance's vertices (plain numbers, complex
        under the complex step)."""
        t_next = None if t is None else t + float(self.model.dt)
        worst: list | None = None
        for vertex in self._vertices:
            first = self.model.step(state, u, vertex)
            values = self._stage_values(barriers, chains, first, length, t_next, True)
            rows = [v - target for v, target in zip(values, targets)]
            if self.between is not None:
                rows.extend(self.between.interior(self.model, state, u, vertex, t, barriers, _raw_value))
            worst = rows if worst is None else [r if r.real < w.real else w for r, w in zip(rows, worst)]
            if vertex is None and u.dtype.kind != "c":
                self._last_step = (u, first, values)
        return worst or []

    def rows_at(self, state: np.ndarray, spec: SafetySpec) -> tuple[StepRows, tuple, list]:
        """``(rows, barriers, chains)`` at ``state`` (:class:`StepRows`)."""
        t = spec.time
        layout = self._layout
        if layout is not None and layout[0] is spec.barriers:  # the same (immutable) barriers as the last step
            barriers, chains, keep, length = layout[1:]
        else:
            barriers = tuple(spec.barriers) if self.between is None else self.between.tightened(spec.barriers)
            chains = [self.chain(i, b, state, t) for i, b in enumerate(barriers)]
            length = max((chain.degree for chain in chains), default=1)
            keep = np.concatenate([np.full(c.degree, c.keep) for c in chains]) if chains else np.zeros(0)
            if isinstance(spec.barriers, tuple):
                self._layout = (spec.barriers, barriers, chains, keep, length)
        cached = self._predicted
        if (cached is not None and cached[0] == t and cached[2] == state.tolist()
                and (cached[1] is barriers or (len(cached[1]) == len(barriers)
                                               and all(a is b for a, b in zip(cached[1], barriers))))):
            stages = cached[3]  # the last step predicted this state exactly: its chain values are known
        else:
            stages = (np.real(np.array(self._stage_values(barriers, chains, state, length, t, False))) if barriers
                      else keep)
        targets = (keep * stages).tolist()
        if self.between is not None:  # the tightened barriers inside the step: >= 0
            targets += [0.0] * (len(self.between.taus) * len(barriers))
        arguments = (state, t, barriers, chains, targets, length)
        residuals = StepRows(self, arguments, stages)
        return residuals, barriers, chains

    def _remember(self, u_exec: np.ndarray, arguments: tuple) -> None:
        """Keep the executed action's prediction: the next step starts there when the env steps the model exactly
        (no disturbance), and its chain values ``psi_i(x+)`` are then the ones the rows were made of (exactly: the
        values themselves, not ``rows + targets``, which rounds)."""
        if self._vertices != [None]:
            return
        last = self._last_step
        if last is None or last[0].tolist() != u_exec.tolist():  # (exact: the float32 values as floats)
            self._residuals(u_exec.astype(np.float64), *arguments)  # (not reached by _certify: it evaluates u_exec)
            last = cast(tuple, self._last_step)
        t = arguments[1]
        self._predicted = (None if t is None else t + float(self.model.dt), arguments[2], last[1].tolist(),
                           np.array(last[2], dtype=np.float64))

    # ------------------------------------------------------------------ the filter
    def _executed(self, u: np.ndarray) -> np.ndarray:
        """``u`` as executed: rounded to the action dtype and clipped in it (:func:`shields.base.execute`), or
        through the action wrappers below the shield."""
        if self.executor is not None:
            return self.executor.execute(u)
        return clip_into(u.astype(self.action_dtype), self._low_exec, self._high_exec)

    @staticmethod
    def _holds(rows: list, targets: list) -> bool:
        """Every row holds by the rounding margin (:data:`shields.core.qp.ROUNDING_MARGIN`), no tolerance below 0."""
        return all(r >= ROUNDING_MARGIN * (1.0 + abs(r) + abs(target)) for r, target in zip(rows, targets))

    def _jacobian(self, u: np.ndarray, arguments: tuple) -> np.ndarray:
        if self._derivative.method == "unchecked":  # the first call's check, inside the action box (module docstring)
            self._derivative(self._check_point, *arguments)
        return np.real(self._derivative(u, *arguments)).reshape(len(arguments[4]), -1)

    def _linearized(self, u_nom: np.ndarray, candidate: np.ndarray, rows: list, tighten: list, J: np.ndarray):
        """The projection onto the rows linearized at ``candidate`` with Jacobian ``J`` (tightened by ``tighten``
        and the float margin): ``(u, solved, solver)``; one input is an interval clip in plain floats, more go to
        the QP."""
        if J.shape[1] == 1 and self.qp.solver in ("auto", "closed-form"):
            a = J[:, 0].tolist()
            u0 = float(candidate[0])
            b = [a_i * u0 - r + extra + self._ulp * abs(a_i) for a_i, r, extra in zip(a, rows, tighten)]
            clipped = clip_to_interval(float(u_nom[0]), a, b, float(self.qp.low[0]), float(self.qp.high[0]))
            if clipped is not None:
                return np.array([clipped]), True, "closed-form"
        b_rows = J @ candidate - np.array(rows) + np.array(tighten) + self._ulp * np.abs(J).sum(axis=1)
        u, status = self.qp.solve(u_nom, J, b_rows)
        return u, status.feasible, status.solver

    def _clearly_violated(self, candidate: np.ndarray, residuals: StepRows) -> tuple:
        """``(J, rows)`` from one complex-step evaluation at the agent's action when the last step was corrected
        (one input, the complex step already checked) and it shows a row violated by more than rounding: the real
        check, which could only fail, is skipped. ``(None, None)`` otherwise (the agent's action is then checked
        on the real step, as always before it passes)."""
        if not (self._corrected_last and candidate.size == 1 and self._derivative.method == "complex-step"):
            return None, None
        probe = candidate.astype(np.complex128)
        probe[0] += 1j * COMPLEX_STEP
        values = residuals(probe)
        approx = [float(v.real) for v in values]
        for r, target in zip(approx, residuals.targets):
            if r < -CLEAR_VIOLATION * (1.0 + abs(target)):  # a row clearly violated
                J = np.array([float(v.imag) / COMPLEX_STEP for v in values]).reshape(-1, 1)
                return J, approx
        return None, None

    def _next_jacobian(self, J: np.ndarray, candidate: np.ndarray, rows: list, u: np.ndarray, new_rows: list,
                       arguments: tuple) -> np.ndarray:
        """The Jacobian at the new candidate ``u``: for one input the secant through the two rows already
        evaluated (no further evaluation), else the complex step again."""
        step = float(u[0] - candidate[0]) if u.size == 1 else 0.0
        if step != 0.0:
            return ((np.array(new_rows) - np.array(rows)) / step).reshape(-1, 1)
        return self._jacobian(u, arguments)

    def certify(self, state: np.ndarray, action: np.ndarray, spec: SafetySpec) -> tuple[np.ndarray, ShieldReport]:
        """:meth:`certify_checked` on ``action`` checked as its shield checks it: finite and of the bounds' size
        (:class:`~shields.InvalidActionError` otherwise), clipped into the bounds."""
        return self.certify_checked(state, self._inputs(action), spec)

    def certify_checked(self, state: np.ndarray, action: np.ndarray,
                        spec: SafetySpec) -> tuple[np.ndarray, ShieldReport]:
        """The safe action nearest ``action`` at ``state`` under ``spec``'s barriers, and the step's report (with
        ``certified`` when the shield's certificate has a region: the step's state in it, read from the stages
        the step computed)."""
        x = state if isinstance(state, np.ndarray) and state.dtype == np.float64 else np.asarray(state, np.float64)
        u, report = self._certify(x, action, spec)
        if self.between is not None:  # the declared rate bound, checked on the executed step
            barriers = self.between.tightened(spec.barriers)
            report["rate_bound_ok"] = self.between.check(self.model, x, self._executed(u.astype(np.float64)),
                                                         spec.time, barriers, _raw_value, "CBFShield")
        certificate = self.region_certificate
        if certificate is not None:
            report["certified"] = bool(certificate.covers(spec.barriers)
                                       and certificate.region.holds_at(x, self._stages))
        elif self.rest_certificate is not None and self._stages.size == len(spec.barriers):  # every degree 1
            report["certified"] = bool(self.rest_certificate.covers(spec.barriers)
                                       and all(h >= 0.0 for h in self._stages.tolist()))  # (NaN fails)
        if not report.get("rate_bound_ok", True):
            report["certified"] = False
        return u, report

    def _certify(self, x: np.ndarray, action: np.ndarray, spec: SafetySpec) -> tuple[np.ndarray, ShieldReport]:
        start = time.perf_counter()
        residuals, barriers, chains = self.rows_at(x, spec)
        self._stages = residuals.stages
        if type(action) is np.ndarray and action.dtype == self.action_dtype and action.ndim == 1:
            u_nom = action.astype(np.float64)  # (the shield's checked action: already in the action dtype, flat)
        else:
            u_nom = np.asarray(action, dtype=self.action_dtype).astype(np.float64).reshape(-1)
        passed = self._executed(u_nom)
        if not barriers:
            return passed, self._report(u_nom, passed, True, start, "none", math.inf, 0)
        arguments = residuals.arguments
        targets = arguments[4]
        candidate = passed.astype(np.float64)
        J, rows = self._clearly_violated(candidate, residuals)
        if rows is None:  # check the agent's action on the real step
            rows = [float(r.real) for r in residuals(candidate)]
            inside = bool((candidate >= self.qp.low).all() and (candidate <= self.qp.high).all())
            if inside and self._holds(rows, targets):
                self._corrected_last = False
                self._remember(candidate, arguments)
                return passed, self._report(u_nom, candidate, True, start, "none", min(rows), 0)
        self._corrected_last = True
        best, best_rows = passed, rows  # (rows from the complex step are only a proposal's; see below)
        tighten = [CURVATURE_MARGIN * (1.0 + abs(target)) for target in targets]
        solver = "none"
        if J is None:
            J = self._jacobian(candidate, arguments)
        for iteration in range(1, self.max_iterations + 1):  # (max_iterations >= 1: iteration is always bound)
            u, solved, solver = self._linearized(u_nom, candidate, rows, tighten, J)
            u_exec = self._executed(u)
            executed = u_exec.astype(np.float64)
            new_rows = [float(r.real) for r in residuals(executed)]
            if min(new_rows) > min(best_rows):
                best, best_rows = u_exec, new_rows
            if self._holds(new_rows, targets):
                predicted = np.array(rows) + J @ (executed - candidate)
                if np.abs(np.array(new_rows) - predicted).max() > LINEAR_ENOUGH * (1.0 + max(map(abs, targets))):
                    # the rows curved over the step: the answer may be far from the nearest action that meets them
                    secant = self._next_jacobian(J, candidate, rows, executed, new_rows, arguments) \
                        if J.shape[1] == 1 else None  # one input: the secant through the two evaluations, free
                    u_exec, new_rows, iteration = self._refine(u_nom, u_exec, new_rows, residuals, iteration, secant)
                self._remember(u_exec, arguments)
                return u_exec, self._report(u_nom, u_exec.astype(np.float64), True, start, solver, min(new_rows),
                                            iteration)
            if not solved:
                break  # the rows linearized here have no solution in the bounds: restore feasibility below
            tighten = [extra + max(-r, 0.0) + ROUNDING_MARGIN * (1.0 + abs(target))
                       for extra, r, target in zip(tighten, new_rows, targets)]
            J = self._next_jacobian(J, candidate, rows, executed, new_rows, arguments)
            candidate, rows = executed, new_rows
        # no linearization reached an action meeting the rows (they curve away from the agent's action): start from
        # an action that meets them -- the backup's, when it does -- and search from it toward the agent's action
        backup = self._executed(self.qp.backup_action)
        backup_rows = [float(r.real) for r in residuals(backup.astype(np.float64))]
        if self._holds(backup_rows, targets):
            edge, edge_rows, used = self._toward(passed, backup, backup_rows, residuals)
            u_exec, edge_rows, iteration = self._refine(u_nom, edge, edge_rows, residuals, iteration + used)
            self._remember(u_exec, arguments)
            return u_exec, self._report(u_nom, u_exec.astype(np.float64), True, start, f"{solver} (restored)",
                                        min(edge_rows), iteration)
        if min(backup_rows) > min(best_rows):
            best, best_rows = backup, backup_rows
        best_rows = [float(r.real) for r in residuals(best.astype(np.float64))]  # decided on the real step only
        feasible = self._holds(best_rows, targets)
        self._remember(best, arguments)
        return best, self._report(u_nom, best.astype(np.float64), feasible, start, solver if feasible else
                                  f"{solver} (infeasible)", min(best_rows), iteration)

    def _toward(self, target: np.ndarray, start: np.ndarray, start_rows: list, residuals: StepRows) -> tuple:
        """``(u, rows, rounds)``: the action furthest from ``start`` toward ``target`` on the segment between them
        that still meets every row, found by bisection (:data:`SEGMENT_BISECTIONS` evaluations, one round of the
        iteration budget), each candidate checked as executed."""
        targets = residuals.targets
        low, high = 0.0, 1.0
        best, best_rows = start, start_rows
        origin, direction = start.astype(np.float64), target.astype(np.float64) - start.astype(np.float64)
        for _ in range(SEGMENT_BISECTIONS):
            middle = 0.5 * (low + high)
            trial = self._executed(origin + middle * direction)
            rows = [float(r.real) for r in residuals(trial.astype(np.float64))]
            if self._holds(rows, targets):
                low, best, best_rows = middle, trial, rows
            else:
                high = middle
        return best, best_rows, 1  # one round of the budget

    def _refine(self, u_nom: np.ndarray, u_exec: np.ndarray, rows: list, residuals: StepRows,
                iteration: int, secant: np.ndarray | None = None) -> tuple:
        """``(u, rows, iterations)``: from an action that meets every row, sequential projections of the agent's
        action onto the rows linearized at the current action, each step backtracked (halved up to
        :data:`BACKTRACKS` times) until the executed action meets the rows and is nearer the agent's, while the
        iteration budget lasts and a step gains more than :data:`REFINE_GAIN` or moves more than
        :data:`REFINE_STEP`. Every accepted action meets the rows on the model's step, so stopping anywhere is
        safe; this makes the correction minimal (a local minimum of ``|u - u_nom|`` on the rows, not the first
        action found). The rows' Jacobian is the complex step's at each accepted action (a secant update, tried,
        needed more rounds on the unicycle and missed the minimum more often), but for one input, where the secant
        through the last two evaluations is the slope itself (``secant``: the first one). A proposed step shorter
        than :data:`REFINE_STEP` ends the refinement without evaluating it."""
        targets, arguments = residuals.targets, residuals.arguments
        tighten = [CURVATURE_MARGIN * (1.0 + abs(target)) for target in targets]
        current = u_exec.astype(np.float64)
        distance = _gap(current, u_nom)
        while iteration < self.max_iterations and distance > 0.0:
            J = secant if secant is not None else self._jacobian(current, arguments)
            proposal, solved, _ = self._linearized(u_nom, current, rows, tighten, J)
            if not solved or _largest(proposal - current) <= REFINE_STEP:
                break
            iteration += 1
            step, accepted = proposal - current, False
            for _ in range(BACKTRACKS):
                trial = self._executed(current + step)
                trial_distance = _gap(trial.astype(np.float64), u_nom)
                if trial_distance < distance:
                    trial_rows = [float(r.real) for r in residuals(trial.astype(np.float64))]
                    if self._holds(trial_rows, targets):
                        accepted = True
                        break
                step = 0.5 * step
            if not accepted:
                break
            moved = trial.astype(np.float64) - current
            gain = distance - trial_distance
            if secant is not None:
                secant = (np.array(trial_rows) - np.array(rows)).reshape(-1, 1) / float(moved[0])
            u_exec, current, rows, distance = trial, trial.astype(np.float64), trial_rows, trial_distance
            if gain <= REFINE_GAIN * (1.0 + distance) or _largest(moved) <= REFINE_STEP:
                break
        return u_exec, rows, iteration

    @staticmethod
    def _report(u_nom, u_safe, feasible, start, solver, residual, iterations) -> ShieldReport:
        report = make_report(u_nom, u_safe, feasible, start, solver, residual)
        report["iterations"] = iterations
        return report


# ---------------------------------------------------------------------------------------------- certificates
SAMPLE_DRAWS = 100
"""The sampled check draws up to this many times ``samples`` states to find ``samples`` inside the kept set."""


def certify_nonlinear(model: Any, barriers: Sequence[Any], low: Any, high: Any, alpha: Gains = None,
                      samples: int = 300, seed: int = 0, filter: NonlinearCBFFilter | None = None,
                      max_cells: int = MAX_CELLS) -> Certificate:
    """What can be said of the nonlinear shield's feasibility on the set it keeps (module docstring).

    * A driftless model stepped by its own RK4 (``u = 0`` then leaves the state unchanged, exactly), or by an
      integrator declared ``exact_rest``, static barriers and ``0`` admissible: the ``"zero-action"``
      certificate, proven (for a declared rest, under that declaration, which is in its assumptions).
    * With ``model.state_bounds``, the model's ``step_jacobian_bounds`` and every barrier's ``gradient_bounds``:
      the proof on cells of :mod:`shields.certificate.cell_proof` (``"lipschitz-cells"``): certified when it closes (the
      set kept, ``K``, is the certificate's ``region``), refuted with a counterexample where no action was found at a
      state of ``K``; when it cannot close within ``max_cells`` cells, the sampled check below, which says so.
      When the model and every barrier have a ``key``, the proof is made once per key and the filter's settings
      (about 0.65 s for ``SafePendulum-v0``; every later pendulum built alike takes it from the cache).
    * Otherwise, with ``model.state_bounds``: states drawn uniformly in them until ``samples`` lie where every chain
      stage ``psi_i >= 0`` (or ``SAMPLE_DRAWS * samples`` were drawn), and the shield's solver run at each from the
      action bounds' corners and centre; the
      ``"sampled"`` result, never ``certified``, with the first state where no action was found as its
      counterexample.
    * Without ``state_bounds``: no certificate, with the reason.
    """
    low = np.asarray(low, dtype=np.float64).reshape(-1)
    high = np.asarray(high, dtype=np.float64).reshape(-1)
    barriers = tuple(barriers)
    dt = float(model.dt)
    static = all(not getattr(b, "time_varying", False) and getattr(b, "d_next", None) is None for b in barriers)
    zero_ok = bool(np.all((low <= 0) & (high >= 0)))
    declared_rest = getattr(model, "exact_rest", False)  # an integrator that rests exactly, as the env declares
    exact_rest = (getattr(model, "driftless", False) and (getattr(model, "integrator", None) is None or declared_rest)
                  and not np.any(getattr(model, "disturbance_bound", np.zeros(0))))
    if barriers and static and zero_ok and exact_rest:
        rest = (("the integrator leaves every state exactly where it is under u = 0 (declared: exact_rest; checked "
                 "at its state bounds' centre, corners and 64 draws)",) if declared_rest else ())
        return Certificate(True, "zero-action", f"u = 0 leaves the driftless plant where it is, so every row of the "
                           f"{len(barriers)} barriers holds on the safe set",
                           assumptions=NONLINEAR_ASSUMPTIONS[:2] + rest, dt=dt)
    bounds = getattr(model, "state_bounds", None)
    if bounds is None:
        return no_certificate("a nonlinear model without state_bounds: nothing to sample the shield's feasibility on")
    if not barriers or not static:
        return no_certificate("the barriers move with time: a sample of states says nothing of later steps")
    filter = filter or NonlinearCBFFilter(model, low, high, alpha=alpha)
    unclosed = ""
    if (getattr(model, "step_jacobian_bounds", None) is not None
            and all(getattr(b, "gradient_bounds", None) is not None for b in barriers)):
        check_declared_derivatives(model, barriers, low, high)  # a false declaration would prove a false claim
        proof = _cached_proof(filter, barriers, bounds, max_cells)
        if proof.proven or proof.counterexample is not None:
            return _cell_certificate(proof, filter, barriers, bounds, dt)
        unclosed = (f"the proof on cells did not close ({proof.cells} cells; unsettled near "
                    f"{np.array2string(cast(np.ndarray, proof.unsettled), precision=4)}); ")
    rng = np.random.default_rng(seed)
    starts = [0.5 * (low + high)] + [np.array(corner) for corner in itertools.product(*zip(low, high))]
    inside = infeasible = drawn = 0
    counterexample = None
    while inside < samples and drawn < SAMPLE_DRAWS * samples:
        states = rng.uniform(bounds[0], bounds[1], size=(samples, model.state_dim))
        drawn += samples
        for state in states:
            spec = SafetySpec(barriers, state=state)
            filter.reset()
            residuals, _, _ = filter.rows_at(state, spec)
            if np.any(residuals.stages < 0):
                continue
            inside += 1
            if not any(filter.certify(state, u0.astype(filter.action_dtype), spec)[1]["feasible"] for u0 in starts):
                infeasible += 1
                counterexample = state if counterexample is None else counterexample
            if inside == samples:
                break
    filter.reset()
    assumptions = NONLINEAR_ASSUMPTIONS + ("feasibility between the sampled states (not proven: a sample)",)
    if counterexample is not None:
        return Certificate(False, "sampled", f"{unclosed}the shield found no safe action at {infeasible} of "
                           f"{inside} sampled states of the kept set", assumptions=assumptions,
                           counterexample=counterexample, conflicting_rows=tuple(b.name for b in barriers), dt=dt)
    if not inside:
        return no_certificate(f"none of {drawn} states drawn in state_bounds lies in the kept set")
    return Certificate(False, "sampled", f"{unclosed}the shield found a safe action at every one of {inside} "
                       f"states drawn in the kept set ({drawn} drawn in state_bounds); a sample, not a proof",
                       assumptions=assumptions, dt=dt)




def _bytes(value: Any) -> bytes:
    return np.asarray(value, dtype=np.float64).tobytes()


def _proof_key(filter: NonlinearCBFFilter, barriers: tuple, bounds: tuple, max_cells: int) -> tuple | None:
    """What a proof on cells depends on, by value: the model's and every barrier's ``key``, and every number the
    filter's rows and solver read. ``None`` (not cached) when the model or a barrier has no key, or when action
    wrappers lie below the shield (their arithmetic is not named by a key)."""
    model = filter.model
    model_key = getattr(model, "key", None)
    if callable(model_key):
        model_key = model_key()
        try:
            hash(model_key)
        except TypeError:
            raise TypeError(f"certify: the model's key() must return a hashable value, got "
                            f"{type(model_key).__name__}") from None
    barrier_keys = [getattr(b, "key", None) for b in barriers]
    if model_key is None or any(key is None for key in barrier_keys) or filter.executor is not None:
        return None
    jacobian_bounds = model.step_jacobian_bounds
    plant = (type(model).__name__, model_key, float(model.dt), getattr(model, "substeps", None),
             getattr(model, "integrator", None) is None, _bytes(model.E), _bytes(model.disturbance_bound),
             _bytes(bounds[0]), _bytes(bounds[1]), _bytes(jacobian_bounds[0]), _bytes(jacobian_bounds[1]))
    rows = tuple((type(b).__name__, key, b.name, b.alpha, b.relative_degree, _bytes(b.gradient_bounds[0]),
                  _bytes(b.gradient_bounds[1])) for b, key in zip(barriers, barrier_keys))
    qp = filter.qp
    backup = None if qp.backup_action is None else _bytes(qp.backup_action)
    solver = (_bytes(qp.low), _bytes(qp.high), qp.solver, float(qp.slack_weight), backup, filter.action_dtype.str,
              filter._ulp, repr(filter.alpha), filter.max_iterations, filter._derivative.relative_step)
    return plant, rows, solver, max_cells


def _cached_proof(filter: NonlinearCBFFilter, barriers: tuple, bounds: tuple, max_cells: int) -> CellProof:
    """:func:`~shields.certificate.cell_proof.prove_on_cells` on the model's ``state_bounds``, once per
    :func:`_proof_key`."""
    key = _proof_key(filter, barriers, bounds, max_cells)
    cached = None if key is None else CELL_PROOFS.get(key)
    if cached is not None:
        proof, degrees = cached
        filter._degrees.update(degrees)
        return proof
    proof = prove_on_cells(filter, barriers, bounds[0], bounds[1], max_cells=max_cells)
    if key is not None:
        CELL_PROOFS[key] = (proof, dict(filter._degrees))
    return proof


CELL_ASSUMPTIONS = NONLINEAR_ASSUMPTIONS[:2] + (
    "the episode starts in the kept set: in the model's state_bounds, every chain stage psi_i >= 0",
    "the step's Jacobian and the barriers' gradients lie within their declared bounds (step_jacobian_bounds, "
    "gradient_bounds) at every state (checked at the state bounds' centre, corners and 64 draws, each at the action "
    "bounds' centre and corners: shields.certificate.declarations)",
)


def _cell_certificate(proof: CellProof, filter: NonlinearCBFFilter, barriers: tuple, bounds: tuple,
                      dt: float) -> Certificate:
    """The ``"lipschitz-cells"`` certificate of a closed proof or of its counterexample."""
    counted = f"{proof.cells} cells: {proof.proven_cells} proven, {proof.missed_cells} outside the kept set"
    if proof.counterexample is not None:
        return Certificate(False, "lipschitz-cells", f"at a state of the kept set no action was found that satisfies "
                           f"every row, nor by the shield's solver from the action box's centre and corners "
                           f"({counted} before it)", assumptions=CELL_ASSUMPTIONS,
                           counterexample=proof.counterexample, conflicting_rows=tuple(b.name for b in barriers),
                           dt=dt)
    own = NonlinearCBFFilter(filter.model, filter.qp.low, filter.qp.high, alpha=filter.alpha,
                             action_dtype=filter.action_dtype)  # contains() must not touch the shield's state
    own._degrees = dict(filter._degrees)  # the relative degrees the proof used
    region = ChainSet(own, barriers, np.asarray(bounds[0], dtype=np.float64), np.asarray(bounds[1], dtype=np.float64))
    return Certificate(True, "lipschitz-cells", f"at every state of the kept set an admissible action satisfies "
                       f"every row, with the next state in state_bounds ({counted})", assumptions=CELL_ASSUMPTIONS,
                       dt=dt, region=region)
