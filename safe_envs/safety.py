"""The safety specification of one step: the barriers, the true state they take, the sensed agents and
the measurements (:class:`SafetySpec`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from safe_envs.barriers import Barrier, DistanceBarrier
from safe_envs.external import RelativeMeasurements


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
        # written out (not the dataclass' __init__ with a __post_init__), since a shield builds one at every step;
        # the same fields: tuples, a float64 copy of the state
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
