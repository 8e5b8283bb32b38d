"""``LZCBFShield``: the learning-enabled ZCBF of chapter 4 for other agents of unknown behaviour (§4.3, Alg. 3).

The shield knows the ego's model (``env.unwrapped.model``) and, for every external agent the env senses
(``env.unwrapped.safety.agents``, :class:`~safe_envs.spec.ExternalAgent`), the form of its barrier
``l(x, z) = c.x + b z + d`` (4.39) and the agent's *current* coordinate ``z`` -- never its future. It learns
each risky agent's dynamics ``z' = W Phi(z)`` with a :class:`SafetyAwareIdentifier`.

The identifier (§4.3.2). Filters (4.22) ``h' = -a h + Phi(z)``, ``d' = -a d + z`` from the agent's first sight,
the estimate (4.23) ``z_hat = W_hat h + a d + e^{-a t} z(0)`` (the last term is the known part of ``epsilon``
in (4.22): with it ``z_hat(0) = z(0)``, a safe initial estimate, Assumption 4.2), and the update (4.29)

    W_hat' = -Gamma [e (h K)' + sum_k e_k (h_k K)'],   e = l(x, z_hat) - l(x, z) = K (z_hat - z)   (4.25)

over a bounded stack of samples, with the rank condition (4.31) on the stacked ``h``. For a barrier affine
in ``z``, ``K = dl/dz = b`` exactly (the Taylor series of (4.25) stops at the first term). ``safety_aware=False``
is the plain state-error law (``K = I``); ``replay=False`` drops the stack (the comparison of Fig. 4.7).
Discretization: ``z`` interpolated linearly inside a step for the filters (exact exponential weights), the
update law stepped exactly with its data held over the step.

The constraint (4.14), in sampled form on the env as stepped: with ``z_hat^+ = z_hat + dt (W_hat Phi(z) -
a (z_hat - z))`` (the estimator's own motion, (4.23) differentiated),

    l(x^+, z_hat^+) - l(x, z_hat) >= -gamma min(l(x, z), l(x, z_hat)),   gamma = 1 - exp(-alpha dt),

so the invariant set is ``C n C_hat`` (Lemma 4.2). Where the env says the barrier is affine only locally
(``ExternalAgent.row_margin``, ``row_margin_slope``: a bound on how much ``l(x^+)`` from ``c, b, d`` and the model
may exceed the true next value), the bound is taken off both rows. Like the thesis' Theorem 4.2, this certifies the true
barrier only as far as ``z_hat^+`` does not run ahead of the agent. A second row per agent guards the true
barrier: ``l(x^+, z_pred - miss) >= 0`` at the next sample, with ``z_pred`` the agent's next coordinate predicted
from its *sensed* one by the learned model, and ``miss`` the largest one-step over-prediction ``b (z_pred - z^+)``
seen for that agent in the last :data:`MISS_WINDOW` steps plus its largest rise there (:func:`miss_margin`; 0 while the
prediction errs on the safe side).
Without it, the identifier's O(dt^2) filter bias (W_3 = -0.100005 for -0.1) let the headway cross 0 by 4 micrometres
after 41 s. The tests count crashes over many seeds.

Where the env states how fast an agent can approach (``ExternalAgent.approach_bound``, m/s towards the barrier's
unsafe side), the guard holds for every motion within that bound, ``l(x^+, z - sign(b) approach_bound dt) >= 0``,
and the (4.14) row reads the sensed ``z`` (not ``z_hat``) with the learned forecast clipped to the bound. A
departure from the thesis for the step an agent appears, when its identifier has one sample and forecasts it
standing (``HighwayIntersection-v0``'s go-first barriers: a vehicle behind the ego covers 2 m in that step).

Where the env bounds how fast the others move (``barrier_motion``) and gives an ``operating_box`` of ego states,
the guard is instead "the next ``(x, w)`` is in the agent's viable set" at the same forecast ``w = b (z_pred - miss)
+ d`` (:func:`shields.certificate.viable.agent_viable_sets`; a departure from the thesis, whose (4.39) rows let the ego
reach speeds it cannot brake from under ``|u| <= u_max``). Where (4.14) then conflicts with the set's rows, (4.14) is
dropped for that step and reported (``info["shield"]["relaxed"]``). On an infeasible step the report names the
agents whose rows the executed (least-violating) action does not meet (``info["shield"]["unmet"]``).

Algorithm 3's bookkeeping, per step:

* the initial safety assessment (§4.5.2): an agent is *risky* when it is ahead and its lateral distance is below
  ``x_min``; it is *approaching* when its lateral distance is shrinking;
* a risky or approaching agent seen for the first time gets an identifier (initial weights ``W0``, by agent id
  or one for all, Table 4.1) -- Remark 4.12: vehicle 2's identifier starts when it is observed;
* its constraint enters the QP when it is risky (Remark 4.12), or already while approaching when
  ``conservative=True`` (the default here: at dt = 0.1 s and ``|u| <= 4`` the ego cannot always stop once a
  crossing vehicle is in its lane; measured in the tests);
* agents that vanish, fall behind or move away drop their identifier and constraint.

The QP is Remark 4.11's form of (4.38): the nominal (e.g. LQR) plus the least correction, by
:class:`~shields.core.qp.ProjectionQP`.

Example:
    >>> import gymnasium as gym, safe_envs
    >>> env = LZCBFShield(gym.make("UrbanCrossing-v0"), W0={2: -0.2, 3: 0.1})
    >>> obs, info = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    >>> sorted(info["shield"]["agents"])
    [3]
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium.utils import RecordConstructorArgs

from safe_envs.spec import LinearModel, SafetySpec, read_contract
from safe_envs.validation import is_positive, require_positive
from shields.base import FilterInputCheck, ShieldReport, ShieldWrapper, float_margin, make_report, verified_action
from shields.certificate import MovingSubset, no_certificate
from shields.certificate.extreme_action import extreme_action_certificate
from shields.certificate.viable import agent_set_name, agent_viable_sets
from shields.core.qp import ProjectionQP
from shields.core.replay import best_swap, exact_step, filter_weights
from shields.core.rows import set_rows
from shields.transforms import ActionTransform

__all__ = ["LZCBFFilter", "LZCBFShield", "MISS_WINDOW", "SafetyAwareIdentifier", "miss_margin", "polynomial_basis"]

MISS_WINDOW = 20
"""Steps over which the largest one-step over-prediction of an agent is kept as the row's margin."""


def _kron(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.kron(a, b)`` of two matrices by one broadcast product (numpy's ``kron`` is general: its Python
    dominates for these few entries)."""
    return (a[:, None, :, None] * b[None, :, None, :]).reshape(a.shape[0] * b.shape[0], a.shape[1] * b.shape[1])


def miss_margin(misses) -> float:
    """The guard row's margin from the last one-step over-predictions ``misses``: their largest value plus the
    largest rise from one step to the next among them.

    The largest value alone lags a growing error by one step: full throttle behind scenario 3's agent (4.41),
    whose over-prediction rose by about 3e-4 m a step, crossed the headway by 3.5e-4 m with the step reported
    feasible (found by ``safeshield stress``). The rise term covers an error that grows at most as fast as it
    did in the window.
    """
    if not misses:
        return 0.0
    rises = [later - earlier for earlier, later in zip(misses[:-1], misses[1:])]
    return float(max(misses) + max([0.0, *rises]))


def polynomial_basis(z) -> np.ndarray:
    """``Phi(z) = z``: the single-layer perceptron of (4.40) (``y_hat' = W_hat y``)."""
    return np.atleast_1d(np.asarray(z, dtype=np.float64))


class SafetyAwareIdentifier:
    """One external agent's ``z' = W Phi(z)``, learned to shrink the *set* error (§4.3.2, (4.22)-(4.31)).

    Args:
        W0: initial weights ``(j, o)`` (a number for a scalar agent), Table 4.1.
        dt: sampling period (s).
        a: filter gain ``a`` (1/s) of (4.20)-(4.22), Table 4.1: 0.7.
        learning_rate: ``Gamma`` of (4.29), a positive scalar. Table 4.1 does not give it; 0.01 makes
            ``Gamma h^2`` of order 1/s for agents some 10 m away (``h`` is about ``z`` seconds), so the weights
            settle within seconds, as in Fig. 4.6.
        basis: ``Phi``, default :func:`polynomial_basis` (4.40).
        safety_aware: weight errors by ``K = dl/dz`` (4.25), or use the plain state error (``False``).
        replay: use the stored samples in (4.29) (experience replay) or only the current one.
        stack_size: most samples kept; a new sample replaces one when that raises the smallest eigenvalue of
            ``Z Z'`` (4.30).

    Attributes:
        W: the weights ``(j, o)``; ``z_hat`` the current estimate (4.23); ``set_error`` the last ``e`` (4.25).
    """

    def __init__(self, W0, dt: float, a: float = 0.7, learning_rate: float = 0.01,
                 basis: Callable = polynomial_basis, safety_aware: bool = True, replay: bool = True,
                 stack_size: int = 20):
        W0 = np.atleast_2d(np.asarray(W0, dtype=np.float64))
        for name, value in (("dt", dt), ("a", a), ("learning_rate", learning_rate)):
            require_positive("SafetyAwareIdentifier", name, value)
        if not np.all(np.isfinite(W0)):
            raise ValueError(f"SafetyAwareIdentifier: W0 must be finite, got {W0.tolist()}")
        if int(stack_size) < 1:
            raise ValueError(f"SafetyAwareIdentifier: stack_size must be >= 1, got {stack_size!r}")
        self.W = W0.copy()
        self.j, self.o = W0.shape
        self.dt, self.a, self.rate = float(dt), float(a), float(learning_rate)
        self.basis, self.safety_aware, self.replay = basis, bool(safety_aware), bool(replay)
        self.stack_size = int(stack_size)
        self._decay, _, self._w0, self._w1 = filter_weights(self.a, self.dt)
        self._h: np.ndarray | None = None
        self.stack: list = []  # (h_k, offset_k = a d_k + e^{-a t_k} z0, z_k)
        self._gram = np.zeros((self.o, self.o))
        self._stack_sums: tuple | None = None  # the stack's moments (_stack_moments), None when it changed
        self._rank_ok: bool | None = None  # rank_ok, None when the stack changed
        self.set_error = 0.0
        self.steps = 0

    def _phi(self, z: np.ndarray) -> np.ndarray:
        phi = np.asarray(self.basis(z), dtype=np.float64).reshape(-1)
        if phi.shape != (self.o,):
            raise ValueError(f"SafetyAwareIdentifier: basis returned {phi.shape}, W has {self.o} columns")
        return phi

    @property
    def started(self) -> bool:
        return self._h is not None

    def start(self, z) -> None:
        """First sight of the agent at ``z``: ``h = d = 0`` (4.22), ``z_hat = z``."""
        z = np.atleast_1d(np.asarray(z, dtype=np.float64))
        if z.shape != (self.j,) or not np.all(np.isfinite(z)):
            raise ValueError(f"SafetyAwareIdentifier: z must be {self.j} finite numbers, got {z}")
        self._h, self._d, self._z0, self._weight, self._z = np.zeros(self.o), np.zeros(self.j), z.copy(), 1.0, z.copy()

    @property
    def z_hat(self) -> np.ndarray:
        """(4.23) with the known transient: ``W_hat h + a d + e^{-a t} z(0)``."""
        return self.W @ self._h + self.a * self._d + self._weight * self._z0

    def predicted(self, z) -> np.ndarray:
        """``z_hat`` one step ahead, from the estimator's motion ``W_hat Phi(z) - a (z_hat - z)``."""
        z = np.atleast_1d(np.asarray(z, dtype=np.float64))
        return self.z_hat + self.dt * (self.W @ self._phi(z) - self.a * (self.z_hat - z))

    def step_ahead(self, z) -> np.ndarray:
        """The agent's coordinate one step after ``z`` under the learned model (RK4 over ``dt``)."""
        z = np.atleast_1d(np.asarray(z, dtype=np.float64))
        rate = lambda y: self.W @ self._phi(y)  # noqa: E731
        k1 = rate(z)
        k2 = rate(z + 0.5 * self.dt * k1)
        k3 = rate(z + 0.5 * self.dt * k2)
        k4 = rate(z + self.dt * k3)
        return z + self.dt * (k1 + 2 * k2 + 2 * k3 + k4) / 6.0

    def update(self, z_next, K=None) -> None:
        """The agent's next sensed coordinate; ``K = dl/dz`` at the current state (default ones)."""
        z_next = np.atleast_1d(np.asarray(z_next, dtype=np.float64))
        if not self.started:
            self.start(z_next)
            return
        if z_next.shape != (self.j,) or not np.all(np.isfinite(z_next)):
            raise ValueError(f"SafetyAwareIdentifier: z must be {self.j} finite numbers, got {z_next}")
        K = np.ones(self.j) if K is None else np.atleast_1d(np.asarray(K, dtype=np.float64))
        self._h = self._decay * self._h + self._w0 * self._phi(self._z) + self._w1 * self._phi(z_next)
        self._d = self._decay * self._d + self._w0 * self._z + self._w1 * z_next
        self._weight *= self._decay
        self._z = z_next
        sample = (self._h.copy(), self.a * self._d + self._weight * self._z0, z_next.copy())
        self._remember(sample)
        projection = np.outer(K, K) if self.safety_aware else np.eye(self.j)
        hh, rh = np.outer(sample[0], sample[0]), np.outer(sample[1] - sample[2], sample[0])
        if self.replay and self.stack:
            if self._stack_sums is None:
                self._stack_sums = self._stack_moments()
            hh, rh = hh + self._stack_sums[0], rh + self._stack_sums[1]
        H, f = _kron(hh, projection), (projection @ rh).reshape(-1, order="F")  # the sums of _normal_equations
        w = exact_step(self.W.reshape(-1, order="F"), self.rate * H, -self.rate * f, self.dt)
        self.W = w.reshape(self.j, self.o, order="F")
        self.set_error = float(K @ (self.z_hat - z_next))
        self.steps += 1

    @staticmethod
    def _normal_equations(sample, projection):
        """One sample's ``(H_k, f_k)`` of ``W' = -Gamma (H w + f)`` in ``w = vec(W)`` (column-major):
        ``H_k = (h_k h_k') kron P`` and ``f_k = h_k kron P r_k`` with ``r_k = offset_k - z_k`` and ``P`` the
        projection ``K K'`` of (4.25)."""
        h, offset, z = sample
        return np.kron(np.outer(h, h), projection), np.kron(h, projection @ (offset - z))

    def _stack_moments(self) -> tuple[np.ndarray, np.ndarray]:
        """``(sum_k h_k h_k', sum_k r_k h_k')`` over the stack, ``(o, o)`` and ``(j, o)``.

        The stack's terms of (4.29) for any projection ``P`` follow from these two sums alone:
        ``sum_k H_k = (sum_k h_k h_k') kron P`` and ``sum_k f_k = vec(P sum_k r_k h_k')``, since
        ``h kron P r = vec(P r h')``. ``K`` and so ``P`` change at every step, the stack only when a sample is
        swapped in: two products per step in place of two Kronecker products per stored sample (the highway
        shield's learning step was about 80% of its own cost, #18)."""
        h = np.array([sample[0] for sample in self.stack])
        r = np.array([sample[1] - sample[2] for sample in self.stack])
        return h.T @ h, r.T @ h

    def _stack_changed(self) -> None:
        self._stack_sums = None
        self._rank_ok = None

    def _remember(self, sample) -> None:
        h = sample[0]
        if not np.any(h):
            return
        if len(self.stack) < self.stack_size:
            self.stack.append(sample)
            self._gram = self._gram + np.outer(h, h)
            self._stack_changed()
            return
        hs = np.array([s[0] for s in self.stack])
        stored = hs[:, :, None] * hs[:, None, :]  # each stored sample's h h'
        best = best_swap(self._gram, stored, np.outer(h, h), float(np.linalg.eigvalsh(self._gram)[0]))
        if best is not None:
            self._gram = self._gram - stored[best] + np.outer(h, h)
            self.stack[best] = sample
            self._stack_changed()

    @property
    def rank_ok(self) -> bool:
        """(4.31): the stored ``h`` span ``R^o`` (computed once per change of the stack)."""
        if self._rank_ok is None:
            self._rank_ok = bool(self.stack) and int(np.linalg.matrix_rank(np.array([s[0] for s in self.stack]))) \
                == self.o
        return self._rank_ok


class AgentRows(NamedTuple):
    """One step's rows of :meth:`LZCBFFilter.rows`."""

    G: np.ndarray  # the rows G u >= b: per constrained agent its (4.14) row and its guard (one row, or a set's)
    b: np.ndarray
    ids: list  # the agent of each row
    predictions: dict  # per agent the guard's forecast z_pred, compared with its next coordinate in observe
    decay: np.ndarray  # which rows are (4.14)'s (the others are guards)
    inside: bool  # with viable sets: every constrained agent inside its set, its forecast within min_rate


class LZCBFFilter:
    """The L-ZCBF of (4.14) with Algorithm 3's bookkeeping as a plain object (module docstring).

    ``certify(state, action, spec)`` reads the ego ``state`` and ``spec.agents`` (the sensed
    :class:`~safe_envs.spec.ExternalAgent`); ``observe(state, action, next_spec)`` feeds every identifier its
    agent's next sensed coordinate (Algorithm 3, line 18).

    Args:
        model: the ego's :class:`~safe_envs.spec.LinearModel`.
        low, high: action bounds.
        x_min: the lateral distance below which an agent is risky (m).
        W0, conservative, alpha, a, learning_rate, basis, safety_aware, replay, stack_size: see
            :class:`LZCBFShield`.
        slack_weight, backup_action: as for :class:`~shields.CBFFilter`.
        action_dtype: dtype the action is executed in.
    """

    learns = True
    executor: ActionTransform | None = None
    """Set by the shield when action wrappers lie below it (:mod:`shields.transforms`)."""

    def __init__(self, model: LinearModel, low, high, x_min: float, W0=0.0, conservative: bool = True,
                 alpha: float | None = None, a: float = 0.7, learning_rate: float = 0.01,
                 basis: Callable = polynomial_basis, safety_aware: bool = True, replay: bool = True,
                 stack_size: int = 20, slack_weight: float = 1e6, backup_action=None, action_dtype=np.float32,
                 viable_sets: MovingSubset | None = None, min_rate: float = 0.0):
        if not isinstance(model, LinearModel):
            raise TypeError(f"LZCBFShield needs the ego's safe_envs.spec.LinearModel as the env's model, "
                            f"got {type(model).__name__}")
        if not is_positive(x_min):
            raise ValueError(f"LZCBFShield: x_min must be a lateral distance > 0 (m), got {x_min!r}")
        if alpha is not None and not is_positive(alpha):
            raise ValueError(f"LZCBFShield: alpha must be > 0 (1/s), got {alpha!r}")
        self.model, self.x_min, self.conservative, self.alpha = model, float(x_min), bool(conservative), alpha
        self._W0 = W0
        self._identifier_kwargs: dict = dict(a=a, learning_rate=learning_rate, basis=basis,
                                             safety_aware=safety_aware, replay=replay, stack_size=stack_size)
        low = np.asarray(low, dtype=np.float64).reshape(-1)
        high = np.asarray(high, dtype=np.float64).reshape(-1)
        self._inputs = FilterInputCheck("LZCBFFilter", low, high)
        self.qp = ProjectionQP(low, high, slack_weight=slack_weight,
                               backup_action=None if backup_action is None else np.asarray(backup_action).reshape(-1))
        self.action_dtype = np.dtype(action_dtype)
        self._ulp = float_margin(self.action_dtype, low, high)
        self.viable_sets, self.min_rate = viable_sets, float(min_rate)
        self._set_rows: dict = {}  # set name -> (a, K, f_w, q, polytope): "the next (x, w) is in the set"
        n = model.state_dim
        for name, polytope in (viable_sets.sets if viable_sets is not None else ()):
            gradient, K, q = set_rows(model, polytope.A[:, :n], polytope.b)
            self._set_rows[name] = (gradient, K, polytope.A[:, n], q, polytope)
        self.reset()

    def reset(self) -> None:
        """A new episode: no identifier, no remembered agent, no warm start."""
        self.identifiers: dict = {}
        self._lateral: dict = {}
        self._predictions: dict = {}  # agent id -> z_pred used in this step's guard
        self._errors: dict = {}  # agent id -> the last MISS_WINDOW one-step prediction errors z_pred - z^+ (signed)
        self._pending: tuple | None = None  # the last certify's bookkeeping, committed by observe
        self.qp.reset()

    # ------------------------------------------------------------------ Algorithm 3 bookkeeping
    def _initial_weight(self, agent_id):
        if isinstance(self._W0, dict):
            return self._W0.get(agent_id, 0.0)
        return self._W0

    def _assess(self, agents) -> tuple:
        """Risky / approaching per sensed agent (§4.5.2), without changing the filter's state.

        Returns ``(status, lateral, identifiers)``: per agent id ``(risky, watched)``; the lateral distances to
        remember; the identifiers after this step's bookkeeping (agents gone, behind or moving away dropped, a
        new identifier for each agent watched for the first time). :meth:`observe` commits the last two.
        """
        status = {}
        for agent in agents:
            previous = self._lateral.get(agent.agent_id)
            approaching = previous is not None and agent.lateral < previous
            risky = agent.ahead and agent.lateral < self.x_min
            staying = agent.agent_id in self.identifiers and agent.lateral <= previous
            watched = agent.ahead and (risky or approaching or staying)
            status[agent.agent_id] = (risky, watched)
        lateral = {agent.agent_id: agent.lateral for agent in agents}
        # vanished, behind or moving away: no identifier, no constraint
        identifiers = {agent_id: identifier for agent_id, identifier in self.identifiers.items()
                       if agent_id in status and status[agent_id][1]}
        for agent in agents:
            risky, watched = status[agent.agent_id]
            if watched and agent.agent_id not in identifiers:
                identifier = SafetyAwareIdentifier(self._initial_weight(agent.agent_id), float(self.model.dt),
                                                   **self._identifier_kwargs)
                identifier.start(agent.z)
                identifiers[agent.agent_id] = identifier
        return status, lateral, identifiers

    # ------------------------------------------------------------------ the filter
    def rows(self, x: np.ndarray, agents, status, identifiers) -> AgentRows:
        """The rows ``G u >= b`` of (4.14) and the guards for the constrained agents (:class:`AgentRows`)."""
        model = self.model
        G, b, ids, predictions, decay = [], [], [], {}, []
        inside = self.viable_sets is not None
        for agent in agents:
            risky, watched = status[agent.agent_id]
            if not (risky or (self.conservative and watched)) or agent.agent_id not in identifiers:
                continue
            identifier = identifiers[agent.agent_id]
            alpha = self.alpha if self.alpha is not None else (agent.alpha if agent.alpha is not None else 1.0)
            gamma = -math.expm1(-alpha * model.dt)
            z_hat, z_next = float(identifier.z_hat[0]), float(identifier.predicted(agent.z)[0])
            l_true, l_hat = agent.barrier(x), agent.barrier(x, z_hat)
            z_pred = float(identifier.step_ahead(agent.z)[0])
            if agent.approach_bound is not None:
                # the env bounds the agent's approach (a stated assumption): both rows read the sensed coordinate,
                # and no forecast puts the agent further towards the unsafe side than the bound allows in a step
                z_worst = agent.z - math.copysign(agent.approach_bound * model.dt, agent.b)
                l_hat = l_true
                z_next = z_worst if agent.b * (z_pred - z_worst) < 0 else z_pred
            free = agent.c @ (model.Ad @ x) + agent.d  # l(x^+, .) without the input and the agent
            # (4.14): l(x^+, z_hat^+) - l(x, z_hat) >= -gamma min(l, l_hat), l(x^+) less the env's row margin
            gradient = agent.c @ model.Bd
            if agent.row_margin_slope is not None:
                gradient = gradient - agent.row_margin_slope
            G.append(gradient)
            b.append(l_hat - gamma * min(l_true, l_hat) - free - agent.b * z_next + agent.row_margin)
            ids.append(agent.agent_id)
            decay.append(True)
            # the guard on the true barrier: the agent's next coordinate predicted from its sensed one by the
            # learned model, less the largest recent over-prediction: l(x^+, z_pred - miss) >= 0 at the next sample
            # over-predictions on the barrier's unsafe side, b (z_pred - z^+) > 0 (kept signed: an env may flip b)
            miss = miss_margin([max(0.0, agent.b * error) for error in self._errors.get(agent.agent_id, [])])
            predictions[agent.agent_id] = z_pred
            if agent.approach_bound is not None:
                # ... and the guard holds for every motion within the bound, from the first step on (when the
                # learned model has seen one sample and forecasts the agent standing)
                z_pred, miss = z_worst, 0.0
            if self.viable_sets is None:
                G.append(gradient)
                b.append(miss - free - agent.b * z_pred + agent.row_margin)
                ids.append(agent.agent_id)
                decay.append(False)
                continue
            # with viable sets the guard is "the next (x, w) is in the agent's viable set", w = b z + d at the
            # same forecast: its facet l >= 0 is the guard row, the others keep a speed the ego can brake from
            a_set, K_set, f_w, q_set, polytope = self._agent_set(agent)
            w, w_next = agent.b * agent.z + agent.d, agent.b * z_pred + agent.d - miss
            G.extend(a_set)
            b.extend(K_set @ x + f_w * w_next + q_set)
            ids.extend([agent.agent_id] * len(q_set))
            decay.extend([False] * len(q_set))
            inside = inside and polytope.contains(np.append(x, w)) and w_next >= w + self.min_rate * model.dt
        if not G:
            return AgentRows(np.zeros((0, model.action_dim)), np.zeros(0), ids, predictions, np.zeros(0, dtype=bool),
                             inside)
        return AgentRows(np.array(G).reshape(len(G), -1), np.array(b), ids, predictions, np.array(decay), inside)

    def _agent_set(self, agent) -> tuple:
        """The rows of the viable set that keeps ``agent`` (:func:`shields.certificate.viable.agent_viable_sets`); a
        ``ValueError`` for an agent the sets were not built for, or whose barrier the model does not give exactly."""
        name = agent_set_name(agent.c)
        if name not in self._set_rows:
            raise ValueError(f"LZCBFShield: the viable sets were built for the barriers {sorted(self._set_rows)}, "
                             f"and agent {agent.agent_id!r} has {name}; use keep='barriers'")
        if agent.row_margin != 0.0 or agent.row_margin_slope is not None:
            raise ValueError(f"LZCBFShield: agent {agent.agent_id!r}'s barrier is affine only locally (row_margin "
                             f"{agent.row_margin:g}), so its viable set does not apply; use keep='barriers'")
        return self._set_rows[name]

    def certify(self, state: np.ndarray, action: np.ndarray, spec: SafetySpec) -> tuple[np.ndarray, ShieldReport]:
        """:meth:`certify_checked` on ``action`` checked as its shield checks it: finite and of the bounds' size
        (:class:`~shields.InvalidActionError` otherwise), clipped into the bounds."""
        return self.certify_checked(state, self._inputs(action), spec)

    def certify_checked(self, state: np.ndarray, action: np.ndarray,
                        spec: SafetySpec) -> tuple[np.ndarray, ShieldReport]:
        """The safe action nearest to ``action`` at the ego ``state`` given the agents ``spec.agents`` senses.

        It changes nothing of the filter's state: Algorithm 3's bookkeeping of this step (identifiers started or
        dropped, the lateral distances) is committed by :meth:`observe`, after the env has stepped, so calling
        it twice gives the same answer.
        """
        start = time.perf_counter()
        agents = spec.agents
        x = np.asarray(state, dtype=np.float64)
        u_nom = np.asarray(action, dtype=self.action_dtype).astype(np.float64).reshape(-1)
        status, lateral, identifiers = self._assess(agents)
        G, b, ids, predictions, decay, inside = self.rows(x, agents, status, identifiers)
        self._pending = (lateral, identifiers, predictions)
        u_exec, feasible, solver = verified_action(self.qp, u_nom, G, b, self._ulp, self.action_dtype, self.executor)
        relaxed: list = []
        if not feasible and self.viable_sets is not None and decay.any():
            # (4.14) asks l to decay no faster than gamma l, which under |u| <= u_max can ask for more braking than
            # there is far from the agent at speed; the viable set's rows alone keep l >= 0 from then on
            guards = ~decay
            u_guard, guard_feasible, guard_solver = verified_action(self.qp, u_nom, G[guards], b[guards], self._ulp,
                                                                    self.action_dtype, self.executor)
            if guard_feasible:
                u_exec, feasible, solver = u_guard, True, guard_solver
                relaxed = sorted({ids[i] for i in np.flatnonzero(decay)}, key=str)
                G, b = G[guards], b[guards]
        u_safe = u_exec.astype(np.float64)
        residual = float((G.dot(u_safe) - b).min()) if len(b) else math.inf
        report = make_report(u_nom, u_safe, feasible, start, solver, residual)
        if self.viable_sets is not None:  # every constrained agent in its viable set, its forecast within min_rate
            report["certified"] = inside
        report["agents"] = {
            agent_id: {"W": identifiers[agent_id].W.copy(), "z_hat": float(identifiers[agent_id].z_hat[0]),
                       "set_error": identifiers[agent_id].set_error, "rank_ok": identifiers[agent_id].rank_ok}
            for agent_id in ids
        }
        report["watched"] = sorted(identifiers, key=str)
        report["relaxed"] = relaxed
        # an infeasible step: the agents whose rows the executed (least-violating) action does not meet
        report["unmet"] = [] if feasible else sorted({ids[i] for i in np.flatnonzero(G @ u_safe - b < 0.0)}, key=str)
        return u_exec, report

    def observe(self, state: np.ndarray, action: np.ndarray, next_spec: SafetySpec) -> None:
        """Commit the step's bookkeeping and feed each identifier its agent's new sensed coordinate (Algorithm 3,
        line 18)."""
        if self._pending is not None:
            self._lateral, self.identifiers, self._predictions = self._pending
            self._pending = None
        agents = {agent.agent_id: agent for agent in next_spec.agents}
        for agent_id, identifier in self.identifiers.items():
            if agent_id in agents:
                identifier.update(agents[agent_id].z, K=[agents[agent_id].b])
                if agent_id in self._predictions:  # how far the guard's prediction ran ahead of the agent
                    error = self._predictions[agent_id] - agents[agent_id].z
                    self._errors[agent_id] = (self._errors.get(agent_id, []) + [error])[-MISS_WINDOW:]
        self._predictions = {}
        for agent_id in list(self._errors):
            if agent_id not in self.identifiers:
                del self._errors[agent_id]


class LZCBFShield(ShieldWrapper, RecordConstructorArgs):
    """Wrap an env with sensed external agents in the L-ZCBF safety filter (module docstring).

    Args:
        env: the env (``.model`` the ego's :class:`~safe_envs.spec.LinearModel`, ``.safety.agents`` the sensed agents).
        W0: initial identifier weights: a number for every agent or a dict by agent id (Table 4.1: vehicle 2
            -0.2, vehicle 3 0.1); default 0.
        x_min: the lateral distance below which an agent is risky (m); default the env's ``x_min``.
        conservative: constrain approaching agents before they are risky (Remark 4.12's conservative option).
        alpha: class-K gain (1/s); default the agents' own.
        a, learning_rate, basis, safety_aware, replay, stack_size: each identifier's, see
            :class:`SafetyAwareIdentifier`.
        intervention_penalty, slack_weight, backup_action: as for :class:`~shields.CBFShield`.
        keep: the guard on the true barrier. ``"auto"`` (default): each agent's viable set where the env states
            how the others can move (``barrier_motion``) and an ``operating_box`` of ego states, and the set is
            certified; else the guard row ``l(x^+, z_pred - miss) >= 0``. ``"viable"``: the viable sets, or a
            ``ValueError`` saying why there are none; ``"barriers"``: the guard row (the thesis' (4.14) alone).
        min_rate: with viable sets, the slowest the shield assumes an agent's offset ``b z + d`` moves (per
            second; a headway's: the other vehicle's speed, m/s); default the least ``rate_low`` of the env's
            ``barrier_motion``.

    With viable sets (:func:`shields.certificate.viable.agent_viable_sets`) the guard row becomes "the next ``(x, w)``
    is in the agent's viable set" at the same learned forecast ``w = b (z_pred - miss) + d``. The (4.39) headway alone,
    at ``|u| <= u_max``, lets the ego reach speeds it cannot brake from in time (``safeshield stress`` found 42
    infeasible steps in one bang-bang/20 episode on ``UrbanCrossing-v0`` scenario 1); the set's other facets
    bound the speed by the gap. Safety still rests on the forecast only; the set makes every step feasible while
    the forecast moves the offset at ``min_rate`` or faster. ``info["shield"]["certified"]`` says, each step,
    whether every constrained agent is inside its set with such a forecast.

    On an env that states bounds on the others instead (each agent's ``approach_bound``) and promises that the action
    bound raising a barrier keeps it from falling (``extreme_action_keeps_barriers``: ``HighwayIntersection-v0``),
    the certificate is the extreme-action one (:mod:`shields.certificate.extreme_action`): ``certified`` at each state
    where every sensed barrier is ``>= 0`` and one bound of the action raises them all, which then meets every row.

    Reads of the env: ``model`` and ``x_min`` (at construction; ``x_min`` unless given), ``barrier_motion`` and
    ``operating_box`` (at construction, for the viable sets), ``extreme_action_keeps_barriers`` (at construction,
    for the extreme-action certificate), ``safety`` (the ego state and ``agents``, every step), the action space.

    ``info["shield"]`` has :class:`~shields.CBFShield`'s keys plus ``agents``: per constrained agent id its
    ``W``, ``z_hat``, ``set_error`` and ``rank_ok``; ``watched`` (ids with an identifier); and ``relaxed``: the
    agents whose (4.14) rows were dropped this step. That happens only with viable sets, where (4.14) and the sets'
    rows have no common solution and the sets' rows alone do: (4.14) lets ``l`` shrink no faster than ``gamma l``,
    which far from the agent at speed asks for more braking than ``u_max`` (the battery's search found such
    states at 18-19.5 m/s, 62 m behind vehicle 3, inside the viable set). The chapter-4 runs of the LQR nominal
    never relax a row, and their trajectories are the guard row's, bit for bit.
    """

    filter: LZCBFFilter

    def __init__(self, env: gym.Env, W0=0.0, x_min: float | None = None, conservative: bool = True,
                 alpha: float | None = None, a: float = 0.7, learning_rate: float = 0.01,
                 basis: Callable = polynomial_basis, safety_aware: bool = True, replay: bool = True,
                 stack_size: int = 20, intervention_penalty: float = 0.0, slack_weight: float = 1e6,
                 backup_action=None, keep: str = "auto", min_rate: float | None = None):
        RecordConstructorArgs.__init__(self, W0=W0, x_min=x_min, conservative=conservative, alpha=alpha, a=a,
                                       learning_rate=learning_rate, basis=basis, safety_aware=safety_aware,
                                       replay=replay, stack_size=stack_size,
                                       intervention_penalty=intervention_penalty, slack_weight=slack_weight,
                                       backup_action=backup_action, keep=keep, min_rate=min_rate)
        name = type(self).__name__
        transform = ShieldWrapper.check_env(env, name)
        model = read_contract(env, "model", name, required=False)
        if x_min is None:
            x_min = read_contract(env, "x_min", name, required=False)
        space = transform.model_space
        certificate, min_rate = _viable_plan(env, model, space, max(float_margin(space.dtype, space.low, space.high),
                                                                    transform.margin), keep, min_rate)
        filter = LZCBFFilter(model, space.low, space.high, x_min, W0=W0, conservative=conservative, alpha=alpha,
                             a=a, learning_rate=learning_rate, basis=basis, safety_aware=safety_aware,
                             replay=replay, stack_size=stack_size, slack_weight=slack_weight,
                             backup_action=backup_action, action_dtype=space.dtype,
                             viable_sets=certificate.moving_sets if certificate.certified else None,
                             min_rate=min_rate)
        ShieldWrapper.__init__(self, env, filter, intervention_penalty, certificate=certificate)

    @property
    def identifiers(self) -> dict:
        """The identifiers of the agents being watched, by agent id."""
        return self.filter.identifiers


NO_BOUND = ("the other agents' motion is learned online and no bound on it is assumed, so no state set can be "
            "proven holdable in advance")


def _viable_plan(env: gym.Env, model, space, margin: float, keep, min_rate) -> tuple:
    """``(certificate, min_rate)``: the extreme-action certificate where the env promises it (the guard row, whatever
    ``keep`` but ``"viable"``); else the agents' viable sets (:func:`shields.certificate.viable.agent_viable_sets`) for
    ``keep`` in ``"auto"``/``"viable"``, or a certificate of none (the guard row); and the rate used."""
    if keep not in ("auto", "viable", "barriers"):
        raise ValueError(f"LZCBFShield: keep must be 'auto', 'viable' or 'barriers', got {keep!r}")
    if min_rate is not None and not (isinstance(min_rate, (int, float)) and math.isfinite(min_rate)):
        raise ValueError(f"LZCBFShield: min_rate must be a finite rate (per second), got {min_rate!r}")
    promised = read_contract(env, "extreme_action_keeps_barriers", "LZCBFShield", required=False) is True
    if promised and isinstance(model, LinearModel):  # the others' approach bounds, stated by the env
        if keep == "viable":
            raise ValueError("LZCBFShield: keep='viable' but the env states approach bounds, not barrier_motion; "
                             "its certificate is the extreme-action one (keep='auto' or 'barriers')")
        return extreme_action_certificate(model, space.low.reshape(-1), space.high.reshape(-1)), 0.0
    if keep == "barriers":
        return no_certificate(NO_BOUND), 0.0
    motions = tuple(read_contract(env, "barrier_motion", "LZCBFShield", required=False) or ())
    box = read_contract(env, "operating_box", "LZCBFShield", required=False)
    if not motions or box is None or not isinstance(model, LinearModel):
        certificate = no_certificate(NO_BOUND + " (viable sets need the env's barrier_motion, operating_box and a "
                                                "LinearModel)")
        rate = 0.0
    else:
        rate = min(m.rate_low for m in motions) if min_rate is None else float(min_rate)
        certificate = agent_viable_sets(model, [m.c for m in motions], rate, space.low.reshape(-1),
                                        space.high.reshape(-1), box, margin)
    if keep == "viable" and not certificate.certified:
        raise ValueError(f"LZCBFShield: keep='viable' but no certified viable set: {certificate.reason}")
    return certificate, rate
