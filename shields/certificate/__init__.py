"""Where a CBF shield's guarantee holds: an exact feasibility certificate for linear plants.

:class:`~shields.CBFShield` keeps ``h >= 0`` only while its QP is feasible. For a
:class:`~safe_envs.spec.LinearModel` with static affine barriers the shield's rows (:mod:`shields.core.rows`)

    a_i u >= K_i x + q_i        (the discrete-time high-order CBF rows, disturbance taken at its worst)

and the action box ``low <= u <= high`` are jointly linear in ``(x, u)``, so the states at which the QP is
feasible are the projection onto ``x`` of a polyhedron: itself a polyhedron ``F``. This module computes
``F``'s halfspaces exactly by Fourier-Motzkin elimination of the inputs (one input gives one pair of rows per
lower and upper bound on ``u``; more inputs are eliminated one at a time, rows implied by the domain pruned by
an LP) and proves ``K ⊆ F`` for the set ``K`` the shield keeps with one LP per halfspace of ``F`` (HiGHS,
through ``scipy.optimize.linprog``). No vertex of ``K`` is enumerated, so unbounded sets are handled too: an
unbounded LP is a refutation.

The set the shield keeps is the intersection of the chains' sets ``psi_i(x) >= 0`` (``psi_0 = h``) of every
barrier: the rows impose ``psi_i(x+) >= (1 - gamma) psi_i(x)``, so wherever the QP is feasible the next state
is in ``K`` again, for every disturbance within its bound. Hence ``K ⊆ F`` makes ``K`` robustly forward
invariant under the shield: from any state in ``K``, whatever any agent proposes, the executed action keeps the
state in ``K`` at every step.

When ``K ⊄ F`` the certificate is a refutation: a state of ``K`` (the LP's minimizer; for an unbounded
shortfall, a state where it is 1) at which no action in the bounds satisfies the rows, and the rows that
conflict there (the ones Fourier-Motzkin combined into the violated halfspace). Then:

* :func:`invariant_subset` computes a certified robust control-invariant subset of the safe set (an LQR backup's
  maximal robust positively invariant set, proven by the backup action), which :class:`~shields.CBFShield`
  keeps by default instead (``keep="auto"``, :func:`shield_plan`); :func:`certify_set` proves any polytope kept
  that way;
* :func:`certified_gains` reports the common scales of the gains at which ``K`` is certified.

Other barriers: :func:`distance_certificate` (the robots: ``u = 0`` keeps every distance) and
:func:`certify_moving` (moving affine barriers, under the env's :class:`~safe_envs.spec.BarrierMotion`
assumption). The shields without a certificate say why (:func:`no_certificate`).

The rows certified are the shield's rows tightened by its float margin (``float_margin |a|``), so a certified
state has an action the shield finds and executes in float32.

The modules: :mod:`~shields.certificate.types` (the polytopes and the certificate),
:mod:`~shields.certificate.linear` (the proof above), :mod:`~shields.certificate.robust` (the AR-CBF's over a prior's
box), :mod:`~shields.certificate.invariant` (the invariant subset), :mod:`~shields.certificate.moving` (moving
barriers), :mod:`~shields.certificate.plan` (what a shield keeps), and beside them
:mod:`~shields.certificate.viable` (the viable sets of moving barriers), :mod:`~shields.certificate.robust_subset`
(the AR-CBF's subset), :mod:`~shields.certificate.cell_proof` (nonlinear plants, on cells) and
:mod:`~shields.certificate.extreme_action` (the highway's extreme-action test). :func:`shields.certify`, the
certificate a :class:`~shields.CBFShield` computes on an env, lives with that shield (:mod:`shields.filters.cbf`).

Example:
    >>> import gymnasium as gym, safe_envs
    >>> from shields import certify
    >>> cert = certify(gym.make("LinearExploration-v0"))
    >>> cert.certified, cert.method
    (True, 'fourier-motzkin+lp')
    >>> cert.contains([0.0, 0.0])
    True
"""

from shields.certificate._cache import clear_cache
from shields.certificate.invariant import certify_set, invariant_subset
from shields.certificate.linear import box_barriers, certify_linear
from shields.certificate.moving import certify_moving
from shields.certificate.plan import KEEP_MODES, batch_plan, distance_certificate, shield_certificate, shield_plan
from shields.certificate.robust import certify_robust
from shields.certificate.types import (
    Certificate,
    MovingSubset,
    Polytope,
    UncertifiedShieldWarning,
    barriers_key,
    halfspaces_hold,
    no_certificate,
)

__all__ = [
    "KEEP_MODES",
    "Certificate",
    "MovingSubset",
    "Polytope",
    "UncertifiedShieldWarning",
    "barriers_key",
    "batch_plan",
    "box_barriers",
    "certify_linear",
    "certify_moving",
    "certify_robust",
    "certify_set",
    "clear_cache",
    "distance_certificate",
    "halfspaces_hold",
    "invariant_subset",
    "no_certificate",
    "shield_certificate",
    "shield_plan",
]
