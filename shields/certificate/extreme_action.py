"""The extreme-action certificate of :class:`~shields.LZCBFShield`: one bound of the action raises every barrier.

Where the others' motion is bounded by what the env states (each sensed agent's ``approach_bound``, m/s) rather
than by a motion model, no set of states can be certified in advance, but each state can: the argument below
proves the QP feasible at any state where it applies, before the QP is solved.

**The env's promise** (``extreme_action_keeps_barriers``, :class:`~safe_envs.spec.KeepsBarriersAtBounds`): for
every sensed agent with an ``approach_bound``, the bound of the action that raises its barrier in the model
(``u*_i = high_i`` where ``(c B_d)_i > 0``, ``low_i`` where ``< 0``) keeps the barrier from falling over the step
as the env steps, ``l(x^+, z^+) >= l(x, z)``, for every motion of the agent within its bound, and its row margin
line is exact at ``u*``. ``HighwayIntersection-v0`` makes it: full braking for the stop and follow barriers
(their obstacle does not move back, and the stopping term counts highway-env's frames), full throttle for the
lead barriers against the vehicle at its speed bound (the catching-up term counts the frames too); both are
tested on grids of speeds.

**The argument.** With an approach bound, :meth:`~shields.filters.lzcbf.LZCBFFilter.rows` gives agent ``k`` two rows:
its (4.14) row at ``z_next`` and its guard at ``z_worst = z - sign(b) bound dt``, the agent moved as far towards the
unsafe side as the bound allows (``z_next`` is never further that way). Each row's left side is the model's
``l(x^+)`` less the row margin line, which at ``u*`` is the barrier as the env steps. So at ``u*`` the (4.14)
row reads ``l(x^+, z_next) >= (1 - gamma) l(x, z)``, and the guard ``l(x^+, z_worst) >= 0``, and both hold with
slack ``gamma l`` and ``l`` when ``l(x, z) >= 0``. **When every agent's ``u*`` is the same action** (every input
that some barrier's raising bound fixes, fixed to the same bound by all of them), that action meets every row, and
the QP is feasible. States where the agents pull different ways (the ego yields at one zone and goes first at
another) are not certified: no single action is known to meet both.

The certificate holds at a state (``info["shield"]["certified"]``) when every sensed agent carries an approach
bound, every barrier is at least :data:`~shields.core.tolerances.EXTREME_ACTION_MARGIN` and their raising bounds agree.
From such a state the shield keeps every ``l >= 0`` at the next step while the others move within their bounds (``info
["assumption_breaches"]`` lists those that did not); the next state is certified again unless an agent appears,
changes sides or breaks its bound.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from safe_envs.spec import LinearModel, SafetySpec
from shields.certificate import Certificate
from shields.core.tolerances import EXTREME_ACTION_MARGIN

__all__ = ["ExtremeActionTest", "extreme_action_certificate"]



class ExtremeActionTest:
    """Whether the extreme-action argument (module docstring) holds at a state: ``holds(state, spec)``.

    Args:
        model: the ego's :class:`~safe_envs.spec.LinearModel`.
        low, high: the action bounds, in the model's units.
    """

    def __init__(self, model: LinearModel, low, high):
        self.Bd = np.asarray(model.Bd, dtype=np.float64)
        self.low = np.asarray(low, dtype=np.float64).reshape(-1)
        self.high = np.asarray(high, dtype=np.float64).reshape(-1)

    def action(self, spec: SafetySpec) -> np.ndarray | None:
        """The one action at the bounds that raises every sensed agent's barrier, or ``None`` when an agent has no
        approach bound or two agents pull an input to opposite bounds (inputs no barrier moves: their low bound)."""
        pulls = np.zeros(self.low.size)
        for agent in spec.agents:
            if agent.approach_bound is None:
                return None
            direction = np.sign(np.asarray(agent.c, dtype=np.float64) @ self.Bd)
            if np.any(direction * pulls < 0):
                return None
            pulls = np.where(direction != 0, direction, pulls)
        return np.where(pulls > 0, self.high, self.low)

    def holds(self, state: Any, spec: SafetySpec) -> bool:
        x = np.asarray(state, dtype=np.float64)
        if self.action(spec) is None:
            return False
        return all(agent.barrier(x) >= EXTREME_ACTION_MARGIN for agent in spec.agents)


def extreme_action_certificate(model: LinearModel, low, high) -> Certificate:
    """The certificate of an L-ZCBF shield on an env that makes the promise (module docstring): ``certified``
    (the argument is proven), with :class:`ExtremeActionTest` as its per-state test."""
    return Certificate(
        certified=True, method="extreme-action",
        reason="at a state where every sensed agent's barrier is >= 0 and one bound of the action raises them all, "
               "that action meets every row (checked each step: info['shield']['certified'])",
        assumptions=("each sensed agent moves within its approach_bound over the step",
                     "the env's promise: the action bound that raises a barrier keeps it from falling as the env "
                     "steps, and the row margin is exact there (extreme_action_keeps_barriers)"),
        dt=float(model.dt), per_state=ExtremeActionTest(model, low, high))
