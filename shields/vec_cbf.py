"""Batched CBF shields for vector envs: one vectorized certification for all sub-envs per step.

:class:`BatchCBFFilter` certifies ``E`` actions at once and returns exactly what ``E`` calls of
:meth:`CBFFilter.certify <shields.cbf.CBFFilter.certify>` would (tested to 1e-9 on every env; the rows come from the same
stacked chains, so the actions differ at most by the rounding of a batched matrix product):

* the constraint rows of affine barriers are built for all sub-envs in one matrix product (the chains of
  :class:`~shields.cbf.CBFFilter` are shared); convex barriers (robot distances) are built per sub-env;
* sub-envs whose nominal action already satisfies every row pass through unchanged (one vectorized check);
* one input: the rows reduce to an interval per sub-env and the QP's solution is a clip -- vectorized over
  all sub-envs, with the same two-ulp tightening and the same check of the executed (rounded) action;
* several inputs, or a sub-env the closed form cannot certify (infeasible rows): that sub-env goes through
  the per-env filter (DAQP, then the slack QP, then the backup action), so nothing is ever passed
  unverified. With several inputs only the sub-envs that need a correction pay for a QP.

:class:`~shields.vec_sb3.VecCBFShield` wraps an SB3 ``VecEnv`` (``DummyVecEnv`` or ``SubprocVecEnv``), :class:`VectorCBFShield`
a ``gymnasium.vector`` env. Both read each sub-env's ``safety`` (barriers and true state) with one
``get_attr`` call per step and put the per-env report in ``infos[i]["shield"]`` (SB3) or ``info["shield"]``
as arrays (gymnasium). Every sub-env must share one :class:`~safe_envs.spec.LinearModel`.

Example:
    >>> from stable_baselines3.common.env_util import make_vec_env  # doctest: +SKIP
    >>> venv = VecCBFShield(make_vec_env("LaneKeeping-v0", n_envs=8))  # doctest: +SKIP
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np

from safe_envs.spec import LinearModel
from shields.cbf import CBFFilter
from shields.qp import FEASIBILITY_TOL

__all__ = ["BatchCBFFilter", "VectorCBFShield", "batch_filter", "clip_actions"]


class BatchCBFFilter:
    """``certify_batch(states, actions, barrier_sets)``: :class:`~shields.cbf.CBFFilter` for ``E`` sub-envs at once.

    Args:
        filter: the per-env filter whose rules (model, bounds, gains, solver, fallbacks) are applied.
    """

    def __init__(self, filter: CBFFilter):
        self.filter = filter
        self.low = filter.qp.low
        self.high = filter.qp.high

    def reset(self) -> None:
        self.filter.reset()

    def constraints_batch(self, states: np.ndarray, barrier_sets):
        """``(G, b)`` of shapes ``(E, M, m)``, ``(E, M)``, or ``None`` when the sub-envs' rows differ in number."""
        structure = [tuple((b.name, bool(getattr(b, "affine", False))) for b in barriers) for barriers in barrier_sets]
        same = all(s == structure[0] for s in structure)
        if same and all(affine for _, affine in structure[0]):
            return self._affine_rows(states, barrier_sets)
        rows = [self.filter.constraints(x, barriers) for x, barriers in zip(states, barrier_sets)]
        if any(len(b) != len(rows[0][1]) for _, b in rows):
            return None
        return np.stack([G for G, _ in rows]), np.stack([b for _, b in rows])

    def _affine_rows(self, states, barrier_sets):
        stack = self.filter.stacked(barrier_sets[0])
        for barriers in barrier_sets[1:]:
            if any(not np.array_equal(mine.c, first.c) for mine, first in zip(barriers, barrier_sets[0])):
                G, b = zip(*(self.filter.constraints(x, barriers) for x, barriers in zip(states, barrier_sets)))
                return np.stack(G), np.stack(b)
        d = np.array([[barrier.d for barrier in barriers] for barriers in barrier_sets], dtype=np.float64)
        d_next = np.array([[barrier.offset_next for barrier in barriers] for barriers in barrier_sets], dtype=np.float64)
        b = self.filter.stacked_offsets(stack, states, d, d_next)
        return np.broadcast_to(stack.a, (len(states),) + stack.a.shape), b

    def _satisfied(self, u, G, b) -> np.ndarray:
        inside = np.all((u >= self.low) & (u <= self.high), axis=1)
        if G.shape[1] == 0:
            return inside
        residual = np.einsum("emk,ek->em", G, u) - b
        return inside & np.all(residual >= -FEASIBILITY_TOL * (1.0 + np.abs(b)), axis=1)

    def certify_batch(self, states, actions, barrier_sets):
        """Safe actions ``(E, m)`` of the filter's dtype and a report of arrays (keys of ``info["shield"]``).

        ``actions`` must already be finite and inside the bounds (the wrappers clip them, as ``CBFShield``).
        """
        start = time.perf_counter()
        filter = self.filter
        dtype = filter.action_dtype
        states = np.asarray(states, dtype=np.float64)
        u_nom = np.asarray(actions, dtype=dtype).astype(np.float64)
        E = len(u_nom)
        u_exec = u_nom.astype(dtype)
        feasible = np.ones(E, dtype=bool)
        solver = np.full(E, "none", dtype=object)
        rows = self.constraints_batch(states, barrier_sets)
        if rows is None:
            pending = np.arange(E)
        else:
            G, b = rows
            pending = np.flatnonzero(~self._satisfied(u_nom, G, b))
            if filter.model.action_dim == 1 and filter.qp.solver in ("auto", "closed-form") and len(pending):
                done = self._interval_clip(pending, u_nom, G, b, u_exec)
                solver[pending[done]] = "closed-form"
                pending = pending[~done]
        for e in pending:  # what the vectorized paths could not certify: the per-env filter, fallbacks included
            u, report = filter.certify(states[e], u_nom[e], barrier_sets[e])
            u_exec[e] = u
            feasible[e] = report["feasible"]
            solver[e] = report["solver"]
        u_safe = u_exec.astype(np.float64)
        correction = np.linalg.norm(u_safe - u_nom, axis=1)
        report = {
            "u_nominal": u_nom,
            "u_safe": u_safe,
            "intervened": correction > 0.0,
            "correction": correction,
            "feasible": feasible,
            "solver": solver,
            "solve_time_s": np.full(E, (time.perf_counter() - start) / max(E, 1)),
        }
        return u_exec, report

    def _interval_clip(self, pending, u_nom, G, b, u_exec) -> np.ndarray:
        """One input, sub-envs ``pending``: ``u = clip(u_nom, lo, hi)`` of the tightened rows; which were certified."""
        filter, dtype = self.filter, self.filter.action_dtype
        a = G[pending, :, 0]
        bt = b[pending] + filter._ulp * np.abs(a)  # the per-env filter's two-ulp tightening
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = bt / a
        lo = np.max(np.where(a > 0, ratio, -np.inf), axis=1, initial=-np.inf)
        hi = np.min(np.where(a < 0, ratio, np.inf), axis=1, initial=np.inf)
        lo = np.maximum(lo, self.low[0])
        hi = np.minimum(hi, self.high[0])
        impossible = np.any((a == 0) & (bt > FEASIBILITY_TOL * (1.0 + np.abs(bt))), axis=1)
        candidate = np.minimum(np.maximum(u_nom[pending, 0], lo), hi)[:, None]
        executed = np.clip(candidate.astype(dtype), self.low.astype(dtype), self.high.astype(dtype))
        ok = ~impossible & (lo <= hi) & self._satisfied(executed.astype(np.float64), G[pending], b[pending])
        u_exec[pending[ok]] = executed[ok]
        return ok


def _shared_model(models) -> LinearModel:
    first = models[0]
    if not isinstance(first, LinearModel):
        raise TypeError(f"a batched CBF shield needs a safe_envs.spec.LinearModel, got {type(first).__name__}")
    for model in models[1:]:
        same = isinstance(model, LinearModel) and all(
            np.array_equal(getattr(model, name), getattr(first, name)) for name in ("A", "B", "Ad", "Bd")
        ) and model.dt == first.dt
        if not same:
            raise ValueError("a batched CBF shield needs every sub-env to share one model (A, B, dt)")
    return first


def clip_actions(actions, space: gym.spaces.Box, where: str) -> np.ndarray:
    u = np.asarray(actions, dtype=np.float64)
    count = u.shape[0] if u.ndim else 0
    u = u.reshape(count, -1)
    if u.shape[1] != int(np.prod(space.shape)):
        raise ValueError(f"{where}: actions must have shape (n_envs, {int(np.prod(space.shape))}), got {np.shape(actions)}")
    if not np.all(np.isfinite(u)):
        raise ValueError(f"{where}: actions must be finite, got {actions!r}")
    return np.clip(u, space.low.reshape(-1), space.high.reshape(-1))


def batch_filter(models, space: gym.spaces.Box, alpha, solver, slack_weight, backup_action) -> BatchCBFFilter:
    low = space.low.reshape(-1).astype(np.float64)
    high = space.high.reshape(-1).astype(np.float64)
    backup = None if backup_action is None else np.asarray(backup_action).reshape(-1)
    return BatchCBFFilter(CBFFilter(_shared_model(models), low, high, alpha=alpha, solver=solver,
                                    slack_weight=slack_weight, backup_action=backup, action_dtype=space.dtype))


class VectorCBFShield(gym.vector.VectorWrapper):
    """The CBF shield for a ``gymnasium.vector`` env; ``info["shield"]`` holds arrays over the sub-envs.

    Args:
        env: the vector env (every sub-env exposing ``safety`` and a shared linear ``model``).
        alpha, solver, slack_weight, backup_action: as for :class:`~shields.CBFShield`.
    """

    def __init__(self, env, alpha=None, solver: str = "auto", slack_weight: float = 1e6, backup_action=None):
        super().__init__(env)
        space = env.single_action_space
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"VectorCBFShield needs a Box action space, got {space}")
        self.batch = batch_filter(list(env.get_attr("model")), space, alpha, solver, slack_weight, backup_action)

    def reset(self, *, seed=None, options=None):
        self.batch.reset()
        return self.env.reset(seed=seed, options=options)

    def step(self, actions):
        specs = self.env.get_attr("safety")
        states = np.stack([spec.state for spec in specs])
        space = self.env.single_action_space
        u_safe, report = self.batch.certify_batch(states, clip_actions(actions, space, "VectorCBFShield"),
                                                  [spec.barriers for spec in specs])
        obs, rewards, terminations, truncations, info = self.env.step(u_safe.reshape((len(u_safe),) + space.shape))
        info = dict(info)
        info["shield"] = report
        return obs, rewards, terminations, truncations, info
