"""The derivative bounds a proof on cells rests on, checked against the model and the barriers they describe.

:mod:`shields.certificate.cell_proof` proves a nonlinear shield feasible from two declarations: the model's
``step_jacobian_bounds`` (``low <= d step(x, u, d)/dx <= high`` element-wise) and every barrier's
``gradient_bounds``. A wrong declaration would turn into a wrong proof, so before the proof they are sample-checked,
as ``exact_rest`` is: at the state bounds' centre, corners (64 at most) and 64 seeded draws, each at the action
bounds' centre and corners (16 at most) and the disturbance box's, the step's Jacobian by central differences and
each barrier's gradient (its own, or the complex step) must lie within the declared bounds, up to the differences'
error. A sample that contradicts a declaration raises ``ValueError`` naming the state, the input and the entry.
This is a check, not a proof: a declaration wrong only between the samples passes it.

Example:
    >>> import gymnasium as gym, numpy as np, safe_envs
    >>> env = gym.make("SafePendulum-v0")
    >>> model, barriers = env.get_wrapper_attr("model"), env.get_wrapper_attr("barriers")
    >>> check_declared_derivatives(model, barriers, np.array([-2.0]), np.array([2.0]))
    >>> import dataclasses
    >>> low, high = model.step_jacobian_bounds
    >>> false = dataclasses.replace(model, step_jacobian_bounds=((low + high) / 2, (low + high) / 2))
    >>> check_declared_derivatives(false, barriers, np.array([-2.0]), np.array([2.0]))  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: ControlAffineModel: step_jacobian_bounds is declared, but d step/dx[0, 0] is 1.0375 at the state ...
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["DIFFERENCE_STEP", "DIFFERENCE_TOL", "check_declared_derivatives", "sample_points"]

DIFFERENCE_STEP = 1e-6
"""The central differences' step, relative to ``1 + |x_j|``."""

DIFFERENCE_TOL = 1e-5
"""How far (relative to ``1 + |bound|``) a sampled derivative may lie outside its declared bounds: the central
differences' error, far below the error of a wrong declaration."""


def sample_points(low: np.ndarray, high: np.ndarray, draws: int, seed: int) -> list[np.ndarray]:
    """The centre, up to 64 corners and ``draws`` seeded uniform draws of the box ``[low, high]``."""
    corners = [np.array(c, dtype=np.float64) for c in itertools.islice(itertools.product(*zip(low, high)), 64)]
    return [0.5 * (low + high), *corners, *np.random.default_rng(seed).uniform(low, high, size=(draws, low.size))]


def _outside(value: np.ndarray, low: np.ndarray, high: np.ndarray) -> tuple[int, ...] | None:
    slack = DIFFERENCE_TOL * (1.0 + np.maximum(np.abs(low), np.abs(high)))
    bad = np.argwhere((value < low - slack) | (value > high + slack))
    return None if not len(bad) else tuple(int(i) for i in bad[0])


def check_declared_derivatives(model: Any, barriers: Sequence[Any], low: Any, high: Any, draws: int = 64,
                               seed: int = 0) -> None:
    """Raise ``ValueError`` where a sample contradicts ``model.step_jacobian_bounds`` or a barrier's
    ``gradient_bounds`` (module docstring); nothing is checked for what is not declared."""
    bounds = getattr(model, "state_bounds", None)
    jacobian_bounds = getattr(model, "step_jacobian_bounds", None)
    if bounds is None:
        return
    states = sample_points(bounds[0], bounds[1], draws, seed)
    for barrier in barriers:
        declared = getattr(barrier, "gradient_bounds", None)
        if declared is None:
            continue
        for x in states:
            gradient = np.asarray(barrier.gradient(x), dtype=np.float64)
            where = _outside(gradient, *declared)
            if where is not None:
                raise ValueError(f"Barrier {barrier.name!r}: gradient_bounds is declared, but dh/dx{list(where)} is "
                                 f"{gradient[where]:.6g} at the state {x.tolist()}, outside "
                                 f"[{declared[0][where]:.6g}, {declared[1][where]:.6g}]")
    if jacobian_bounds is None:
        return
    low = np.asarray(low, dtype=np.float64).reshape(-1)
    high = np.asarray(high, dtype=np.float64).reshape(-1)
    inputs = [0.5 * (low + high)] + [np.array(c) for c in itertools.islice(itertools.product(*zip(low, high)), 16)]
    bound = np.asarray(getattr(model, "disturbance_bound", np.zeros(0)), dtype=np.float64)
    disturbances: list[np.ndarray | None] = ([None] if not bound.size or not np.any(bound) else
                                             [np.array(s) * bound for s in itertools.product((-1.0, 1.0),
                                                                                            repeat=bound.size)][:16])
    n = model.state_dim
    for x in states:
        for u in inputs:
            for d in disturbances:
                J = np.empty((n, n))
                for j in range(n):
                    h = DIFFERENCE_STEP * (1.0 + abs(x[j]))
                    step = np.zeros(n)
                    step[j] = h
                    J[:, j] = (np.asarray(model.step(x + step, u, d)) - np.asarray(model.step(x - step, u, d)))
                    J[:, j] /= 2 * h
                where = _outside(J, *jacobian_bounds)
                if where is not None:
                    raise ValueError(f"ControlAffineModel: step_jacobian_bounds is declared, but d step/dx{list(where)}"
                                     f" is {J[where]:.6g} at the state {x.tolist()} under u = {u.tolist()}, outside "
                                     f"[{jacobian_bounds[0][where]:.6g}, {jacobian_bounds[1][where]:.6g}]")
