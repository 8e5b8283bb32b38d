"""``ExperienceReplayIdentifier``: the filtered-regressor model learner of §3.4.1, (3.13)-(3.27).

The unknown plant ``x' = A x + B u = W phi``, ``W = [A, B]``, ``phi = [x; u]`` (3.13), is written as
``x' = G(t) psi`` with ``G = phi' (x) I_n`` and ``psi = vec(W)`` (column-major) (3.14). The filters

    sigma' = -beta sigma + x'        (3.15)
    Omega' = -beta Omega + G         (3.16),  Omega = x_s' (x) I_n
    x_s'   = -beta x_s + phi         (3.17)

give ``sigma = Omega psi`` (3.22) with ``sigma = x(t) - e^{-beta t} x(0) - beta x_s[:n]`` (3.23) -- no
derivative of ``x`` is needed. (The converted text prints ``e^{+beta t}`` in (3.23); integrating (3.18) by
parts gives ``e^{-beta t}``, used here, and only the state part of ``x_s`` enters.) The estimate follows the
experience-replay law (3.26)

    psi_hat' = beta_psi1 Omega' e + beta_psi2 sum_i Omega_i' e_i,   e = sigma - Omega psi_hat (3.24)-(3.25)

over a memory stack of ``(sigma_i, Omega_i)``; once the rank condition (3.27) ``rank [Omega_1', ...,
Omega_p'] = n^2 + n m`` holds, ``psi_hat`` converges exponentially (Lemma 3.1).

Discretization at the env's ``dt`` (stated, as the sampled data require one):

* ``u`` is held over each step (the env's zero-order hold), so the input part of ``x_s`` is exact;
* ``x`` is interpolated linearly between samples inside the step, and the filter's exponential weight is
  integrated exactly against that interpolation (closed-form weights ``w0``, ``w1``);
* (3.26) is stepped exactly with ``Omega``, ``sigma`` and the stack held over the step (a linear ODE with a
  symmetric matrix: one eigendecomposition), so no gain is too large for ``dt``.

The error bound (what :class:`shields.ARCBFShield` needs in (3.32)) is computed from the stack, not assumed:
with ``S`` the stacked ``Omega_i``, ``r`` the stacked residuals ``sigma_i - Omega_i psi_hat`` and ``delta``
the (unknown) discretization error of the stacked filters, ``psi - psi_hat = S^+ (r - delta)`` whenever ``S``
has full column rank, so element-wise

    |psi - psi_hat|_j <= |(S^+ r)_j| + ||row_j(S^+)|| ||delta||.

``||delta||`` is bounded rigorously from the data and the prior: inside a step ``x'' = A x'``, so the
interpolation error of ``x`` is at most ``tau (dt - tau) / 2 * M`` with ``M <= a_bar ||chord|| / (1 - a_bar dt)``
(``chord = (x_{k+1} - x_k) / dt``, ``a_bar`` an upper bound of ``||A||_2`` from the prior), which accumulates
in the filter as ``eps_{k+1} = e^{-beta dt} eps_k + M dt^3 / 12`` and enters each sample as
``||delta_i|| <= (beta + a_bar) eps``. The bound is also never looser than the prior's own
``bound_0 + |psi_hat - psi_0|``. It holds if the prior holds; that is what it assumes.

Example:
    >>> import numpy as np
    >>> ident = ExperienceReplayIdentifier(A0=np.zeros((1, 1)), B0=np.ones((1, 1)), dt=0.01, prior_bound=3.0)
    >>> x = np.array([0.5])
    >>> for k in range(400):
    ...     u = np.array([np.sin(0.05 * k)])
    ...     x_next = np.exp(-0.01) * x + (1 - np.exp(-0.01)) * 2.0 * u   # x' = -x + 2u
    ...     ident.update(x, u, x_next)
    ...     x = x_next
    >>> ident.rank_ok, bool(np.all(np.abs(ident.W - [[-1.0, 2.0]]) <= ident.bound))
    (True, True)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from safe_envs.validation import require_positive
from shields.core.replay import best_swap, exact_step, filter_weights

__all__ = ["ExperienceReplayIdentifier", "IdentifierSample"]


@dataclass
class IdentifierSample:
    """One memory-stack entry: ``sigma_i`` (n,), ``Omega_i`` (n, N) and the bound on its filter error."""

    sigma: np.ndarray
    omega: np.ndarray
    delta_bound: float
    gram: np.ndarray  # omega' omega
    moment: np.ndarray  # omega' sigma


class ExperienceReplayIdentifier:
    """Learn ``W = [A, B]`` of ``x' = A x + B u`` online with the filters and replay law of §3.4.1.

    Args:
        A0, B0: the initial estimate ``(A_hat_0, B_hat_0)``, ``(n, n)`` and ``(n, m)`` (Assumption 3.1).
        dt: sampling period (s) of the data.
        prior_bound: element-wise bound on ``|[A - A0, B - B0]|``: a number or ``(n, n + m)``. Used until
            the rank condition holds, as a cap afterwards, and for ``a_bar`` in the data bound.
        beta: filter gain ``beta`` (1/s) of (3.15)-(3.17).
        beta_psi1, beta_psi2: gains of (3.26) (Table 3.1: 10, 10).
        stack_size: most entries kept in the memory stack (default ``3 (n^2 + n m)``).
        rank_tol: the stack has full rank when its smallest singular value exceeds ``rank_tol`` times its
            largest.

    Attributes:
        W: the current estimate ``[A_hat, B_hat]`` (n, n + m); ``A``, ``B`` are views of it.
        bound: element-wise bound on ``|W - W_true|`` (n, n + m), see the module docstring.
        rank_ok: whether (3.27) holds on the stack.

    Raises:
        ValueError: on shapes that do not match, a non-finite entry or a gain ``<= 0``.
    """

    def __init__(self, A0, B0, dt: float, prior_bound, beta: float = 1.0, beta_psi1: float = 10.0,
                 beta_psi2: float = 10.0, stack_size: int | None = None, rank_tol: float = 1e-6):
        A0 = np.atleast_2d(np.asarray(A0, dtype=np.float64))
        n = A0.shape[0]
        B0 = np.asarray(B0, dtype=np.float64)
        B0 = B0.reshape(n, -1) if B0.ndim == 1 else B0
        if A0.shape != (n, n) or B0.ndim != 2 or B0.shape[0] != n:
            raise ValueError(f"ExperienceReplayIdentifier: need A0 (n, n), B0 (n, m); got {A0.shape}, {B0.shape}")
        m = B0.shape[1]
        for name, value in (("dt", dt), ("beta", beta), ("beta_psi1", beta_psi1), ("beta_psi2", beta_psi2)):
            require_positive("ExperienceReplayIdentifier", name, value)
        try:
            prior = np.broadcast_to(np.asarray(prior_bound, dtype=np.float64), (n, n + m)).copy()
        except ValueError as error:
            raise ValueError(f"ExperienceReplayIdentifier: prior_bound must be a number or ({n}, {n + m}) for "
                             f"A0 {A0.shape} and B0 {B0.shape}, got shape {np.shape(prior_bound)}") from error
        if not np.all(np.isfinite(prior)) or np.any(prior < 0):
            raise ValueError(f"ExperienceReplayIdentifier: prior_bound must be finite and >= 0, got {prior_bound!r}")
        if not (np.all(np.isfinite(A0)) and np.all(np.isfinite(B0))):
            raise ValueError("ExperienceReplayIdentifier: A0 and B0 must be finite")
        self.n, self.m = n, m
        self.N = n * (n + m)
        self.dt, self.beta = float(dt), float(beta)
        self.beta_psi1, self.beta_psi2 = float(beta_psi1), float(beta_psi2)
        self.stack_size = int(stack_size) if stack_size is not None else 3 * self.N
        if self.stack_size < self.N // n:
            raise ValueError(f"ExperienceReplayIdentifier: stack_size must be >= {self.N // n}, got {stack_size!r}")
        self.rank_tol = float(rank_tol)
        self.W0 = np.hstack([A0, B0])
        self.prior_bound = prior
        # an upper bound of ||A||_2 from the prior: ||A0||_2 + ||bound_A||_F
        self.a_bar = float(np.linalg.norm(A0, 2) + np.linalg.norm(prior[:, :n]))
        if self.a_bar * self.dt >= 1.0:  # the interpolation bound of the module docstring needs a_bar dt < 1
            raise ValueError(
                f"ExperienceReplayIdentifier: the data bound needs a_bar dt < 1, with a_bar = {self.a_bar:.4g} 1/s "
                f"(an upper bound of ||A|| from the prior); at dt = {self.dt} s it would be infinite and every "
                f"sample dropped. Use dt < {1.0 / self.a_bar:.4g} s, or a tighter prior")
        self._decay, self._c0, self._w0, self._w1 = filter_weights(self.beta, self.dt)
        self.psi = self.W0.reshape(-1, order="F").copy()
        self.stack: list = []
        self._gram = np.zeros((self.N, self.N))
        self._gram_floor = 0.0  # smallest eigenvalue of the stack's Gram matrix
        self._moment = np.zeros(self.N)  # sum of omega_i' sigma_i over the stack
        self._gram_inverse: np.ndarray | None = None
        self.sigma_min = 0.0
        self.rank = 0
        self.steps = 0
        self.bound = prior.copy()
        self._eye = np.eye(n)
        self.restart()

    # ------------------------------------------------------------------ estimates
    @property
    def W(self) -> np.ndarray:
        """``[A_hat, B_hat]`` (n, n + m)."""
        return self.psi.reshape(self.n, self.n + self.m, order="F")

    @property
    def A(self) -> np.ndarray:
        return self.W[:, : self.n]

    @property
    def B(self) -> np.ndarray:
        return self.W[:, self.n:]

    @property
    def rank_ok(self) -> bool:
        """(3.27): the stacked ``Omega_i`` have full column rank ``n^2 + n m``."""
        return self.rank == self.N

    @property
    def error_bound(self) -> float:
        """A bound on ``||psi_hat - psi||_2`` (the ``a`` of (3.32)): the norm of the element-wise bound."""
        return float(np.linalg.norm(self.bound))

    # ------------------------------------------------------------------ data
    def restart(self) -> None:
        """Restart the filters (a new episode: the state jumps). The stack and the estimate are kept."""
        self._x_s = np.zeros(self.n + self.m)
        self._x_start: np.ndarray | None = None
        self._start_weight = 1.0  # e^{-beta t}
        self._eps = 0.0  # bound on the interpolation error accumulated in x_s[:n]

    def update(self, x, u, x_next) -> None:
        """One sample: state ``x``, the input ``u`` held over the step and the next state ``x_next``."""
        x = np.asarray(x, dtype=np.float64).reshape(self.n)
        u = np.asarray(u, dtype=np.float64).reshape(self.m)
        x_next = np.asarray(x_next, dtype=np.float64).reshape(self.n)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u)) and np.all(np.isfinite(x_next))):
            raise ValueError(f"ExperienceReplayIdentifier: non-finite sample x={x}, u={u}, x_next={x_next}")
        if self._x_start is None:
            self._x_start = x.copy()
        n, dt = self.n, self.dt
        self._x_s[:n] = self._decay * self._x_s[:n] + self._w0 * x + self._w1 * x_next
        self._x_s[n:] = self._decay * self._x_s[n:] + self._c0 * u
        self._start_weight *= self._decay
        if self.a_bar * dt < 1.0:
            chord = float(np.linalg.norm(x_next - x)) / dt
            curvature = self.a_bar * chord / (1.0 - self.a_bar * dt)  # max ||x''|| inside the step
            self._eps = self._decay * self._eps + curvature * dt ** 3 / 12.0
        else:
            self._eps = math.inf
        sigma = x_next - self._start_weight * self._x_start - self.beta * self._x_s[:n]
        omega = np.zeros((n, self.N))  # x_s' (x) I_n
        for j, value in enumerate(self._x_s):
            omega[:, j * n:(j + 1) * n] = value * self._eye
        gram = np.kron(np.outer(self._x_s, self._x_s), self._eye)
        sample = IdentifierSample(sigma=sigma, omega=omega, delta_bound=(self.beta + self.a_bar) * self._eps,
                                  gram=gram, moment=omega.T @ sigma)
        self._remember(sample)
        self._step_estimate(sigma, omega)
        self._update_bound()
        self.steps += 1

    def _remember(self, sample: IdentifierSample) -> None:
        """Add the sample to the stack, or swap it in where that raises the stack's smallest singular value."""
        if not math.isfinite(sample.delta_bound) or not np.any(sample.omega):
            return
        if len(self.stack) < self.stack_size:
            self.stack.append(sample)
            self._gram = self._gram + sample.gram
            self._moment = self._moment + sample.moment
        else:
            best = best_swap(self._gram, np.stack([s.gram for s in self.stack]), sample.gram, self._gram_floor)
            if best is None:
                return
            self._gram = self._gram - self.stack[best].gram + sample.gram
            self._moment = self._moment - self.stack[best].moment + sample.moment
            self.stack[best] = sample
        self._gram_floor = float(np.linalg.eigvalsh(self._gram)[0])
        self._gram_inverse = None

    def _step_estimate(self, sigma: np.ndarray, omega: np.ndarray) -> None:
        """Exact step of (3.26) over ``dt`` with its data held: ``psi' = g - H psi``."""
        H = self.beta_psi1 * omega.T @ omega + self.beta_psi2 * self._gram
        g = self.beta_psi1 * omega.T @ sigma + self.beta_psi2 * self._moment
        self.psi = exact_step(self.psi, H, g, self.dt)

    def _update_bound(self) -> None:
        """Element-wise error bound from the stack (module docstring), capped by the prior's.

        With ``G = S'S`` (the stack's Gram matrix) ``S^+ r = G^-1 sum_i Omega_i' sigma_i - psi_hat`` and
        ``||row_j(S^+)||^2 = (G^-1)_jj``, so no SVD of the tall ``S`` is needed.
        """
        prior_now = self.prior_bound + np.abs(self.W - self.W0)
        if self._gram_inverse is None and self.stack:
            eigenvalues, vectors = np.linalg.eigh(self._gram)
            top = max(float(eigenvalues[-1]), 0.0)
            self.rank = int(np.sum(eigenvalues > (self.rank_tol ** 2) * top)) if top > 0 else 0
            self.sigma_min = math.sqrt(max(float(eigenvalues[0]), 0.0)) if self.rank == self.N else 0.0
            if self.rank == self.N:
                inverse = (vectors / eigenvalues) @ vectors.T
                self._gram_inverse = inverse
                self._centre = inverse @ self._moment  # the least-squares fit of the stack
                self._row_norms = np.sqrt(np.maximum(np.diag(inverse), 0.0))
                self._delta_norm = math.sqrt(sum(s.delta_bound ** 2 for s in self.stack))
            else:
                self._gram_inverse = np.zeros((0, 0))
        if not self.rank_ok:
            self.bound = prior_now
            return
        data = np.abs(self._centre - self.psi) + self._row_norms * self._delta_norm
        self.bound = np.minimum(prior_now, data.reshape(self.n, self.n + self.m, order="F"))

    def model_set(self):
        """``(W_c, r)``: the element-wise box ``|W_true - W_c| <= r`` of models both the prior and the data allow.

        It is the intersection of the prior's box ``W0 +- prior_bound`` with the data's ``W_hat +- bound``; its
        centre ``W_c`` is the estimate a robust shield should use (it equals ``W0`` before the data say more).
        """
        low = np.maximum(self.W0 - self.prior_bound, self.W - self.bound)
        high = np.minimum(self.W0 + self.prior_bound, self.W + self.bound)
        high = np.maximum(high, low)  # empty only if the prior was false: keep a degenerate box, never NaN
        return 0.5 * (low + high), 0.5 * (high - low)

    def report(self) -> dict:
        """Status for ``info["shield"]``: rank, stack size, smallest singular value, the bound."""
        return {
            "identifier_rank": self.rank,
            "identifier_rank_ok": self.rank_ok,
            "identifier_stack": len(self.stack),
            "identifier_sigma_min": self.sigma_min,
            "error_bound": self.error_bound,
        }
