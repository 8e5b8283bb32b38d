"""The env contract: everything a shield or an agent reads of an environment, and nothing else.

This module is the stable API between environments and shields (DESIGN.md, "The environments").
An environment, ours or a user's, exposes the attributes of :data:`CONTRACT`, each declared by a
``typing.Protocol`` below (a shield needs only the ones its docstring lists):

==========================  =========================  ========================================================
attribute                   protocol                   what it is
==========================  =========================  ========================================================
``safety``                  :class:`HasSafety`         :class:`SafetySpec` of the *current* step: the barriers
                                                       ``h_i(x) >= 0`` (safe), the true state ``x`` they take,
                                                       the sensed agents and the agents' measurements
``model``                   :class:`HasModel`          the known plant, a :class:`LinearModel` or a
                                                       :class:`ControlAffineModel`
``model_prior``             :class:`HasModelPrior`     a guess of an unknown plant and its error bound
``dt``                      :class:`HasStepPeriod`     the step period (s)
``barriers``                :class:`HasStaticBarriers` the barriers, readable before ``reset`` (envs whose
                                                       safe set does not move)
``x_min``                   :class:`SensesAgents`      lateral distance (m) below which a sensed agent is risky
``measurement_error_bounds``  :class:`MeasuresAgents`  each agent's known measurement error bound (m)
``cost``                    :class:`HasCost`           the quadratic running cost the reward integrates
``forecasts_barriers``      :class:`ForecastsBarriers` ``False`` when moving barriers carry no ``d_next``
``barrier_motion``          :class:`HasBarrierMotion`  how fast each moving barrier's offset may change
``operating_box``           :class:`HasOperatingBox`   ``(low, high)``: the box of states (``inf`` where
                                                       unbounded) a certified subset may be bounded by
==========================  =========================  ========================================================

and ``extreme_action_keeps_barriers`` (:class:`KeepsBarriersAtBounds`): ``True`` when the bound of the action that
raises a sensed agent's barrier keeps it from falling.

The action bounds are the env's ``action_space`` (a ``gymnasium.spaces.Box``).

Shields find these attributes with :func:`contract_provider`: the outermost layer of the wrapper stack that
defines the name, the order of gymnasium's ``get_wrapper_attr``, so that a user's wrapper can supply
``.safety`` and ``.model`` for an env the user does not own. Unlike ``get_wrapper_attr`` it never evaluates a
property to find it (``safety`` is defined only after ``reset``). A missing attribute raises
:class:`EnvContractError` naming it.

Barriers are of two kinds:

* :class:`AffineBarrier` ``h(x) = c.x + d``: the box of chapter 3 (3.38), the lane of chapter 2, the
  headway of chapter 4 (4.39). A barrier whose offset moves with the world (the headway to another
  vehicle) carries ``d_next``, its offset at the next sample, when the env knows it.
* :class:`DistanceBarrier` ``h(x) = ||P_i x - P_j x|| - D``: the pairwise distance of chapter 5 (5.7).
  It is convex in ``x``, so its linearization is a global lower bound -- which is what makes a
  discrete-time CBF condition built on it exact (see ``shields.filters.cbf``).
* :class:`Barrier` ``h(x)`` or ``h(x, t)``: any smooth function, its gradient given or differentiated
  (:mod:`safe_envs.autodiff`); shielded by evaluating it on the model's own step (:mod:`shields.filters.nonlinear`).

Models are of two kinds: :class:`LinearModel` (exact zero-order hold) and :class:`ControlAffineModel`
``x' = f(x) + g(x) u (+ E d)``, stepped by its own integrator (RK4 sub-steps by default, or the env's).

Changing these classes' fields or meaning is a breaking change and bumps the package's major version.

Example:
    >>> import numpy as np
    >>> from safe_envs.spec import AffineBarrier, SafetySpec
    >>> upper = AffineBarrier("x1 <= 1", c=np.array([-1.0, 0.0]), d=1.0)
    >>> spec = SafetySpec(barriers=(upper,), state=np.array([0.25, 0.0]))
    >>> spec.values()
    array([0.75])
"""

from __future__ import annotations

import inspect
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, cast

import numpy as np
import scipy.linalg

from safe_envs.autodiff import Derivative
from safe_envs.validation import all_finite

__all__ = [
    "AffineBarrier",
    "Barrier",
    "ControlAffineModel",
    "BarrierMotion",
    "CONTRACT",
    "DistanceBarrier",
    "EnvContractError",
    "ForecastsBarriers",
    "ExternalAgent",
    "HasBarrierMotion",
    "HasOperatingBox",
    "KeepsBarriersAtBounds",
    "HasCost",
    "HasModel",
    "HasModelPrior",
    "HasSafety",
    "HasStaticBarriers",
    "HasStepPeriod",
    "LinearModel",
    "MeasuresAgents",
    "ModelPrior",
    "QuadraticCost",
    "RelativeMeasurements",
    "SafetySpec",
    "SensesAgents",
    "contract_provider",
    "has_contract",
    "read_contract",
    "zoh_discretize",
]


def _as_vector(name: str, value, length: int | None = None) -> np.ndarray:
    """A read-only float64 copy of ``value`` (the spec's records are immutable, so shields may cache by them)."""
    array = np.array(value, dtype=np.float64)
    if array.ndim != 1 or (length is not None and array.shape[0] != length):
        want = f"shape ({length},)" if length is not None else "a 1-D array"
        raise ValueError(f"{name} must be {want}, got shape {array.shape}")
    if not all_finite(array):
        raise ValueError(f"{name} must be finite, got {array}")
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class AffineBarrier:
    """Affine barrier ``h(x) = c.x + d``; the set ``{x : h(x) >= 0}`` is safe.

    Attributes:
        name: human-readable label, e.g. ``"y <= y_max"``.
        c: gradient ``dh/dx``, shape ``(n,)``.
        d: offset (units of ``h``).
        d_next: the offset at the next sample when the barrier moves with the world (e.g. the position
            of a lead vehicle one step ahead); ``None`` when it does not move.
        alpha: the class-K gain (1/s) the env suggests for this barrier (a thesis table value, or a
            choice documented by the env); shields use it unless told otherwise.
    """

    name: str
    c: np.ndarray
    d: float
    d_next: float | None = None
    alpha: float | None = None
    affine = True
    convex = True

    def __post_init__(self):
        object.__setattr__(self, "c", _as_vector(f"AffineBarrier {self.name!r} c", self.c))
        if not math.isfinite(self.d):
            raise ValueError(f"AffineBarrier {self.name!r}: d must be finite, got {self.d}")
        if not any(self.c.tolist()):
            raise ValueError(f"AffineBarrier {self.name!r}: c must not be all zeros")

    @property
    def offset_next(self) -> float:
        """Offset at the next sample (``d`` when the barrier does not move)."""
        return float(self.d if self.d_next is None else self.d_next)

    def value(self, x: np.ndarray) -> float:
        """``h(x)``."""
        return float(self.c @ x + self.d)

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """``dh/dx`` (constant)."""
        return self.c


@dataclass(frozen=True, eq=False)
class DistanceBarrier:
    """Distance barrier ``h(x) = ||x[i] - x[j]|| - D`` between two position blocks of the state, (5.7).

    Attributes:
        name: label, e.g. ``"|p1 - p2| >= D_s"``.
        i: indices of the first position in ``x`` (e.g. ``(0, 1)``).
        j: indices of the second position in ``x``.
        distance: minimum distance ``D`` (m).
        alpha: suggested class-K gain (1/s), as for :class:`AffineBarrier`.
    """

    name: str
    i: tuple
    j: tuple
    distance: float
    alpha: float | None = None
    affine = False
    convex = True

    def __post_init__(self):
        if len(self.i) != len(self.j) or len(self.i) == 0:
            raise ValueError(f"DistanceBarrier {self.name!r}: i and j must be equal-length index tuples")
        if not self.distance > 0:
            raise ValueError(f"DistanceBarrier {self.name!r}: distance must be > 0, got {self.distance}")

    def value(self, x: np.ndarray) -> float:
        """``h(x) = ||p_i - p_j|| - D``."""
        delta = x[list(self.i)] - x[list(self.j)]
        return float(np.sqrt(delta @ delta) - self.distance)

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """``dh/dx``: the unit vector from ``p_j`` to ``p_i`` on block ``i``, its negative on ``j``."""
        delta = x[list(self.i)] - x[list(self.j)]
        norm = float(np.sqrt(delta @ delta))
        grad = np.zeros_like(x, dtype=np.float64)
        if norm == 0.0:
            return grad
        grad[list(self.i)] = delta / norm
        grad[list(self.j)] = -delta / norm
        return grad


def _derivative_bounds(name: str, value: Any, ndim: int) -> tuple[np.ndarray, np.ndarray]:
    """Element-wise bounds ``(low, high)`` on a derivative: two finite arrays of ``ndim`` dimensions and one shape,
    ``low <= high`` (read-only)."""
    try:
        low, high = (np.array(v, dtype=np.float64) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (low, high) of arrays of numbers, got {value!r}") from None
    if (low.shape != high.shape or low.ndim != ndim or not low.size or not np.all(np.isfinite(low))
            or not np.all(np.isfinite(high)) or np.any(low > high)):
        shape = "(n,)" if ndim == 1 else "(n, n)"
        raise ValueError(f"{name} must be (low, high), two finite {shape} arrays with low <= high, got {value!r}")
    for bound in (low, high):
        bound.setflags(write=False)
    return low, high


def _takes_time(fn: Callable) -> bool:
    """Whether ``fn`` is called ``fn(x, t)`` (two or more positional parameters without a default) or ``fn(x)``."""
    try:
        parameters = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):  # a builtin without a signature: called with x alone
        return False
    positional = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    required = [p for p in parameters if p.kind in positional and p.default is p.empty]
    return len(required) >= 2 or any(p.kind == p.VAR_POSITIONAL for p in parameters)


def _hashable_key(owner: str, key: Any) -> None:
    """Raise ``TypeError`` unless ``key`` is hashable (``None`` is)."""
    try:
        hash(key)
    except TypeError:
        raise TypeError(f"{owner}: key must be hashable (a tuple of numbers and strings, say), got "
                        f"{type(key).__name__}") from None


@dataclass(frozen=True, eq=False)
class Barrier:
    """Any smooth barrier ``h(x) >= 0`` (or time-varying ``h(x, t) >= 0``, ``t`` in s), the safe set.

    The shield evaluates ``h`` on the model's own one-step prediction (:mod:`shields.filters.nonlinear`), so ``h`` needs
    no particular form; its gradient serves the linearization that proposes an action (every proposed action is
    then checked on ``h`` itself) and the relative-degree test.

    Attributes:
        name: label, e.g. ``"|theta| <= 0.6"``.
        h: ``h(x) -> float`` or ``h(x, t) -> float``, on a numpy state ``(n,)`` (taken to be time-varying when it
            has two positional parameters; the shield then reads ``t`` from :attr:`SafetySpec.time`).
        grad: ``grad(x) -> (n,)`` (or ``grad(x, t)``); default: differentiated (:mod:`safe_envs.autodiff`:
            the complex step, checked once against central differences).
        alpha: class-K gain (1/s) the env suggests, as for :class:`AffineBarrier`.
        relative_degree: the barrier's relative degree, when known; default: found from the model's Lie
            derivatives at the first state the shield sees.
        gradient_bounds: ``(low, high)``, each ``(n,)``: ``low <= dh/dx (x) <= high`` element-wise at every state
            (``(c, c)`` for ``h = c.x + d``). With the model's ``step_jacobian_bounds`` it lets
            :func:`shields.filters.nonlinear.certify_nonlinear` prove the shield's feasibility
            (:mod:`shields.certificate.cell_proof`).
        key: a hashable value naming ``h`` and ``grad`` (e.g. the parameters they close over): two barriers with
            equal keys promise the same functions. With a :attr:`ControlAffineModel.key` as well, the proof of
            the shield's feasibility is cached by them (one proof for every env built alike); ``None`` (the
            default) caches nothing.
    """

    name: str
    h: Callable
    grad: Callable | None = None
    alpha: float | None = None
    relative_degree: int | None = None
    gradient_bounds: Any = None
    key: Any = None
    time_varying: bool = field(init=False, default=False)  # whether h takes (x, t), found from its signature
    affine = False
    convex = False

    def __post_init__(self):
        if not callable(self.h):
            raise TypeError(f"Barrier {self.name!r}: h must be a callable h(x) or h(x, t), got {type(self.h).__name__}")
        if self.grad is not None and not callable(self.grad):
            raise TypeError(f"Barrier {self.name!r}: grad must be a callable or None, got {type(self.grad).__name__}")
        if self.relative_degree is not None and not (isinstance(self.relative_degree, int)
                                                     and self.relative_degree >= 1):
            raise ValueError(f"Barrier {self.name!r}: relative_degree must be an int >= 1, got "
                             f"{self.relative_degree!r}")
        if self.gradient_bounds is not None:
            object.__setattr__(self, "gradient_bounds",
                               _derivative_bounds(f"Barrier {self.name!r}: gradient_bounds", self.gradient_bounds, 1))
        _hashable_key(f"Barrier {self.name!r}", self.key)
        object.__setattr__(self, "time_varying", _takes_time(self.h))
        object.__setattr__(self, "_derivative", Derivative(self.h, f"Barrier {self.name!r}'s h"))

    def _time(self, t: float | None) -> float:
        if t is None:
            raise ValueError(f"Barrier {self.name!r} is time-varying (h(x, t)) and needs the time: the env's "
                             "SafetySpec must give `time`")
        return float(t)

    def value(self, x: np.ndarray, t: float | None = None) -> float:
        """``h(x)`` (``h(x, t)`` for a time-varying barrier)."""
        if type(x) is not np.ndarray or x.dtype != np.float64:
            x = np.asarray(x, dtype=np.float64)
        raw = self.h(x, self._time(t)) if self.time_varying else self.h(x)
        value = raw if type(raw) is float else float(np.real(raw))
        if not math.isfinite(value):
            raise ValueError(f"Barrier {self.name!r}: h is not finite at {np.asarray(x).tolist()}")
        return value

    def gradient(self, x: np.ndarray, t: float | None = None) -> np.ndarray:
        """``dh/dx`` at ``x``: the given ``grad``, else differentiated (see :attr:`derivative_method`)."""
        x = np.asarray(x, dtype=np.float64)
        args = (self._time(t),) if self.time_varying else ()
        source = self.grad if self.grad is not None else self.__dict__["_derivative"]
        grad = np.asarray(source(x, *args), dtype=np.float64).reshape(-1)
        if grad.shape != x.shape or not all_finite(grad):
            raise ValueError(f"Barrier {self.name!r}: the gradient must be {x.size} finite numbers at "
                             f"{x.tolist()}, got {grad.tolist()}")
        return grad

    @property
    def derivative_method(self) -> str:
        """How the gradient is computed: ``"given"``, ``"complex-step"``, ``"central-differences"`` or
        ``"unchecked"`` (not yet used)."""
        return "given" if self.grad is not None else self.__dict__["_derivative"].method


@dataclass(frozen=True, eq=False)
class BarrierMotion:
    """What is assumed of a moving affine barrier ``h(x) = c.x + d(t)``: how fast its offset can change.

    A certificate for moving barriers (:mod:`shields.certificate`) holds under this assumption: over any step,
    ``(d_next - d) / dt`` lies in ``[rate_low, rate_high]`` (units of ``h`` per second; for a headway, the other
    vehicle's speed, m/s).

    Attributes:
        name: the barrier's name, as the :class:`SafetySpec` lists it while it applies.
        c: its gradient ``dh/dx``, shape ``(n,)`` (fixed; only the offset moves).
        rate_low, rate_high: the assumed bounds on the offset's rate of change.
        alpha: the class-K gain the env suggests (as :class:`AffineBarrier`'s).
    """

    name: str
    c: np.ndarray
    rate_low: float
    rate_high: float
    alpha: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "c", _as_vector(f"BarrierMotion {self.name!r} c", self.c))
        if not (np.isfinite(self.rate_low) and np.isfinite(self.rate_high) and self.rate_low <= self.rate_high):
            raise ValueError(f"BarrierMotion {self.name!r}: need finite rate_low <= rate_high, got "
                             f"{self.rate_low!r}, {self.rate_high!r}")


@dataclass(frozen=True, eq=False)
class ExternalAgent:
    """Another agent as the ego senses it at this step (chapter 4): no model, only its current state.

    Its barrier is affine in the ego state ``x`` and in the agent's coordinate ``z``, (4.39):
    ``l(x, z) = c.x + b z + d`` (the headway ``y_other - y_e - v_e / 2``: ``c = [-1, -1/2]``, ``b = 1``,
    ``d = 0``). :class:`shields.LZCBFShield` learns ``z' = W Phi(z)`` for each risky agent from these.

    Attributes:
        agent_id: identity, stable while the agent stays in view.
        z: the agent's coordinate that enters the barrier (m), e.g. its position along the ego's path.
        lateral: its lateral distance to the ego's path (m), for the initial safety assessment (§4.5.2).
        ahead: whether it is ahead of the ego along the path (an agent behind cannot be headed into).
        c, b, d: the barrier ``l(x, z) = c.x + b z + d``.
        alpha: the class-K gain (1/s) the env suggests.
        row_margin, row_margin_slope: a bound ``row_margin + row_margin_slope . u`` (m), for every action ``u``
            within the bounds, on how much ``l`` at the next sample, computed from these ``c, b, d`` and the ego's
            model, may exceed the barrier's true next value. 0 and ``None`` for a barrier affine in ``x`` and an
            exact model; for a barrier affine only locally (``c, d`` its tangent at the sensed state), or a model
            that departs from the plant, the env states the bound here and a shield takes it off the rows that
            look one step ahead.
        approach_bound: a bound (m/s) on how fast ``z`` can move towards the barrier's unsafe side,
            ``-sign(b) z' <= approach_bound``, that the env knows of the agent (a stated assumption, e.g. a speed
            limit the agent keeps); ``None`` (default): none, the shield relies on what it learns.
    """

    agent_id: object
    z: float
    lateral: float
    ahead: bool
    c: np.ndarray
    b: float = 1.0
    d: float = 0.0
    alpha: float | None = None
    row_margin: float = 0.0
    row_margin_slope: np.ndarray | None = None
    approach_bound: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "c", _as_vector(f"ExternalAgent {self.agent_id!r} c", self.c))
        if self.approach_bound is not None and not (math.isfinite(self.approach_bound) and self.approach_bound >= 0):
            raise ValueError(f"ExternalAgent {self.agent_id!r}: approach_bound must be a finite number >= 0 (m/s) "
                             f"or None, got {self.approach_bound!r}")
        if self.row_margin_slope is not None:
            object.__setattr__(self, "row_margin_slope",
                               _as_vector(f"ExternalAgent {self.agent_id!r} row_margin_slope", self.row_margin_slope))
        for name in ("z", "lateral", "b", "d", "row_margin"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"ExternalAgent {self.agent_id!r}: {name} must be finite, got {getattr(self, name)}")
        if self.row_margin < 0:
            raise ValueError(f"ExternalAgent {self.agent_id!r}: row_margin must be >= 0, got {self.row_margin}")

    def barrier(self, x: np.ndarray, z: float | None = None) -> float:
        """``l(x, z)`` at the ego state ``x`` (and the agent coordinate ``z``, default the sensed one)."""
        return float(self.c @ x + self.b * (self.z if z is None else z) + self.d)


@dataclass(frozen=True, eq=False)
class RelativeMeasurements:
    """What the agents of a multi-agent env measure of each other this step (chapter 5, (5.14)).

    Attributes:
        relative: ``(N, N, d)``; entry ``[i, j]`` is agent ``i``'s noisy measurement of ``p_i - p_j`` (m).
        confidence: ``(N,)``, agent ``i``'s confidence ``1/phi_i`` in its own measurements (1/m).
    """

    relative: np.ndarray
    confidence: np.ndarray


@dataclass(frozen=True, eq=False, init=False)
class SafetySpec:
    """The barriers of the current step and the true state they take.

    Attributes:
        barriers: tuple of :class:`AffineBarrier` / :class:`DistanceBarrier` (any object with ``name``,
            ``value(x)``, ``gradient(x)``, ``affine`` and ``convex``).
        state: the true state ``x`` of the controlled system at this step, shape ``(n,)``.
        agents: the external agents sensed this step (:class:`ExternalAgent`), for shields that learn them;
            empty for envs without any.
        measurements: the agents' measurements of each other (:class:`RelativeMeasurements`), for the
            distributed shield of chapter 5; ``None`` for envs without them.
        time: the env's time at this step (s), for time-varying :class:`Barrier` s; ``None`` when the env does
            not give it.
    """

    barriers: tuple
    state: np.ndarray = field(default_factory=lambda: np.zeros(0))
    agents: tuple = ()
    measurements: RelativeMeasurements | None = None
    time: float | None = None

    def __init__(self, barriers: Any, state: Any = None, agents: Any = (),
                 measurements: RelativeMeasurements | None = None, time: float | None = None):
        # written out (not the dataclass' __init__ with a __post_init__): a shield builds one at every step, and
        # this costs about half (1.9 against 3.5 µs for the lane's); the same fields: tuples, a float64 copy of
        # the state
        fields = self.__dict__
        fields["barriers"] = barriers if type(barriers) is tuple else tuple(barriers)
        fields["state"] = (state.copy(order="K") if type(state) is np.ndarray and state.dtype == np.float64
                           else np.zeros(0) if state is None else np.array(state, dtype=np.float64))
        fields["agents"] = agents if type(agents) is tuple else tuple(agents)
        fields["measurements"] = measurements
        fields["time"] = time

    def values(self, x: np.ndarray | None = None) -> np.ndarray:
        """Barrier values ``h_i(x)`` at ``x`` (default: the spec's own state); two or more distance barriers all at
        once, and then for states ``(E, n)`` too (``(E, nb)``, each row as for its state alone)."""
        x = self.state if x is None else np.asarray(x, dtype=np.float64)
        pairs = _distance_pairs(self.barriers)
        if pairs is not None:
            delta = x[..., pairs[0]] - x[..., pairs[1]]
            return np.sqrt((delta * delta).sum(axis=-1)) - pairs[2]
        return np.array([b.value(x, self.time) if isinstance(b, Barrier) else b.value(x) for b in self.barriers],
                        dtype=np.float64)


_DISTANCE_PAIRS: dict = {}  # id(barriers tuple) -> (the tuple, its index arrays and distances, or None)


def _distance_pairs(barriers: tuple) -> tuple | None:
    """``(i, j, D)`` arrays when every barrier is a :class:`DistanceBarrier` (cached by the tuple), else ``None``.

    ``sqrt(sum(delta * delta)) - D`` is each barrier's ``value`` to the bit (both sum short vectors in order)."""
    cached = _DISTANCE_PAIRS.get(id(barriers))
    if cached is not None and cached[0] is barriers:
        return cached[1]
    pairs = None
    if len(barriers) > 1 and all(isinstance(b, DistanceBarrier) for b in barriers):
        pairs = (np.array([b.i for b in barriers]), np.array([b.j for b in barriers]),
                 np.array([b.distance for b in barriers], dtype=np.float64))
    if len(_DISTANCE_PAIRS) > 64:
        _DISTANCE_PAIRS.clear()
    _DISTANCE_PAIRS[id(barriers)] = (barriers, pairs)
    return pairs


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
            else _as_vector("LinearModel disturbance_bound", self.disturbance_bound, E.shape[1])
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
            _hashable_key(owner, self.key)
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
            jacobian = _derivative_bounds(f"{owner}: step_jacobian_bounds", self.step_jacobian_bounds, 2)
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
                 else _as_vector(f"{owner} disturbance_bound", self.disturbance_bound, E.shape[1]))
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
        goal = _as_vector("QuadraticCost goal", self.goal, Q.shape[0])
        if Q.shape != (goal.size, goal.size) or R.shape[0] != R.shape[1]:
            raise ValueError(f"QuadraticCost: need Q (n, n) for a goal of {goal.size} and a square R, "
                             f"got {Q.shape} and {R.shape}")
        for name, value in (("Q", Q), ("R", R), ("goal", goal)):
            if not np.all(np.isfinite(value)):
                raise ValueError(f"QuadraticCost: {name} must be finite, got {value.tolist()}")
            value.setflags(write=False)
            object.__setattr__(self, name, value)


# ---------------------------------------------------------------------------------------------- the contract
class HasSafety(Protocol):
    """``safety``: the :class:`SafetySpec` of the current step (defined after ``reset``)."""

    @property
    def safety(self) -> SafetySpec: ...


class HasModel(Protocol):
    """``model``: the known plant."""

    @property
    def model(self) -> LinearModel | ControlAffineModel: ...


class HasModelPrior(Protocol):
    """``model_prior``: what is known of an unknown linear plant before any data."""

    @property
    def model_prior(self) -> ModelPrior: ...


class HasStepPeriod(Protocol):
    """``dt``: the period (s) at which the env is stepped, the action held in between."""

    @property
    def dt(self) -> float: ...


class HasStaticBarriers(Protocol):
    """``barriers``: the env's barriers, readable before ``reset`` (for envs whose safe set does not move)."""

    @property
    def barriers(self) -> tuple: ...


class SensesAgents(Protocol):
    """``x_min``: the lateral distance (m) below which an agent of ``safety.agents`` is risky (§4.5.2)."""

    @property
    def x_min(self) -> float: ...


class MeasuresAgents(Protocol):
    """``measurement_error_bounds``: ``(N,)`` known bounds (m) of each agent's measurement error (5.14)."""

    @property
    def measurement_error_bounds(self) -> np.ndarray: ...


class ForecastsBarriers(Protocol):
    """``forecasts_barriers``: ``False`` when barriers move with the world but carry no ``d_next`` (the env does
    not know where the others go next). A shield that needs the next offset (``CBFShield``) refuses such an env;
    an env that does not say is taken to give ``d_next`` for every barrier that moves."""

    @property
    def forecasts_barriers(self) -> bool: ...


class HasBarrierMotion(Protocol):
    """``barrier_motion``: a :class:`BarrierMotion` for every moving barrier the env can list (readable before
    ``reset``): the assumption under which a shield's feasibility can be certified for them."""

    @property
    def barrier_motion(self) -> tuple: ...


class HasOperatingBox(Protocol):
    """``operating_box``: ``(low, high)``, arrays of the state's size (``-inf``/``inf`` where unbounded): the states
    the env is meant to be driven in (a speed range, say). A certificate for moving barriers bounds its viable
    sets by it (:mod:`shields.certificate.viable`), and a shield that keeps such a set keeps the state in the box
    too."""

    @property
    def operating_box(self) -> tuple: ...


class KeepsBarriersAtBounds(Protocol):
    """``extreme_action_keeps_barriers``: ``True`` when the env promises, for every sensed agent
    (:class:`ExternalAgent`) that carries an ``approach_bound``: at the bound of the action that raises its barrier
    in the model (``u_i = high_i`` where ``(c B_d)_i > 0``, ``low_i`` where it is ``< 0``), its barrier does not
    fall over the step as the env steps, ``l(x^+, z^+) >= l(x, z)``, for every motion of the agent within the bound;
    and its ``row_margin`` line is exact at that action. :mod:`shields.certificate.extreme_action` certifies the
    L-ZCBF's QP on it (``HighwayIntersection-v0``)."""

    @property
    def extreme_action_keeps_barriers(self) -> bool: ...


class HasCost(Protocol):
    """``cost``: the :class:`QuadraticCost` the env's reward integrates."""

    @property
    def cost(self) -> QuadraticCost: ...


CONTRACT: dict = {
    "safety": (HasSafety, "the barriers and the true state of the current step, a SafetySpec"),
    "model": (HasModel, "the known plant, a LinearModel or a ControlAffineModel"),
    "model_prior": (HasModelPrior, "a guess of the plant and its error bound, a ModelPrior"),
    "dt": (HasStepPeriod, "the step period in seconds"),
    "barriers": (HasStaticBarriers, "the barriers, readable before reset"),
    "x_min": (SensesAgents, "the lateral distance below which a sensed agent is risky, in m"),
    "measurement_error_bounds": (MeasuresAgents, "each agent's measurement error bound, in m"),
    "cost": (HasCost, "the quadratic running cost of the reward, a QuadraticCost"),
    "forecasts_barriers": (ForecastsBarriers, "whether moving barriers carry their next offset d_next"),
    "barrier_motion": (HasBarrierMotion, "how fast each moving barrier's offset may change, a BarrierMotion each"),
    "operating_box": (HasOperatingBox, "the box (low, high) of states a certified subset may be bounded by"),
    "extreme_action_keeps_barriers": (KeepsBarriersAtBounds, "whether the action bound that raises a sensed "
                                                             "agent's barrier keeps it from falling"),
}
"""The attributes an env may offer a shield or an agent: name -> (protocol, meaning)."""


class EnvContractError(TypeError):
    """An env (with its wrappers) lacks an attribute of :data:`CONTRACT` that a shield or an agent reads."""


def _defines(layer: Any, name: str) -> bool:
    return name in vars(layer) or hasattr(type(layer), name)


def contract_provider(env: Any, name: str, reader: str) -> Any:
    """The outermost layer of ``env``'s wrapper stack that defines contract attribute ``name``.

    ``reader`` names the shield or agent for the error. Raises :class:`EnvContractError` when no layer does.

    Example:
        >>> import gymnasium as gym, safe_envs
        >>> env = gym.make("LinearExploration-v0")
        >>> contract_provider(env, "model", "CBFShield") is env.unwrapped
        True
    """
    if name not in CONTRACT:
        raise KeyError(f"{name!r} is not an attribute of the env contract; known: {sorted(CONTRACT)}")
    layer = env
    while True:
        if _defines(layer, name):
            return layer
        inner = vars(layer).get("env")
        if inner is None or inner is layer:
            break
        layer = inner
    base = getattr(env, "unwrapped", env)
    raise EnvContractError(
        f"{reader}: {type(base).__name__} has no .{name} ({CONTRACT[name][1]}); see safe_envs.spec"
    )


def read_contract(env: Any, name: str, reader: str, required: bool = True) -> Any:
    """The value of contract attribute ``name`` (see :func:`contract_provider`).

    With ``required`` a missing attribute or a ``None`` value raises :class:`EnvContractError`; without it
    both give ``None``, for a caller that raises its own, more specific error.
    """
    base = getattr(env, "unwrapped", env)
    try:
        value = getattr(contract_provider(env, name, reader), name)
    except (EnvContractError, AttributeError) as error:  # absent, or a property that says it is absent
        if not required:
            return None
        raise EnvContractError(f"{reader}: {type(base).__name__} has no .{name} ({CONTRACT[name][1]}): "
                               f"{error}") from error
    if value is None and required:
        raise EnvContractError(f"{reader}: {type(base).__name__}.{name} is None ({CONTRACT[name][1]})")
    return value


def has_contract(env: Any, name: str) -> bool:
    """Whether some layer of ``env`` defines ``name`` (without evaluating it)."""
    try:
        contract_provider(env, name, "")
    except EnvContractError:
        return False
    return True
