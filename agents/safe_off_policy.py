"""``SafeOffPolicyRL``: Algorithm 1 of chapter 2, safe off-policy RL with the barrier-augmented cost.

The learner solves the modified problem (2.9): minimize ``int (Q(x) + u'Ru + B(x)) dt`` with the barrier
term ``B`` of (2.10), by off-policy policy iteration on the integral Bellman equation (2.35)::

    J^i(x(t)) - J^i(x(t-T)) = - int_{t-T}^t (Q(x) + B(x) + u^i'R u^i) dtau - 2 int_{t-T}^t u^{i+1}'R (u - u^i) dtau

with the critic ``J^i = W' Phi(x)`` (2.36) and the actor ``u^{i+1} = P Psi(x)`` (2.37), solved for ``[W, P]`` by
least squares over ``N`` intervals of collected data, (2.38)-(2.43). The data come from a *behaviour* policy
``u`` (safe, noisy, Remark 2.12); the target policies ``u^i`` are never applied. The learner reads only the
observed states, the applied actions, ``dt``, the barriers of ``safety`` (and ``barriers``, to choose the critic
basis) and ``cost``'s weights (see :mod:`safe_envs.spec`): never ``A`` or ``B`` (it does not touch ``.model``).

Choices where the thesis is silent or garbled (stated here, measured in the tests):

* (2.30) prints ``r_a + B`` (the barrier counted twice); we use ``r_a`` of (2.11), which (2.35) implies.
* The barrier term is used *shifted*, ``B~(x) = B(x) - B(0) - dB(0)'x``: a convex function that is zero with
  zero slope at the origin and still goes to infinity at the boundary (Assumption 2.1, 2). The thesis'
  ``B(0) > 0`` makes the infinite-horizon cost (2.9) infinite for every policy, and a nonzero ``dB(0)``
  (``gamma1 != gamma2``) would move the optimal equilibrium off the origin. The shift changes neither the
  barrier's blow-up nor the Hamiltonian's minimizer away from the origin's neighbourhood.
* ``B`` is capped at ``cap`` where ``h <= 0`` (as :class:`shields.BarrierCost`), so data that leave the
  safe set give finite numbers.
* General (not only diagonal) ``R``: the actor regressor of output ``j`` is ``2 int Psi(x) (R v)_j``, which is
  ``2 rho_j int Psi v_j`` of (2.40) when ``R`` is diagonal.
* The integrals over each interval ``T = interval_steps * dt`` are composite trapezoids over the env's
  samples, with the action held over each step (exact for the ``Psi(x) u'`` term's piecewise-constant ``u``);
  their error is ``O(dt^2)``, so use a fine ``dt`` for accurate weights (the tests use 0.005 s).
* :meth:`fit` uses ``numpy.linalg.lstsq`` for (2.43) (same minimizer as the normal equations, better
  conditioned) after checking (2.44) ``N > l_Phi + m l_Psi``, and the rank and condition number of ``H``
  with its columns scaled to unit norm (so that the units of the basis functions do not count).

Example:
    >>> import gymnasium as gym, safe_envs
    >>> env = gym.make("LaneKeeping-v0", dt=0.005, disturbance_schedule=((0.0, 0.0),))
    >>> learner = SafeOffPolicyRL(env)
    >>> data = learner.collect(SafeBehaviour(env), intervals=300, seed=0)   # doctest: +SKIP
    >>> learner.fit(data).iterations <= 10                                           # doctest: +SKIP
    True
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.lqr import LQR
from safe_envs.spec import AffineBarrier, read_contract
from safe_envs.validation import require_positive
from shields.filters.cbf import CBFShield

__all__ = [
    "FitResult",
    "InsufficientDataError",
    "IntervalData",
    "NotConvergedError",
    "SafeBehaviour",
    "SafeOffPolicyRL",
    "lane_keeping_critic_basis",
    "train_safe_off_policy",
    "linear_actor_basis",
]


class InsufficientDataError(ValueError):
    """The collected data cannot determine the weights: too few intervals, rank-deficient or ill-conditioned."""


class NotConvergedError(RuntimeError):
    """Policy iteration did not meet its stopping criterion; ``.result`` holds the weights it went through."""

    def __init__(self, message: str, result: Any):
        super().__init__(message)
        self.result = result


def lane_keeping_critic_basis(y_max: float = 0.45) -> Callable[[np.ndarray], np.ndarray]:
    """The critic activations of §2.5: the 10 quadratic monomials of ``x``, ``x1 - y_max`` and ``x1^4``."""

    def phi(x: np.ndarray) -> np.ndarray:
        x1, x2, x3, x4 = x
        return np.array([x1 * x1, x2 * x2, x3 * x3, x4 * x4, x1 * x2, x1 * x3, x1 * x4, x2 * x3, x2 * x4,
                         x3 * x4, x1 - y_max, x1 ** 4])

    return phi


def upper_bound_of_first_state(barriers) -> float | None:
    """``y_max`` of an affine barrier ``x[0] <= y_max`` (``c = -k e_0``, ``k > 0``) in ``barriers``, else ``None``."""
    for barrier in barriers:
        c = getattr(barrier, "c", None)
        if isinstance(barrier, AffineBarrier) and c is not None and c[0] < 0 and not np.any(c[1:]):
            return float(barrier.d / -c[0])
    return None


def quadratic_basis(x: np.ndarray) -> np.ndarray:
    """All monomials ``x_i x_j``, ``i <= j`` (the critic for any ``n`` when no basis is given)."""
    i, j = np.triu_indices(len(x))
    return x[i] * x[j]


def linear_actor_basis(x: np.ndarray) -> np.ndarray:
    """``Psi(x) = x`` (§2.5)."""
    return np.asarray(x, dtype=np.float64)


@dataclass
class IntervalData:
    """Per-interval integrals, everything (2.40)-(2.41) need for any target policy.

    Attributes (``N`` intervals):
        delta_phi: ``Phi(x(t)) - Phi(x(t-T))``, ``(N, l_Phi)``.
        state_cost: ``int (Q(x) + B~(x)) dtau``, ``(N,)``.
        psi_psi: ``int Psi Psi' dtau``, ``(N, l_Psi, l_Psi)``.
        psi_u: ``int Psi u' dtau``, ``(N, l_Psi, m)``.
        states: every sampled state, for plots, ``(K, n)``.
        min_barrier: smallest ``h`` met in the data (how near the boundary the behaviour went).
    """

    delta_phi: np.ndarray
    state_cost: np.ndarray
    psi_psi: np.ndarray
    psi_u: np.ndarray
    states: np.ndarray
    min_barrier: float

    def __len__(self) -> int:
        return len(self.state_cost)


@dataclass
class FitResult:
    """Outcome of :meth:`SafeOffPolicyRL.fit`: weights per iteration and whether they converged."""

    critic_history: list = field(default_factory=list)
    actor_history: list = field(default_factory=list)
    converged: bool = False

    @property
    def iterations(self) -> int:
        return len(self.actor_history)


class SafeOffPolicyRL:
    """Algorithm 1: learn a safe, optimal policy ``u = P Psi(x)`` from data of a safe behaviour policy.

    Args:
        env: the env to learn on (its observation is the state ``x``); only its ``dt``, its ``.safety``
            barriers (affine), its action bounds and its cost weights ``params.Q``, ``params.R`` are read.
        gamma: barrier coefficients of (2.10), one per barrier or one for all (Table 2.1: ``(0.95, 2)``);
            ``None`` drops the barrier (the plain quadratic cost, ``gamma -> infinity``).
        Q, R: cost weights (default: the env's ``params.Q``, ``params.R``).
        critic_basis, actor_basis: ``Phi``, ``Psi`` as callables of the state (default: §2.5's for a
            4-state env with barriers on ``x1``, otherwise all quadratic monomials; ``Psi(x) = x``).
        interval_steps: env steps per Bellman interval ``T``.
        initial_actor: ``P^0``, the first target policy's weights ``(m, l_Psi)``; it should be stabilizing
            (policy iteration starts from an admissible policy). Default: ``-K`` of a behaviour that has a
            gain ``K`` (the noiseless behaviour, Algorithm 1 step 3) when ``Psi(x) = x``, else zeros.
        cap: value of ``B`` where ``h <= 0``.
        tolerance: stop when ``||[W, P]^{i+1} - [W, P]^i|| < tolerance``.
        max_iterations: stop there at the latest (``FitResult.converged`` says which).
        max_condition: largest condition number of the regression matrix accepted by :meth:`fit`.
    """

    def __init__(
        self,
        env,
        gamma=(0.95, 2.0),
        Q=None,
        R=None,
        critic_basis: Callable | None = None,
        actor_basis: Callable | None = None,
        interval_steps: int = 10,
        initial_actor=None,
        cap: float = 50.0,
        tolerance: float = 1e-6,
        max_iterations: int = 30,
        max_condition: float = 1e10,
    ):
        self.env = env
        self.dt = float(read_contract(env, "dt", "SafeOffPolicyRL"))
        space = env.action_space
        self.action_low = np.asarray(space.low, dtype=np.float64).reshape(-1)
        self.action_high = np.asarray(space.high, dtype=np.float64).reshape(-1)
        self.action_dtype = space.dtype
        self.m = self.action_low.size
        self.n = int(np.prod(env.observation_space.shape))
        cost = read_contract(env, "cost", "SafeOffPolicyRL", required=Q is None or R is None)
        self.Q = self._weight("Q", cost.Q if Q is None else Q, self.n)
        self.R = self._weight("R", cost.R if R is None else R, self.m)
        if not np.all(np.linalg.eigvalsh(self.R) > 0):
            raise ValueError(f"SafeOffPolicyRL: R must be positive definite, got {self.R.tolist()}")
        self._gamma_argument = gamma
        self.gamma = None if gamma is None else self._gamma(gamma, None)
        self.barriers: tuple = ()  # read from the env's safety spec at the first reset (see _read_barriers)
        if not (isinstance(interval_steps, int) and interval_steps >= 1):
            raise ValueError(f"SafeOffPolicyRL: interval_steps must be an integer >= 1, got {interval_steps!r}")
        self.interval_steps = interval_steps
        require_positive("SafeOffPolicyRL", "cap", cap)
        self.cap = float(cap)
        self.tolerance = float(tolerance)
        self.max_iterations = int(max_iterations)
        self.max_condition = float(max_condition)
        self.critic_basis = critic_basis or self._default_critic()
        self.actor_basis = actor_basis or linear_actor_basis
        zero = np.zeros(self.n)
        self.l_phi = len(np.atleast_1d(self.critic_basis(zero)))
        self.l_psi = len(np.atleast_1d(self.actor_basis(zero)))
        self._initial_actor_given = initial_actor is not None
        self.P = np.zeros((self.m, self.l_psi)) if initial_actor is None else np.array(initial_actor, dtype=np.float64)
        if self.P.shape != (self.m, self.l_psi):
            raise ValueError(f"SafeOffPolicyRL: initial_actor must have shape {(self.m, self.l_psi)}, "
                             f"got {self.P.shape}")
        self.W = np.zeros(self.l_phi)
        self.fit_result: FitResult | None = None  # the last fit's weight history
        self._barrier_origin = (0.0, np.zeros(self.n))

    def _read_barriers(self, env) -> None:
        """Take the barriers from the env's safety spec (defined once the env is reset)."""
        barriers = tuple(read_contract(env, "safety", "SafeOffPolicyRL").barriers)
        if not all(isinstance(b, AffineBarrier) for b in barriers):
            raise TypeError("SafeOffPolicyRL: only affine barriers (safe_envs.spec.AffineBarrier) are supported")
        if self.gamma is not None:
            self.gamma = self._gamma(self._gamma_argument, len(barriers))
        self.barriers = barriers
        zero = np.zeros(self.n)
        self._barrier_origin = self._raw_barrier(zero), self._raw_barrier_gradient(zero)
        if not np.isfinite(self._barrier_origin[0]) or not all(b.value(zero) > 0 for b in barriers):
            raise ValueError("SafeOffPolicyRL: the origin must lie strictly inside the safe set")

    # ----------------------------------------------------------------------------------- set-up helpers
    @staticmethod
    def _weight(name, value, size) -> np.ndarray:
        array = np.asarray(value, dtype=np.float64)
        matrix = array * np.eye(size) if array.ndim == 0 else (np.diag(array) if array.ndim == 1 else array)
        if matrix.shape != (size, size) or not np.all(np.isfinite(matrix)):
            raise ValueError(f"SafeOffPolicyRL: {name} must be a scalar, a vector of {size} or a {size}x{size} matrix")
        return matrix

    @staticmethod
    def _gamma(gamma, count) -> np.ndarray:
        array = np.atleast_1d(np.asarray(gamma, dtype=np.float64))
        if count is not None and array.size == 1:
            array = np.full(count, array.item())
        wrong_count = count is not None and array.shape != (count,)
        if array.ndim != 1 or wrong_count or not np.all(np.isfinite(array)) or np.any(array <= 0):
            raise ValueError(f"SafeOffPolicyRL: gamma must be one or {count or 'one per barrier'} numbers > 0 "
                             f"(or None), got {gamma!r}")
        return array

    def _default_critic(self):
        static = read_contract(self.env, "barriers", "SafeOffPolicyRL", required=False)
        y_max = None if static is None else upper_bound_of_first_state(static)
        if self.n == 4 and y_max is not None:
            return lane_keeping_critic_basis(float(y_max))
        return quadratic_basis

    # ----------------------------------------------------------------------------------- the cost (2.11)
    def _raw_barrier(self, x) -> float:
        if self.gamma is None:
            return 0.0
        total = 0.0
        for barrier, gamma in zip(self.barriers, self.gamma):
            h = barrier.value(x)
            total += self.cap if h <= 0 else min(math.log1p(1.0 / (gamma * h)), self.cap)
        return total

    def _raw_barrier_gradient(self, x) -> np.ndarray:
        gradient = np.zeros(self.n)
        if self.gamma is None:
            return gradient
        for barrier, gamma in zip(self.barriers, self.gamma):
            h = barrier.value(x)
            if h > 0:
                gradient += -1.0 / (gamma * h * h + h) * barrier.c
        return gradient

    def barrier_term(self, x) -> float:
        """``B~(x) = B(x) - B(0) - dB(0)'x`` with ``B`` the sum of (2.10) over the barriers (see module notes)."""
        value, slope = self._barrier_origin
        return self._raw_barrier(x) - value - float(slope @ x)

    def running_state_cost(self, x) -> float:
        """``Q(x) + B~(x)``, the state part of the augmented utility (2.11)."""
        return float(x @ self.Q @ x) + self.barrier_term(x)

    # ----------------------------------------------------------------------------------- data (Alg. 1, 2-4)
    def collect(self, behaviour: Callable, intervals: int, seed: int = 0, episode_intervals: int | None = None):
        """Run ``behaviour(obs, rng) -> action`` for ``intervals`` Bellman intervals; return :class:`IntervalData`.

        The env stepped is ``behaviour.env`` if the behaviour has one (e.g. :class:`SafeBehaviour`'s shielded
        env, which must wrap the learner's env), else the learner's env. The action recorded is the one applied:
        ``info["shield"]["u_safe"]`` when a shield changed it. Episodes restart (seeds ``seed, seed + 1, ...``) when
        the env ends one or
        after ``episode_intervals``; ``behaviour.reset(rng)`` is called at each start if it exists.
        """
        if not (isinstance(intervals, int) and intervals >= 1):
            raise ValueError(f"SafeOffPolicyRL.collect: intervals must be an integer >= 1, got {intervals!r}")
        env = getattr(behaviour, "env", self.env)
        start_episode = getattr(behaviour, "reset", lambda rng: None)
        gain = getattr(behaviour, "K", None)
        if not self._initial_actor_given and gain is not None and self.actor_basis is linear_actor_basis:
            self.P = -np.asarray(gain, dtype=np.float64).reshape(self.m, self.l_psi)
        rng = np.random.default_rng(seed)
        rows: dict = {"delta_phi": [], "state_cost": [], "psi_psi": [], "psi_u": []}
        states, min_h, episode = [], math.inf, 0
        obs, _ = env.reset(seed=seed)
        self._read_barriers(self.env)
        start_episode(rng)
        x = np.asarray(obs, dtype=np.float64)
        in_episode = 0
        while len(rows["state_cost"]) < intervals:
            xs, us, ended = [x], [], False
            for _ in range(self.interval_steps):
                proposed = np.asarray(behaviour(obs, rng), dtype=np.float64).reshape(-1)
                u = np.clip(proposed, self.action_low, self.action_high)
                obs, _, terminated, truncated, info = env.step(u.astype(self.action_dtype))
                if "shield" in info:
                    u = np.asarray(info["shield"]["u_safe"], dtype=np.float64).reshape(-1)
                x = np.asarray(obs, dtype=np.float64)
                xs.append(x)
                us.append(u)
                if terminated or truncated:
                    ended = True
                    break
            if len(us) == self.interval_steps:
                self._add_interval(rows, np.array(xs), np.array(us))
                states.extend(xs[:-1])
                min_h = min(min_h, min(b.value(s) for s in xs for b in self.barriers))
            in_episode += 1
            if ended or (episode_intervals is not None and in_episode >= episode_intervals):
                episode += 1
                in_episode = 0
                obs, _ = env.reset(seed=seed + episode)
                start_episode(rng)
                x = np.asarray(obs, dtype=np.float64)
        return IntervalData(
            delta_phi=np.array(rows["delta_phi"]), state_cost=np.array(rows["state_cost"]),
            psi_psi=np.array(rows["psi_psi"]), psi_u=np.array(rows["psi_u"]), states=np.array(states),
            min_barrier=float(min_h),
        )

    def _add_interval(self, rows, xs: np.ndarray, us: np.ndarray) -> None:
        dt = self.dt
        phi_start, phi_end = self.critic_basis(xs[0]), self.critic_basis(xs[-1])
        cost = np.array([self.running_state_cost(x) for x in xs])
        psi = np.array([self.actor_basis(x) for x in xs])
        outer = np.einsum("ki,kj->kij", psi, psi)
        rows["delta_phi"].append(np.asarray(phi_end) - np.asarray(phi_start))
        rows["state_cost"].append(dt * (cost[0] / 2 + cost[1:-1].sum() + cost[-1] / 2))
        rows["psi_psi"].append(dt * (outer[0] / 2 + outer[1:-1].sum(axis=0) + outer[-1] / 2))
        midpoints = (psi[:-1] + psi[1:]) / 2  # trapezoid of Psi over each step, u held constant on it
        rows["psi_u"].append(dt * np.einsum("ki,kj->ij", midpoints, us))

    # ----------------------------------------------------------------------------------- learning (Alg. 1, 5-9)
    def regression(self, data: IntervalData, P: np.ndarray):
        """``(H, y)`` of (2.39)-(2.42) for the target policy ``u^i = P Psi``: rows are intervals."""
        R = self.R
        # int u^i' R u^i = tr(P'RP int Psi Psi')
        target_cost = np.einsum("nij,ij->n", data.psi_psi, P.T @ R @ P)
        # 2 int Psi (R v)' with v = u - P Psi:  2 (int Psi u' - int Psi Psi' P') R
        actor_terms = 2.0 * (data.psi_u - np.einsum("nij,kj->nik", data.psi_psi, P)) @ R
        H = np.hstack([data.delta_phi, actor_terms.transpose(0, 2, 1).reshape(len(data), -1)])
        y = -(data.state_cost + target_cost)
        return H, y

    def fit(self, data: IntervalData, allow_unconverged: bool = False) -> FitResult:
        """Policy iteration on (2.35) with the collected data; sets ``W``, ``P`` and returns the history.

        Raises:
            NotConvergedError: the weights did not settle within ``max_iterations`` (their last iterate may
                not even be stabilizing), unless ``allow_unconverged``; the learner's weights are then unchanged.
            InsufficientDataError: (2.44) fails, or the regression matrix is rank-deficient or its condition
                number exceeds ``max_condition``.
        """
        unknowns = self.l_phi + self.m * self.l_psi
        if len(data) <= unknowns:
            raise InsufficientDataError(
                f"(2.44) needs N > l_Phi + m l_Psi = {unknowns} intervals, got N = {len(data)}: collect more data"
            )
        result = FitResult()
        P = self.P.copy()
        previous, step = None, math.inf
        for _ in range(self.max_iterations):
            H, y = self.regression(data, P)
            if not np.all(np.isfinite(H)) or not np.all(np.isfinite(y)):
                raise InsufficientDataError("the regression data contain NaN or inf (did the behaviour diverge?)")
            scale = np.linalg.norm(H, axis=0)
            if np.any(scale == 0):
                raise InsufficientDataError(
                    f"basis function(s) {np.flatnonzero(scale == 0).tolist()} of [Phi, Psi] never vary in the data"
                )
            H = H / scale  # column equilibration: the rank and condition checks then ignore the units
            singular = np.linalg.svd(H, compute_uv=False)
            rank = int(np.sum(singular > singular[0] * 1e-12)) if singular[0] > 0 else 0
            if rank < unknowns:
                raise InsufficientDataError(
                    f"the regression matrix has rank {rank} < {unknowns} unknowns: the behaviour does not excite "
                    "every basis function (add exploration noise, or drop redundant basis functions)"
                )
            condition = singular[0] / singular[-1]
            if condition > self.max_condition:
                raise InsufficientDataError(
                    f"the regression matrix is ill-conditioned (condition number {condition:.3g} > "
                    f"{self.max_condition:.3g}): richer exploration data are needed"
                )
            theta = np.linalg.lstsq(H, y, rcond=None)[0] / scale
            W, P = theta[: self.l_phi], theta[self.l_phi:].reshape(self.m, self.l_psi)
            result.critic_history.append(W.copy())
            result.actor_history.append(P.copy())
            if previous is not None:
                step = float(np.linalg.norm(theta - previous))
                if step < self.tolerance:
                    result.converged = True
                    break
            previous = theta
        if not result.converged and not allow_unconverged:
            raise NotConvergedError(
                f"policy iteration did not converge in {self.max_iterations} iterations (last change {step:.3g} > "
                f"tolerance {self.tolerance:.3g}); the data may not suit the bases: try other data or bases",
                result,
            )
        self.W, self.P = result.critic_history[-1], result.actor_history[-1]
        self.fit_result = result
        return result

    # ----------------------------------------------------------------------------------- acting
    def value(self, x) -> float:
        """The critic ``J(x) = W' Phi(x)`` (2.36)."""
        return float(self.W @ self.critic_basis(np.asarray(x, dtype=np.float64)))

    def action(self, x) -> np.ndarray:
        """``u = P Psi(x)`` (2.37), clipped to the action bounds, in the action space's dtype."""
        u = self.P @ self.actor_basis(np.asarray(x, dtype=np.float64))
        return np.clip(u, self.action_low, self.action_high).astype(self.action_dtype)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3-style ``predict`` for one observation ``(n,)`` or a batch ``(k, n)``."""
        obs = np.asarray(observation, dtype=np.float64)
        if obs.ndim == 1:
            return self.action(obs), state
        return np.stack([self.action(row) for row in obs]), state


class SafeBehaviour:
    """A safe noisy behaviour policy (Remark 2.12): ``u = -K (x - x_ref(t)) + e(t)``, applied through ``CBFShield``.

    ``e(t) = noise * sum_k sin(2 pi f_k t + phase_k)`` with random phases per episode excites every mode;
    the reference ``x_ref(t) = reach * sin(2 pi f_ref t + phase) * excursion`` sweeps the state towards both
    sides of the safe set so that the data cover the region near the boundary where the barrier term
    matters; the CBF shield keeps it safe. :meth:`lane_keeping` gives the defaults used for ``LaneKeeping-v0``.
    The shield uses the env's model: that is the
    "partial knowledge of the dynamics" Remark 2.13 allows the *behaviour* policy; the learner never reads it,
    and records the action the shield applied (``info["shield"]["u_safe"]``), not the proposed one.

    Args:
        env: the env (unshielded); ``self.env`` is the shielded env to collect on.
        gain: ``K`` (default: the LQR gain of the env's model with its cost weights).
        noise: amplitude per sinusoid (action units).
        frequencies: ``f_k`` (Hz).
        excursion: state offset of the reference at full swing, ``(n,)`` (default: none).
        reference_frequency: ``f_ref`` (Hz) of the reference sweep.
        keep: what the shield keeps (:class:`shields.CBFShield`). Default ``"barriers"``: the CBF on the safe
            set's own barriers, so the data reach the boundary (Remark 2.12); on the lane its QP is not proven
            feasible everywhere, and the shield warns so (``"auto"`` keeps a certified subset, farther from the
            edges: measured on ``data_env``, the closest approach to an edge is 0.27 m with it, under 0.15 m
            without).
    """

    def __init__(self, env, gain=None, noise: float = 0.03, frequencies: Sequence[float] = (0.3, 0.7, 1.9, 4.3),
                 excursion=None, reference_frequency: float = 0.2, keep="barriers"):
        self.K = LQR.from_env(env).K if gain is None else np.atleast_2d(np.asarray(gain, dtype=np.float64))
        self.env = CBFShield(env, keep=keep)
        self.dt = float(read_contract(env, "dt", "SafeBehaviour"))
        self.noise = float(noise)
        self.frequencies = np.asarray(frequencies, dtype=np.float64)
        n = self.K.shape[1]
        self.excursion = np.zeros(n) if excursion is None else np.asarray(excursion, dtype=np.float64).reshape(n)
        self.reference_frequency = float(reference_frequency)
        self._t = 0.0
        self._phases = np.zeros(len(self.frequencies) + 1)

    @classmethod
    def lane_keeping(cls, env, gain=None, noise: float = 0.03, reach: float = 0.7):
        """For ``LaneKeeping-v0``: the reference sweeps ``y`` to ``reach * y_max`` on both sides of the lane.

        With ``reach = 0.7`` the data come within about 0.1 m of the edges (``h ~ 0.1``), and policy iteration
        converged in 7 iterations for each of 10 data seeds; with ``reach = 0.9`` (``h ~ 0.03``) it did not
        converge for 4 of 10 seeds with the thesis' critic basis, which :meth:`SafeOffPolicyRL.fit` reports.
        """
        y_max = upper_bound_of_first_state(read_contract(env, "barriers", "SafeBehaviour.lane_keeping"))
        if y_max is None:
            raise ValueError("SafeBehaviour.lane_keeping: the env has no barrier x[0] <= y_max")
        return cls(env, gain=gain, noise=noise, excursion=[reach * y_max, 0.0, 0.0, 0.0])

    def reset(self, rng: np.random.Generator) -> None:
        """New episode: time 0 and new random phases."""
        self._t = 0.0
        self._phases = rng.uniform(0.0, 2.0 * np.pi, len(self.frequencies) + 1)

    def __call__(self, obs, rng) -> np.ndarray:
        two_pi_t = 2.0 * np.pi * self._t
        e = self.noise * np.sum(np.sin(self.frequencies * two_pi_t + self._phases[1:]))
        reference = np.sin(self.reference_frequency * two_pi_t + self._phases[0]) * self.excursion
        self._t += self.dt
        return -self.K @ (np.asarray(obs, dtype=np.float64) - reference) + e


def train_safe_off_policy(env, gamma=(0.95, 2.0), intervals: int = 400, seed: int = 0, substeps: int = 10):
    """Algorithm 1 end to end for an env like ``LaneKeeping-v0``: collect safe data, fit, return the learner.

    The data are collected on a copy of ``env`` made from its spec with ``dt / substeps`` (fine integrals)
    and a straight road (``disturbance_schedule=((0, 0),)``: the curvature is an unmodelled input for
    (2.35)), under :meth:`SafeBehaviour.lane_keeping` with half the LQR gain. The returned learner acts at
    any ``dt`` (its policy is a state feedback).
    """
    import gymnasium as gym

    if env.spec is None:
        raise ValueError("train_safe_off_policy needs an env made by gym.make (it rebuilds it from env.spec)")
    kwargs = dict(env.spec.kwargs)
    kwargs.update(dt=float(read_contract(env, "dt", "train_safe_off_policy")) / substeps,
                  disturbance_schedule=((0.0, 0.0),), terminate_on_violation=False)
    data_env = gym.make(env.spec.id, max_episode_steps=100 * 10 * substeps, **kwargs)
    behaviour = SafeBehaviour.lane_keeping(data_env)
    behaviour.K = 0.5 * behaviour.K
    learner = SafeOffPolicyRL(data_env, gamma=gamma)
    learner.fit(learner.collect(behaviour, intervals=intervals, seed=seed, episode_intervals=100))
    return learner
