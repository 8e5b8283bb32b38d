"""``SafeStableOffPolicyRL``: Algorithm 2 of chapter 3, safe and stable off-policy RL for an unknown plant.

Off-policy policy iteration (3.9)-(3.12) in the matrix form (3.36): for a stabilizing ``K_k`` (``u = -K x``,
(3.4)) the data of ``l`` intervals solve, by least squares,

    Theta_k [p_hat_k; vec(K_{k+1})] = Xi_k,
    Theta_k = [delta_xx, -2 I_xx (I_n (x) K_k' R) - 2 I_xu (I_n (x) R)],   Xi_k = -I_xx vec(Q_k),

with ``Q_k = Q + K_k' R K_k``, ``delta_xx`` the differences of ``x_bar`` (the ``n (n + 1) / 2`` monomials) over
each interval, ``I_xx = int x (x) x``, ``I_xu = int x (x) u`` (Kleinman's iteration without ``A``, ``B``;
Jiang & Jiang 2012). The thesis' (3.36) prints ``+K`` where its (3.4) uses ``u = -K x``; the row solved here is
the one derived from (3.12) for ``u = -K x``:
``x'P_k x |_{t_i}^{t_(i+1)} = -int x' Q_k x + 2 int (u + K_k x)' R K_(k+1) x``.

The three phases of Algorithm 2, as :meth:`SafeStableOffPolicyRL.learn` runs them:

1. *Safe and stable data collection*: the behaviour ``u = -K_hat x + e`` (``K_hat`` the LQR gain of the
   identifier's current estimate, ``e`` the exploration noise (3.4)) goes through the AR-CBF shield (with its
   CLF row, (3.35)); the shield's identifier learns the plant. It ends when the identifier's rank condition
   (3.27) holds and ``Theta_k`` has full column rank (with at least ``min_intervals`` intervals).
2. *Optimal policy approximation*: policy iteration on the stored data until ``||P_k - P_(k+1)|| < epsilon``.
3. *Safe target policy*: the learned ``u = -K x`` is applied through the same shield, which keeps learning.

``shield=False`` is the plain off-policy learner (Fig. 3.3): the same behaviour with the fixed initial gain
``K_0`` and no shield.

The integrals are composite trapezoids over the env's samples with ``u`` held over each step, error ``O(dt^2)``
(``P`` off by 2e-2 relative at 0.05 s, 7e-4 at 0.01 s, on exact data); with the identifier's estimate the
end correction of :class:`OffPolicyIntervals` brings that to 2e-4 and 1e-6 (measured in the tests).

Example:
    >>> import gymnasium as gym, safe_envs
    >>> learner = SafeStableOffPolicyRL(gym.make("LinearExploration-v0", dt=0.01))
    >>> run = learner.learn(seed=0)                                        # doctest: +SKIP
    >>> run.violations, run.converged                                      # doctest: +SKIP
    (0, True)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from agents.safe_off_policy import InsufficientDataError, NotConvergedError
from safe_envs.spec import read_contract
from shields.filters.arcbf import ARCBFShield

__all__ = [
    "OffPolicyIntervals",
    "PolicyIterationResult",
    "SafeStableOffPolicyRL",
    "SafeStableRun",
    "SinusoidalNoise",
    "off_policy_iteration",
    "train_safe_stable_off_policy",
]


def _monomials(x: np.ndarray) -> np.ndarray:
    """``x_bar`` of §3.5: ``x_i x_j`` for ``i <= j``."""
    i, j = np.triu_indices(len(x))
    return x[i] * x[j]


def _symmetric_from(p_hat: np.ndarray, n: int) -> np.ndarray:
    """``P`` from ``p_hat = [p11, 2 p12, ..., p22, ...]`` (§3.5)."""
    i, j = np.triu_indices(n)
    P = np.zeros((n, n))
    P[i, j] = np.where(i == j, p_hat, 0.5 * p_hat)
    return P + np.triu(P, 1).T


@dataclass
class OffPolicyIntervals:
    """The data of (3.36), kept as raw samples: per interval the states ``x_0..x_s`` and the inputs held.

    :meth:`matrices` integrates them into ``delta_xx`` (l, n(n+1)/2), ``I_xx`` (l, n^2), ``I_xu`` (l, n m)
    (``x (x) x`` and ``x (x) u`` are Kronecker products, matching ``vec`` by columns) by the composite
    trapezoid rule, with ``u`` held over each step. Its error is ``O(dt^2)``. Given a model estimate
    ``(A_hat, B_hat)`` it adds the Euler-Maclaurin end correction ``-dt^2/12 (f'(t_(k+1)) - f'(t_k))`` per step,
    with ``x' = A_hat x + B_hat u_k`` at both ends of the step: the error becomes ``O(dt^2 ||W - W_hat|| + dt^4)``.
    """

    n: int
    m: int
    dt: float
    intervals: list = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.intervals)

    def add(self, states: np.ndarray, actions: np.ndarray) -> None:
        """One interval from its samples ``x_0..x_s`` (s + 1, n) and the inputs ``u_0..u_(s-1)`` held (s, m)."""
        states = np.array(states, dtype=np.float64).reshape(-1, self.n)
        actions = np.array(actions, dtype=np.float64).reshape(len(states) - 1, self.m)
        self.intervals.append((states, actions))

    def matrices(self, A_hat=None, B_hat=None):
        """``(delta_xx, I_xx, I_xu)``; the end correction when ``A_hat``, ``B_hat`` are given."""
        dt = self.dt
        rows: tuple = ([], [], [])
        for states, actions in self.intervals:
            start, end = states[:-1], states[1:]
            xx = lambda a, b: np.einsum("ki,kj->kij", a, b).reshape(len(a), -1)  # noqa: E731
            I_xx = 0.5 * dt * (xx(start, start) + xx(end, end)).sum(axis=0)
            x_integral = 0.5 * dt * (start + end)  # (s, n) per step
            if A_hat is not None:
                rate_start = start @ A_hat.T + actions @ B_hat.T
                rate_end = end @ A_hat.T + actions @ B_hat.T
                slope_end = xx(rate_end, end) + xx(end, rate_end)
                slope_start = xx(rate_start, start) + xx(start, rate_start)
                I_xx = I_xx - dt * dt / 12.0 * (slope_end - slope_start).sum(axis=0)
                x_integral = x_integral - dt * dt / 12.0 * (rate_end - rate_start)
            rows[0].append(_monomials(states[-1]) - _monomials(states[0]))
            rows[1].append(I_xx)
            rows[2].append(np.einsum("ki,kj->ij", x_integral, actions).reshape(-1))
        return np.array(rows[0]), np.array(rows[1]), np.array(rows[2])


@dataclass
class PolicyIterationResult:
    """``P_k``, ``K_k`` of every iteration (``K[0]`` the initial gain), and whether it converged."""

    P: list
    K: list
    converged: bool

    @property
    def iterations(self) -> int:
        return len(self.P)


def off_policy_iteration(data: OffPolicyIntervals, K0: np.ndarray, Q: np.ndarray, R: np.ndarray,
                         epsilon: float = 1e-9, max_iterations: int = 50, max_condition: float = 1e10,
                         model=None):
    """Solve (3.36) repeatedly from ``K0`` until ``||P_k - P_(k-1)||_F < epsilon`` (relative to ``||P_k||``).

    ``model = (A_hat, B_hat)`` turns on the end-corrected quadrature of :class:`OffPolicyIntervals`.

    Raises:
        InsufficientDataError: ``Theta_k`` does not have full column rank (or is worse conditioned than
            ``max_condition`` with unit-norm columns): collect more, richer data.
        NotConvergedError: ``max_iterations`` reached; ``.result`` holds the iterates.
    """
    n, m = data.n, data.m
    delta_xx, I_xx, I_xu = data.matrices(*(model if model is not None else (None, None)))
    unknowns = n * (n + 1) // 2 + n * m
    if len(data) < unknowns:
        raise InsufficientDataError(f"(3.36) has {unknowns} unknowns; {len(data)} intervals are too few")
    K = np.asarray(K0, dtype=np.float64).reshape(m, n)
    Ps, Ks = [], [K.copy()]
    I_n = np.eye(n)
    for _ in range(max_iterations):
        Q_k = Q + K.T @ R @ K
        # 2 int (u + K x)' R K' x = vec(K')' [2 (I (x) R) int x (x) u + 2 (I (x) R K) int x (x) x]
        theta = np.hstack([delta_xx, -2.0 * I_xx @ np.kron(I_n, R @ K).T - 2.0 * I_xu @ np.kron(I_n, R).T])
        xi = -I_xx @ Q_k.reshape(-1)
        scale = np.linalg.norm(theta, axis=0)
        if np.any(scale == 0) or np.linalg.cond(theta / scale) > max_condition:
            raise InsufficientDataError(
                f"Theta_k of (3.36) is rank-deficient or ill-conditioned over {len(data)} intervals: "
                "collect longer or with more exploration noise")
        solution = np.linalg.lstsq(theta, xi, rcond=None)[0]
        P = _symmetric_from(solution[: n * (n + 1) // 2], n)
        # vec(K_{k+1}) with x (x) (R v): the unknown is K_{k+1} arranged as (n, m) by rows of x
        K = solution[n * (n + 1) // 2:].reshape(n, m).T
        Ps.append(P)
        Ks.append(K.copy())
        if len(Ps) > 1 and np.linalg.norm(Ps[-1] - Ps[-2]) < epsilon * max(1.0, float(np.linalg.norm(P))):
            return PolicyIterationResult(P=Ps, K=Ks, converged=True)
    result = PolicyIterationResult(P=Ps, K=Ks, converged=False)
    raise NotConvergedError(f"off-policy iteration did not converge in {max_iterations} iterations", result)


class SinusoidalNoise:
    """Exploration noise ``e(t) = amplitude sqrt(2 / terms) sum_i sin(omega_i t + phi_i)`` per input (RMS
    ``amplitude``).

    Frequencies are drawn uniformly in ``[0.5, 10]`` rad/s and phases in ``[0, 2 pi)`` from ``seed``; a sum of
    sinusoids is the usual persistently exciting probe of off-policy RL (Jiang & Jiang 2012). The thesis does
    not print its noise; ``amplitude`` is in the action's units.
    """

    def __init__(self, amplitude: float, inputs: int = 1, terms: int = 10, seed: int = 0):
        if not (math.isfinite(amplitude) and amplitude >= 0):
            raise ValueError(f"SinusoidalNoise: amplitude must be >= 0, got {amplitude!r}")
        rng = np.random.default_rng(seed)
        self.amplitude = float(amplitude)
        self.frequencies = rng.uniform(0.5, 10.0, size=(inputs, terms))
        self.phases = rng.uniform(0.0, 2.0 * np.pi, size=(inputs, terms))

    def __call__(self, t: float) -> np.ndarray:
        terms = self.frequencies.shape[1]
        return self.amplitude * math.sqrt(2.0 / terms) * np.sin(self.frequencies * t + self.phases).sum(axis=1)


@dataclass
class SafeStableRun:
    """What one run of Algorithm 2 did, step by step (for Figs. 3.2-3.5) and in sum.

    Attributes:
        t: time of each step (s), ``(T,)``; states ``(T + 1, n)``; nominal and applied actions ``(T, m)``.
        phase: 1 (data collection), 3 (learned policy) per step; the iteration (phase 2) runs between them.
        W_hat, bound: the identifier's estimate ``[A_hat, B_hat]`` and its element-wise bound per step
            (``(T, n, n + m)``; empty for the plain learner).
        iteration: the policy iteration's ``P_k``, ``K_k`` (``None`` if it never ran).
        violations: steps whose next state was outside the safe set. diverged: the env truncated on
            divergence. converged: policy iteration met its criterion.
    """

    t: np.ndarray
    states: np.ndarray
    nominal: np.ndarray
    applied: np.ndarray
    phase: np.ndarray
    W_hat: np.ndarray
    bound: np.ndarray
    iteration: PolicyIterationResult | None
    violations: int
    diverged: bool
    collection_steps: int

    @property
    def converged(self) -> bool:
        return self.iteration is not None and self.iteration.converged

    @property
    def K(self) -> np.ndarray | None:
        """The learned gain (``u = -K x``)."""
        return None if self.iteration is None else self.iteration.K[-1]

    @property
    def P(self) -> np.ndarray | None:
        return None if self.iteration is None else self.iteration.P[-1]


class SafeStableOffPolicyRL:
    """Algorithm 2: collect data safely under the AR-CBF shield, iterate (3.36), apply the result safely.

    Args:
        env: the env of the unknown linear plant (``LinearExploration-v0`` or any with ``.safety``, ``dt``,
            a Box action space and the state as observation). Its ``.model`` is never read.
        shield: wrap the env in :class:`shields.ARCBFShield` (Algorithm 2) or not (the plain learner of
            Fig. 3.3, which applies the behaviour as it is).
        noise: the exploration noise ``e(t)`` (a callable ``t -> (m,)``), default
            ``SinusoidalNoise(noise_amplitude)``.
        noise_amplitude: RMS of the default noise, in the action's units (default 1.6 ``u_max``: on
            ``LinearExploration-v0`` the plain learner diverges with it, and violates without diverging at 0.6).
        A0, B0, prior_bound: the prior (default ``env.unwrapped.model_prior``); ``K_0`` is the LQR gain of
            ``(A0, B0)`` unless ``K0`` is given.
        Q, R: cost weights (3.3) (default: Table 3.1's ``I``, ``1``).
        interval_steps: env steps per interval of (3.36) (default: 0.1 s worth).
        min_intervals: intervals to collect before trying (3.36) (default ten times its unknowns).
        max_collection_steps: give up collecting after this many steps (``InsufficientDataError``).
        epsilon, max_iterations: the stopping rule of phase 2.
        clf: use the CLF row (3.35) in the shield (default ``True``, as in the thesis).
        quadrature: ``"corrected"`` (default with the shield): the integrals of (3.36) get the end correction
            of :class:`OffPolicyIntervals` from the identifier's estimate at the time of the iteration; the
            plain learner has no estimate and uses ``"trapezoid"``. The iteration itself reads only data.
        shield_kwargs: more keyword arguments for :class:`shields.ARCBFShield` (``keep="barriers"`` unless given:
            the thesis' rows, not a certified subset).
    """

    def __init__(self, env, shield: bool = True, noise: Callable | None = None,
                 noise_amplitude: float | None = None, A0=None, B0=None, prior_bound=None, K0=None, Q=None,
                 R=None, interval_steps: int | None = None, min_intervals: int | None = None,
                 max_collection_steps: int = 200_000, epsilon: float = 1e-9, max_iterations: int = 50,
                 clf: bool = True, quadrature: str = "corrected", shield_kwargs: dict | None = None):
        base = env.unwrapped
        prior = read_contract(env, "model_prior", "SafeStableOffPolicyRL", required=False)
        A0 = prior.A if A0 is None and prior is not None else A0
        B0 = prior.B if B0 is None and prior is not None else B0
        prior_bound = prior.bound if prior_bound is None and prior is not None else prior_bound
        if A0 is None or B0 is None:
            raise TypeError(f"SafeStableOffPolicyRL: {type(base).__name__} offers no model_prior; pass A0 and B0")
        self.A0 = np.atleast_2d(np.asarray(A0, dtype=np.float64))
        self.n = self.A0.shape[0]
        self.B0 = np.asarray(B0, dtype=np.float64).reshape(self.n, -1)
        self.m = self.B0.shape[1]
        self.Q = np.eye(self.n) if Q is None else np.atleast_2d(np.asarray(Q, dtype=np.float64))
        self.R = np.eye(self.m) if R is None else np.atleast_2d(np.asarray(R, dtype=np.float64))
        self.dt = float(read_contract(env, "dt", "SafeStableOffPolicyRL"))
        space = env.action_space
        self.low, self.high = space.low.astype(np.float64), space.high.astype(np.float64)
        if noise is None:
            amplitude = 1.6 * float(np.max(self.high)) if noise_amplitude is None else float(noise_amplitude)
            noise = SinusoidalNoise(amplitude, inputs=self.m)
        self.noise = noise
        K_start = (self._lqr_gain(self.A0, self.B0) if K0 is None
                   else np.asarray(K0, dtype=np.float64).reshape(self.m, self.n))
        if K_start is None:
            raise ValueError("SafeStableOffPolicyRL: (A0, B0) is not stabilizable; pass a stabilizing K0")
        self.K0: np.ndarray = K_start
        unknowns = self.n * (self.n + 1) // 2 + self.n * self.m
        self.interval_steps = max(1, int(round(0.1 / self.dt))) if interval_steps is None else int(interval_steps)
        self.min_intervals = 10 * unknowns if min_intervals is None else int(min_intervals)
        if self.interval_steps < 1 or self.min_intervals < unknowns:
            raise ValueError(f"SafeStableOffPolicyRL: need interval_steps >= 1 and min_intervals >= {unknowns}")
        self.max_collection_steps = int(max_collection_steps)
        self.epsilon, self.max_iterations = float(epsilon), int(max_iterations)
        self.shielded = bool(shield)
        if quadrature not in ("corrected", "trapezoid"):
            raise ValueError(f"SafeStableOffPolicyRL: quadrature must be 'corrected' or 'trapezoid', "
                             f"got {quadrature!r}")
        self.corrected = quadrature == "corrected" and self.shielded
        self._learned_K: np.ndarray | None = None
        if shield:
            # Algorithm 2 explores with the AR-CBF's own rows (3.32)/(3.34), as in the thesis, not with a certified
            # subset of the box (shields.certificate.robust_subset): its data should reach the box's edges
            kwargs = dict(A0=self.A0, B0=self.B0, prior_bound=prior_bound, clf=clf, Q=self.Q, R=self.R,
                          keep="barriers")
            kwargs.update(shield_kwargs or {})
            self.env = ARCBFShield(env, **kwargs)
        else:
            self.env = env

    def _lqr_gain(self, A, B) -> np.ndarray | None:
        try:
            P = scipy.linalg.solve_continuous_are(A, B, self.Q, self.R)
        except (np.linalg.LinAlgError, ValueError):
            return None
        return np.linalg.solve(self.R, B.T @ P)

    @property
    def identifier(self):
        return self.env.identifier if self.shielded else None

    def behaviour_gain(self) -> np.ndarray:
        """``K_hat``: the LQR gain of the identifier's current estimate (shielded), else ``K_0``."""
        if self.shielded:
            K = self._lqr_gain(self.identifier.A, self.identifier.B)
            if K is not None:
                return K
        return self.K0

    def learn(self, seed: int = 0, exploit_time: float = 5.0) -> SafeStableRun:
        """Run the three phases from ``env.reset(seed=seed)`` and return the record (see :class:`SafeStableRun`).

        Raises:
            InsufficientDataError: no full-rank data within ``max_collection_steps`` (or the state diverged
                first: then the run is returned through ``error.run``).
        """
        log: dict = {"t": [], "states": [], "nominal": [], "applied": [], "phase": [], "W": [], "bound": []}
        obs, _ = self.env.reset(seed=seed)
        state = self._state(obs)
        log["states"].append(state)
        data = OffPolicyIntervals(self.n, self.m, self.dt)
        violations, diverged, t = 0, False, 0.0
        interval_x, interval_u = [state], []
        K_behaviour = self.behaviour_gain()
        iteration: PolicyIterationResult | None = None
        exploit_steps = int(round(exploit_time / self.dt))
        phase, steps, exploit_done = 1, 0, 0
        while True:
            if phase == 1:
                u_nom = -K_behaviour @ state + self.noise(t)
            else:
                u_nom = -iteration.K[-1] @ state  # type: ignore[union-attr]  # phase 2 starts once it ran
            u_nom = np.clip(u_nom, self.low, self.high)
            obs, _, terminated, truncated, info = self.env.step(u_nom.astype(self.env.action_space.dtype))
            applied = info["shield"]["u_safe"] if self.shielded else u_nom.astype(np.float32).astype(np.float64)
            new_state = self._state(obs)
            violations += int(info["violation"])
            steps += 1
            t += self.dt
            for key, value in (("t", t), ("nominal", u_nom), ("applied", applied), ("phase", phase),
                               ("states", new_state)):
                log[key].append(value)
            if self.shielded:
                log["W"].append(self.identifier.W.copy())
                log["bound"].append(self.identifier.bound.copy())
            state = new_state
            if info.get("diverged", False):
                diverged = True
                break
            if phase == 1:
                interval_x.append(state)
                interval_u.append(applied)
                if terminated or truncated:
                    obs, _ = self.env.reset()
                    state = self._state(obs)
                    interval_x, interval_u = [state], []
                    continue
                if len(interval_u) == self.interval_steps:
                    data.add(np.array(interval_x), np.array(interval_u))
                    interval_x, interval_u = [state], []
                    K_behaviour = self.behaviour_gain()
                    ready = len(data) >= self.min_intervals and (not self.shielded or self.identifier.rank_ok)
                    if ready:
                        try:
                            model = (self.identifier.A, self.identifier.B) if self.corrected else None
                            iteration = off_policy_iteration(data, self.K0, self.Q, self.R, self.epsilon,
                                                             self.max_iterations, model=model)
                            collection = steps
                            phase = 3
                        except InsufficientDataError:
                            pass
                if phase == 1 and steps >= self.max_collection_steps:
                    raise InsufficientDataError(f"no full-rank data of (3.36) in {steps} steps")
            else:
                exploit_done += 1
                if terminated or truncated:
                    obs, _ = self.env.reset()
                    state = self._state(obs)
                if exploit_done >= exploit_steps:
                    break
        empty = np.zeros((0, self.n, self.n + self.m))
        if iteration is not None:
            self._learned_K = iteration.K[-1]
        return SafeStableRun(
            t=np.array(log["t"]), states=np.array(log["states"]), nominal=np.array(log["nominal"]),
            applied=np.array(log["applied"]), phase=np.array(log["phase"]),
            W_hat=np.array(log["W"]) if log["W"] else empty, bound=np.array(log["bound"]) if log["bound"] else empty,
            iteration=iteration, violations=violations, diverged=diverged,
            collection_steps=collection if iteration is not None else steps,
        )

    def _state(self, obs) -> np.ndarray:
        """The plant's state: the shielded env's true state (``.safety``), which the observation rounds to float32."""
        return np.array(read_contract(self.env, "safety", "SafeStableOffPolicyRL").state, dtype=np.float64)[: self.n]

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3-style ``predict`` of the learned policy ``-K x`` (after :meth:`learn`)."""
        if self._learned_K is None:
            raise RuntimeError("SafeStableOffPolicyRL.predict: call learn() first")
        obs = np.asarray(observation, dtype=np.float64)
        u = np.clip(-(obs[..., : self.n] @ self._learned_K.T), self.low, self.high)
        return u.astype(np.float32), None


def train_safe_stable_off_policy(env, seed: int = 0, exploit_time: float = 1.0, **kwargs) -> SafeStableOffPolicyRL:
    """Run Algorithm 2 on a fresh env of ``env``'s spec (no time limit) and return the trained learner.

    ``predict`` of the result is the learned ``u = -K x`` (apply it through a shield for Algorithm 2's phase 3).
    """
    import gymnasium as gym

    spec = env.spec
    if spec is None:
        raise ValueError("train_safe_stable_off_policy: the env needs a registered spec (gym.make)")
    fresh = gym.make(spec.id, max_episode_steps=10 ** 9, **spec.kwargs)
    learner = SafeStableOffPolicyRL(fresh, **kwargs)
    learner.learn(seed=seed, exploit_time=exploit_time)
    return learner
