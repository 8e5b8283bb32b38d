"""``CBFShield``: the zeroing-CBF safety filter of §3.3.1 / §4.2.2, exact for the simulator as stepped.

The continuous-time ZCBF condition (3.5)/(4.7)/(5.3), ``dh/dt + alpha h >= 0``, keeps ``h >= 0`` in
continuous time; an environment that holds ``u`` over a step of ``dt`` seconds can still cross the
boundary between two checks. This shield therefore imposes the *discrete-time* condition
``h(x+) >= (1 - gamma) h(x)``, ``gamma = 1 - exp(-alpha dt)``, on the exact zero-order-hold model, with the
discrete-time high-order chain where the relative degree exceeds 1 (the rows: :mod:`shields.core.rows`).

What it reads of the env (:mod:`safe_envs.spec`): ``model`` (a :class:`~safe_envs.spec.LinearModel`, at
construction), ``safety`` (barriers and true state, every step) and the action space's bounds.

Example:
    >>> import gymnasium as gym, safe_envs
    >>> from shields import CBFShield
    >>> env = CBFShield(gym.make("LinearExploration-v0"))
    >>> obs, info = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    >>> sorted(info["shield"])[:3]
    ['certified', 'correction', 'feasible']
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium.utils import RecordConstructorArgs

from safe_envs.spec import ControlAffineModel, LinearModel, SafetySpec, read_contract
from shields.base import FilterInputCheck, ShieldReport, ShieldWrapper, float_margin, make_report, verified_action
from shields.certificate import Certificate, MovingSubset, Polytope, barriers_key, shield_plan
from shields.certificate.types import Keep
from shields.core import compiled
from shields.core.gains import barrier_gain, validate_alpha
from shields.core.qp import ProjectionQP, clip_to_interval
from shields.core.rows import CBFRows, MovingSetRows, SetRows, StackedRows
from shields.core.tolerances import ROUNDING_MARGIN
from shields.core.types import Gains, Kernel, Solver
from shields.filters.nonlinear import NonlinearCBFFilter, certify_nonlinear, needs_nonlinear_filter
from shields.transforms import ActionTransform

__all__ = ["CBFFilter", "CBFShield", "certified_gains", "certify"]


class CBFFilter:
    """The CBF-QP as a plain object: ``certify(state, action, spec) -> (safe_action, report)``.

    Args:
        model: the known plant (:class:`~safe_envs.spec.LinearModel`).
        low, high: action bounds.
        alpha: class-K gain(s) ``alpha`` (1/s): a number for every barrier, a sequence (one per barrier,
            in the spec's order) or a dict by barrier name; ``None`` uses each barrier's own ``alpha``
            when it has one (the thesis' tables, set by the env), else ``DEFAULT_ALPHA``.
        solver: ``"auto"``, ``"closed-form"``, ``"daqp"`` or ``"osqp"`` (see :mod:`shields.core.qp`).
        slack_weight: weight of the slack in the least-violating QP when the CBF-QP is infeasible.
        backup_action: applied when even the slack QP fails.
        action_dtype: dtype the action is executed in; the QP's rows are tightened by two ulps of it so
            that the rounded action still satisfies them.
        invariant_set: a control-invariant :class:`~shields.certificate.Polytope` inside the safe set to keep
            instead of the barriers' chains: the rows say "the next state is in it"
            (:class:`shields.core.rows.SetRows`); or a :class:`~shields.certificate.MovingSubset`, each moving barrier's
            viable set, kept by "the next
            state and offset are in it" (:class:`shields.core.rows.MovingSetRows`).
        kernel: the one-input closed form's implementation (:data:`shields.core.compiled.KERNELS`): ``"auto"``
            compiled when numba is installed, ``"numba"``, or ``"numpy"`` (plain Python floats). Both give the
            same actions bit for bit (:func:`shields.core._compiled_loops.scalar_certify`; tested).
    """

    learns = False
    executor: ActionTransform | None = None
    """Set by the shield when action wrappers lie below it (:mod:`shields.transforms`)."""

    def __init__(
        self,
        model: LinearModel,
        low,
        high,
        alpha=None,
        solver: Solver = "auto",
        slack_weight: float = 1e6,
        backup_action=None,
        action_dtype=np.float32,
        invariant_set: Polytope | MovingSubset | None = None,
        kernel: Kernel = "auto",
    ):
        if not isinstance(model, LinearModel):
            raise TypeError(
                f"CBFShield needs a safe_envs.spec.LinearModel as the env's model, got {type(model).__name__}"
            )
        self.model = model
        self._inputs = FilterInputCheck("CBFFilter", low, high)
        self.qp = ProjectionQP(np.asarray(low, dtype=np.float64).reshape(-1),
                              np.asarray(high, dtype=np.float64).reshape(-1), solver=solver,
                              slack_weight=slack_weight, backup_action=backup_action)
        if self.qp.action_dim != model.action_dim:
            raise ValueError(
                f"CBFShield: the action space has {self.qp.action_dim} inputs, the model {model.action_dim}"
            )
        validate_alpha(alpha)
        self.alpha = alpha
        self.invariant_set = invariant_set
        action_bound = np.maximum(np.abs(self.qp.low), np.abs(self.qp.high))
        self.rows: CBFRows
        if invariant_set is None:
            self.rows = CBFRows(model, alpha, action_bound)
        elif isinstance(invariant_set, MovingSubset):
            self.rows = MovingSetRows(model, invariant_set.sets)
        else:
            self.rows = SetRows(model, invariant_set.A, invariant_set.b)
        self.action_dtype = np.dtype(action_dtype)
        self._round_scalar = self.action_dtype.type  # a float to the action dtype (the closed form's nominal)
        self._ulp = float_margin(self.action_dtype, self.qp.low, self.qp.high)
        self._scalar_path = self.qp.action_dim == 1 and self.qp.solver in ("auto", "closed-form")
        self._low_scalar = float(self.qp.low[0])
        self._high_scalar = float(self.qp.high[0])
        self._low_exec = float(self.qp.low.astype(self.action_dtype)[0])
        self._high_exec = float(self.qp.high.astype(self.action_dtype)[0])
        self.kernel = kernel
        self._compiled = compiled.compiles(kernel, self.action_dtype, "CBFFilter") and self._scalar_path
        if self._compiled:
            from shields.core._compiled_loops import scalar_certify

            self._scalar_certify = scalar_certify
            self._scalar_bounds = (self._low_scalar, self._high_scalar, self._low_exec, self._high_exec, self._ulp,
                                   self.action_dtype == np.float32)

    def gain(self, index: int, barrier) -> float:
        """Class-K gain ``alpha`` (1/s) for the ``index``-th barrier of the spec."""
        return self.rows.gain(index, barrier)

    def reset(self) -> None:
        """Forget solver warm starts."""
        self.qp.reset()

    def observe(self, state: Any, action: np.ndarray, next_spec: SafetySpec) -> None:
        """Nothing to learn: the model is known."""

    def stacked(self, barriers) -> StackedRows | None:
        """The stacked rows of a set of affine barriers (see :meth:`shields.core.rows.CBFRows.stacked`)."""
        return self.rows.stacked(barriers)

    def constraints(self, state: np.ndarray, barriers):
        """Rows ``(G, b)`` of ``G u >= b`` for the barriers at ``state`` (before float tightening)."""
        return self.rows.rows(state, barriers)

    # ------------------------------------------------------------------ the filter
    def certify(self, state: np.ndarray, action: np.ndarray, spec: SafetySpec) -> tuple[np.ndarray, ShieldReport]:
        """:meth:`certify_checked` on ``action`` checked as its shield checks it: finite and of the bounds' size
        (:class:`~shields.InvalidActionError` otherwise), clipped into the bounds."""
        return self.certify_checked(state, self._inputs(action), spec)

    def certify_checked(self, state: np.ndarray, action: np.ndarray,
                        spec: SafetySpec) -> tuple[np.ndarray, ShieldReport]:
        """The safe action nearest to ``action`` under ``spec``'s barriers at ``state``, and its report.

        ``action`` is checked as :class:`~shields.ShieldWrapper` checks it (finite, of the bounds' size: else
        :class:`~shields.InvalidActionError`; clipped into the bounds). The returned action is of ``action_dtype``
        and, when ``report["feasible"]``, satisfies every row as executed.
        """
        start = time.perf_counter()
        barriers = spec.barriers
        if self._scalar_path and self.executor is None:
            fast = self._certify_scalar(state, action, barriers, start)
            if fast is not None:
                return fast
        u_nom = np.asarray(action, dtype=self.action_dtype).astype(np.float64)
        G, b = self.rows.rows(state, barriers)
        u_exec, feasible, solver = verified_action(self.qp, u_nom, G, b, self._ulp, self.action_dtype, self.executor)
        u_safe = u_exec.astype(np.float64)
        residual = float((G.dot(u_safe) - b).min()) if len(b) else math.inf
        return u_exec, make_report(u_nom, u_safe, feasible, start, solver, residual)

    def _certify_scalar(self, state, action, barriers, start):
        """One input, affine barriers: the same interval clip as the QP path, in plain floats.

        Returns ``None`` whenever the general path is needed (a zero row, an empty interval, an executed action
        that does not verify), so the result is always the one :meth:`certify`'s general path would give.
        """
        stack = self.rows.stacked(barriers)
        if stack is None:
            return None
        if self._compiled:
            return self._certify_scalar_compiled(stack, state, action, barriers, start)
        x = (state if isinstance(state, np.ndarray) and state.dtype == np.float64
             else np.asarray(state, dtype=np.float64)).tolist()
        d, d_next = self.rows.scalar_offsets(barriers)
        b = []
        for K_row, f_d, f_next, robust, owner in stack.rows_scalar:
            # the same operations, in the same order, as CBFRows.offsets: bit-identical rows
            Kx = x[0] * K_row[0]
            for x_k, K_k in zip(x[1:], K_row[1:]):
                Kx = Kx + x_k * K_k
            b.append(Kx + f_d * d[owner] + f_next * d_next[owner] + robust)
        u0 = self._scalar_nominal(action)
        rows = list(zip(stack.a_scalar, b))
        tol = ROUNDING_MARGIN  # rows must hold by the rounding margin (qp.holds), never within a tolerance below 0
        if self._low_scalar <= u0 <= self._high_scalar and all(
                a * u0 - bi >= tol * (1.0 + abs(a * u0) + abs(bi)) for a, bi in rows):
            u_exec, solver = u0, "none"
        else:
            ulp = self._ulp
            clipped = clip_to_interval(u0, stack.a_scalar, [bi + ulp * abs(a) for a, bi in rows],
                                       self._low_scalar, self._high_scalar)
            if clipped is None:
                return None
            executed = float(np.asarray(clipped, dtype=self.action_dtype))
            u_exec = min(max(executed, self._low_exec), self._high_exec)
            if not all(a * u_exec - bi >= tol * (1.0 + abs(a * u_exec) + abs(bi)) for a, bi in rows):
                return None
            solver = "closed-form"
        return self._scalar_answer(u0, u_exec, solver, min((a * u_exec - bi for a, bi in rows), default=math.inf),
                                   start)

    def _scalar_answer(self, u0: float, u_exec: float, solver: str, min_residual: float, start: float):
        """The closed form's executed action and report (a feasible step)."""
        correction = abs(u_exec - u0)
        report: ShieldReport = {
            "u_nominal": np.array([u0]),
            "u_safe": np.array([u_exec]),
            "intervened": correction > 0.0,
            "correction": correction,
            "feasible": True,
            "solve_time_s": time.perf_counter() - start,
            "solver": solver,
            "min_residual": min_residual,
        }
        return np.array([u_exec], dtype=self.action_dtype), report

    def _scalar_nominal(self, action) -> float:
        """The nominal action of one input as a float of the action dtype."""
        return float(self._round_scalar(action.item(0)) if isinstance(action, np.ndarray) and action.ndim == 1
                     else np.asarray(action, dtype=self.action_dtype).reshape(-1)[0])

    def _certify_scalar_compiled(self, stack, state, action, barriers, start):
        """:meth:`_certify_scalar` through its compiled twin (:func:`shields.core._compiled_loops.scalar_certify`)."""
        x = state if isinstance(state, np.ndarray) and state.dtype == np.float64 and state.flags.c_contiguous \
            else np.ascontiguousarray(state, dtype=np.float64)
        d, d_next = self.rows.array_offsets(barriers)
        u0 = self._scalar_nominal(action)
        status, u_exec, min_residual = self._scalar_certify(stack.table_scalar, stack.owner_scalar, x.reshape(-1), d,
                                                            d_next, u0, *self._scalar_bounds)
        if status < 0:
            return None
        return self._scalar_answer(u0, u_exec, "none" if status == 0 else "closed-form", min_residual, start)


class CBFShield(ShieldWrapper, RecordConstructorArgs):
    """Wrap any env with ``.safety`` and a known model in a CBF safety filter.

    With a :class:`~safe_envs.spec.LinearModel` and affine or distance barriers, the filter is
    :class:`CBFFilter` (exact rows, certificates of :mod:`shields.certificate`). With a
    :class:`~safe_envs.spec.ControlAffineModel`, or any :class:`~safe_envs.spec.Barrier` among the env's static
    barriers, it is :class:`shields.filters.nonlinear.NonlinearCBFFilter` (every action checked on the model's own step;
    its certificate is :func:`shields.filters.nonlinear.certify_nonlinear`'s).

    At each step the agent's action ``u_nom`` is clipped into the action space (documented behaviour:
    SB3 policies can propose out-of-bounds actions), replaced by the solution of the CBF-QP
    ``argmin ||u - u_nom||^2`` s.t. the discrete-time CBF rows and the bounds, and the env is stepped with
    it. ``info["shield"]`` reports ``u_nominal``, ``u_safe``, ``intervened``, ``correction``
    (``||u_safe - u_nom||``), ``feasible``, ``solve_time_s``, ``solver`` (path used, ``"none"`` when the
    nominal action was already safe), ``min_residual``, and the running counts ``interventions`` and
    ``infeasible_steps`` (also attributes of the wrapper). ``info["env_reward"]`` is the env's own reward,
    before the intervention penalty (or any outer reward shaping).

    Args:
        env: the env to protect.
        alpha: class-K gain(s), see :class:`CBFFilter`.
        solver: QP path, see :mod:`shields.core.qp`.
        intervention_penalty: ``k`` in ``reward - k ||u_safe - u_nom||^2``, default 0 (reward unchanged).
        slack_weight: weight of the slack when the CBF-QP is infeasible.
        backup_action: the action applied when even the slack QP fails (default zeros).
        keep: what the shield keeps (:func:`shields.certificate.shield_plan`). ``"auto"`` (default): the
            barriers' CBF rows when the QP is proven feasible on the whole set they keep, otherwise a certified
            control-invariant subset of the safe set when one is found (lane keeping; for moving barriers, each
            headway's viable set within the env's ``operating_box``: the urban crossing), otherwise the barriers'
            rows with an :class:`~shields.certificate.UncertifiedShieldWarning`. ``"barriers"``: always the
            barriers' rows; ``"subset"``: always the subset; or a :class:`~shields.certificate.Polytope`.
            :attr:`certificate` says what was proven and ``info["shield"]["certified"]`` whether it holds at
            the step's state.
        between_samples: keep ``h >= 0`` along the whole step under the held action, not only at the samples:
            ``True`` (10 sub-intervals) or their number ``K``; it needs ``rate_bound``, a bound on ``|dh/dt|``
            along every motion a step can make (h units per second; one, or one per barrier), and takes the
            nonlinear filter (:mod:`shields.filters.between_samples`). Default ``None``: the rows hold at the
            samples.
        rate_bound: see ``between_samples``.
        kernel: the closed form's implementation, as for :class:`CBFFilter` (a linear model's one input; the same
            actions either way).

    Raises:
        ValueError: on a NaN, inf or wrong-shaped action (naming the shield and showing the action).
        TypeError: when the env's model is neither a ``LinearModel`` nor a ``ControlAffineModel``.

    SB3 stores the agent's *proposed* action in its replay buffer; ``info["shield"]["u_safe"]`` is the
    executed one for users who want the other reading.

    Reads of the env: ``model`` (at construction), ``safety`` (every step), the action space.
    """

    filter: CBFFilter

    def __init__(
        self,
        env: gym.Env,
        alpha=None,
        solver: Solver = "auto",
        intervention_penalty: float = 0.0,
        slack_weight: float = 1e6,
        backup_action=None,
        keep="auto",
        kernel: Kernel = "auto",
        between_samples=None,
        rate_bound=None,
    ):
        RecordConstructorArgs.__init__(
            self,
            keep=keep,
            kernel=kernel,
            between_samples=between_samples,
            rate_bound=rate_bound,
            alpha=alpha,
            solver=solver,
            intervention_penalty=intervention_penalty,
            slack_weight=slack_weight,
            backup_action=backup_action,
        )
        transform = ShieldWrapper.check_env(env, type(self).__name__)
        space = transform.model_space
        if read_contract(env, "forecasts_barriers", type(self).__name__, required=False) is False:
            raise TypeError(f"CBFShield: {type(env.unwrapped).__name__}'s barriers move without a forecast of their "
                            f"next offset (forecasts_barriers is False), which the discrete-time CBF condition needs; "
                            f"use LZCBFShield, which learns the other agents' motion")
        model = read_contract(env, "model", type(self).__name__, required=False)
        if not isinstance(model, (LinearModel, ControlAffineModel)):
            raise TypeError(f"CBFShield needs a safe_envs.spec.LinearModel or ControlAffineModel as the env's model, "
                            f"got {type(model).__name__}")
        low, high = space.low.reshape(-1).astype(np.float64), space.high.reshape(-1).astype(np.float64)
        static = tuple(read_contract(env, "barriers", type(self).__name__, required=False) or ())
        if needs_nonlinear_filter(model, static) or between_samples not in (None, False):
            if keep not in ("auto", "barriers"):
                raise ValueError(f"CBFShield: keep={keep!r} needs a LinearModel with affine barriers (a certified "
                                 f"invariant polytope); on a nonlinear model or barrier use keep='auto' or 'barriers'")
            nonlinear = NonlinearCBFFilter(model, low, high, alpha=alpha, solver=solver, slack_weight=slack_weight,
                                           backup_action=None if backup_action is None else
                                           np.asarray(backup_action).reshape(-1), action_dtype=space.dtype,
                                           between_samples=between_samples, rate_bound=rate_bound)
            nonlinear._ulp = max(nonlinear._ulp, transform.margin)
            if not transform.identity:  # the certificate's actions are executed through the wrappers
                nonlinear.executor = transform
            kept = static if nonlinear.between is None else nonlinear.between.tightened(static)  # (h - mu)
            certificate = certify_nonlinear(model, kept, low, high, alpha=alpha, filter=nonlinear)
            if certificate.method != "none":
                certificate = dataclasses.replace(certificate, barrier_key=barriers_key(static))
            if nonlinear.between is not None:  # what the between-samples guarantee rests on, in the certificate
                between = nonlinear.between
                certificate = dataclasses.replace(certificate, assumptions=(*certificate.assumptions, (
                    f"between samples: |dh/dt| <= rate_bound ({between.rate_bound}) along every step, h >= 0 at "
                    f"{between.points + 1} points of each with the margin rate_bound dt / {2 * between.points} "
                    "(checked on each executed step, not proven)")))
            if certificate.certified and certificate.region is not None:
                nonlinear.region_certificate = certificate
            elif certificate.certified and certificate.method == "zero-action":
                nonlinear.rest_certificate = certificate
            ShieldWrapper.__init__(self, env, nonlinear, intervention_penalty, certificate=certificate)
            return
        margin = max(float_margin(space.dtype, low, high), transform.margin)
        certificate, invariant_set = shield_plan(env, model, low, high, alpha, margin, keep, type(self).__name__)
        filter = CBFFilter(
            cast(LinearModel, model),  # a ControlAffineModel took the nonlinear path above
            space.low.reshape(-1).astype(np.float64),
            space.high.reshape(-1).astype(np.float64),
            alpha=alpha,
            solver=solver,
            slack_weight=slack_weight,
            backup_action=None if backup_action is None else np.asarray(backup_action).reshape(-1),
            action_dtype=space.dtype,
            invariant_set=invariant_set,
            kernel=kernel,
        )
        if isinstance(filter.rows, SetRows):
            filter.rows.certified = certificate
        ShieldWrapper.__init__(self, env, filter, intervention_penalty, certificate=certificate)


def certify(env: gym.Env, alpha: Gains = None, keep: Keep = "auto", margin: float | None = None) -> Certificate:
    """The certificate :class:`~shields.CBFShield` computes on ``env`` (``model``, static ``barriers``, bounds).

    Args:
        env: an env with the contract's ``model`` and ``barriers`` (static: readable before reset).
        alpha: the shield's gains (default: each barrier's own).
        keep: what the shield keeps (:func:`shield_plan`): ``"auto"``, ``"barriers"``, ``"subset"`` or a set.
        margin: the float margin certified (default: the shield's, two ulps of the action dtype).
    """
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
                    alpha: Gains = None) -> list[tuple[float, Certificate]]:
    """:func:`certify` with every barrier's gain multiplied by each of ``scales``: ``[(scale, certificate)]``."""
    barriers = tuple(read_contract(env, "barriers", "certified_gains"))
    base = [barrier_gain(alpha, i, b) for i, b in enumerate(barriers)]
    return [(float(scale), certify(env, alpha=[g * scale for g in base], keep="barriers")) for scale in scales]
