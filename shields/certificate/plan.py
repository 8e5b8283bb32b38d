"""The shield's plan: what a CBF shield keeps (the barriers' rows or a certified subset) and its
certificate, for one env or the sub-envs of a vector env."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from safe_envs.spec import DistanceBarrier, LinearModel, has_contract, read_contract
from shields.certificate.invariant import certify_set, invariant_subset
from shields.certificate.linear import certify_linear
from shields.certificate.moving import certify_moving
from shields.certificate.types import (
    Certificate,
    Keep,
    MovingSubset,
    Polytope,
    barrier_normal,
    barriers_key,
    no_certificate,
)
from shields.core.types import KEEP_MODES, Gains


def shield_plan(env: Any, model: Any, low: Any, high: Any, alpha: Gains, margin: float, keep: Keep = "auto",
                reader: str = "CBFShield") -> tuple[Certificate, Polytope | MovingSubset | None]:
    """:func:`_plan`, with the certified barriers recorded in the certificate (``barrier_key``), so that a step
    whose barriers differ from them is not reported certified (:meth:`Certificate.covers`)."""
    certificate, invariant_set = _plan(env, model, low, high, alpha, margin, keep, reader)
    if certificate.method == "none":
        return certificate, invariant_set
    if certificate.method.endswith("(moving)"):
        motions = tuple(read_contract(env, "barrier_motion", reader))
        key: tuple | None = tuple((m.name, barrier_normal(m)) for m in motions)
    elif isinstance(env, (list, tuple)):
        key = barriers_key(env)
    else:
        key = barriers_key(tuple(read_contract(env, "barriers", reader))) if has_contract(env, "barriers") else None
    return dataclasses.replace(certificate, barrier_key=key), invariant_set


def _plan(env: Any, model: Any, low: Any, high: Any, alpha: Gains, margin: float, keep: Keep = "auto",
          reader: str = "CBFShield") -> tuple[Certificate, Polytope | MovingSubset | None]:
    """What a CBF shield keeps, and its certificate: ``(certificate, invariant_set)``.

    ``keep``: ``"barriers"`` imposes the env's barriers' (high-order) CBF rows; ``"subset"`` the certified
    invariant subset of :func:`invariant_subset` (static barriers) or
    :func:`shields.certificate.viable.moving_invariant_subset` (moving barriers with a ``barrier_motion`` and an
    ``operating_box``), ``ValueError`` if none is found; ``"auto"`` the barriers' rows when their certificate
    holds, else the subset when one is certified, else the barriers' rows (the shield then warns); a
    :class:`Polytope` keeps that set (one-step rows), certified by :func:`certify_set`. ``invariant_set`` is
    ``None`` when the barriers' rows are used, a :class:`MovingSubset` for moving barriers.
    """
    if isinstance(keep, Polytope):
        return certify_set(model, keep, low, high, margin), keep
    if keep not in KEEP_MODES:
        raise ValueError(f"{reader}: keep must be one of {KEEP_MODES} or a shields.certificate.Polytope, got {keep!r}")
    chain = shield_certificate(env, model, low, high, alpha, margin, reader) if keep != "subset" else None
    if chain is not None and (keep == "barriers" or chain.certified or
                              chain.method not in ("fourier-motzkin+lp", "fourier-motzkin+lp (moving)")):
        return chain, None
    barriers = tuple(env) if isinstance(env, (list, tuple)) else (
        tuple(read_contract(env, "barriers", reader)) if has_contract(env, "barriers") else ())
    motions = () if barriers or isinstance(env, (list, tuple)) else tuple(
        read_contract(env, "barrier_motion", reader, required=False) or ())
    if barriers and all(getattr(b, "affine", False) and b.d_next is None for b in barriers) and \
            isinstance(model, LinearModel):
        subset = invariant_subset(model, barriers, low, high, margin)
        if subset.certified:
            return subset, subset.set
    elif motions and isinstance(model, LinearModel):
        from shields.certificate.viable import moving_invariant_subset  # viable builds on this module

        box = read_contract(env, "operating_box", reader, required=False)
        subset = (no_certificate("the env gives no operating_box of states to bound the moving barriers' viable sets")
                  if box is None else moving_invariant_subset(model, motions, low, high, box, margin))
        if subset.certified:
            return subset, subset.moving_sets
    else:
        subset = no_certificate("an invariant subset needs affine barriers (static, or moving with a barrier_motion) "
                                "and a LinearModel")
    if keep == "subset":
        raise ValueError(f"{reader}: keep='subset' but no certified invariant subset was found: {subset.reason}")
    return cast(Certificate, chain), None


def distance_certificate(model: LinearModel, barriers: Sequence[DistanceBarrier], low: Any,
                         high: Any) -> Certificate:
    """The robots' argument (chapter 5) as a certificate: ``u = 0`` satisfies every distance row.

    With ``x+ = x + Bd u`` on the positions (no drift, no disturbance), ``u = 0`` leaves every distance
    unchanged, so ``h(x+) = h(x) >= (1 - gamma) h(x)`` whenever ``h(x) >= 0``: the QP is feasible on the whole
    safe set if ``0`` is an admissible action.
    """
    low = np.asarray(low, dtype=np.float64).reshape(-1)
    high = np.asarray(high, dtype=np.float64).reshape(-1)
    assumptions = ("the env steps exactly this LinearModel by zero-order hold",
                   "the shield sees the true positions")
    if not np.all((low <= 0) & (high >= 0)):
        return no_certificate("u = 0 is not an admissible action")
    if np.any(model.Ad != np.eye(model.state_dim)):
        return no_certificate("the positions drift (Ad != I): u = 0 does not hold them")
    if np.any(np.asarray(model.disturbance_bound) > 0) and np.any(model.Ed):
        return no_certificate("a disturbance moves the positions: u = 0 does not hold them")
    return Certificate(True, "zero-action",
                       f"u = 0 keeps every one of the {len(barriers)} distances, so every row holds on the safe set",
                       assumptions=assumptions, dt=model.dt)


def shield_certificate(env: Any, model: Any, low: Any, high: Any, alpha: Gains, margin: float,
                       reader: str = "CBFShield") -> Certificate:
    """The certificate of a CBF shield with this ``model``, bounds, gains and float margin on ``env``'s static
    ``barriers`` (a gymnasium env, or a list of sub-envs' barriers for the vector shields)."""
    if isinstance(env, (list, tuple)):
        barriers = env
    elif has_contract(env, "barriers"):
        barriers = tuple(read_contract(env, "barriers", reader))
    elif read_contract(env, "barrier_motion", reader, required=False):
        return certify_moving(model, tuple(read_contract(env, "barrier_motion", reader)), low, high, alpha, margin)
    else:
        return no_certificate("the env's barriers are not static (no `barriers` before reset): they move with the "
                              "world, and a certificate needs bounds on the other agents' motion (the env "
                              "contract's `barrier_motion`)")
    if barriers and all(isinstance(b, DistanceBarrier) for b in barriers):
        return distance_certificate(model, barriers, low, high)
    return certify_linear(model, barriers, low, high, alpha=alpha, margin=margin)






@dataclass(frozen=True)
class _MovingContract:
    """The contract entries the sub-envs of a vector env share for moving barriers (:func:`batch_plan`)."""

    barrier_motion: tuple
    operating_box: tuple | None


def _shared_moving_contract(get_attr: Any) -> _MovingContract | None:
    """The sub-envs' ``barrier_motion`` and ``operating_box`` when every sub-env has the same, else ``None``."""
    try:
        motions = [tuple(m) for m in get_attr("barrier_motion")]
    except (AttributeError, TypeError):
        return None
    try:
        boxes = list(get_attr("operating_box"))
    except (AttributeError, TypeError):
        boxes = [None] * len(motions)
    if not motions or not motions[0]:
        return None
    key = [tuple((m.name, barrier_normal(m), m.rate_low, m.rate_high) for m in sub) for sub in motions]
    box_key = [None if box is None else tuple(np.asarray(b, dtype=np.float64).tobytes() for b in box)
               for box in boxes]
    if any(k != key[0] for k in key[1:]) or any(k != box_key[0] for k in box_key[1:]):
        return None
    return _MovingContract(motions[0], boxes[0])


def batch_plan(get_attr: Any, model: Any, low: Any, high: Any, alpha: Gains, margin: float, keep: Keep = "auto",
               reader: str = "VectorCBFShield") -> tuple[Certificate, Polytope | MovingSubset | None]:
    """:func:`shield_plan` for a batched shield (``get_attr`` is the vector env's): on the sub-envs' static
    barriers, when they share them; on their moving barriers' ``barrier_motion`` and ``operating_box``, when
    they share those."""
    try:
        barrier_sets = list(get_attr("barriers"))
    except (AttributeError, TypeError):
        moving = _shared_moving_contract(get_attr)
        if moving is not None:
            return shield_plan(moving, model, low, high, alpha, margin, keep, reader)
        if keep == "subset" or isinstance(keep, Polytope):
            return shield_plan((), model, low, high, alpha, margin, keep, reader)
        return no_certificate("the sub-envs' barriers are not static (no `barriers` before reset)"), None
    first = tuple(barrier_sets[0]) if barrier_sets else ()
    if any(barriers_key(b) != barriers_key(first) for b in barrier_sets[1:]):
        return no_certificate("the sub-envs' barriers differ"), None
    return shield_plan(first, model, low, high, alpha, margin, keep, reader)
