"""The proofs' caches (private): a certificate depends only on its inputs, so each is computed once per process.

:func:`shields.certificate.clear_cache` empties them (benchmarks time a proof from scratch that way).
"""

from __future__ import annotations

CACHE: dict = {}
"""Linear, robust, moving and invariant-subset certificates, by the inputs they were proven for."""

CELL_PROOFS: dict = {}
"""The nonlinear shield's proofs on cells (:func:`shields.filters.nonlinear.certify_nonlinear`), by the model's and
the barriers' keys and every filter setting the proof reads."""


def clear_cache() -> None:
    """Forget every certificate proven so far in this process (the next request proves it again)."""
    CACHE.clear()
    CELL_PROOFS.clear()
