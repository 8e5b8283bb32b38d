"""What the experience-replay identifiers of chapters 3 and 4 share: sampled filters, the exact step, the stack.

* :func:`filter_weights` -- the exponential filter ``y' = -a y + s(t)`` over one sample period ``dt``, with
  ``s`` interpolated linearly between samples: ``y_(k+1) = decay y_k + w0 s_k + w1 s_(k+1)`` (and ``c0 s`` for a
  signal held constant over the step), the weights integrated exactly.
* :func:`exact_step` -- one step of the linear update law ``w' = g - H w`` with ``H`` symmetric PSD and ``g``
  held over ``dt`` (one eigendecomposition), stable for any gain.
* :func:`best_swap` -- the stack policy: which stored sample a new one should replace so that the smallest
  eigenvalue of the stack's Gram matrix grows (``None``: keep the stack as it is).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["best_swap", "exact_step", "filter_weights"]


def filter_weights(rate: float, dt: float):
    """``(decay, c0, w0, w1)`` of ``y' = -rate y + s`` over ``dt`` (module docstring)."""
    decay = math.exp(-rate * dt)
    c0 = (1.0 - decay) / rate  # int_0^dt e^{-rate (dt - tau)} dtau
    w1 = c0 - (1.0 - decay * (1.0 + rate * dt)) / (rate ** 2 * dt)  # the weight of the step's end sample
    return decay, c0, c0 - w1, w1


def exact_step(w: np.ndarray, H: np.ndarray, g: np.ndarray, dt: float) -> np.ndarray:
    """``w`` after ``dt`` of ``w' = g - H w`` (``H`` symmetric PSD, ``g`` held)."""
    eigenvalues, vectors = np.linalg.eigh(0.5 * (H + H.T))
    eigenvalues = np.maximum(eigenvalues, 0.0)
    scaled = eigenvalues * dt
    # (1 - e^{-lambda dt}) / lambda, -> dt as lambda -> 0
    gain = np.where(scaled > 1e-12, -np.expm1(-scaled) / np.where(scaled > 1e-12, eigenvalues, 1.0), dt)
    return w + vectors @ (gain * (vectors.T @ (g - H @ w)))


def best_swap(gram: np.ndarray, stored: np.ndarray, new: np.ndarray, floor: float) -> int | None:
    """Index of the stored sample whose replacement by ``new`` most raises the smallest eigenvalue of ``gram``.

    ``stored`` are the stored samples' Gram contributions ``(p, N, N)``, ``new`` the new one's, ``floor`` the
    current smallest eigenvalue; ``None`` when no swap raises it.
    """
    smallest = np.linalg.eigvalsh(gram[None] - stored + new[None])[:, 0]
    best = int(np.argmax(smallest))
    return best if smallest[best] > floor else None
