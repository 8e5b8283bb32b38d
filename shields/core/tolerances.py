"""Every margin and tolerance the shields share, in one place: what each protects, and against what.

The margins on the safe side (:data:`ROUNDING_MARGIN`, :data:`SOLUTION_MARGIN`, :data:`THRESHOLD_MARGIN`) are
what the executed action is held to; the tolerances (:data:`FEASIBILITY_TOL`, :data:`LP_TOLERANCE`, ...) only
decide when a solver's or an LP's answer is accepted, never whether an action passes unverified.
"""

from __future__ import annotations

import numpy as np

__all__ = ["CANDIDATE_TOL", "DAQP_PRIMAL_TOL", "EXTREME_ACTION_MARGIN", "FEASIBILITY_TOL", "LP_TOLERANCE", "NEAR_BAND",
           "PRUNE_MARGIN", "ROUNDING_MARGIN", "SOLUTION_MARGIN", "THRESHOLD_MARGIN"]

ROUNDING_MARGIN = 8.0 * float(np.finfo(np.float64).eps)
"""What the shields ask of the action they execute: every row holds by this much relative to the size of its
terms, ``G u - b >= ROUNDING_MARGIN (1 + |G| |u| + |b|)`` (:func:`shields.core.qp.holds`) -- no tolerance on the
unsafe side. A row held with only a solver's tolerance (``-1e-9``) let an agent aiming at the edge of what passes
unchanged reach ``h = -7.7e-10`` (a counted violation); the margin also covers the rounding of the env's own
float64 step and ``h``. The solvers' answers are on rows tightened by :func:`shields.base.float_margin`, far above
it."""

SOLUTION_MARGIN = 1e-8
"""The least tightening of the rows the QP is solved on (per unit of ``|G|``): above DAQP's and OSQP's primal
tolerances, so that a solved action also :func:`~shields.core.qp.holds` for float64 action spaces."""

FEASIBILITY_TOL = 1e-9
"""Rows may be violated by at most this (plus 1e-9 relative) for a solution to count as verified."""

DAQP_PRIMAL_TOL = 1e-11
"""DAQP's primal feasibility tolerance; its default (1e-6) returns "solved" answers that fail the 1e-9 check
(seen on the five-robot swap: a 6e-7 violation, then the slack QP and a 2e-5 m breach of ``D_s``)."""

CANDIDATE_TOL = 1e-12
"""Relative slack below which a two-input projection's candidate still counts as feasible (the rounding of its own
construction); the caller tightens the rows before and verifies the executed action after."""

THRESHOLD_MARGIN = ROUNDING_MARGIN + 8.0 * float(np.finfo(np.float64).eps)
"""``m`` of the batched kernels' verification thresholds (:mod:`shields.core.batch_kernels`, step 2)."""

NEAR_BAND = 1e-12
"""Nominal actions this close (relative) to the batched kernels' interval are checked row by row
(:mod:`shields.core.batch_kernels`, step 3)."""

PRUNE_MARGIN = 1e-9
"""A distance pair's row is left out when its bound on what the step can do is below ``-PRUNE_MARGIN (1 + |h|)``."""

LP_TOLERANCE = 1e-9
"""Relative slack (``LP_TOLERANCE * (1 + |q|)``) below which an LP's value counts as a violation in the
certificates' proofs (:mod:`shields.certificate`)."""

EXTREME_ACTION_MARGIN = 1e-9
"""The least barrier value (m) the extreme-action certificate holds at (:mod:`shields.certificate.extreme_action`):
the rows' slack ``gamma l`` must exceed the rounding margin the executed action is checked with."""
