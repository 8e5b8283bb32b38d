"""Many small projection QPs of two inputs at once, exactly, by enumerating their active sets.

:func:`project_two_inputs` solves ``Q`` problems ``min ||u - u_nom||^2  s.t.  G u >= b,  low <= u <= high`` with
``u`` in R^2, in whole-batch numpy passes. The objective is strictly convex, so the solution is unique, and by
the KKT conditions it is one of:

* ``u_nom`` itself (no constraint active);
* the projection of ``u_nom`` onto the line of one constraint (one active);
* the intersection of the lines of two constraints with independent normals (two active: with two inputs, any
  larger active set has such a pair through the same point).

Every candidate that satisfies all constraints is a feasible point, so the feasible candidate nearest ``u_nom``
is the solution. Problem ``q`` is unsolved (``solved[q] == False``) when no candidate is feasible: the
constraints conflict, and the caller's slack QP takes over. The action bounds are four more rows; rows of zeros
pad problems with fewer constraints.

Cost: with ``R`` rows (bounds included) a problem has ``1 + R + R (R - 1) / 2`` candidates, each checked on ``R``
rows. This is for the small ``R`` of one sub-env's or one robot's rows (``R <= 12``); it replaces a DAQP call
per problem by a few array passes for all of them.
"""

from __future__ import annotations

import functools

import numpy as np

from shields.core.tolerances import CANDIDATE_TOL
from shields.core.types import Kernel

__all__ = ["project_two_inputs"]



def project_two_inputs(u_nom: np.ndarray, G: np.ndarray, b: np.ndarray, low: np.ndarray,
                       high: np.ndarray, kernel: Kernel = "auto") -> tuple[np.ndarray, np.ndarray]:
    """``(u, solved)``: ``(Q, 2)`` solutions and a ``(Q,)`` mask (module docstring).

    Args:
        u_nom: ``(Q, 2)`` nominal actions.
        G: ``(Q, R, 2)`` constraint normals (rows of zeros for padding).
        b: ``(Q, R)`` offsets of ``G u >= b`` (``b <= 0`` where ``G`` is a padding row).
        low, high: ``(2,)`` action bounds, or ``(Q, 2)``: each problem's own.
        kernel: ``"auto"`` (compiled when numba is installed: :func:`shields.core._compiled_loops.projection_loop`, the
            same candidates in the same order), ``"numba"`` or ``"numpy"`` (:data:`shields.core.compiled.KERNELS`).
    """
    from shields.core import compiled

    u_nom = np.asarray(u_nom, dtype=np.float64)
    count = len(u_nom)
    if G.shape[1:] != (G.shape[1], 2) or u_nom.shape != (count, 2) or b.shape != G.shape[:2] or len(G) != count:
        raise ValueError(f"project_two_inputs: need u_nom (Q, 2), G (Q, R, 2), b (Q, R); got {u_nom.shape}, "
                         f"{G.shape}, {b.shape}")
    low = np.broadcast_to(np.asarray(low, dtype=np.float64), (count, 2))
    high = np.broadcast_to(np.asarray(high, dtype=np.float64), (count, 2))
    if compiled.compiles(kernel, np.float64, "project_two_inputs"):
        from shields.core._compiled_loops import projection_loop

        u, solved = np.empty((count, 2)), np.empty(count, dtype=bool)
        projection_loop(u_nom, np.ascontiguousarray(G, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64),
                        np.ascontiguousarray(low), np.ascontiguousarray(high), u, solved)
        return u, solved
    box_normals = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    box_offsets = np.stack([low[:, 0], -high[:, 0], low[:, 1], -high[:, 1]], axis=1)
    normals = np.concatenate([G, np.broadcast_to(box_normals, (count, 4, 2))], axis=1)  # (Q, R, 2)
    offsets = np.concatenate([b, box_offsets], axis=1)  # (Q, R)
    reach = np.maximum(np.abs(low), np.abs(high)).max(axis=1, keepdims=True)  # |g u| <= |g|_1 reach in the bounds
    tolerance = CANDIDATE_TOL * (1.0 + np.abs(offsets) + np.abs(normals).sum(axis=2) * reach)  # (Q, R)
    u = u_nom.copy()
    solved = np.all(_slack(u_nom[:, None, :], normals, offsets)[:, 0] >= -tolerance, axis=1)  # the nominal holds
    rest = np.flatnonzero(~solved)
    if len(rest):
        u[rest], solved[rest] = _enumerate(u_nom[rest], normals[rest], offsets[rest], tolerance[rest])
    return u, solved


def _slack(points: np.ndarray, normals: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """``g_r . point_c - b_r`` for points ``(Q, C, 2)`` and rows ``(Q, R, 2)``, ``(Q, R)``: ``(Q, C, R)``."""
    return (points[..., 0, None] * normals[:, None, :, 0] + points[..., 1, None] * normals[:, None, :, 1]
            - offsets[:, None, :])


@functools.lru_cache(maxsize=64)
def _pairs(rows: int) -> tuple[np.ndarray, np.ndarray]:
    """The index pairs ``r < s`` of ``rows`` constraints."""
    return np.triu_indices(rows, k=1)


def _enumerate(u_nom, normals, offsets, tolerance) -> tuple[np.ndarray, np.ndarray]:
    """The nearest feasible candidate of each problem (module docstring) and whether there is one."""
    count, rows = offsets.shape
    norm2 = (normals * normals).sum(axis=2)
    single = norm2 > 0.0
    shortfall = offsets - (normals * u_nom[:, None, :]).sum(axis=2)
    onto_line = u_nom[:, None, :] + (shortfall / np.where(single, norm2, 1.0))[..., None] * normals
    first, second = _pairs(rows)
    g_r, g_s = normals[:, first], normals[:, second]  # (Q, P, 2)
    b_r, b_s = offsets[:, first], offsets[:, second]
    det = g_r[..., 0] * g_s[..., 1] - g_r[..., 1] * g_s[..., 0]
    independent = np.abs(det) > 1e-12 * np.sqrt(norm2[:, first] * norm2[:, second])
    safe_det = np.where(independent, det, 1.0)
    vertex = np.stack([(b_r * g_s[..., 1] - b_s * g_r[..., 1]) / safe_det,
                       (g_r[..., 0] * b_s - g_s[..., 0] * b_r) / safe_det], axis=-1)
    candidates = np.concatenate([onto_line, vertex], axis=1)  # (Q, C, 2); the nominal is known infeasible
    valid = np.concatenate([single, independent], axis=1)
    feasible = valid & np.all(_slack(candidates, normals, offsets) >= -tolerance[:, None, :], axis=2)
    distance = ((candidates - u_nom[:, None, :]) ** 2).sum(axis=2)
    distance[~feasible] = np.inf
    best = np.argmin(distance, axis=1)
    index = np.arange(count)
    return candidates[index, best], np.isfinite(distance[index, best])
