"""Safe between samples: the barriers kept along the whole step under the held action, not only at its end.

The discrete-time rows (:mod:`shields.filters.nonlinear`) keep ``h >= 0`` at the samples. Between them the state
moves along the model's flow under the held ``u``, and ``h`` can dip below 0 (on the unicycle at ``alpha = 20``,
by 1.4 mm). With ``between_samples = K`` and a declared ``rate_bound L`` (a bound on ``|dh/dt|`` along every motion
a step can make, in units of ``h`` per second) the shield instead keeps, for every barrier,

    ``h(x(tau_j)) >= mu``  at the ``K + 1`` points ``tau_j = j dt / K`` of the step,   ``mu = L dt / (2 K)``,

the end point through the CBF rows of the tightened barrier ``h - mu`` and the ``K - 1`` interior points as rows of
their own (``h - mu >= 0`` at ``x(tau_j)``, the model's :meth:`state_within`). Between two neighbouring points,
``|dh/dt| <= L`` bounds the dip: ``h(tau) >= mu - L (dt / K) / 2 = 0`` for every ``tau`` of the step. The start
of the step is the last step's end point, so the guarantee holds from a state with ``h >= mu`` on.

That is a sampled-data CBF condition with a Lipschitz margin (e.g. Breeden, Garg & Panagou 2021, "Control barrier
functions in sampled-data systems"): it holds under the declared ``L``, which the shield checks on every executed
step. The mean value theorem gives ``|h(tau_(j+1)) - h(tau_j)| <= L dt / K`` for any motion within the bound, so a
larger difference between two neighbouring points proves the declaration false: the report then says
``rate_bound_ok=False`` and ``certified=False``, and a :class:`RateBoundWarning` names the barrier (once per
episode). A difference within it does not prove the bound (nothing sampled can); the certificate lists it as an
assumption.

For the unicycle's discs (unit gradient) ``L = v_max``; for a double integrator's disc, the largest speed the
shield is to allow.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from safe_envs.spec import AffineBarrier, Barrier, LinearModel

__all__ = ["DEFAULT_POINTS", "BetweenSamples", "RateBoundWarning"]

DEFAULT_POINTS = 10
"""``between_samples=True``: this many sub-intervals of a step."""


class RateBoundWarning(UserWarning):
    """A step's barrier changed faster than the declared ``rate_bound`` allows: the between-samples guarantee rests on
    a false declaration; ``info["shield"]["certified"]`` is ``False`` at that step."""


@dataclasses.dataclass
class BetweenSamples:
    """The between-samples rows of one shield (module docstring): ``points`` sub-intervals and the rate bounds."""

    points: int
    rate_bound: Any  # a float for every barrier, or one per barrier (in the order the env lists them)
    dt: float
    taus: tuple = ()
    _cache: dict = dataclasses.field(default_factory=dict)
    warned: bool = False

    @classmethod
    def make(cls, model: Any, points, rate_bound) -> BetweenSamples | None:
        """The between-samples rows of ``model``, or ``None`` for ``points=None`` (the default: at the samples)."""
        if points is None or points is False:
            if rate_bound is not None:
                raise ValueError("CBFShield: rate_bound is for between_samples; give between_samples too")
            return None
        if points is True:
            points = DEFAULT_POINTS
        if isinstance(points, bool) or not isinstance(points, (int, np.integer)) or points < 2:
            raise ValueError(f"CBFShield: between_samples must be True or an int >= 2 (sub-intervals of a step), "
                             f"got {points!r}")
        if rate_bound is None:
            raise ValueError("CBFShield: between_samples needs rate_bound, a bound on |dh/dt| along every motion a "
                             "step can make (units of h per second; for a disc and a unicycle, its top speed)")
        bounds = np.asarray(rate_bound, dtype=np.float64).reshape(-1)
        if bounds.size == 0 or not np.all(np.isfinite(bounds)) or not np.all(bounds > 0):
            raise ValueError(f"CBFShield: rate_bound must be finite and > 0 (one, or one per barrier), got "
                             f"{rate_bound!r}")
        if not (isinstance(model, LinearModel) or getattr(model, "has_flow", False)):
            raise TypeError("CBFShield: between_samples needs the states inside a step, and this model steps by an "
                            "env's own integrator without a flow(x, u, tau, d) (safe_envs.spec.ControlAffineModel)")
        dt = float(model.dt)
        taus = tuple(j * dt / int(points) for j in range(1, int(points)))
        return cls(int(points), bounds if bounds.size > 1 else float(bounds[0]), dt, taus)

    def bound(self, index: int, count: int) -> float:
        """The rate bound of barrier ``index`` of ``count`` (h units per second)."""
        if isinstance(self.rate_bound, float):
            return self.rate_bound
        if self.rate_bound.size != count:
            raise ValueError(f"CBFShield: rate_bound has {self.rate_bound.size} entries for {count} barriers")
        return float(self.rate_bound[index])

    def margin(self, index: int, count: int) -> float:
        """``mu = L dt / (2 K)`` of barrier ``index`` (units of h)."""
        return self.bound(index, count) * self.dt / (2 * self.points)

    def tightened(self, barriers: Sequence[Any]) -> tuple:
        """``barriers`` with ``mu`` taken off each (``h - mu``), each built once per barrier object."""
        key = tuple(id(b) for b in barriers)
        cached = self._cache.get(key)
        if cached is not None and all(a is b for a, b in zip(cached[0], barriers)):
            return cached[1]
        tight = tuple(_tighten(b, self.margin(i, len(barriers))) for i, b in enumerate(barriers))
        self._cache = {key: (tuple(barriers), tight)}
        return tight

    def interior(self, model: Any, state, u, vertex, t: float | None, barriers: Sequence[Any],
                 value: Callable) -> list:
        """The rows ``h_i(x(tau_j)) - mu_i`` of the tightened ``barriers`` at the points inside the step (plain or
        complex numbers: the complex step goes through them); ``value(barrier, x, t, next_sample)`` is ``h``."""
        rows: list = []
        for tau in self.taus:
            inside = model.state_within(state, u, tau, vertex)
            at = None if t is None else t + tau
            rows.extend(value(b, inside, at, False) for b in barriers)
        return rows

    def check(self, model: Any, state, u, t: float | None, barriers: Sequence[Any], value: Callable,
              name: str) -> bool:
        """Whether the executed step respects the declared rate bounds at its ``K + 1`` points (module docstring); a
        :class:`RateBoundWarning` once per episode where it does not."""
        x = np.asarray(state, dtype=np.float64)
        action = np.asarray(u, dtype=np.float64)
        points = [x, *(model.state_within(x, action, tau) for tau in self.taus), model.step(x, action)]
        times = [0.0, *self.taus, self.dt]
        step = self.dt / self.points
        for i, barrier in enumerate(barriers):
            values = [float(np.real(value(barrier, p, None if t is None else t + s, False)))
                      for p, s in zip(points, times)]
            allowed = self.bound(i, len(barriers)) * step
            worst = max(abs(b - a) for a, b in zip(values[:-1], values[1:]))
            if not worst <= allowed * (1 + 1e-9) + 1e-12:
                if not self.warned:
                    self.warned = True
                    warnings.warn(f"{name}: barrier {getattr(barrier, 'name', i)!r} changed by {worst:.3g} in "
                                  f"{step:.3g} s inside the step, more than its rate_bound allows ({allowed:.3g}): "
                                  f"the between-samples guarantee does not hold (certified=False)",
                                  RateBoundWarning, stacklevel=4)
                return False
        return True


def _tighten(barrier: Any, mu: float) -> Any:
    """``barrier`` with ``mu`` taken off ``h``."""
    if isinstance(barrier, Barrier):
        h = barrier.h
        shifted = (lambda x, t: h(x, t) - mu) if barrier.time_varying else (lambda x: h(x) - mu)
        key = None if barrier.key is None else ("tightened", barrier.key, mu)
        return Barrier(f"{barrier.name} (by {mu:.3g})", h=shifted, grad=barrier.grad, alpha=barrier.alpha,
                       relative_degree=barrier.relative_degree, gradient_bounds=barrier.gradient_bounds, key=key)
    if isinstance(barrier, AffineBarrier):
        if barrier.d_next is not None and barrier.d_next != barrier.d:
            raise ValueError(f"CBFShield: between_samples keeps static barriers; {barrier.name!r} moves (d_next), "
                             "and where it is inside a step is not known")
        return dataclasses.replace(barrier, name=f"{barrier.name} (by {mu:.3g})", d=barrier.d - mu,
                                   d_next=None if barrier.d_next is None else barrier.d_next - mu)
    raise ValueError(f"CBFShield: between_samples takes Barrier and AffineBarrier barriers, got "
                     f"{type(barrier).__name__}")

