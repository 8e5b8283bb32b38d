"""``CBFShield``: the zeroing-CBF safety filter of §3.3.1 / §4.2.2, exact for the simulator as stepped.

The continuous-time ZCBF condition (3.5)/(4.7)/(5.3), ``dh/dt + alpha h >= 0``, keeps ``h >= 0`` in
continuous time; an environment that holds ``u`` over a step of ``dt`` seconds can still cross the
boundary between two checks. This shield therefore imposes the *discrete-time* condition on the exact
zero-order-hold model ``x+ = Ad x + Bd u + Ed w`` (``|w| <= w_bar`` element-wise, worst case taken):

    h(x+) >= (1 - gamma) h(x),   gamma = 1 - exp(-alpha dt)  in (0, 1],

which is the sampled form of ``dh/dt >= -alpha h`` and gives ``h(x_k) >= (1 - gamma)^k h(x_0) >= 0`` at
every step. It is exact for affine barriers and a sufficient condition for convex ones (their
linearization is a global lower bound, so ``h(x) + grad h (x+ - x) >= (1 - gamma) h(x)`` implies it).

Relative degree ``r > 1`` (lane keeping's ``y_max - y`` in steering: ``c B = 0``, ``c A B != 0``) is found
from the continuous model as the first ``k`` with ``c A^(k-1) B != 0`` and handled by the discrete-time
high-order chain ``psi_0 = h``, ``psi_i(x) = psi_(i-1)(Ad x) - (1 - gamma_i) psi_(i-1)(x)``: each
``psi_i`` is affine and the QP imposes ``psi_i(x+) >= (1 - gamma_(i+1)) psi_i(x)`` for ``i = 0..r-1``. The
constraint on ``psi_(r-1)`` has the strong lever on ``u``; keeping ``psi_i >= 0`` keeps the ``psi_(i-1)``
row feasible at the next step. (This is the discrete-time counterpart of the exponential/high-order
CBF of Nguyen & Sreenath 2016 and Xiong et al. 2022; the thesis' chapters use relative degree 1.)

The shield needs ``env.unwrapped.model`` to be a :class:`~safe_envs.spec.LinearModel` and reads the
barriers and the true state from ``env.unwrapped.safety`` at every step -- nothing else of the env.

Example:
    >>> import gymnasium as gym, safe_envs
    >>> from shields import CBFShield
    >>> env = CBFShield(gym.make("LinearExploration-v0"))
    >>> obs, info = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    >>> sorted(info["shield"])[:3]
    ['correction', 'feasible', 'intervened']
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Optional

import gymnasium as gym
import numpy as np
from gymnasium.utils import RecordConstructorArgs

from safe_envs.spec import DistanceBarrier, LinearModel
from shields.qp import FEASIBILITY_TOL, ProjectionQP, clip_to_interval, satisfies

__all__ = ["CBFShield", "CBFFilter", "ShieldWrapper", "shield_report", "barrier_gain", "relative_degree", "validate_alpha"]

DEFAULT_ALPHA = 1.0
"""Class-K gain (1/s) used when neither the shield's ``alpha`` nor the barrier suggests one."""


def validate_alpha(alpha) -> None:
    """Raise ``ValueError`` unless ``alpha`` is ``None``, a gain, a sequence or a dict of gains, all finite ``> 0``."""
    values = []
    if isinstance(alpha, dict):
        values = list(alpha.values())
    elif isinstance(alpha, (list, tuple, np.ndarray)):
        values = list(alpha)
    elif alpha is not None:
        values = [alpha]
    for value in values:
        if not (isinstance(value, (int, float, np.floating, np.integer)) and math.isfinite(value) and value > 0):
            raise ValueError(f"CBFShield: alpha must be finite numbers > 0 (1/s), got {alpha!r}")


def barrier_gain(alpha, index: int, barrier) -> float:
    """Class-K gain (1/s) of the ``index``-th barrier: from ``alpha`` (number, sequence or dict by name), else
    the barrier's own ``alpha``, else :data:`DEFAULT_ALPHA`."""
    if isinstance(alpha, dict):
        if barrier.name in alpha:
            return float(alpha[barrier.name])
    elif isinstance(alpha, (list, tuple, np.ndarray)):
        if index >= len(alpha):
            raise ValueError(f"CBFShield: {len(alpha)} gains given for at least {index + 1} barriers")
        return float(alpha[index])
    elif alpha is not None:
        return float(alpha)
    own = getattr(barrier, "alpha", None)
    return float(own) if own is not None else DEFAULT_ALPHA


def shield_report(u_nom: np.ndarray, u_safe: np.ndarray, feasible: bool, start: float, solver: str,
                  min_residual: float) -> dict:
    """The keys every shield puts in ``info["shield"]`` (``start`` is the ``perf_counter`` at the call)."""
    correction = float(np.linalg.norm(u_safe - u_nom))
    return {
        "u_nominal": u_nom,
        "u_safe": u_safe,
        "intervened": bool(correction > 0.0),
        "correction": correction,
        "feasible": bool(feasible),
        "solve_time_s": time.perf_counter() - start,
        "solver": solver,
        "min_residual": min_residual,
    }


def relative_degree(c: np.ndarray, A: np.ndarray, B: np.ndarray, rtol: float = 1e-10) -> Optional[int]:
    """Relative degree of ``h = c.x + d`` w.r.t. ``u`` for ``x' = A x + B u``; ``None`` if uncontrollable.

    It is the first ``k >= 1`` with ``c A^(k-1) B != 0`` (to ``rtol`` relative to ``|c| |A|^(k-1) |B|``).
    """
    row = np.asarray(c, dtype=np.float64)
    scale_a = max(np.linalg.norm(A, 2), 1e-300)
    scale = np.linalg.norm(row) * max(np.linalg.norm(B, 2), 1e-300)
    for k in range(1, A.shape[0] + 1):
        if np.linalg.norm(row @ B) > rtol * scale:
            return k
        row = row @ A
        scale *= scale_a
    return None


@dataclass
class _StackedRows:
    """The chains of a whole set of affine barriers, stacked: row ``i`` belongs to barrier ``owner[i]``.

    ``b = K x + f_d * d[owner] + f_next * d_next[owner] + robust`` and the rows read ``a u >= b``.
    """

    a: np.ndarray  # (M, m)
    K: np.ndarray  # (M, n)
    f_d: np.ndarray  # (M,)
    f_next: np.ndarray  # (M,)
    robust: np.ndarray  # (M,)
    owner: np.ndarray  # (M,) index of the barrier of each row
    a_scalar: list  # a[:, 0] as floats when m == 1 (the closed-form fast path)
    rows_scalar: list  # per row (K row, f_d, f_next, robust, owner) as floats, for the fast path


@dataclass
class _AffineChain:
    """Precomputed rows of one affine barrier's discrete-time (high-order) CBF constraints.

    Row ``i`` reads ``a_i u >= K_i x + f_i d + f'_i d_next + robust_i``.
    """

    a: np.ndarray  # (r, m)
    K: np.ndarray  # (r, n)
    f_d: np.ndarray  # (r,) coefficient of the barrier's current offset d
    f_next: np.ndarray  # (r,) coefficient of the next offset d_next
    robust: np.ndarray  # (r,) worst-case disturbance term
    degree: int


class CBFFilter:
    """The CBF-QP as a plain object: ``certify(state, action, barriers) -> (safe_action, report)``.

    Args:
        model: the known plant (:class:`~safe_envs.spec.LinearModel`).
        low, high: action bounds.
        alpha: class-K gain(s) ``alpha`` (1/s): a number for every barrier, a sequence (one per barrier,
            in the spec's order) or a dict by barrier name; ``None`` uses each barrier's own ``alpha``
            when it has one (the thesis' tables, set by the env), else ``DEFAULT_ALPHA``.
        solver: ``"auto"``, ``"closed-form"``, ``"daqp"`` or ``"osqp"`` (see :mod:`shields.qp`).
        slack_weight: weight of the slack in the least-violating QP when the CBF-QP is infeasible.
        backup_action: applied when even the slack QP fails.
        action_dtype: dtype the action is executed in; the QP's rows are tightened by two ulps of it so
            that the rounded action still satisfies them.
    """

    def __init__(
        self,
        model: LinearModel,
        low,
        high,
        alpha=None,
        solver: str = "auto",
        slack_weight: float = 1e6,
        backup_action=None,
        action_dtype=np.float32,
    ):
        if not isinstance(model, LinearModel):
            raise TypeError(
                f"CBFShield needs a safe_envs.spec.LinearModel as the env's model, got {type(model).__name__}"
            )
        self.model = model
        self.qp = ProjectionQP(low, high, solver=solver, slack_weight=slack_weight, backup_action=backup_action)
        if self.qp.action_dim != model.action_dim:
            raise ValueError(
                f"CBFShield: the action space has {self.qp.action_dim} inputs, the model {model.action_dim}"
            )
        self.alpha = alpha
        self._validate_alpha(alpha)
        self.action_dtype = np.dtype(action_dtype)
        eps = np.finfo(self.action_dtype).eps if self.action_dtype.kind == "f" else 0.0
        self._ulp = 2.0 * float(eps) * float(max(np.max(np.abs(self.qp.low)), np.max(np.abs(self.qp.high)), 1.0))
        self._chains: dict = {}
        self._stacks: dict = {}
        self._scalar_path = self.qp.action_dim == 1 and self.qp.solver in ("auto", "closed-form")
        self._low_scalar = float(self.qp.low[0])
        self._high_scalar = float(self.qp.high[0])
        self._low_exec = float(self.qp.low.astype(self.action_dtype)[0])
        self._high_exec = float(self.qp.high.astype(self.action_dtype)[0])

    @staticmethod
    def _validate_alpha(alpha) -> None:
        validate_alpha(alpha)

    def gain(self, index: int, barrier) -> float:
        """Class-K gain ``alpha`` (1/s) for the ``index``-th barrier of the spec."""
        return barrier_gain(self.alpha, index, barrier)

    def reset(self) -> None:
        """Forget solver warm starts."""
        self.qp.reset()

    # ------------------------------------------------------------------ constraint rows
    def _affine_chain(self, barrier, alpha: float) -> _AffineChain:
        key = (barrier.name, barrier.c.tobytes(), alpha)
        chain = self._chains.get(key)
        if chain is not None:
            return chain
        model = self.model
        degree = relative_degree(barrier.c, model.A, model.B)
        if degree is None:
            raise ValueError(
                f"CBFShield: barrier {barrier.name!r} cannot be influenced by the input (no relative degree)"
            )
        keep = math.exp(-alpha * model.dt)  # 1 - gamma
        n = model.state_dim
        bound = model.disturbance_bound
        rows_a, rows_k, f_d, f_next, robust = [], [], [], [], []
        c_i, offset_weight = barrier.c.astype(np.float64), 1.0  # psi_i = c_i x + offset_weight * d
        for i in range(degree):
            rows_a.append(c_i @ model.Bd)
            rows_k.append(keep * c_i - c_i @ model.Ad)
            # psi_i(x+) uses d_next for the barrier itself (i = 0); higher stages are defined with d.
            if i == 0:
                f_d.append(keep * offset_weight)
                f_next.append(-offset_weight)
            else:
                f_d.append(keep * offset_weight - offset_weight)
                f_next.append(0.0)
            robust.append(float(np.abs(c_i @ model.Ed) @ bound) if bound.size else 0.0)
            c_i, offset_weight = c_i @ model.Ad - keep * c_i, (1.0 - keep) * offset_weight
        chain = _AffineChain(
            a=np.array(rows_a).reshape(degree, -1),
            K=np.array(rows_k).reshape(degree, n),
            f_d=np.array(f_d),
            f_next=np.array(f_next),
            robust=np.array(robust),
            degree=degree,
        )
        self._chains[key] = chain
        return chain

    def stacked(self, barriers) -> Optional[_StackedRows]:
        """The stacked rows of a set of affine barriers (cached by names, normals and gains), else ``None``."""
        key = tuple((b.name, b.c.tobytes()) if getattr(b, "affine", False) else None for b in barriers)
        stack = self._stacks.get(key)
        if stack is not None or None in key:
            return stack
        chains = [self._affine_chain(b, self.gain(i, b)) for i, b in enumerate(barriers)]
        m, n = self.model.action_dim, self.model.state_dim
        stack = _StackedRows(
            a=np.vstack([c.a for c in chains]) if chains else np.zeros((0, m)),
            K=np.vstack([c.K for c in chains]) if chains else np.zeros((0, n)),
            f_d=np.concatenate([c.f_d for c in chains]) if chains else np.zeros(0),
            f_next=np.concatenate([c.f_next for c in chains]) if chains else np.zeros(0),
            robust=np.concatenate([c.robust for c in chains]) if chains else np.zeros(0),
            owner=np.concatenate([np.full(c.degree, i) for i, c in enumerate(chains)]).astype(int) if chains else np.zeros(0, int),
            a_scalar=[],
            rows_scalar=[],
        )
        if m == 1:
            stack.a_scalar = stack.a[:, 0].tolist()
            stack.rows_scalar = [
                (K_row, f_d, f_next, robust, int(owner))
                for K_row, f_d, f_next, robust, owner in zip(stack.K.tolist(), stack.f_d.tolist(),
                                                             stack.f_next.tolist(), stack.robust.tolist(), stack.owner)
            ]
        self._stacks[key] = stack
        return stack

    @staticmethod
    def stacked_offsets(stack: _StackedRows, states: np.ndarray, d: np.ndarray, d_next: np.ndarray) -> np.ndarray:
        """``b`` of the stacked rows for states ``(n,)`` or ``(E, n)`` and offsets ``(nb,)`` or ``(E, nb)``.

        ``K x`` is accumulated column by column with elementwise operations, not a matrix product, so that
        one state and a batch of states give bit-identical rows (BLAS sums in a shape-dependent order).
        """
        x = states[..., None]
        Kx = x[..., 0, :] * stack.K[:, 0]
        for k in range(1, stack.K.shape[1]):
            Kx = Kx + x[..., k, :] * stack.K[:, k]
        return Kx + stack.f_d * d[..., stack.owner] + stack.f_next * d_next[..., stack.owner] + stack.robust

    def constraints(self, state: np.ndarray, barriers):
        """Rows ``(G, b)`` of ``G u >= b`` for the barriers at ``state`` (before float tightening)."""
        model = self.model
        x = np.asarray(state, dtype=np.float64)
        stack = self.stacked(barriers)
        if stack is not None:
            d = np.array([b.d for b in barriers], dtype=np.float64)
            d_next = np.array([b.offset_next for b in barriers], dtype=np.float64)
            return stack.a, self.stacked_offsets(stack, x, d, d_next)
        if barriers and all(isinstance(b, DistanceBarrier) for b in barriers):
            return self._distance_rows(x, barriers)
        G_rows, b_rows = [], []
        for index, barrier in enumerate(barriers):
            alpha = self.gain(index, barrier)
            if getattr(barrier, "affine", False):
                chain = self._affine_chain(barrier, alpha)
                d_next = barrier.offset_next
                G_rows.append(chain.a)
                b_rows.append(chain.K @ x + chain.f_d * barrier.d + chain.f_next * d_next + chain.robust)
            elif getattr(barrier, "convex", False):
                grad = np.asarray(barrier.gradient(x), dtype=np.float64)
                if not np.any(grad @ model.B):
                    raise ValueError(
                        f"CBFShield: convex barrier {barrier.name!r} has relative degree > 1 at this state; "
                        "only affine barriers support higher relative degree"
                    )
                h = barrier.value(x)
                keep = math.exp(-alpha * model.dt)
                bound = model.disturbance_bound
                robust = float(np.abs(grad @ model.Ed) @ bound) if bound.size else 0.0
                G_rows.append((grad @ model.Bd).reshape(1, -1))
                b_rows.append(np.array([keep * h - h - grad @ (model.Ad @ x - x) + robust]))
            else:
                raise ValueError(
                    f"CBFShield: barrier {barrier.name!r} is neither affine nor convex; "
                    "the discrete-time condition would not be exact"
                )
        if not G_rows:
            return np.zeros((0, model.action_dim)), np.zeros(0)
        return np.vstack(G_rows), np.concatenate(b_rows)

    def _distance_rows(self, x: np.ndarray, barriers):
        """All-pairs distance barriers (5.7) at once: the convex rows of :meth:`constraints`, vectorized.

        Row ``k``: ``grad_k Bd u >= keep_k h_k - h_k - grad_k (Ad x - x) + robust_k`` with ``grad_k`` the unit
        vector of pair ``k`` on its two position blocks (the same linearization as the per-barrier code).
        """
        model = self.model
        key = tuple((b.name, b.i, b.j) for b in barriers)
        layout = self._stacks.get(("distance",) + key)
        if layout is None:
            i = np.array([b.i for b in barriers])
            j = np.array([b.j for b in barriers])
            keep = np.array([math.exp(-self.gain(k, b) * model.dt) for k, b in enumerate(barriers)])
            layout = (i, j, keep, np.array([b.distance for b in barriers]))
            self._stacks[("distance",) + key] = layout
        i, j, keep, distance = layout
        delta = x[i] - x[j]  # (P, dim)
        norm = np.sqrt(np.einsum("pk,pk->p", delta, delta))
        unit = np.divide(delta, norm[:, None], out=np.zeros_like(delta), where=norm[:, None] > 0)
        grad = np.zeros((len(barriers), model.state_dim))
        rows = np.arange(len(barriers))[:, None]
        grad[rows, i] = unit
        grad[rows, j] = -unit
        if not np.all(np.any(grad @ model.B, axis=1)):
            bad = barriers[int(np.flatnonzero(~np.any(grad @ model.B, axis=1))[0])]
            raise ValueError(
                f"CBFShield: convex barrier {bad.name!r} has relative degree > 1 at this state; "
                "only affine barriers support higher relative degree"
            )
        h = norm - distance
        bound = model.disturbance_bound
        robust = np.abs(grad @ model.Ed) @ bound if bound.size else np.zeros(len(barriers))
        drift = model.Ad @ x - x
        return grad @ model.Bd, keep * h - h - grad @ drift + robust

    # ------------------------------------------------------------------ the filter
    def certify(self, state: np.ndarray, action: np.ndarray, barriers):
        """The safe action nearest to ``action`` and a report (the keys of ``info["shield"]``).

        ``action`` must already be finite and inside the bounds. The returned action is of
        ``action_dtype`` and, when ``report["feasible"]``, satisfies every row as executed.
        """
        start = time.perf_counter()
        if self._scalar_path:
            fast = self._certify_scalar(state, action, barriers, start)
            if fast is not None:
                return fast
        u_nom = np.asarray(action, dtype=self.action_dtype).astype(np.float64)
        G, b = self.constraints(state, barriers)
        qp = self.qp
        if satisfies(u_nom, G, b, qp.low, qp.high):
            u_exec, feasible, solver = u_nom.astype(self.action_dtype), True, "none"
        else:
            margin = self._ulp * (np.abs(G).sum(axis=1) if len(b) else 0.0)
            u, status = qp.solve(u_nom, G, b + margin)
            u_exec = np.clip(u.astype(self.action_dtype), qp.low.astype(self.action_dtype), qp.high.astype(self.action_dtype))
            feasible = status.feasible and satisfies(u_exec.astype(np.float64), G, b, qp.low, qp.high)
            solver = status.solver
        u_safe = u_exec.astype(np.float64)
        residual = float(np.min(G @ u_safe - b)) if len(b) else math.inf
        return u_exec, shield_report(u_nom, u_safe, feasible, start, solver, residual)


    def _certify_scalar(self, state, action, barriers, start):
        """One input, affine barriers: the same interval clip as the QP path, in plain floats.

        Returns ``None`` whenever the general path is needed (a zero row, an empty interval, an executed action
        that does not verify), so the result is always the one :meth:`certify`'s general path would give.
        """
        stack = self.stacked(barriers)
        if stack is None:
            return None
        x = np.asarray(state, dtype=np.float64).tolist()
        d = [barrier.d for barrier in barriers]
        d_next = [barrier.offset_next for barrier in barriers]
        b = []
        for K_row, f_d, f_next, robust, owner in stack.rows_scalar:
            # the same operations, in the same order, as stacked_offsets: bit-identical rows
            Kx = x[0] * K_row[0]
            for x_k, K_k in zip(x[1:], K_row[1:]):
                Kx = Kx + x_k * K_k
            b.append(Kx + f_d * d[owner] + f_next * d_next[owner] + robust)
        u0 = float(np.asarray(action, dtype=self.action_dtype).reshape(-1)[0])
        rows = list(zip(stack.a_scalar, b))
        tol = FEASIBILITY_TOL
        if self._low_scalar <= u0 <= self._high_scalar and all(a * u0 - bi >= -tol * (1.0 + abs(bi)) for a, bi in rows):
            u_exec, solver = u0, "none"
        else:
            ulp = self._ulp
            clipped = clip_to_interval(u0, stack.a_scalar, [bi + ulp * abs(a) for a, bi in rows],
                                       self._low_scalar, self._high_scalar)
            if clipped is None:
                return None
            executed = float(np.asarray(clipped, dtype=self.action_dtype))
            u_exec = min(max(executed, self._low_exec), self._high_exec)
            if not all(a * u_exec - bi >= -tol * (1.0 + abs(bi)) for a, bi in rows):
                return None
            solver = "closed-form"
        correction = abs(u_exec - u0)
        report = {
            "u_nominal": np.array([u0]),
            "u_safe": np.array([u_exec]),
            "intervened": correction > 0.0,
            "correction": correction,
            "feasible": True,
            "solve_time_s": time.perf_counter() - start,
            "solver": solver,
            "min_residual": min((a * u_exec - bi for a, bi in rows), default=math.inf),
        }
        return np.array([u_exec], dtype=self.action_dtype), report


class ShieldWrapper(gym.Wrapper):
    """What every action shield does around its filter: check the action, count, step, report.

    A subclass sets ``self.filter`` (an object with ``certify(state, action, barriers)`` and ``reset()``) and
    may override :meth:`_after_step` to learn from the transition. The action is validated (NaN, inf or a wrong
    shape raise ``ValueError`` naming the shield and the action), clipped into the action space, certified,
    and the env is stepped with the executed action; ``info["shield"]`` carries the filter's report with the
    running counts ``interventions`` and ``infeasible_steps``, ``info["env_reward"]`` the env's own reward.
    """

    def __init__(self, env: gym.Env, intervention_penalty: float = 0.0):
        gym.Wrapper.__init__(self, env)
        name = type(self).__name__
        base = env.unwrapped
        if not (hasattr(type(base), "safety") or "safety" in vars(base)):
            raise TypeError(f"{name}: {type(base).__name__} has no .safety (see safe_envs.spec)")
        if not isinstance(env.action_space, gym.spaces.Box):
            raise TypeError(f"{name} needs a Box action space, got {env.action_space}")
        if not (isinstance(intervention_penalty, (int, float)) and math.isfinite(intervention_penalty)
                and intervention_penalty >= 0):
            raise ValueError(f"{name}: intervention_penalty must be >= 0, got {intervention_penalty!r}")
        space = env.action_space
        self.intervention_penalty = float(intervention_penalty)
        self._scalar_action = int(np.prod(space.shape)) == 1
        self._action_low = float(space.low.reshape(-1)[0])
        self._action_high = float(space.high.reshape(-1)[0])
        self.interventions = 0
        self.infeasible_steps = 0

    def certify(self, state: np.ndarray, action: np.ndarray, barriers=None):
        """Filter ``action`` at ``state`` (barriers default: the env's current spec)."""
        if barriers is None:
            barriers = self.env.unwrapped.safety.barriers
        return self.filter.certify(state, self._validated(action), barriers)

    def _validated(self, action) -> np.ndarray:
        space = self.action_space
        name = type(self).__name__
        if self._scalar_action and isinstance(action, np.ndarray) and action.size == 1:
            value = float(action.reshape(-1)[0])
            if not math.isfinite(value):
                raise ValueError(f"{name}: action must be finite, got {action!r}")
            return np.array([min(max(value, self._action_low), self._action_high)])
        u = np.asarray(action, dtype=np.float64)
        if u.size != int(np.prod(space.shape)):
            raise ValueError(f"{name}: action must have shape {space.shape}, got shape {u.shape}: {action!r}")
        if not np.all(np.isfinite(u)):
            raise ValueError(f"{name}: action must be finite, got {action!r}")
        return np.clip(u.reshape(-1), space.low.reshape(-1), space.high.reshape(-1))

    def reset(self, *, seed=None, options=None):
        self.filter.reset()
        return self.env.reset(seed=seed, options=options)

    def _certify_step(self, action):
        """Certify ``action`` at the env's current state (subclasses with other inputs override this)."""
        spec = self.env.unwrapped.safety
        self._state_before = spec.state
        return self.filter.certify(spec.state, self._validated(action), spec.barriers)

    def _after_step(self, u_safe: np.ndarray, report: dict, info: dict) -> None:
        """Hook after the env stepped (learning shields update their model here)."""

    def step(self, action):
        u_safe, report = self._certify_step(action)
        self.interventions += int(report["intervened"])
        self.infeasible_steps += int(not report["feasible"])
        report["interventions"] = self.interventions
        report["infeasible_steps"] = self.infeasible_steps
        obs, reward, terminated, truncated, info = self.env.step(u_safe.reshape(self.action_space.shape))
        self._after_step(u_safe, report, info)
        info.setdefault("env_reward", float(reward))
        if self.intervention_penalty:
            reward = float(reward) - self.intervention_penalty * report["correction"] ** 2
        info["shield"] = report
        return obs, reward, terminated, truncated, info


class CBFShield(ShieldWrapper, RecordConstructorArgs):
    """Wrap any env with ``.safety`` and a :class:`~safe_envs.spec.LinearModel` in a CBF safety filter.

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
        solver: QP path, see :mod:`shields.qp`.
        intervention_penalty: ``k`` in ``reward - k ||u_safe - u_nom||^2``, default 0 (reward unchanged).
        slack_weight: weight of the slack when the CBF-QP is infeasible.
        backup_action: the action applied when even the slack QP fails (default zeros).

    Raises:
        ValueError: on a NaN, inf or wrong-shaped action (naming the shield and showing the action).
        TypeError: when the env's model is not a ``LinearModel``.

    SB3 stores the agent's *proposed* action in its replay buffer; ``info["shield"]["u_safe"]`` is the
    executed one for users who want the other reading.
    """

    def __init__(
        self,
        env: gym.Env,
        alpha=None,
        solver: str = "auto",
        intervention_penalty: float = 0.0,
        slack_weight: float = 1e6,
        backup_action=None,
    ):
        RecordConstructorArgs.__init__(
            self,
            alpha=alpha,
            solver=solver,
            intervention_penalty=intervention_penalty,
            slack_weight=slack_weight,
            backup_action=backup_action,
        )
        ShieldWrapper.__init__(self, env, intervention_penalty)
        base = env.unwrapped
        space = env.action_space
        self.filter = CBFFilter(
            getattr(base, "model", None),
            space.low.reshape(-1).astype(np.float64),
            space.high.reshape(-1).astype(np.float64),
            alpha=alpha,
            solver=solver,
            slack_weight=slack_weight,
            backup_action=None if backup_action is None else np.asarray(backup_action).reshape(-1),
            action_dtype=space.dtype,
        )
