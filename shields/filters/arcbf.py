"""``ARCBFShield``: the adaptive robustified CBF of §3.4.3-3.4.4, safe while it learns the plant.

The shield knows the barriers, ``dt``, an initial guess ``(A0, B0)`` and a prior bound on its error, and learns
``[A, B]`` with :class:`~shields.filters.identifier.ExperienceReplayIdentifier` from the states it sees and the actions
it applies. It never reads ``env.unwrapped.model``.

The constraint. (3.32)/(3.34) is the continuous-time condition ``dh/dx (G psi_hat) - ||dh/dx G|| a + alpha h
>= 0``; like :class:`~shields.CBFShield`, this shield imposes its sampled form on the env as stepped. With
``M = [[A, B], [0, 0]]``, its estimate ``M_hat`` and an element-wise bound ``|M - M_hat| <= E`` (by default
the centre and half-width of the box of models both the prior and the identifier's data allow),
the ZOH matrices satisfy, element-wise,

    |expm(M dt) - expm(M_hat dt)| <= expm((|M_hat| + E) dt) - expm(|M_hat| dt) =: [Dx, Du]

(each power ``(M_hat + E~)^k - M_hat^k`` is a sum of products with at least one ``E~`` factor). For an affine
barrier ``h = c x + d`` the worst case of ``h(x+)`` over the models the bound allows is therefore at least
``c (Ad_hat x + Bd_hat u) + d_next - |c| (Dx |x| + Du |u|)``, and the row

    c Bd_hat u - |c| Du t >= (1 - gamma) h(x) - c Ad_hat x - d_next + |c| Dx |x|,   t >= u, t >= -u,

with ``gamma = 1 - exp(-alpha dt)`` keeps ``h >= 0`` for the true plant whenever the bound holds. This is the
element-wise form (3.39) of the thesis, with ``|u|`` lifted exactly (the coefficient of ``t`` is
non-positive, so ``t = |u|`` at the optimum) instead of Remark 3.8's ``sgn(u) u``. For one input each row is
an interval in ``u`` and the QP is a clip (closed form); otherwise DAQP solves the lifted QP in ``(u, t)``.

The bound. By default (``bound="data"``) it is the identifier's data bound (see
:mod:`shields.filters.identifier`): valid whenever the prior bound is. ``bound="schedule"`` uses the thesis'
``w_bar(t) = w_bar(0) e^{-rate t}`` of Table 3.1 instead, ``t`` the time the shield has run: it is valid only if
the identifier really converges at that rate, which nothing checks.

The optional CLF (3.31)/(3.35) (``clf=True``): ``V = x' P x`` with ``P`` the solution of the Lyapunov
equation of the estimated closed loop ``A_hat - B_hat K_hat`` (``K_hat`` the LQR gain of the estimate, Q, R)
and the soft row ``dV/dt = 2 x' P (A_hat x + B_hat u) <= -lambda_min(Q) ||x||^2 + rho`` with the relaxation
``rho >= 0`` weighted by ``clf_weight`` (Table 3.1's ``H = diag(1, 10)``: weight 1 on ``u``, 10 on ``rho``).
Table 3.1's ``F = [1, -1]`` is not used: the text does not say what it multiplies.

Example:
    >>> import gymnasium as gym, safe_envs
    >>> from shields import ARCBFShield
    >>> env = ARCBFShield(gym.make("LinearExploration-v0"))
    >>> obs, info = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    >>> info["shield"]["identifier_rank_ok"], info["shield"]["feasible"]
    (False, True)
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import cast

import daqp
import gymnasium as gym
import numpy as np
import scipy.linalg
from gymnasium.utils import RecordConstructorArgs

from safe_envs.spec import SafetySpec, read_contract
from safe_envs.validation import require_positive
from shields.base import FilterInputCheck, ShieldReport, ShieldWrapper, execute, float_margin, make_report
from shields.certificate import KEEP_MODES, Certificate, certify_robust, no_certificate
from shields.certificate.robust_subset import robust_invariant_subset, subset_barriers
from shields.core.gains import barrier_gain, validate_alpha
from shields.core.rows import relative_degree, robust_zoh
from shields.core.tolerances import DAQP_PRIMAL_TOL, ROUNDING_MARGIN
from shields.core.types import KeepMode
from shields.filters.identifier import ExperienceReplayIdentifier
from shields.monitor import robust_monitor
from shields.transforms import ActionTransform

__all__ = ["ARCBFFilter", "ARCBFShield", "BOUNDS"]

BOUNDS = ("data", "schedule")
"""Where the model-error bound comes from (module docstring)."""
LIFT_WEIGHT = 1e-9
"""Hessian weight of the lifted ``t`` (DAQP needs a positive definite Hessian); it only pulls ``t`` to ``|u|``."""


def robust_interval(a: float, b: float, r: float):
    """``{u : a u - b |u| >= r}`` (``b >= 0``) as ``(lo, hi)``, or ``None`` when empty.

    ``a u - b |u|`` is concave and zero at 0 with slopes ``a + b`` left and ``a - b`` right of it. A finite
    end ``r / slope`` is computed with the slope made smaller in magnitude by ``8 eps (|a| + b)``, so that the
    interval is exact to rounding: evaluated in floats, ``a u - b |u|`` has an error of about
    ``|u| eps (|a| + b)``, which near a nearly flat slope (``|u|`` large) exceeds the row's tolerance; the
    shrunk slope keeps the end inside by more than that error. A slope within that amount of zero cannot
    reach ``r > 0`` reliably, and the interval is empty.
    """
    tiny = 8.0 * _EPS * (abs(a) + b)
    right, left = a - b, a + b
    if r <= 0.0:
        hi = math.inf if right >= 0.0 else r / (right - tiny)
        lo = -math.inf if left <= 0.0 else r / (left + tiny)
        return lo, hi
    if right > tiny:
        return r / (right - tiny), math.inf
    if left < -tiny:
        return -math.inf, r / (left + tiny)
    return None


_EPS = float(np.finfo(np.float64).eps)


class ARCBFFilter:
    """The AR-CBF QP as a plain object: ``certify(state, action, spec) -> (safe_action, report)``.

    ``observe(state, action, next_spec)`` feeds the identifier the transition (unless ``learn`` is false).

    Args:
        identifier: the model learner (its ``W`` and ``bound`` are read at every call).
        low, high: action bounds.
        alpha: class-K gain(s), as for :class:`~shields.CBFFilter`.
        bound: ``"data"`` or ``"schedule"`` (module docstring).
        schedule_rate: the rate (1/s) of the schedule (Table 3.1: 0.5).
        clf: add the CLF row (3.35).
        clf_weight: weight of the relaxation ``rho`` (Table 3.1: 10).
        Q, R: weights of the CLF's LQR gain and Lyapunov equation (Table 3.1: I, 1).
        slack_weight: weight of the slack when the AR-CBF rows are infeasible.
        backup_action: applied when even the slack QP fails (default zeros).
        action_dtype: dtype the action is executed in (rows are tightened by two of its ulps).
        learn: update the identifier from every observed step; ``False`` freezes the model.
    """

    learns = True
    executor: ActionTransform | None = None
    """Set by the shield when action wrappers lie below it (:mod:`shields.transforms`)."""
    kept_barriers: tuple | None = None
    """Set by the shield when it keeps a certified subset (:mod:`shields.certificate.robust_subset`): the subset's
    halfspaces, imposed instead of the env's barriers as "the next state is in the subset" for every model of the
    box."""
    kept_certificate: Certificate | None = None
    """The subset's certificate: the env's barriers must stay the ones it was built for."""

    def __init__(self, identifier: ExperienceReplayIdentifier, low, high, alpha=None, bound: str = "data",
                 schedule_rate: float = 0.5, clf: bool = False, clf_weight: float = 10.0, Q=None, R=None,
                 slack_weight: float = 1e6, backup_action=None, action_dtype=np.float32, learn: bool = True):
        if bound not in BOUNDS:
            raise ValueError(f"ARCBFShield: bound must be one of {BOUNDS}, got {bound!r}")
        for name, value in (("schedule_rate", schedule_rate), ("clf_weight", clf_weight),
                            ("slack_weight", slack_weight)):
            require_positive("ARCBFShield", name, value)
        validate_alpha(alpha)
        self.learn = bool(learn)
        self.identifier = identifier
        n, m = identifier.n, identifier.m
        self.low = np.asarray(low, dtype=np.float64).reshape(-1)
        self.high = np.asarray(high, dtype=np.float64).reshape(-1)
        self._inputs = FilterInputCheck("ARCBFFilter", self.low, self.high)
        if self.low.shape != (m,):
            raise ValueError(f"ARCBFShield: the action space has {self.low.size} inputs, the model guess {m}")
        backup = np.zeros(m) if backup_action is None else np.asarray(backup_action, dtype=np.float64).reshape(-1)
        if backup.shape != (m,) or not np.all(np.isfinite(backup)):
            raise ValueError(f"ARCBFShield: backup_action must be finite of shape ({m},), got {backup_action!r}")
        self.backup_action = np.clip(backup, self.low, self.high)
        self.alpha, self.bound, self.schedule_rate = alpha, bound, float(schedule_rate)
        self.clf, self.clf_weight, self.slack_weight = bool(clf), float(clf_weight), float(slack_weight)
        self.Q = np.eye(n) if Q is None else np.atleast_2d(np.asarray(Q, dtype=np.float64))
        self.R = np.eye(m) if R is None else np.atleast_2d(np.asarray(R, dtype=np.float64))
        if self.Q.shape != (n, n) or self.R.shape != (m, m):
            raise ValueError(f"ARCBFShield: need Q ({n}, {n}) and R ({m}, {m}), got {self.Q.shape}, {self.R.shape}")
        self.action_dtype = np.dtype(action_dtype)
        self._ulp = float_margin(self.action_dtype, self.low, self.high)
        self._lambda_q = float(np.min(np.linalg.eigvalsh(self.Q)))
        self._rows_cache: dict = {}

    def reset(self) -> None:
        """A new episode: the identifier's filters restart (its stack and estimate are kept)."""
        self.identifier.restart()

    def observe(self, state: np.ndarray, action: np.ndarray, next_spec: SafetySpec) -> None:
        """One transition for the identifier (skipped when ``learn`` is false or the next state is not finite)."""
        if not self.learn:
            return
        x_next = next_spec.state
        if np.all(np.isfinite(x_next)):
            self.identifier.update(state, action, x_next)

    # ------------------------------------------------------------------ the rows
    def model_set(self):
        """``(W_c, r)``: the estimate the rows use and the element-wise bound of its error.

        ``"data"``: the identifier's :meth:`~shields.filters.identifier.ExperienceReplayIdentifier.model_set` (prior box
        intersected with the data box). ``"schedule"``: ``W_hat`` with ``w_bar(0) e^{-rate t}``.
        """
        ident = self.identifier
        if self.bound == "schedule":
            return ident.W, ident.prior_bound * math.exp(-self.schedule_rate * ident.steps * ident.dt)
        return ident.model_set()

    def element_bound(self) -> np.ndarray:
        """The element-wise bound on ``|[A, B] - W_c|`` in use (n, n + m)."""
        return self.model_set()[1]

    def discrete_model(self):
        """``(Ad_hat, Bd_hat, Dx, Du)``: the estimate's ZOH matrices and their element-wise error bounds."""
        centre, radius = self.model_set()
        return robust_zoh(centre, radius, self.identifier.dt)

    def rows(self, state: np.ndarray, barriers):
        """``(a, b_t, r)``: row ``i`` reads ``a_i u - b_t_i |u| >= r_i`` (before float tightening)."""
        x = np.asarray(state, dtype=np.float64)
        m = self.identifier.m
        if not barriers:
            return np.zeros((0, m)), np.zeros((0, m)), np.zeros(0)
        C, C_abs, keep = self._barrier_rows(barriers)
        Ad, Bd, Dx, Du = self.discrete_model()
        d = np.array([b.d for b in barriers], dtype=np.float64)
        d_next = np.array([b.offset_next for b in barriers], dtype=np.float64)
        r = keep * (C @ x + d) - C @ (Ad @ x) - d_next + C_abs @ (Dx @ np.abs(x))
        return C @ Bd, C_abs @ Du, r

    def check_barriers(self, barriers) -> None:
        """``ValueError`` for a barrier that is not affine; ``TypeError`` for one of relative degree > 1 in the
        prior model (``c B0 = 0``): the rows (3.32)/(3.34) have no lever on ``u`` there, so every step near the
        boundary would be infeasible."""
        ident = self.identifier
        for barrier in barriers:
            if not getattr(barrier, "affine", False):
                raise ValueError(
                    f"ARCBFShield: barrier {barrier.name!r} is not affine; the AR-CBF rows need h = c x + d")
            degree = relative_degree(barrier.c, ident.W0[:, :ident.n], ident.W0[:, ident.n:])
            if degree != 1:
                raise TypeError(
                    f"ARCBFShield: barrier {barrier.name!r} has relative degree {degree} in the prior model "
                    f"(c B0 = 0); the AR-CBF rows (3.32)/(3.34) need relative degree 1. Use CBFShield with a known "
                    f"model, or a barrier that the input moves directly")

    def _barrier_rows(self, barriers):
        """Stacked normals ``C``, ``|C|`` and ``1 - gamma`` per barrier (cached by names, normals and gains). The
        kept subset's halfspaces carry their own gain (``inf``) and are one-step rows, of any relative degree."""
        subset = barriers is self.kept_barriers
        alpha = None if subset else self.alpha
        key = tuple((b.name, b.c.tobytes(), barrier_gain(alpha, i, b)) if getattr(b, "affine", False) else None
                    for i, b in enumerate(barriers))
        cached = self._rows_cache.get(key)
        if cached is None:
            if not subset:
                self.check_barriers(barriers)
            C = np.array([np.asarray(b.c, dtype=np.float64) for b in barriers])
            keep = np.array([math.exp(-barrier_gain(alpha, i, b) * self.identifier.dt)
                             for i, b in enumerate(barriers)])
            cached = self._rows_cache[key] = (C, np.abs(C), keep)
        return cached

    def clf_row(self, state: np.ndarray):
        """``(g, q)``: the CLF row ``g u - rho <= q`` of (3.35) on the current estimate, or ``None``."""
        ident = self.identifier
        x = np.asarray(state, dtype=np.float64)
        try:
            P_are = scipy.linalg.solve_continuous_are(ident.A, ident.B, self.Q, self.R)
            K = np.linalg.solve(self.R, ident.B.T @ P_are)
            closed = ident.A - ident.B @ K
            if np.max(np.linalg.eigvals(closed).real) >= 0:
                return None
            P = scipy.linalg.solve_continuous_lyapunov(closed.T, -self.Q)
        except (np.linalg.LinAlgError, ValueError):
            return None
        # dV/dt = 2 x'P (A x + B u) <= -lambda_min(Q) |x|^2 + rho
        g = 2.0 * (x @ P @ ident.B)
        q = -self._lambda_q * float(x @ x) - 2.0 * float(x @ P @ ident.A @ x)
        return g, q

    @staticmethod
    def residuals(u: np.ndarray, a: np.ndarray, b_t: np.ndarray, r: np.ndarray) -> np.ndarray:
        """``a u - b_t |u| - r`` per row (>= 0 is satisfied)."""
        return a @ u - b_t @ np.abs(u) - r

    def _ok(self, u: np.ndarray, a, b_t, r) -> bool:
        if np.any(u < self.low) or np.any(u > self.high):
            return False
        size = 1.0 + np.abs(a) @ np.abs(u) + b_t @ np.abs(u) + np.abs(r)
        return bool(np.all(self.residuals(u, a, b_t, r) >= ROUNDING_MARGIN * size))  # no tolerance below 0

    # ------------------------------------------------------------------ the filter
    def certify(self, state: np.ndarray, action: np.ndarray, spec: SafetySpec) -> tuple[np.ndarray, ShieldReport]:
        """:meth:`certify_checked` on ``action`` checked as its shield checks it: finite and of the bounds' size
        (:class:`~shields.InvalidActionError` otherwise), clipped into the bounds."""
        return self.certify_checked(state, self._inputs(action), spec)

    def certify_checked(self, state: np.ndarray, action: np.ndarray,
                        spec: SafetySpec) -> tuple[np.ndarray, ShieldReport]:
        """The safe action nearest to ``action`` under the AR-CBF rows (and the CLF row), and a report."""
        start = time.perf_counter()
        barriers = spec.barriers if self.kept_barriers is None else self._kept(spec.barriers)
        u_nom = np.asarray(action, dtype=self.action_dtype).astype(np.float64).reshape(-1)
        a, b_t, r = self.rows(state, barriers)
        clf = self.clf_row(state) if self.clf else None
        rho = 0.0
        passed = self._execute(u_nom)
        if clf is None and self._ok(passed.astype(np.float64), a, b_t, r):
            u_exec, solver = passed, "none"
        else:
            tight = r + self._ulp * (np.abs(a).sum(axis=1) + b_t.sum(axis=1))
            u, rho, solver = self._solve(u_nom, a, b_t, tight, clf)
            if u is None or not self._ok(u, a, b_t, r):
                u, solver = self._least_violating(u_nom, a, b_t, tight), "slack"
            u_exec = self._execute(u)
        u_safe = u_exec.astype(np.float64)
        residual = float(np.min(self.residuals(u_safe, a, b_t, r))) if len(r) else math.inf
        report = make_report(u_nom, u_safe, self._ok(u_safe, a, b_t, r), start, solver, residual)
        report["clf_relaxation"], report["bound"] = float(rho), self.bound
        report.update(self.identifier.report())  # type: ignore[typeddict-item]
        report["error_bound"] = float(np.linalg.norm(self.element_bound()))
        return u_exec, report

    def _kept(self, barriers) -> tuple:
        """The subset's rows, while the env's barriers are the ones it was certified for; else ``ValueError``."""
        if self.kept_certificate is not None and not self.kept_certificate.covers(barriers):
            raise ValueError("ARCBFShield: the invariant subset was certified for the env's static affine barriers, "
                             f"and the env now gives others ({[b.name for b in barriers]}); build the shield again "
                             "for them, or use keep='barriers'")
        return cast(tuple, self.kept_barriers)

    def _execute(self, u: np.ndarray) -> np.ndarray:
        """``u`` as executed: in the action dtype, or through the action wrappers below the shield."""
        if self.executor is not None:
            return self.executor.execute(u)
        return execute(u, self.low, self.high, self.action_dtype)

    def _solve(self, u_nom, a, b_t, r, clf):
        """Closed form (one input, no CLF) or the lifted QP in ``(u, t[, rho])`` by DAQP."""
        m = len(u_nom)
        if m == 1 and clf is None:
            lo, hi = float(self.low[0]), float(self.high[0])
            for a_i, b_i, r_i in zip(a[:, 0], b_t[:, 0], r):
                interval = robust_interval(float(a_i), float(b_i), float(r_i))
                if interval is None:
                    return None, 0.0, "closed-form"
                lo, hi = max(lo, interval[0]), min(hi, interval[1])
            if lo > hi:
                return None, 0.0, "closed-form"
            return np.array([min(max(float(u_nom[0]), lo), hi)]), 0.0, "closed-form"
        return self._lifted_qp(u_nom, a, b_t, r, clf, slack=False)

    def _lifted_qp(self, u_nom, a, b_t, r, clf, slack: bool):
        """``min |u - u_nom|^2 (+ w rho^2) (+ w_s s^2)`` over ``z = (u, t, [rho], [s])`` subject to the rows."""
        m, rows = len(u_nom), len(r)
        extra = (1 if clf is not None else 0) + (1 if slack else 0)
        size = 2 * m + extra
        H = np.zeros(size)
        H[:m], H[m:2 * m] = 1.0, LIFT_WEIGHT
        f = np.zeros(size)
        f[:m] = -u_nom
        A_rows, lower, upper = [], [], []
        slack_index = size - 1 if slack else None
        for i in range(rows):  # a u - b_t t (+ s) >= r
            row = np.zeros(size)
            row[:m], row[m:2 * m] = a[i], -b_t[i]
            if slack:
                row[slack_index] = 1.0
            A_rows.append(row)
            lower.append(r[i])
            upper.append(1e30)
        for j in range(m):  # t - u >= 0, t + u >= 0
            for sign in (-1.0, 1.0):
                row = np.zeros(size)
                row[m + j], row[j] = 1.0, sign
                A_rows.append(row)
                lower.append(0.0)
                upper.append(1e30)
        if clf is not None:  # -g u + rho >= -q
            rho_index = 2 * m
            H[rho_index] = self.clf_weight
            row = np.zeros(size)
            row[:m], row[rho_index] = -clf[0], 1.0
            A_rows.append(row)
            lower.append(-clf[1])
            upper.append(1e30)
        if slack:
            H[slack_index] = self.slack_weight
        bound_low = np.concatenate([self.low, np.zeros(m), np.zeros(extra)])
        span = float(max(np.max(np.abs(self.low)), np.max(np.abs(self.high))))
        bound_high = np.concatenate([self.high, np.full(m, span), np.full(extra, 1e30)])
        A = np.array(A_rows)
        upper_all = np.concatenate([bound_high, upper])
        lower_all = np.concatenate([bound_low, lower])
        sense = np.zeros(size + len(A_rows), dtype=np.int32)
        z, _, exitflag, _ = daqp.solve(np.diag(H), f, A, upper_all, lower_all, sense, primal_tol=DAQP_PRIMAL_TOL)
        if exitflag != 1 or not np.all(np.isfinite(z)):
            return None, 0.0, "daqp"
        z = np.asarray(z, dtype=np.float64)
        rho = float(z[2 * m]) if clf is not None else 0.0
        return np.clip(z[:m], self.low, self.high), rho, "daqp"

    def _least_violating(self, u_nom, a, b_t, r):
        """The slack QP (AR-CBF rows softened with a large weight), else the backup action."""
        u, _, _ = self._lifted_qp(u_nom, a, b_t, r, None, slack=True)
        return self.backup_action.copy() if u is None else u


class ARCBFShield(ShieldWrapper, RecordConstructorArgs):
    """Wrap an env of an *unknown* linear plant in the AR-CBF safety filter, learning the plant as it goes.

    Args:
        env: the env. Reads: ``model_prior`` (unless ``A0``, ``B0`` and ``prior_bound`` are all given) and
            ``dt`` at construction, ``safety`` (affine barriers, true state) every step, the action space.
            ``.model`` is never read.
        A0, B0, prior_bound: initial guess and element-wise bound on its error (module docstring); default
            ``env.unwrapped.model_prior`` (``LinearExploration-v0``: Table 3.1's bounds around a documented
            guess). Safety from the first step holds when the prior bound is true.
        alpha: class-K gain(s) (default: the barriers' own, Table 3.1 for ``LinearExploration-v0``).
        bound: ``"data"`` (the identifier's bound, default) or ``"schedule"`` (Table 3.1's ``w_bar e^{-rate t}``).
        schedule_rate: rate of the schedule (1/s), Table 3.1: 0.5.
        clf, clf_weight, Q, R: the optional CLF row of (3.35).
        beta, beta_psi1, beta_psi2, stack_size: the identifier's gains (Table 3.1: ``beta_psi1 = beta_psi2 = 10``).
        learn: update the identifier from every step (default); ``False`` freezes the model.
        intervention_penalty, slack_weight, backup_action: as for :class:`~shields.CBFShield`.
        keep: ``"auto"`` (default) imposes the barriers' rows where their certificate over the prior's box holds,
            else a certified robust control-invariant subset (:mod:`shields.certificate.robust_subset`) where one is
            found, else the barriers' rows (the shield then warns); ``"barriers"`` always the barriers' rows;
            ``"subset"`` always the subset (``ValueError`` when none is found). The subset's rows are "the next
            state is in the subset" for every model of the box, in the same robust form (3.39).

    ``info["shield"]`` has :class:`~shields.CBFShield`'s keys plus ``error_bound`` (``||psi_tilde||`` bound in
    use), ``bound``, ``identifier_rank``, ``identifier_rank_ok`` (3.27), ``identifier_stack``,
    ``identifier_sigma_min`` and ``clf_relaxation``.

    Raises:
        TypeError: when no guess is given and the env has no ``model_prior``; for a barrier of relative degree
            > 1 in the prior model (at construction when the env offers ``barriers``, else at the first step).
        ValueError: on bad arguments, a ``dt`` at which the identifier's bound cannot be computed (the message
            names the largest that works), and on a NaN, inf or wrong-shaped action (naming the shield).
    """

    filter: ARCBFFilter

    def __init__(self, env: gym.Env, A0=None, B0=None, prior_bound=None, alpha=None, bound: str = "data",
                 schedule_rate: float = 0.5, clf: bool = False, clf_weight: float = 10.0, Q=None, R=None,
                 beta: float = 1.0, beta_psi1: float = 10.0, beta_psi2: float = 10.0,
                 stack_size: int | None = None, learn: bool = True, intervention_penalty: float = 0.0,
                 slack_weight: float = 1e6, backup_action=None, keep: KeepMode = "auto"):
        RecordConstructorArgs.__init__(
            self, A0=A0, B0=B0, prior_bound=prior_bound, alpha=alpha, bound=bound, schedule_rate=schedule_rate,
            clf=clf, clf_weight=clf_weight, Q=Q, R=R, beta=beta, beta_psi1=beta_psi1, beta_psi2=beta_psi2,
            stack_size=stack_size, learn=learn, intervention_penalty=intervention_penalty,
            slack_weight=slack_weight, backup_action=backup_action, keep=keep,
        )
        name = type(self).__name__
        if keep not in KEEP_MODES:
            raise ValueError(f"{name}: keep must be one of {KEEP_MODES}, got {keep!r}")
        transform = ShieldWrapper.check_env(env, name)
        if A0 is None or B0 is None or prior_bound is None:
            prior = read_contract(env, "model_prior", name, required=False)
            if prior is None:
                raise TypeError(
                    f"ARCBFShield: {type(env.unwrapped).__name__} offers no model_prior; pass A0, B0 and prior_bound"
                )
            if prior.disturbed:
                raise TypeError(
                    f"ARCBFShield: {type(env.unwrapped).__name__}'s plant has a disturbance (model_prior.disturbed), "
                    f"which the identifier (3.15)-(3.26) and its error bound (3.33) do not carry; the bound would be "
                    f"unsound. Use CBFShield with the known model and its disturbance_bound")
            A0 = prior.A if A0 is None else A0
            B0 = prior.B if B0 is None else B0
            prior_bound = prior.bound if prior_bound is None else prior_bound
        dt = read_contract(env, "dt", name)
        self.identifier = ExperienceReplayIdentifier(A0, B0, dt=float(dt), prior_bound=prior_bound, beta=beta,
                                                     beta_psi1=beta_psi1, beta_psi2=beta_psi2,
                                                     stack_size=stack_size)
        space = transform.model_space
        if int(np.prod(space.shape)) != self.identifier.m:
            raise ValueError(f"ARCBFShield: the action space has {int(np.prod(space.shape))} inputs, "
                             f"B0 has {self.identifier.m} columns")
        filter = ARCBFFilter(self.identifier, space.low, space.high, alpha=alpha, bound=bound,
                             schedule_rate=schedule_rate, clf=clf, clf_weight=clf_weight, Q=Q, R=R,
                             slack_weight=slack_weight, backup_action=backup_action, action_dtype=space.dtype,
                             learn=learn)
        static = read_contract(env, "barriers", name, required=False)
        if static is not None:  # else the first step checks them
            filter.check_barriers(static)
        ident = self.identifier
        monitor = robust_monitor(ident.W0[:, :ident.n], ident.W0[:, ident.n:], ident.prior_bound, ident.dt)
        ShieldWrapper.__init__(self, env, filter, intervention_penalty,
                               certificate=self._certificate(static, space, alpha, bound, filter, keep),
                               monitor=monitor)

    def _certificate(self, static, space, alpha, bound: str, filter: ARCBFFilter, keep: KeepMode) -> Certificate:
        """The robust QP certified over the prior's box (:func:`~shields.certificate.certify_robust`); where that is
        refuted (or ``keep="subset"``), a certified subset
        (:func:`~shields.certificate.robust_subset.robust_invariant_subset`), which the filter then keeps instead of the
        barriers; or why there is none."""
        if bound == "schedule":
            reason = ("bound='schedule' uses an error bound nothing checks (Table 3.1's w_bar e^{-rate t} around the "
                      "estimate); only the data bound is certified")
        elif static is None:
            reason = "the env's barriers are not static (no `barriers` before reset)"
        else:
            reason = ""
        if reason:
            if keep == "subset":
                raise ValueError(f"ARCBFShield: keep='subset' needs a certificate: {reason}")
            return no_certificate(reason)
        ident = self.identifier
        prior = (ident.W0[:, :ident.n], ident.W0[:, ident.n:], ident.prior_bound, ident.dt)
        whole = None if keep == "subset" else certify_robust(*prior, static, space.low, space.high, alpha=alpha,
                                                             margin=filter._ulp)
        if whole is not None and (keep == "barriers" or whole.certified or whole.method == "none"):
            return whole
        subset = robust_invariant_subset(*prior, static, space.low, space.high, margin=filter._ulp)
        if subset.certified and subset.set is not None:
            filter.kept_barriers, filter.kept_certificate = subset_barriers(subset.set), subset
            return subset
        if whole is None:
            raise ValueError(f"ARCBFShield: keep='subset' but no certified subset was found: {subset.reason}")
        return dataclasses.replace(whole, reason=f"{whole.reason}; and {subset.reason}")

    @property
    def learn(self) -> bool:
        """Whether the identifier learns from every step (``False`` freezes the model)."""
        return self.filter.learn

    @learn.setter
    def learn(self, value: bool) -> None:
        self.filter.learn = bool(value)
