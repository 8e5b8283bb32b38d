"""A certified subset for moving barriers: each headway's viable set, by the backward-reachable-set iteration.

A moving affine barrier ``h = c.x + d`` (a headway (4.39) to another vehicle, whose offset ``d`` is that
vehicle's position) keeps ``h >= 0`` under a braking bound only on part of ``{h >= 0}``: at ``h = 0`` with the
ego closing fast, no admissible action keeps the next ``h >= 0`` (:func:`shields.certificate.certify_moving`'s
refutation). The set from which some admissible action keeps the state safe at every later step, for every
motion of the offset within its :class:`~safe_envs.spec.BarrierMotion` bounds, is the barrier's *viable set*.

It is computed in the coordinates ``z = (x, d)``, where the offset moves by ``d+ = d + r dt`` with the rate
``r`` anywhere in ``[rate_low, rate_high]``, inside ``{h >= 0}`` and the env's ``operating_box`` of states (a
speed range, say): the standard iteration ``S_0 = safe``, ``S_(k+1) = S_k ∩ Pre(S_k)`` (Bertsekas 1972;
Blanchini & Miani 2015, §5.4), with ``Pre(S) = {z : some low <= u <= high puts z+ in S for every r}``. For one
row of ``S`` the worst rate is an endpoint of its range, and the inputs are eliminated by Fourier-Motzkin
(:func:`shields.certificate._lp.eliminate`). The iteration stops at the first ``S_k`` that implies every row of
``Pre(S_k)`` (each row tested by an LP): ``S_k`` is then control invariant. Only the rows built from a row
added at the previous step are new (a row built from older rows was tested one step before), so each step
tests a few rows, not all. Each row of ``Pre`` is tightened by the shield's float margin and a contraction of
:data:`~shields.certificate.CONTRACTION`, so the set found leaves the shield's rows that much slack.

For the urban crossing's headway the set is ``{v_min <= v <= v_max, v <= min_j (g_j + a_j (d - y))}``: a speed
that falls with the gap to the other vehicle, one facet per step of braking at the bound.

The shield keeps it with the one-step rows "the next ``(x, d_next)`` is in the set" on the forecast offset
(:class:`shields.core.rows.MovingSetRows`). The set is proven again, independently of its construction, by the
same Fourier-Motzkin + LP proof as the other certificates, over every barrier at once (the joint state
``(x, d_1, ..., d_k)``), with each offset's rate at its worst: :func:`moving_invariant_subset`.

For :class:`shields.LZCBFShield`, which learns the others' motion instead of reading ``d_next``,
:func:`agent_viable_sets` builds the same sets per barrier gradient, for offsets that move at ``min_rate`` or faster.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from safe_envs.spec import BarrierMotion, LinearModel
from shields.certificate._cache import CACHE
from shields.certificate._lp import Rows, eliminate, implied
from shields.certificate.invariant import CONTRACTION
from shields.certificate.linear import prove_rows
from shields.certificate.moving import MOVING_ASSUMPTIONS
from shields.certificate.types import Certificate, MovingSubset, Polytope, irredundant, no_certificate
from shields.core.rows import set_rows
from shields.core.tolerances import LP_TOLERANCE

__all__ = ["AGENT_ASSUMPTIONS", "MAX_VIABLE_FACETS", "MAX_VIABLE_STEPS", "agent_set_name", "agent_viable_sets",
           "moving_invariant_subset", "viable_set"]

MAX_VIABLE_STEPS = 500
"""Steps of the backward-reachable-set iteration before :func:`viable_set` gives up."""

MAX_VIABLE_FACETS = 200
"""Halfspaces of the iterate before :func:`viable_set` gives up (the urban crossing's sets have 48-58; an offset
that closes in faster than the ego can back away adds facets at every step while the set empties slowly: 20 steps
took 1.7 s there)."""

SUBSET_ASSUMPTIONS = MOVING_ASSUMPTIONS[:3] + (
    "a barrier that starts to apply does so at a state inside its viable set (the certificate's barrier_sets)",
    "the states stay in the env's operating_box (the shield keeps them there)",
)


def _normalized(F: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    scale = np.abs(F).max(axis=1)
    return F / scale[:, None], g / scale


def _step_rows(model: LinearModel, F: np.ndarray, g: np.ndarray, rates: np.ndarray, margin: float,
               contract: bool = True) -> Rows:
    """``Pu u + Pz z >= q`` of "``z+`` is in ``{F z <= g}``" for every rate (each row at its worst rate), with
    ``z = (x, d)``, tightened by the float ``margin`` (``margin |Pu|``) and, with ``contract``, by the
    construction's slack (twice the proof's tolerance and the contraction); the action bounds are added later."""
    n = model.state_dim
    fd = F[:, n]
    Pu, K, q = set_rows(model, F[:, :n], g)  # the state's part: -Fx Bd u >= Fx Ad x + |Fx Ed| w_bar - g
    worst_move = np.max(np.outer(fd, rates * model.dt), axis=1)
    slack = margin * np.abs(Pu).sum(axis=1)
    if contract:
        slack = 2.0 * slack + (2.0 * LP_TOLERANCE + CONTRACTION) * (1.0 + np.abs(g))
    return Rows(-np.hstack([K, fd[:, None]]), Pu, worst_move + q + slack, [frozenset([i]) for i in range(len(g))])


def _pre(model: LinearModel, F: np.ndarray, g: np.ndarray, rates: np.ndarray, low: np.ndarray, high: np.ndarray,
         margin: float) -> tuple[np.ndarray, np.ndarray, list] | None:
    """``Pre({F z <= g})`` as halfspaces ``(F', g', parents)`` (normalized, zero rows dropped), the parents being
    the rows of ``F`` each one combines; ``None`` when ``Pre`` is empty (a zero row that cannot hold)."""
    m = model.action_dim
    rows = _step_rows(model, F, g, rates, margin)
    units = np.eye(m)
    count = len(g)
    rows = Rows(np.vstack([rows.Px, np.zeros((2 * m, F.shape[1]))]), np.vstack([rows.Pu, units, -units]),
                 np.concatenate([rows.q, low, -high]), rows.origin + [frozenset()] * (2 * m))
    for j in range(m):
        rows = eliminate(rows, j)
    F_new, g_new = -rows.Px, -rows.q
    nonzero = np.abs(F_new).max(axis=1) > 1e-12
    if np.any(~nonzero & (g_new < -LP_TOLERANCE * (1.0 + np.abs(g_new)))):
        return None
    F_new, g_new = _normalized(F_new[nonzero], g_new[nonzero])
    parents = [frozenset(i for i in origin if i < count) for origin, keep in zip(rows.origin, nonzero) if keep]
    return F_new, g_new, parents


def viable_set(model: LinearModel, motion: Any, low: Any, high: Any, box_low: Any, box_high: Any,
               margin: float = 0.0, max_steps: int = MAX_VIABLE_STEPS) -> Polytope | None:
    """The viable set of one moving barrier (module docstring), a polyhedron over ``z = (x, d)``; ``None`` when the
    iteration empties the set or does not stop within ``max_steps`` steps and :data:`MAX_VIABLE_FACETS` halfspaces.

    Args:
        model: the ego's plant.
        motion: the barrier's :class:`~safe_envs.spec.BarrierMotion` (normal ``c``, rate bounds of ``d``).
        low, high: the action bounds.
        box_low, box_high: the operating box of states (``-inf``/``inf`` where unbounded).
        margin: the shield's float margin on each row ``a u >= b`` (as ``b + margin |a|``).
    """
    n = model.state_dim
    rows_F, rows_g, names = [np.concatenate([-motion.c, [-1.0]])], [0.0], [f"{motion.name} >= 0"]
    for k in range(n):
        unit = np.eye(n + 1)[k]
        if np.isfinite(box_high[k]):
            rows_F.append(unit)
            rows_g.append(float(box_high[k]))
            names.append(f"x[{k}] <= {box_high[k]:g}")
        if np.isfinite(box_low[k]):
            rows_F.append(-unit)
            rows_g.append(-float(box_low[k]))
            names.append(f"x[{k}] >= {box_low[k]:g}")
    F, g = _normalized(np.array(rows_F), np.array(rows_g))
    rates = np.array([motion.rate_low, motion.rate_high], dtype=np.float64)
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    added = set(range(len(g)))  # the rows the last step added (at first: all)
    for step in range(1, max_steps + 1):
        pre = _pre(model, F, g, rates, low, high, margin)
        if pre is None:
            return None
        F_new, g_new, parents = pre
        fresh = []
        for j in range(len(g_new)):
            if parents[j] and not parents[j] & added:
                continue  # built from rows tested at an earlier step: implied by the set, or in it
            same = np.all(np.abs(F - F_new[j]) <= 1e-12, axis=1) & (g <= g_new[j] + LP_TOLERANCE * (1 + abs(g_new[j])))
            if not np.any(same) and not implied(F_new[j], g_new[j], F, g, fast=True):
                fresh.append(j)
        if not fresh:
            return irredundant(Polytope(F, g, tuple(names)))
        if len(g) + len(fresh) > MAX_VIABLE_FACETS:
            return None
        added = set(range(len(g), len(g) + len(fresh)))
        F, g = np.vstack([F, F_new[fresh]]), np.concatenate([g, g_new[fresh]])
        names.extend(f"{motion.name}: viable after {step} steps" for _ in fresh)
    return None


def moving_invariant_subset(model: LinearModel, motions: Sequence[Any], low: Any, high: Any, box: Any,
                            margin: float = 0.0, max_steps: int = MAX_VIABLE_STEPS) -> Certificate:
    """A certified subset for moving barriers: each barrier's :func:`viable_set`, proven jointly.

    The proof adds every offset to the state, ``z = (x, d_1, ..., d_k)``, keeps the intersection of the viable
    sets, and checks with :func:`shields.certificate.linear.prove_rows` that the shield's rows ("``(x+, d_b + r_b dt)``
    is in the viable set of ``b``", each row at its worst rate) and the action bounds have a solution at every state
    of it. So from any state where every listed barrier's ``(x, d_b)`` lies in its viable set, some admissible
    action keeps them all there, for every motion of the offsets within their bounds.

    Args:
        model: the ego's plant. motions: one :class:`~safe_envs.spec.BarrierMotion` per moving barrier.
        low, high: the action bounds. box: ``(box_low, box_high)``, the env's ``operating_box`` of states.
        margin: the shield's float margin.
    """
    if not isinstance(model, LinearModel):
        return no_certificate(f"the model is a {type(model).__name__}, not a LinearModel")
    low = np.asarray(low, dtype=np.float64).reshape(-1)
    high = np.asarray(high, dtype=np.float64).reshape(-1)
    box_low, box_high = (np.asarray(b, dtype=np.float64).reshape(-1) for b in box)
    n, k = model.state_dim, len(motions)
    if box_low.shape != (n,) or box_high.shape != (n,) or np.any(box_low >= box_high):
        raise ValueError(f"moving_invariant_subset: the operating box must be (low, high) of {n} states each with "
                         f"low < high, got {box!r}")
    key = ("moving-subset", model.A.tobytes(), model.B.tobytes(), model.Ed.tobytes(),
           np.asarray(model.disturbance_bound).tobytes(), model.dt, low.tobytes(), high.tobytes(),
           box_low.tobytes(), box_high.tobytes(), margin, max_steps,
           tuple((m.name, m.c.tobytes(), m.rate_low, m.rate_high) for m in motions))
    if key in CACHE:
        return CACHE[key]
    sets = {}
    for motion in motions:
        polytope = viable_set(model, motion, low, high, box_low, box_high, margin, max_steps)
        if polytope is None:
            certificate = no_certificate(f"the viable set of {motion.name!r} is empty or was not reached within "
                                         f"{max_steps} steps and {MAX_VIABLE_FACETS} halfspaces")
            CACHE[key] = certificate
            return certificate
        sets[motion.name] = polytope
    Pz: list[np.ndarray] = []
    Pu: list[np.ndarray] = []
    q: list[np.ndarray] = []
    set_A: list[np.ndarray] = []
    set_b: list[np.ndarray] = []
    names: list[str] = []
    set_names: list[str] = []
    for index, motion in enumerate(motions):
        polytope = sets[motion.name]
        rates = np.array([motion.rate_low, motion.rate_high])
        rows = _step_rows(model, polytope.A, polytope.b, rates, margin, contract=False)  # the shield's own rows
        embed = np.zeros((n + 1, n + k))
        embed[:n, :n] = np.eye(n)
        embed[n, n + index] = 1.0
        Pz.append(rows.Px @ embed)
        Pu.append(rows.Pu)
        q.append(rows.q)
        names.extend(f"next state in: {name}" for name in polytope.names)
        set_A.append(polytope.A @ embed)
        set_b.append(polytope.b)
        set_names.extend(polytope.names)
    kept = Polytope(np.vstack(set_A), np.concatenate(set_b), tuple(set_names))
    proof = prove_rows(model.dt, np.vstack(Pz), np.vstack(Pu), np.concatenate(q), names, kept, low, high,
                   "invariant-subset (moving)", {}, SUBSET_ASSUMPTIONS)
    subset = MovingSubset(tuple(sets.items()))
    reason = (f"each moving barrier's viable set ({', '.join(f'{len(p.b)} halfspaces' for p in sets.values())}, "
              f"in the state and the offset) is proven jointly: {proof.reason}" if proof.certified else proof.reason)
    certificate = Certificate(proof.certified, proof.method, reason, set=kept, assumptions=SUBSET_ASSUMPTIONS,
                              counterexample=proof.counterexample, conflicting_rows=proof.conflicting_rows,
                              dt=model.dt, halfspaces_checked=proof.halfspaces_checked, moving_sets=subset)
    CACHE[key] = certificate
    return certificate


AGENT_ASSUMPTIONS = (
    "the env steps exactly the ego's LinearModel by zero-order hold",
    "safety: each constrained agent's next offset b z + d is at or beyond the shield's forecast of it (the learned "
    "one-step prediction less the largest recent over-prediction and its rise)",
    "feasibility: that forecast moves the offset at min_rate per second or faster (steps where it does not are "
    "reported certified = False)",
    "an agent's constraint starts to apply at a state inside its viable set (reported certified = False otherwise)",
    "the ego's state stays in the env's operating_box (the shield keeps it there)",
)


@dataclass(frozen=True, eq=False)
class AgentSets(MovingSubset):
    """:func:`agent_viable_sets`' sets: one per barrier gradient, so a barrier ``c.x + d`` (an agent's, or the env's
    own view of it) is looked up by its gradient ``c``, not by its name."""

    def polytope_for(self, barrier: Any) -> Polytope | None:
        return self.polytope(agent_set_name(barrier.c))


def agent_set_name(c: Any) -> str:
    """The name of the viable set that keeps the sensed agents whose barrier has the gradient ``c`` in ``x``."""
    return "l(x, z) with c = [" + ", ".join(f"{value:g}" for value in np.asarray(c, dtype=np.float64)) + "]"


def agent_viable_sets(model: LinearModel, gradients: Sequence[Any], min_rate: float, low: Any, high: Any, box: Any,
                      margin: float = 0.0) -> Certificate:
    """Viable sets for :class:`shields.LZCBFShield`'s sensed agents: one per barrier gradient ``c``, over ``(x, w)``
    with ``w = b z + d`` the barrier ``l = c.x + w``'s offset, proven jointly (:func:`moving_invariant_subset`).

    Each set is built for an offset that moves at exactly ``min_rate`` (per second), and it then holds for every
    rate ``>= min_rate``: every facet's coefficient of ``w`` is ``<= 0`` (checked here; the iteration only adds
    non-negative combinations of the rows ``l >= 0`` and the box), so a larger offset only loosens the set. For
    the same reason one set serves any number of agents of one gradient: the sets at offsets ``w_1, w_2`` meet in
    the set at ``min(w_1, w_2)``, an offset that also moves at ``min_rate`` or faster.

    Returns the certificate (its ``moving_sets`` by :func:`agent_set_name`, its assumptions
    :data:`AGENT_ASSUMPTIONS`), or one with ``certified=False`` and the reason.
    """
    unique: dict[str, np.ndarray] = {}
    for c in gradients:
        unique.setdefault(agent_set_name(c), np.asarray(c, dtype=np.float64))
    motions = [BarrierMotion(name, c, float(min_rate), float(min_rate)) for name, c in unique.items()]
    certificate = moving_invariant_subset(model, motions, low, high, box, margin)
    if not certificate.certified or certificate.moving_sets is None:
        return certificate
    n = model.state_dim
    for name, polytope in certificate.moving_sets.sets:
        if np.any(polytope.A[:, n] > 1e-12):
            return no_certificate(f"the viable set of {name!r} tightens as the offset grows, so it does not hold for "
                                  f"every rate >= min_rate")
    return dataclasses.replace(certificate, assumptions=AGENT_ASSUMPTIONS,
                               moving_sets=AgentSets(certificate.moving_sets.sets))
