"""Moving affine barriers: the CBF-QP certified under the env's BarrierMotion (the offsets join the
state)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from safe_envs.spec import AffineBarrier, LinearModel
from shields.certificate.linear import prove_rows
from shields.certificate.types import (
    Certificate,
    Polytope,
    no_certificate,
)
from shields.core.gains import barrier_gain, validate_alpha
from shields.core.rows import CBFRows
from shields.core.types import Gains

MOVING_ASSUMPTIONS = (
    "the env steps exactly this LinearModel by zero-order hold",
    "every disturbance stays within the model's disturbance_bound",
    "each moving barrier's offset changes at a rate within its BarrierMotion bounds over every step",
    "a barrier that starts to apply does so at a state where it is >= 0",
)


def certify_moving(model: LinearModel, motions: Sequence[Any], low: Any, high: Any, alpha: Gains = None,
                   margin: float = 0.0) -> Certificate:
    """Certify the CBF-QP of moving affine barriers ``h_b = c_b.x + d_b`` under their :class:`BarrierMotion`.

    The offsets join the state, ``z = (x, d_1, ..., d_k)``. The shield's row of barrier ``b`` reads
    ``a u >= K x + f_d d_b + f_next d_b' + robust`` with the forecast ``d_b'``; with ``d_b' - d_b`` anywhere in
    ``[rate_low, rate_high] dt`` its worst case is a static row in ``z``, and an action that meets the worst case
    meets the forecast one. So :func:`certify_linear`'s proof, in ``z``, over the set ``{h_b >= 0 for all b}``
    (every barrier at once: any subset of them then has a feasible QP too), certifies the shield under the
    motion assumption; a refutation is a state ``x`` and offsets ``d`` where no admissible action is safe.
    """
    if not isinstance(model, LinearModel):
        return no_certificate(f"the model is a {type(model).__name__}, not a LinearModel")
    validate_alpha(alpha, "certify")
    low = np.asarray(low, dtype=np.float64).reshape(-1)
    high = np.asarray(high, dtype=np.float64).reshape(-1)
    n, k = model.state_dim, len(motions)
    builder = CBFRows(model, None)
    Px, Pu, q, names, set_A, set_b, set_names = [], [], [], [], [], [], []
    gains = []
    for index, motion in enumerate(motions):
        gain = barrier_gain(alpha, index, motion)
        gains.append(gain)
        template = AffineBarrier(motion.name, c=motion.c, d=0.0, d_next=0.0)
        chain = builder.affine_chain(template, gain)
        if chain.degree > 1:
            return no_certificate(f"moving barrier {motion.name!r} has relative degree {chain.degree}: the shield "
                                  "refuses it")
        step = np.array([motion.rate_low, motion.rate_high]) * model.dt
        offset = np.zeros(k)
        offset[index] = 1.0
        Pu.append(chain.a[0])
        Px.append(np.concatenate([-chain.K[0], -(chain.f_d[0] + chain.f_next[0]) * offset]))
        q.append(float(np.max(chain.f_next[0] * step)) + chain.robust[0] + margin * float(np.abs(chain.a[0]).sum()))
        names.append(f"CBF row of {motion.name} (offset moving at {motion.rate_low:g} to {motion.rate_high:g}/s)")
        set_A.append(np.concatenate([-motion.c, -offset]))
        set_b.append(0.0)
        set_names.append(f"{motion.name} >= 0")
    kept = Polytope(np.array(set_A).reshape(-1, n + k), np.array(set_b), tuple(set_names))
    return prove_rows(model.dt, np.array(Px).reshape(-1, n + k), np.array(Pu).reshape(len(q), -1), np.array(q), names,
                  kept, low, high, "fourier-motzkin+lp (moving)", dict(gains=tuple(gains)), MOVING_ASSUMPTIONS)
