"""Derivatives of the user's numpy functions: the complex step, checked once against central differences.

:class:`~safe_envs.spec.ControlAffineModel` and :class:`~safe_envs.spec.Barrier` take plain callables on numpy
arrays (``f(x)``, ``g(x)``, ``h(x)``). Their derivatives, when not given, come from :class:`Derivative`:

* **The complex step** (Squire & Trapp 1998; Martins, Sturdza & Alonso 2003):
  ``J[:, j] = Im(fn(x + i eps e_j)) / eps`` with ``eps = 1e-30``. There is no subtraction, so the result is
  exact to rounding (a forward-mode derivative, like dual numbers) for any function built from analytic numpy
  operations (``+ * / ** sin cos exp log sqrt tanh @`` ...), at the cost of ``n`` calls on complex input.
* **The check.** A function that is not analytic in that sense (``np.abs``, ``np.maximum``, ``np.clip``, a
  comparison, a cast to float) would silently give a wrong complex step. So the first call also takes central
  differences (step ``1e-6 (1 + |x_j|)``) and compares: where the two disagree by more than
  ``1e-4 (1 + |J|)`` (a central difference is good to about ``1e-8`` relative), or the complex call fails, the
  derivative switches to central differences for good and says so in :attr:`Derivative.method`. The check is
  made at one point; ``abs``, ``norm`` and casts are wrong everywhere under the complex step, so one point finds
  them (``maximum`` and ``clip`` compare real parts first and give the right one-sided derivative).

Why not ``torch.func``: it differentiates torch-written functions only, while the contract takes numpy
callables (Gymnasium's own Pendulum is numpy), and a ``jacrev`` call costs tens of microseconds of dispatch on
vectors of size 3, more than the whole shielded step's budget. The complex step needs no dependency and works
on the user's code as written. A user with a torch model gives its Jacobian as a callable.

Example:
    >>> import numpy as np
    >>> d = Derivative(lambda x: np.array([np.sin(x[0]) * x[1]]), "h")
    >>> np.round(d(np.array([0.0, 2.0])), 12).tolist()
    [[2.0, 0.0]]
    >>> d.method
    'complex-step'
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import numpy as np

__all__ = ["COMPLEX_STEP", "Derivative", "central_differences", "complex_step"]

COMPLEX_STEP = 1e-30
"""The complex step ``eps``: far below rounding, so ``x + i eps`` changes nothing of the real part."""
AGREEMENT = 1e-4
"""Relative tolerance of the first-call check of the complex step against central differences."""


def complex_step(fn: Callable, x: np.ndarray, *args) -> np.ndarray:
    """``d fn(x, *args) / d x`` at ``x`` as ``(k, n)`` by the complex step (``fn`` of shape ``(k,)`` or scalar)."""
    x = np.asarray(x, dtype=np.float64)
    columns = []
    for j in range(x.size):
        probe = x.astype(np.complex128)
        probe[j] += 1j * COMPLEX_STEP
        columns.append(np.imag(np.atleast_1d(np.asarray(fn(probe, *args)))) / COMPLEX_STEP)
    return np.stack(columns, axis=-1) if columns else np.zeros((np.atleast_1d(fn(x, *args)).size, 0))


def central_differences(fn: Callable, x: np.ndarray, *args, relative_step: float = 1e-6) -> np.ndarray:
    """``d fn(x, *args) / d x`` at ``x`` as ``(k, n)`` by central differences, step
    ``relative_step (1 + |x_j|)``."""
    x = np.asarray(x, dtype=np.float64)
    columns = []
    for j in range(x.size):
        step = relative_step * (1.0 + abs(float(x[j])))
        up, down = x.copy(), x.copy()
        up[j] += step
        down[j] -= step
        columns.append((np.atleast_1d(np.asarray(fn(up, *args), dtype=np.float64))
                        - np.atleast_1d(np.asarray(fn(down, *args), dtype=np.float64))) / (2.0 * step))
    return np.stack(columns, axis=-1) if columns else np.zeros((np.atleast_1d(fn(x, *args)).size, 0))


class Derivative:
    """The Jacobian of ``fn`` in its first argument (module docstring): ``Derivative(fn, name)(x, *args) -> (k, n)``.

    ``relative_step`` is the central differences' (``1e-6``): a function that rounds its input, as an integrator
    that casts the action to float32 does, needs a step far above that rounding (see
    :class:`shields.filters.nonlinear.NonlinearCBFFilter`), or its differences measure the rounding.

    Attributes:
        method: ``"unchecked"`` before the first call, then ``"complex-step"`` or ``"central-differences"``.
        reason: why central differences were chosen (empty otherwise).
    """

    def __init__(self, fn: Callable, name: str, relative_step: float = 1e-6):
        self.fn = fn
        self.name = name
        self.relative_step = float(relative_step)
        self.method = "unchecked"
        self.reason = ""

    def __call__(self, x: np.ndarray, *args) -> np.ndarray:
        if self.method == "complex-step":
            return complex_step(self.fn, x, *args)
        if self.method == "central-differences":
            return central_differences(self.fn, x, *args, relative_step=self.relative_step)
        return self._choose(np.asarray(x, dtype=np.float64), args)

    def _choose(self, x: np.ndarray, args: tuple) -> np.ndarray:
        reference = central_differences(self.fn, x, *args, relative_step=self.relative_step)
        try:
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", np.exceptions.ComplexWarning)  # a cast to float: caught below
                exact = complex_step(self.fn, x, *args)
        except (TypeError, ValueError, ArithmeticError) as error:  # a function that refuses complex input
            return self._fall_back(reference, f"{self.name} does not take complex input ({error})")
        if exact.shape != reference.shape or not np.all(np.isfinite(exact)):
            return self._fall_back(reference, f"{self.name}'s complex step is not finite")
        if np.any(np.abs(exact - reference) > AGREEMENT * (1.0 + np.abs(reference))):
            return self._fall_back(reference, f"{self.name}'s complex step disagrees with central differences "
                                              "(a non-analytic operation such as abs, clip or a comparison)")
        self.method = "complex-step"
        return exact

    def _fall_back(self, reference: np.ndarray, reason: str) -> np.ndarray:
        self.method, self.reason = "central-differences", reason
        return reference
