"""The plants of the env contract: :class:`LinearModel` (exact zero-order hold), :class:`ControlAffineModel`
``x' = f(x) + g(x) u (+ E d)`` (its own integrator), a prior of an unknown plant (:class:`ModelPrior`)
and the running cost (:class:`QuadraticCost`)."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import scipy.linalg

from safe_envs.autodiff import Derivative
from safe_envs.validation import as_vector, derivative_bounds, require_hashable_key


def zoh_discretize(A, B, E, dt: float):
    """Exact zero-order-hold discretization of ``x' = A x + B u + E d`` over ``dt`` seconds.

    Uses one matrix exponential of the block matrix ``[[A, B, E], [0, 0, 0]] dt``.

    Returns:
        ``(Ad, Bd, Ed)`` with ``x_{k+1} = Ad x_k + Bd u_k + Ed d_k``.
    """
    n, m = B.shape
    p = E.shape[1]
    block = np.zeros((n + m + p, n + m + p))
    block[:n, :n] = A
    block[:n, n : n + m] = B
    block[:n, n + m :] = E
    phi = scipy.linalg.expm(block * dt)
    return phi[:n, :n].copy(), phi[:n, n : n + m].copy(), phi[:n, n + m :].copy()


@dataclass(frozen=True, eq=False)
class LinearModel:
    """Known linear plant ``x' = A x + B u + E d`` stepped by zero-order hold at ``dt`` (s).

    ``d`` is an exogenous disturbance the controller does not choose (road curvature in chapter 2);
    ``disturbance_bound`` bounds ``|d|`` element-wise, so a shield can be robust to it without knowing
    ``d(t)``.

    Attributes:
        A: drift matrix, ``(n, n)``.
        B: input matrix, ``(n, m)``.
        dt: sampling period (s).
        E: disturbance matrix, ``(n, p)``; ``(n, 0)`` when there is none.
        disturbance_bound: element-wise bound on ``|d|``, ``(p,)``.
        Ad, Bd, Ed: the exact ZOH matrices (computed).
        step_matrix: ``[Ad Bd Ed]``, ``(n, n + m + p)`` (computed): :meth:`step` is this matrix times
            ``[x; u; d]``, one product, as the envs step their plants (bit for bit).
    """

    A: np.ndarray
    B: np.ndarray
    dt: float
    E: np.ndarray | None = None
    disturbance_bound: np.ndarray | None = None
    Ad: np.ndarray = field(init=False)
    Bd: np.ndarray = field(init=False)
    Ed: np.ndarray = field(init=False)
    step_matrix: np.ndarray = field(init=False)

    def __post_init__(self):
        A = np.atleast_2d(np.asarray(self.A, dtype=np.float64))
        B = np.asarray(self.B, dtype=np.float64)
        if B.ndim == 1:
            B = B.reshape(-1, 1)
        n = A.shape[0]
        if A.shape != (n, n):
            raise ValueError(f"LinearModel: A must be square, got shape {A.shape}")
        if B.ndim != 2 or B.shape[0] != n:
            raise ValueError(f"LinearModel: B must have {n} rows, got shape {B.shape}")
        E = np.zeros((n, 0)) if self.E is None else np.asarray(self.E, dtype=np.float64).reshape(n, -1)
        bound = (
            np.zeros(E.shape[1])
            if self.disturbance_bound is None
            else as_vector("LinearModel disturbance_bound", self.disturbance_bound, E.shape[1])
        )
        if np.any(bound < 0):
            raise ValueError(f"LinearModel: disturbance_bound must be >= 0, got {bound}")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"LinearModel: dt must be a positive number of seconds, got {self.dt}")
        for name, value in (("A", A), ("B", B), ("E", E)):
            object.__setattr__(self, name, value)
            value.setflags(write=False)
        object.__setattr__(self, "disturbance_bound", bound)
        Ad, Bd, Ed = zoh_discretize(A, B, E, float(self.dt))
        for name, value in (("Ad", Ad), ("Bd", Bd), ("Ed", Ed), ("step_matrix", np.hstack((Ad, Bd, Ed)))):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def state_dim(self) -> int:
        return self.A.shape[0]

    @property
    def action_dim(self) -> int:
        return self.B.shape[1]

    def f(self, x: np.ndarray) -> np.ndarray:
        """Drift ``f(x) = A x``."""
        return self.A @ x

    def g(self, x: np.ndarray) -> np.ndarray:
        """Input matrix ``g(x) = B``."""
        return self.B

    def step(self, x: np.ndarray, u: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """Exact ZOH step ``Ad x + Bd u + Ed d`` (``d`` omitted: zero), as the one product
        ``step_matrix @ [x; u; d]``: what the envs compute (bit for bit)."""
        p = self.Ed.shape[1]
        disturbance = np.zeros(p) if d is None or not p else np.ravel(d)
        return self.step_matrix.dot(np.concatenate((np.ravel(x), np.ravel(u), disturbance)))

    def state_within(self, x: np.ndarray, u: np.ndarray, tau: float, d: np.ndarray | None = None) -> np.ndarray:
        """The state ``tau`` seconds into a step from ``x`` under ``u`` (and ``d``) held, ``0 <= tau <= dt``: the
        ZOH over ``tau`` (each ``tau``'s matrices computed once)."""
        cache = self.__dict__.setdefault("_within", {})
        matrices = cache.get(tau)
        if matrices is None:
            matrices = cache[tau] = zoh_discretize(self.A, self.B, self.E, float(tau))
        Ad, Bd, Ed = matrices
        value = Ad.dot(x) + Bd.dot(u)
        return value if d is None or not Ed.shape[1] else value + Ed.dot(np.ravel(d))


def _zero_drift(x: np.ndarray) -> np.ndarray:
    """``f = 0``: the drift of a driftless :class:`ControlAffineModel`."""
    return np.zeros_like(x)


def _rk4(field_fn: Callable, x: np.ndarray, u: np.ndarray, d: np.ndarray | None, dt: float, substeps: int):
    """``substeps`` classical Runge-Kutta steps of ``x' = field_fn(x, u, d)`` over ``dt``, ``u`` and ``d`` held."""
    h = dt / substeps
    for _ in range(substeps):
        k1 = field_fn(x, u, d)
        k2 = field_fn(x + (0.5 * h) * k1, u, d)
        k3 = field_fn(x + (0.5 * h) * k2, u, d)
        k4 = field_fn(x + h * k3, u, d)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


@dataclass(frozen=True, eq=False)
class ControlAffineModel:
    """Known nonlinear plant ``x' = f(x) + g(x) u + E d``, stepped over ``dt`` (s) with ``u`` and ``d`` held.

    ``step`` is the plant as the env steps it: classical RK4 with ``substeps`` sub-steps by default, or the env's
    own ``integrator(x, u, d) -> x_next`` (Gymnasium's Pendulum integrates by semi-implicit Euler; its safety
    wrapper passes that). The CBF shield's guarantee is about this ``step``: it holds for an env that steps
    through the same function (:mod:`shields.filters.nonlinear`).

    ``f`` and ``g`` are callables on numpy arrays. Written with analytic numpy operations they are differentiated
    exactly by the complex step (:mod:`safe_envs.autodiff`), else by central differences; a given
    ``jacobian_f`` is used as is.

    Attributes:
        f: drift ``f(x) -> (n,)``; ``None`` for a driftless plant (``f = 0``, e.g. a kinematic unicycle; ``f`` is
            then the zero function and ``driftless`` is ``True``).
        g: input matrix ``g(x) -> (n, m)``.
        dt: step (s).
        state_dim: ``n``; default the size of ``state_bounds``.
        E: disturbance matrix ``(n, p)`` (default none); ``disturbance_bound``: ``|d| <= bound`` element-wise.
        integrator: ``integrator(x, u, d) -> x_next`` over ``dt``; default RK4 with ``substeps``.
        substeps: RK4 sub-steps per ``dt`` (default 4).
        jacobian_f: ``df/dx (x) -> (n, n)``, when known.
        state_bounds: ``(low, high)``, the box (in state units) where the model is meant to hold: the
            feasibility check of :func:`shields.filters.nonlinear.certify_nonlinear` covers it.
        step_jacobian_bounds: ``(low, high)``, each ``(n, n)``: ``low <= d step(x, u, d) / dx <= high``
            element-wise at every state, every admissible ``u`` and every ``d`` within its bound (for a step with
            clips or other kinks, Lipschitz, its generalized Jacobian). With it, and ``gradient_bounds`` on every
            barrier, the feasibility check is a proof (:mod:`shields.certificate.cell_proof`) instead of a sample.
        flow: ``flow(x, u, tau, d) -> x(tau)``, the state ``tau`` seconds into a step under the held ``u`` (for
            :class:`~shields.CBFShield`'s ``between_samples``); default RK4 over ``tau``, none for an ``integrator``.
        exact_rest: the ``integrator`` leaves every state exactly where it is under ``u = 0`` and no disturbance
            (an exact flow of a driftless plant does; RK4 of a driftless plant does so without it). Declared by
            the env, checked at construction on the ``state_bounds``' centre, corners and 64 seeded draws; with it
            a driftless plant keeps the ``"zero-action"`` certificate
            (:func:`shields.filters.nonlinear.certify_nonlinear`).
        key: a hashable value naming ``f``, ``g`` and ``integrator`` (e.g. the physical parameters they read), or a
            zero-argument callable returning one, for a plant whose parameters can change (it is read at each
            certification). Two models with equal keys (and equal ``dt``, ``E``, bounds and ``substeps``)
            promise the same step; the nonlinear shield's proof on cells is then cached by it
            (:func:`shields.filters.nonlinear.certify_nonlinear`). ``None`` (the default) caches nothing.
    """

    f: Callable | None
    g: Callable
    dt: float
    state_dim: int | None = None
    E: Any = None
    disturbance_bound: Any = None
    integrator: Callable | None = None
    substeps: int = 4
    jacobian_f: Callable | None = None
    state_bounds: tuple | None = None
    step_jacobian_bounds: Any = None
    key: Any = None
    exact_rest: bool = False
    flow: Callable | None = None
    driftless: bool = field(init=False, default=False)
    action_dim: int = field(init=False, default=0)

    def __post_init__(self):
        owner = "ControlAffineModel"
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"{owner}: dt must be a positive number of seconds, got {self.dt!r}")
        if not callable(self.g) or (self.f is not None and not callable(self.f)):
            raise TypeError(f"{owner}: f (or None) and g must be callables on numpy arrays")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"{owner}: substeps must be an int >= 1, got {self.substeps!r}")
        if self.integrator is not None and not callable(self.integrator):
            raise TypeError(f"{owner}: integrator must be a callable integrator(x, u, d) -> x_next")
        if not callable(self.key):
            require_hashable_key(owner, self.key)
        bounds = None
        if self.state_bounds is not None:
            low, high = (np.asarray(b, dtype=np.float64).reshape(-1) for b in self.state_bounds)
            if low.shape != high.shape or not np.all(np.isfinite(low) & np.isfinite(high) & (low < high)):
                raise ValueError(f"{owner}: state_bounds must be (low, high) of equal size, finite, low < high; got "
                                 f"{self.state_bounds!r}")
            bounds = (low, high)
            object.__setattr__(self, "state_bounds", bounds)
        n = self.state_dim if self.state_dim is not None else (None if bounds is None else bounds[0].size)
        if not (isinstance(n, int) and n >= 1) or (bounds is not None and bounds[0].size != n):
            raise ValueError(f"{owner}: give state_dim (an int >= 1) or state_bounds of that size; got state_dim="
                             f"{self.state_dim!r}")
        object.__setattr__(self, "state_dim", n)
        if self.step_jacobian_bounds is not None:
            jacobian = derivative_bounds(f"{owner}: step_jacobian_bounds", self.step_jacobian_bounds, 2)
            if jacobian[0].shape != (n, n):
                raise ValueError(f"{owner}: step_jacobian_bounds must be two ({n}, {n}) arrays, got shape "
                                 f"{jacobian[0].shape}")
            object.__setattr__(self, "step_jacobian_bounds", jacobian)
        probe = np.zeros(n) if bounds is None else 0.5 * (bounds[0] + bounds[1])
        G = np.asarray(self.g(probe), dtype=np.float64)
        G = G.reshape(n, 1) if G.ndim == 1 and G.size == n else G
        if G.ndim != 2 or G.shape[0] != n:
            raise ValueError(f"{owner}: g(x) must be an (n, m) = ({n}, m) array, got shape {G.shape}")
        object.__setattr__(self, "action_dim", G.shape[1])
        if self.f is None:  # driftless: f = 0, still callable as model.f(x) like LinearModel.f
            object.__setattr__(self, "driftless", True)
            object.__setattr__(self, "f", _zero_drift)
        else:
            drift = np.asarray(self.f(probe), dtype=np.float64)
            if drift.shape != (n,):
                raise ValueError(f"{owner}: f(x) must be an ({n},) array, got shape {drift.shape}")
        E = np.zeros((n, 0)) if self.E is None else np.asarray(self.E, dtype=np.float64).reshape(n, -1)
        bound = (np.zeros(E.shape[1]) if self.disturbance_bound is None
                 else as_vector(f"{owner} disturbance_bound", self.disturbance_bound, E.shape[1]))
        if np.any(bound < 0):
            raise ValueError(f"{owner}: disturbance_bound must be >= 0, got {bound}")
        E.setflags(write=False)
        object.__setattr__(self, "E", E)
        object.__setattr__(self, "disturbance_bound", bound)
        object.__setattr__(self, "_f_jacobian", Derivative(self._drift, "ControlAffineModel's f"))
        if self.exact_rest:
            self._check_exact_rest(owner)

    def _check_exact_rest(self, owner: str) -> None:
        """Raise ``ValueError`` unless ``step(x, 0)`` returns ``x`` exactly at the state bounds' centre and corners
        and at 64 seeded draws in them (a check of the declaration, not a proof)."""
        if self.integrator is None or self.state_bounds is None:
            raise ValueError(f"{owner}: exact_rest declares an integrator's rest: give the integrator and "
                             f"state_bounds (RK4 of a driftless plant rests exactly without it)")
        low, high = self.state_bounds
        corners = [np.array(c) for c in itertools.product(*zip(low.tolist(), high.tolist()))][:64]
        draws = list(np.random.default_rng(0).uniform(low, high, size=(64, low.size)))
        zero = np.zeros(self.action_dim)
        for x in [0.5 * (low + high)] + corners + draws:
            moved = np.asarray(self.step(x, zero), dtype=np.float64)
            if moved.shape != x.shape or not bool((moved == x).all()):
                raise ValueError(f"{owner}: exact_rest is declared, but the integrator moves {x.tolist()} to "
                                 f"{moved.tolist()} under u = 0")

    # ------------------------------------------------------------------ the plant
    def _drift(self, x: np.ndarray) -> np.ndarray:
        return cast(Callable, self.f)(x)  # None was replaced by the zero function at construction

    def _input_matrix(self, x: np.ndarray) -> np.ndarray:
        G = np.asarray(self.g(x))
        return G.reshape(-1, 1) if G.ndim == 1 else G

    def vector_field(self, x: np.ndarray, u: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """The vector field ``f(x) + g(x) u + E d``."""
        # ndarray.dot: @'s BLAS product (bit for bit, real and complex) without its dispatch; RK4 calls this 4
        # times a sub-step
        value = self._input_matrix(x).dot(u)
        if not self.driftless:
            value = self._drift(x) + value
        return value if d is None or not self.E.shape[1] else value + self.E @ d

    def step(self, x: np.ndarray, u: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """The state after ``dt`` under ``u`` (and ``d``) held: the env's ``integrator``, or RK4."""
        if type(u) is not np.ndarray or u.ndim == 0:
            u = np.atleast_1d(u)
        if self.integrator is not None:
            return self.integrator(x, u, d)
        return _rk4(self.vector_field, x, u, d, float(self.dt), self.substeps)

    @property
    def has_flow(self) -> bool:
        """Whether :meth:`state_within` can give the state inside a step: a declared ``flow``, or the default RK4
        (an env's own ``integrator`` says nothing about the states between its samples)."""
        return self.flow is not None or self.integrator is None

    def state_within(self, x: np.ndarray, u: np.ndarray, tau: float, d: np.ndarray | None = None) -> np.ndarray:
        """The state ``tau`` seconds into a step from ``x`` under ``u`` (and ``d``) held, ``0 <= tau <= dt``: the
        declared ``flow(x, u, tau, d)``, else RK4 over ``tau`` with ``substeps`` sub-steps. An env's own
        ``integrator`` without a ``flow`` raises ``TypeError``."""
        if type(u) is not np.ndarray or u.ndim == 0:
            u = np.atleast_1d(u)
        if self.flow is not None:
            return self.flow(x, u, tau, d)
        if self.integrator is not None:
            raise TypeError("ControlAffineModel: the states inside a step need a flow(x, u, tau, d); this model "
                            "steps by an env's own integrator and declares none")
        return _rk4(self.vector_field, x, u, d, float(tau), self.substeps)

    # ------------------------------------------------------------------ derivatives
    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """``df/dx`` at ``x``, ``(n, n)``: the given ``jacobian_f``, else differentiated."""
        if self.jacobian_f is not None:
            return np.asarray(self.jacobian_f(np.asarray(x, dtype=np.float64)), dtype=np.float64)
        return self.__dict__["_f_jacobian"](np.asarray(x, dtype=np.float64))

    @property
    def derivative_method(self) -> str:
        """How ``df/dx`` is computed: ``"given"``, ``"complex-step"``, ``"central-differences"``, ``"unchecked"``."""
        return "given" if self.jacobian_f is not None else self.__dict__["_f_jacobian"].method

    def linearize(self, x: Any, u: Any) -> LinearModel:
        """The continuous-time linearization at ``(x, u)``: ``A = d(f + g u)/dx``, ``B = g(x)``, as a
        :class:`LinearModel` at this ``dt`` (e.g. for an LQR nominal controller)."""
        x = np.asarray(x, dtype=np.float64)
        u = np.atleast_1d(np.asarray(u, dtype=np.float64))
        input_part = Derivative(lambda z: self._input_matrix(z) @ u, "g(x) u")(x)
        return LinearModel(A=self.jacobian(x) + input_part, B=self._input_matrix(x), dt=float(self.dt),
                           E=self.E if self.E.shape[1] else None,
                           disturbance_bound=self.disturbance_bound if self.E.shape[1] else None)


@dataclass(frozen=True, eq=False)
class ModelPrior:
    """What a user knows of an unknown linear plant before any data: a guess and a bound on its error.

    The learning shields (:class:`shields.ARCBFShield`) start from it. An env that offers one exposes it as
    ``env.unwrapped.model_prior``; it is *not* the plant (that is ``.model``, which those shields never read).

    Attributes:
        A: guess ``A0`` of the drift matrix, ``(n, n)``; with ``B`` it must be stabilizable (Assumption 3.1).
        B: guess ``B0`` of the input matrix, ``(n, m)``.
        bound: element-wise bound on ``|[A - A0, B - B0]|``, ``(n, n + m)`` (a number is broadcast): the
            ``w_bar_i`` of Table 3.1 at ``t = 0``. Safety from the first step holds only if it is true.
        disturbed: whether the plant has an exogenous disturbance ``E d`` (known to the user even when the
            plant is not). The AR-CBF's identifier and error bound (3.15)-(3.33) assume none, so
            :class:`shields.ARCBFShield` refuses a prior that says so.
    """

    A: Any  # array-like in, np.ndarray (n, n) after construction
    B: Any  # array-like in, np.ndarray (n, m)
    bound: Any  # a number or array-like in, np.ndarray (n, n + m)
    disturbed: bool = False

    def __post_init__(self):
        A = np.atleast_2d(np.asarray(self.A, dtype=np.float64))
        n = A.shape[0]
        B = np.asarray(self.B, dtype=np.float64)
        B = B.reshape(n, -1) if B.ndim == 1 and B.size == n else B
        if A.shape != (n, n) or B.ndim != 2 or B.shape[0] != n:
            raise ValueError(f"ModelPrior: need A (n, n) and B (n, m), got {A.shape} and {B.shape}")
        bound = np.broadcast_to(np.asarray(self.bound, dtype=np.float64), (n, n + B.shape[1])).copy()
        for name, value in (("A", A), ("B", B), ("bound", bound)):
            if not np.all(np.isfinite(value)):
                raise ValueError(f"ModelPrior: {name} must be finite, got {value.tolist()}")
        if np.any(bound < 0):
            raise ValueError(f"ModelPrior: bound must be >= 0, got {bound.tolist()}")
        for name, value in (("A", A), ("B", B), ("bound", bound)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)


@dataclass(frozen=True, eq=False)
class QuadraticCost:
    """The running cost ``(x - goal)' Q (x - goal) + u' R u`` whose integral over a step is minus the reward.

    Attributes:
        Q: state weight ``(n, n)``.
        R: input weight ``(m, m)``.
        goal: the state the cost is measured from, ``(n,)`` (the origin for most envs).
    """

    Q: np.ndarray
    R: np.ndarray
    goal: np.ndarray

    def __post_init__(self):
        Q = np.atleast_2d(np.asarray(self.Q, dtype=np.float64))
        R = np.atleast_2d(np.asarray(self.R, dtype=np.float64))
        goal = as_vector("QuadraticCost goal", self.goal, Q.shape[0])
        if Q.shape != (goal.size, goal.size) or R.shape[0] != R.shape[1]:
            raise ValueError(f"QuadraticCost: need Q (n, n) for a goal of {goal.size} and a square R, "
                             f"got {Q.shape} and {R.shape}")
        for name, value in (("Q", Q), ("R", R), ("goal", goal)):
            if not np.all(np.isfinite(value)):
                raise ValueError(f"QuadraticCost: {name} must be finite, got {value.tolist()}")
            value.setflags(write=False)
            object.__setattr__(self, name, value)
