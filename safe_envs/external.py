"""The other agents of the env contract: the sensed vehicles of chapter 4 (:class:`ExternalAgent`) and the
robots' noisy relative measurements of chapter 5 (:class:`RelativeMeasurements`, (5.14))."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from safe_envs.validation import as_vector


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
        object.__setattr__(self, "c", as_vector(f"ExternalAgent {self.agent_id!r} c", self.c))
        if self.approach_bound is not None and not (math.isfinite(self.approach_bound) and self.approach_bound >= 0):
            raise ValueError(f"ExternalAgent {self.agent_id!r}: approach_bound must be a finite number >= 0 (m/s) "
                             f"or None, got {self.approach_bound!r}")
        if self.row_margin_slope is not None:
            object.__setattr__(self, "row_margin_slope",
                               as_vector(f"ExternalAgent {self.agent_id!r} row_margin_slope", self.row_margin_slope))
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
