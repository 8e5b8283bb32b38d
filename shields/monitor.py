"""The model monitor: every next state the env reports, compared with the shield's own prediction.

A shield's guarantee rests on its model (or prior) and on the state it is told. Neither is checked by the maths of
the QP, so the shield checks them against the world: after each step, the state the env reports, ``x+``, is
compared with the set the model allows for the executed action, the centre ``c(x, u)`` plus or minus the
half-widths ``w(x, u)`` that the declared disturbance bound (or the prior's error bound) permits. The step's
**model residual** is

    ``max_i |x+_i - c_i| / (w_i + tol_i)``,   ``tol_i = MONITOR_TOL (1 + |x+_i| + |c_i|)`` (float rounding),

so ``<= 1`` is within what the shield assumed and ``> 1`` is a **model mismatch**: a wrong model, unmodelled
dynamics, a disturbance beyond its bound, or a stale or lying ``safety.state``. The wrapper
(:class:`shields.base.ShieldWrapper`) reports both every step (``model_residual``, ``model_mismatch``), counts the
mismatches, warns once per episode (:class:`ModelMismatchWarning`) and reports ``certified=False`` from the
mismatching step until a step's residual is back within the bound.

What each shield predicts with:

* a :class:`~safe_envs.spec.LinearModel` (``CBFShield``, the ego of ``LZCBFShield``, ``InfoGapCBFShield``):
  ``c = Ad x + Bd u``, ``w = |Ed| disturbance_bound``: exact, as the envs step the same ZOH;
* a :class:`~safe_envs.spec.ControlAffineModel` (``CBFShield`` on a nonlinear plant): ``c`` and ``w`` the centre
  and half-widths of ``model.step(x, u, d)`` over the vertices of the disturbance box (``d = 0`` without one);
* a prior box ``|[A, B] - [A0, B0]| <= bound`` (``ARCBFShield``): ``c = Ad0 x + Bd0 u``, ``w = Dx |x| + Du |u|``
  (:func:`shields.core.rows.robust_zoh`), every model of the box allowed.

Example:
    >>> import numpy as np
    >>> from safe_envs.spec import LinearModel
    >>> monitor = linear_monitor(LinearModel(A=[[0.0]], B=[[1.0]], dt=0.1))
    >>> monitor.residual(np.array([0.0]), np.array([1.0]), np.array([0.1]))  # as predicted
    0.0
    >>> monitor.residual(np.array([0.0]), np.array([1.0]), np.array([0.0])) > 1  # a frozen state
    True
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from safe_envs.spec import ControlAffineModel, LinearModel
from shields.core.rows import robust_zoh

__all__ = ["MONITOR_TOL", "BatchMonitor", "ControlAffineMonitor", "LinearMonitor", "ModelMismatchWarning",
           "ModelMonitor", "RobustMonitor", "control_affine_monitor", "linear_monitor", "model_monitor",
           "robust_monitor"]

MONITOR_TOL = 1e-9
"""Relative slack of the monitor per state component (the rounding of the env's step and of the prediction)."""

MAX_VERTICES = 64
"""Disturbance-box vertices a nonlinear prediction evaluates; beyond them, the ``2p`` points at each axis' ends."""


class ModelMismatchWarning(UserWarning):
    """The env's next state left what the shield's model allows (a wrong model, unmodelled dynamics, a disturbance
    beyond its bound, or a stale state); the shield reports ``certified=False`` until it is back within it."""


class ModelMonitor:
    """Predicts the set of next states the model allows and measures how far the env's next state lies outside it.

    A subclass gives :meth:`predict` and a ``description`` of what it assumes (named in the warning).
    """

    description = "the model"

    def predict(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(centre, half_widths)`` of the next states allowed from ``x`` under ``u`` (float64, the state's shape)."""
        raise NotImplementedError

    def residual(self, state: np.ndarray, action: np.ndarray, next_state: np.ndarray) -> float:
        """The step's model residual (module docstring): ``<= 1`` within the bound; ``inf`` for a non-finite or
        wrongly shaped ``next_state``."""
        return self.assess(state, action, next_state)[0]

    def assess(self, state: np.ndarray, action: np.ndarray, next_state: np.ndarray) -> tuple[float, bool]:
        """``(residual, informative)``: the residual, and whether the model predicted a move it could tell from
        standing still (``|c - x| > w`` somewhere). Only an informative step that agrees confirms a model that was
        contradicted: a state that does not move agrees with a frozen sensor as well as with the truth."""
        x = np.asarray(state, dtype=np.float64).reshape(-1)
        centre, widths = self.predict(x, np.asarray(action, dtype=np.float64))
        reported = np.asarray(next_state, dtype=np.float64).reshape(-1)
        moved = np.abs(centre - x) > widths + MONITOR_TOL * (1.0 + np.abs(x) + np.abs(centre))
        informative = bool(moved.any()) if centre.shape == x.shape else True
        if reported.shape != centre.shape or not np.all(np.isfinite(reported)):
            return math.inf, informative
        tolerance = MONITOR_TOL * (1.0 + np.abs(reported) + np.abs(centre))
        return float(np.max(np.abs(reported - centre) / (widths + tolerance), initial=0.0)), informative


def _compared(centre: list, start: list, reported: list, widths: list) -> tuple[float, bool]:
    """:meth:`ModelMonitor.assess`'s ``(residual, informative)`` in plain floats, one IEEE operation per component
    as its numpy path (a width of ``0.0`` adds exactly nothing): the fast paths of the monitors that run every
    step."""
    informative = any(abs(c - s) > w + MONITOR_TOL * (1.0 + abs(s) + abs(c)) for c, s, w in zip(centre, start, widths))
    if len(reported) != len(centre) or not all(map(math.isfinite, reported)):
        return math.inf, informative
    residual = max((abs(r - c) / (w + MONITOR_TOL * (1.0 + abs(r) + abs(c)))
                    for r, c, w in zip(reported, centre, widths)), default=0.0)
    return residual, informative


class LinearMonitor(ModelMonitor):
    """The monitor of a :class:`~safe_envs.spec.LinearModel`: ``Ad x + Bd u`` within ``|Ed| disturbance_bound``."""

    def __init__(self, model: LinearModel, model_error=None):
        """``model_error``: the env's declared ``model_error(x, u)`` (:class:`safe_envs.contract.HasModelError`),
        added to the half-widths; ``None``: the model is exact but for its disturbance."""
        self.model = model
        self.model_error = model_error
        self.widths = (np.abs(model.Ed) @ model.disturbance_bound if model.Ed.shape[1]
                       else np.zeros(model.state_dim))
        bound = "every disturbance within its bound" if np.any(self.widths) else "no disturbance"
        declared = ", within the env's declared model_error" if model_error is not None else ""
        self.description = f"the LinearModel's zero-order hold, {bound}{declared}"

    def predict(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.model.Ad.dot(x.reshape(-1)) + self.model.Bd.dot(u.reshape(-1)), self._widths(x, u)

    def _widths(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        if self.model_error is None:
            return self.widths
        error = np.asarray(self.model_error(x.reshape(-1), u.reshape(-1)), dtype=np.float64).reshape(-1)
        if error.shape != self.widths.shape or not np.all(error >= 0.0):  # NaN fails too
            raise ValueError(f"model_error must give {self.widths.size} half-widths >= 0, got {error.tolist()}")
        return self.widths + error

    def assess(self, state: np.ndarray, action: np.ndarray, next_state: np.ndarray) -> tuple[float, bool]:
        """:meth:`ModelMonitor.assess`, the comparisons in plain floats: the same IEEE operations, one per
        component, without a numpy call each (the shield runs this at every step)."""
        x = state if type(state) is np.ndarray and state.dtype == np.float64 else np.asarray(state, np.float64)
        u = action if type(action) is np.ndarray and action.dtype == np.float64 else np.asarray(action, np.float64)
        centre = (self.model.Ad.dot(x.reshape(-1)) + self.model.Bd.dot(u.reshape(-1))).tolist()
        start = x.reshape(-1).tolist()
        reported = np.asarray(next_state, dtype=np.float64).reshape(-1).tolist()
        if self.model_error is None:
            widths = self.__dict__.get("_width_list") or self.__dict__.setdefault("_width_list", self.widths.tolist())
        else:
            widths = self._widths(x, u).tolist()
        return _compared(centre, start, reported, widths)


class ControlAffineMonitor(ModelMonitor):
    """The monitor of a :class:`~safe_envs.spec.ControlAffineModel`: its own step, over the disturbance box."""

    def __init__(self, model: ControlAffineModel):
        self.model = model
        bound = np.asarray(model.disturbance_bound, dtype=np.float64)
        p = bound.size
        if p == 0 or not np.any(bound):
            self.disturbances: list[np.ndarray | None] = [None]
        elif 2 ** p <= MAX_VERTICES:
            self.disturbances = [np.array(signs) * bound for signs in itertools.product((-1.0, 1.0), repeat=p)]
        else:
            self.disturbances = [sign * bound[k] * np.eye(p)[k] for k in range(p) for sign in (-1.0, 1.0)]
        self.description = "the ControlAffineModel's step" + (
            ", the disturbance at its bounds' vertices" if self.disturbances[0] is not None else "")

    def predict(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        points = np.array([np.asarray(self.model.step(x, u, d), dtype=np.float64).reshape(-1)
                           for d in self.disturbances])
        high, low = points.max(axis=0), points.min(axis=0)
        return (high + low) / 2, (high - low) / 2

    def assess(self, state: np.ndarray, action: np.ndarray, next_state: np.ndarray) -> tuple[float, bool]:
        """:meth:`ModelMonitor.assess`; without a disturbance (one prediction, no allowance) the comparisons in
        plain floats, the same IEEE operations (the shield runs this at every step)."""
        if self.disturbances != [None]:
            return super().assess(state, action, next_state)
        x = state if type(state) is np.ndarray and state.dtype == np.float64 else np.asarray(state, np.float64)
        u = action if type(action) is np.ndarray and action.dtype == np.float64 else np.asarray(action, np.float64)
        x = x.reshape(-1)
        centre = np.asarray(self.model.step(x, u.reshape(-1)), dtype=np.float64).reshape(-1).tolist()
        start = x.tolist()
        reported = np.asarray(next_state, dtype=np.float64).reshape(-1).tolist()
        return _compared(centre, start, reported, [0.0] * len(centre))


class RobustMonitor(ModelMonitor):
    """The monitor of a prior box ``|[A, B] - [A0, B0]| <= prior_bound``: every model of the box allowed."""

    description = "some plant of the prior's box, by zero-order hold"

    def __init__(self, A0: np.ndarray, B0: np.ndarray, prior_bound: np.ndarray, dt: float):
        centre = np.hstack([np.asarray(A0, dtype=np.float64), np.asarray(B0, dtype=np.float64)])
        radius = np.asarray(prior_bound, dtype=np.float64) * np.ones_like(centre)
        self.Ad, self.Bd, self.Dx, self.Du = robust_zoh(centre, radius, dt)

    def predict(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x, u = x.reshape(-1), u.reshape(-1)
        return self.Ad.dot(x) + self.Bd.dot(u), self.Dx.dot(np.abs(x)) + self.Du.dot(np.abs(u))


linear_monitor = LinearMonitor
control_affine_monitor = ControlAffineMonitor
robust_monitor = RobustMonitor


def model_monitor(model: object, model_error=None) -> ModelMonitor | None:
    """The monitor of ``model`` (linear or control-affine), or ``None`` for anything else; ``model_error`` the env's
    declared one (:class:`safe_envs.contract.HasModelError`, linear models)."""
    if isinstance(model, LinearModel):
        return LinearMonitor(model, model_error)
    if isinstance(model, ControlAffineModel):
        return ControlAffineMonitor(model)
    return None


class BatchMonitor:
    """The model monitor of a batched shield: every sub-env's transition against one shared model.

    :meth:`update` takes the states before the step, the executed actions, the states the env reports after it
    and which sub-envs made a transition (not those that reset at the step), and returns each sub-env's residual
    (NaN where no transition was made), whether it mismatched, and the certified flags with the mismatches (and
    the mismatches still unconfirmed from the step before) taken out.
    """

    def __init__(self, model: object, num_envs: int):
        self.monitor = model_monitor(model)
        self.pending = np.zeros(num_envs, dtype=bool)  # mismatched at the last step, not yet back within the bound
        self.counts = np.zeros(num_envs, dtype=np.int64)

    def reset(self, indices: np.ndarray | None = None) -> None:
        """Forget the unconfirmed mismatches of the sub-envs ``indices`` (all by default) at their reset."""
        if indices is None:
            self.pending[:] = False
        else:
            self.pending[indices] = False

    def update(self, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray | None, moved: np.ndarray,
               certified: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(residuals, mismatches, certified)`` of this step (class docstring)."""
        count = len(moved)
        residuals = np.full(count, np.nan)
        certified = np.asarray(certified, dtype=bool) & ~self.pending
        if self.monitor is None or next_states is None:
            self.pending[:] = False
            return residuals, np.zeros(count, dtype=bool), certified
        informative = np.ones(count, dtype=bool)
        for e in np.flatnonzero(moved):
            residuals[e], informative[e] = self.monitor.assess(states[e], actions[e], next_states[e])
        # a contradicted model stays flagged until an informative step agrees with it (ModelMonitor.assess)
        mismatches = moved & (~(residuals <= 1.0) | (self.pending & ~informative))
        self.counts += mismatches
        self.pending = mismatches.copy()
        return residuals, mismatches, certified & ~mismatches
