"""The barriers of the env contract: ``h(x) >= 0`` is safe.

* :class:`AffineBarrier` ``h(x) = c.x + d``: the box of chapter 3 (3.38), the lane of chapter 2, the
  headway of chapter 4 (4.39); :class:`BarrierMotion` bounds how fast a moving one's offset changes.
* :class:`DistanceBarrier` ``h(x) = ||P_i x - P_j x|| - D``: the pairwise distance of chapter 5 (5.7).
* :class:`Barrier` ``h(x)`` or ``h(x, t)``: any smooth function, its gradient given or differentiated.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from safe_envs.autodiff import Derivative
from safe_envs.validation import all_finite, as_vector, derivative_bounds, require_hashable_key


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
        object.__setattr__(self, "c", as_vector(f"AffineBarrier {self.name!r} c", self.c))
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



def _takes_time(fn: Callable) -> bool:
    """Whether ``fn`` is called ``fn(x, t)`` (two or more positional parameters without a default) or ``fn(x)``."""
    try:
        parameters = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):  # a builtin without a signature: called with x alone
        return False
    positional = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    required = [p for p in parameters if p.kind in positional and p.default is p.empty]
    return len(required) >= 2 or any(p.kind == p.VAR_POSITIONAL for p in parameters)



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
                               derivative_bounds(f"Barrier {self.name!r}: gradient_bounds", self.gradient_bounds, 1))
        require_hashable_key(f"Barrier {self.name!r}", self.key)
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
        object.__setattr__(self, "c", as_vector(f"BarrierMotion {self.name!r} c", self.c))
        if not (np.isfinite(self.rate_low) and np.isfinite(self.rate_high) and self.rate_low <= self.rate_high):
            raise ValueError(f"BarrierMotion {self.name!r}: need finite rate_low <= rate_high, got "
                             f"{self.rate_low!r}, {self.rate_high!r}")
