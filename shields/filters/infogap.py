"""``InfoGapCBFShield``: the distributed ZCBF of chapter 5 with the info-gap split of ``alpha_ij`` (§5.3, Alg. 4).

Each agent ``i`` solves its own QP (5.28), ``min ||u_i - u_hat_i||^2`` subject to one row per neighbour ``j``
(5.17), built from *its own* measurement ``dp_i = p_i - p_j + e_i`` (5.14) only -- no agent reads another's
true position. As :class:`~shields.CBFShield` does, the rows are the sampled form of the ZCBF, so that the
sum of two agents' rows implies the pair's discrete-time condition on the env as stepped:

    n_i' u_i dt + gamma_i h_i >= 0,    n_i = dp_i / ||dp_i||,  h_i = ||dp_i|| - D_s,
    gamma_i = (alpha_i / alpha_ij) (1 - exp(-alpha_ij dt)).

With exact measurements the two rows add up to ``n'(u_i - u_j) dt + gamma h >= 0``, which keeps
``h(x+) >= (1 - gamma) h(x)`` (the distance is convex: its linearization is a lower bound).

The split of ``alpha_ij = alpha_i + alpha_j`` (5.13), by ``allocation``:

* ``"info-gap"`` (5.27): ``alpha_i = alpha_ij phi_j / (phi_i + phi_j)`` with ``1/phi_i`` agent ``i``'s
  confidence, so ``alpha_i phi_i = alpha_j phi_j`` (5.26): the more confident agent takes the larger share. A
  failing sensor (confidence 0, ``phi_i = inf``) gives its whole share to the neighbour (Remark 5.2).
* ``"equal"``: ``alpha_i = alpha_j = alpha_ij / 2``, the distributed baseline (5.11)-(5.13).
* ``"worst-case"``: the equal split on ``h_i - e_bar_i``, each agent subtracting a known bound ``e_bar_i`` of
  its error (Remark 5.6's robust baseline; default bound: the env's ``info["measurement_errors"]``).

Shares are event-triggered (§5.3.3): a pair's shares are recomputed only when one of its confidences changes
or the pair enters the neighbour graph (measured distance within ``sensing_radius``); ``info["shield"]``
counts these re-negotiations.

The info-gap horizon (5.24)-(5.25), in this sampled form. For radial errors (the thesis' ``cos theta ~ 1``)
with ``||e_i|| <= phi_i s``, the pair's true condition is at least ``v - (gamma_i phi_i + gamma_j phi_j) s``, where
``v`` is the sum of the two rows' slacks at the applied actions. So the pair is certified for every error
within the horizon ``s* = v / (gamma_i phi_i + gamma_j phi_j)``; the info-gap split makes it uniform,
``s_i* = s_j*``. (The thesis' (5.21) takes the measured distance *smaller* than the true one; the harmful
direction, used here, is larger.) Where rows are active ``v = 0`` and nothing is certified: the split
maximizes the tolerable horizon, it does not guarantee safety for every error. Under a steady error the
pair can settle ``(gamma_i phi_i + gamma_j phi_j) s / gamma`` below ``D_s`` (:func:`steady_dip`).

Example:
    >>> import gymnasium as gym, safe_envs
    >>> env = InfoGapCBFShield(gym.make("MultiRobotSwap-v0"))
    >>> obs, info = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    >>> info["shield"]["renegotiations"], info["shield"]["neighbour_pairs"]
    (10, 10)
"""

from __future__ import annotations

import math
import time
from typing import cast

import gymnasium as gym
import numpy as np
from gymnasium.utils import RecordConstructorArgs

from safe_envs.spec import LinearModel, SafetySpec, read_contract
from safe_envs.validation import is_positive, require_positive
from shields.base import FilterInputCheck, ShieldReport, ShieldWrapper, execute, float_margin, make_report
from shields.certificate import no_certificate
from shields.core.projection import project_two_inputs
from shields.core.qp import ProjectionQP
from shields.core.tolerances import ROUNDING_MARGIN
from shields.core.types import ALLOCATIONS, Allocation
from shields.monitor import linear_monitor

__all__ = ["ALLOCATIONS", "InfoGapCBFShield", "InfoGapFilter", "errors_beyond_horizon", "share", "steady_dip"]



def share(alpha_ij: float, confidence_i: float, confidence_j: float, allocation: Allocation = "info-gap"):
    """``(alpha_i, alpha_j)`` with ``alpha_i + alpha_j = alpha_ij`` (5.13) for the pair's confidences ``1/phi``.

    ``"info-gap"`` is (5.27): ``alpha_i = alpha_ij c_i / (c_i + c_j)`` (``c = 1/phi``), so ``alpha_i phi_i =
    alpha_j phi_j``; a zero confidence hands the whole share over (both zero: equal). Other allocations split
    equally.
    """
    if allocation != "info-gap":
        return 0.5 * alpha_ij, 0.5 * alpha_ij
    total = confidence_i + confidence_j
    if not total > 0 or not math.isfinite(total):
        if math.isinf(confidence_i) and math.isinf(confidence_j) or total == 0:
            return 0.5 * alpha_ij, 0.5 * alpha_ij
        return (alpha_ij, 0.0) if math.isinf(confidence_i) else (0.0, alpha_ij)
    return alpha_ij * confidence_i / total, alpha_ij * confidence_j / total


def steady_dip(alpha_ij: float, dt: float, errors, allocation: Allocation = "info-gap") -> float:
    """Largest settle-below-``D_s`` (m) of any pair under steady harmful errors ``errors`` (m) and active rows.

    From ``h_(k+1) = (1 - gamma) h_k - (gamma_i e_i + gamma_j e_j)``: the fixed point is
    ``-(gamma_i e_i + gamma_j e_j) / gamma``. ``"worst-case"`` subtracts the errors, so its dip is 0.
    """
    if allocation == "worst-case":
        return 0.0
    worst, errors = 0.0, list(errors)
    for i, e_i in enumerate(errors):
        for e_j in errors[i + 1:]:
            a_i, a_j = share(alpha_ij, 1.0 / e_i if e_i > 0 else math.inf, 1.0 / e_j if e_j > 0 else math.inf,
                             allocation)
            worst = max(worst, (a_i * e_i + a_j * e_j) / alpha_ij)
    return worst


class InfoGapFilter:
    """The per-agent QPs as a plain object: ``certify(state, action, spec) -> (u, report)``.

    It reads only ``spec.measurements`` (:class:`~safe_envs.spec.RelativeMeasurements`: each agent's own
    noisy measurements and confidence); ``state``, the true positions, is never read.

    Args:
        n_agents, dim: number of agents and the dimension of each one's position (2 in the plane).
        safe_distance: ``D_s`` (m).
        dt: the env's sampling period (s).
        low, high: bounds of the joint action ``(n_agents * dim,)``.
        alpha: ``alpha_ij`` (1/s), the same for every pair (thesis: a design parameter).
        allocation: one of :data:`ALLOCATIONS`.
        sensing_radius: neighbours are agents measured within this distance (m); ``None``: all agents. Must
            exceed ``D_s`` plus the largest distance a pair can close in one step.
        error_bounds: ``"worst-case"`` only: each agent's known error bound (m), ``(n_agents,)``.
        slack_weight, backup_action: as for :class:`~shields.CBFFilter`.
        action_dtype: dtype the action is executed in.
    """

    learns = False

    def __init__(self, n_agents: int, dim: int, safe_distance: float, dt: float, low, high, alpha: float = 1.0,
                 allocation: Allocation = "info-gap", sensing_radius: float | None = None, error_bounds=None,
                 slack_weight: float = 1e6, backup_action=None, action_dtype=np.float32):
        if allocation not in ALLOCATIONS:
            raise ValueError(f"InfoGapCBFShield: allocation must be one of {ALLOCATIONS}, got {allocation!r}")
        for name, value in (("safe_distance", safe_distance), ("dt", dt), ("alpha", alpha)):
            require_positive("InfoGapCBFShield", name, value)
        self.n, self.dim = int(n_agents), int(dim)
        self.low = np.asarray(low, dtype=np.float64).reshape(self.n, self.dim)
        self.high = np.asarray(high, dtype=np.float64).reshape(self.n, self.dim)
        self._inputs = FilterInputCheck("InfoGapFilter", self.low, self.high)
        self.safe_distance, self.dt, self.alpha = float(safe_distance), float(dt), float(alpha)
        self.allocation = allocation
        closing = 2.0 * float(np.max(np.linalg.norm(np.maximum(np.abs(self.low), np.abs(self.high)), axis=1))) * dt
        if sensing_radius is not None:
            if not (is_positive(sensing_radius) and sensing_radius > self.safe_distance + closing):
                raise ValueError(
                    f"InfoGapCBFShield: sensing_radius must exceed D_s + {closing:.3g} m (one step of closing), "
                    f"got {sensing_radius!r}")
        self.sensing_radius = None if sensing_radius is None else float(sensing_radius)
        if error_bounds is not None:
            error_bounds = np.asarray(error_bounds, dtype=np.float64).reshape(-1)
            if error_bounds.shape != (self.n,) or np.any(error_bounds < 0) or not np.all(np.isfinite(error_bounds)):
                raise ValueError(f"InfoGapCBFShield: error_bounds must be {self.n} numbers >= 0, got {error_bounds!r}")
        self.error_bounds = error_bounds
        self.declared_bounds: np.ndarray | None = None  # set by the shield from the env's measurement_error_bounds
        backup = (None if backup_action is None
                  else np.asarray(backup_action, dtype=np.float64).reshape(self.n, self.dim))
        self.qps = [ProjectionQP(self.low[i], self.high[i], slack_weight=slack_weight,
                                 backup_action=None if backup is None else backup[i]) for i in range(self.n)]
        self.action_dtype = np.dtype(action_dtype)
        self._ulp = float_margin(self.action_dtype, self.low, self.high)
        self._gamma = -math.expm1(-self.alpha * self.dt)  # 1 - exp(-alpha_ij dt)
        self._upper = np.triu(np.ones((self.n, self.n), dtype=bool), 1)  # the pairs (i, j), i < j
        self.reset()

    def reset(self) -> None:
        """Forget the negotiated shares (a new episode: the agents communicate again)."""
        self.shares: dict = {}  # (i, j) -> (confidence_i, confidence_j, alpha_i, alpha_j)
        self._pair_shares: tuple | None = None  # (the pairs last negotiated, their (alpha_i, alpha_j) array)
        self._pair_indices: tuple | None = None  # (the pairs neighbours() last returned, their index arrays)
        self.renegotiations = 0
        for qp in self.qps:
            qp.reset()

    def neighbours(self, measurements: np.ndarray) -> list:
        """Pairs ``(i, j)``, ``i < j``, that sense each other (either one's measurement within the radius)."""
        if self.sensing_radius is None:
            i, j = np.nonzero(self._upper)
        else:
            close = _norms(measurements) <= self.sensing_radius
            i, j = np.nonzero((close | close.T) & self._upper)
        pairs = list(zip(i.tolist(), j.tolist()))
        self._pair_indices = (pairs, i, j)
        return pairs

    def _indices_of(self, pairs) -> tuple:
        """``(first, second)``: the pairs' agents as index arrays (the last :meth:`neighbours`' when ``pairs`` is
        the list it returned)."""
        found = self._pair_indices
        if found is not None and found[0] is pairs:
            return found[1], found[2]
        first, second = np.array(pairs, dtype=np.intp).reshape(-1, 2).T
        return first, second

    def _negotiate(self, pairs, confidence: np.ndarray) -> None:
        """Recompute the shares of pairs whose confidences changed or that just met (§5.3.3)."""
        current = {}
        values = confidence.tolist()
        for i, j in pairs:
            known = self.shares.get((i, j))
            c_i, c_j = values[i], values[j]
            if known is None or known[0] != c_i or known[1] != c_j:
                a_i, a_j = share(self.alpha, c_i, c_j, self.allocation)
                known = (c_i, c_j, a_i, a_j)
                self.renegotiations += 1
            current[(i, j)] = known
        self.shares = current  # pairs that left the graph drop their shares
        self._pair_shares = (pairs, np.array([known[2:] for known in current.values()]).reshape(-1, 2))

    def _shares_of(self, pairs) -> np.ndarray:
        """``(len(pairs), 2)``: each pair's negotiated ``(alpha_i, alpha_j)`` (the last negotiation's array when
        ``pairs`` is the list it negotiated)."""
        negotiated = self._pair_shares
        if negotiated is not None and negotiated[0] is pairs:
            return negotiated[1]
        return np.array([self.shares[pair][2:] for pair in pairs]).reshape(-1, 2)

    def observe(self, state, action: np.ndarray, next_spec: SafetySpec) -> None:
        """Nothing to learn: the shares follow the confidences of each step's measurements."""

    def certify(self, state, action: np.ndarray, spec: SafetySpec) -> tuple[np.ndarray, ShieldReport]:
        """:meth:`certify_checked` on ``action`` checked as its shield checks it: finite and of the bounds' size
        (:class:`~shields.InvalidActionError` otherwise), clipped into the bounds."""
        return self.certify_checked(state, self._inputs(action), spec)

    def certify_checked(self, state, action: np.ndarray, spec: SafetySpec) -> tuple[np.ndarray, ShieldReport]:
        """Every agent's safe velocity from its own QP; ``action`` is the joint nominal ``(n * dim,)``.

        ``spec.measurements`` holds the agents' measurements; ``state`` is not read.
        """
        start = time.perf_counter()
        if spec.measurements is None:
            raise ValueError("InfoGapCBFShield: the safety spec carries no measurements (SafetySpec.measurements)")
        measurements = np.asarray(spec.measurements.relative, dtype=np.float64)
        confidence = np.asarray(spec.measurements.confidence, dtype=np.float64).reshape(-1)
        if measurements.shape != (self.n, self.n, self.dim) or confidence.shape != (self.n,):
            raise ValueError(f"InfoGapCBFShield: need measurements ({self.n}, {self.n}, {self.dim}) and "
                             f"confidences ({self.n},), got {measurements.shape} and {confidence.shape}")
        if not ((confidence >= 0).all() and np.isfinite(measurements).all()):  # a NaN confidence fails >= 0
            raise ValueError("InfoGapCBFShield: measurements must be finite and confidences >= 0")
        u_nom = np.asarray(action, dtype=self.action_dtype).astype(np.float64).reshape(self.n, self.dim)
        pairs = self.neighbours(measurements)
        self._negotiate(pairs, confidence)
        if self.dim == 2:
            u_safe, feasible, worst, slacks = self._solve_batched(u_nom, measurements, pairs)
        else:
            u_safe, feasible, worst, slacks = self._solve_each(u_nom, measurements, pairs, range(self.n))
        flat_nominal, flat_safe = u_nom.reshape(-1), u_safe.reshape(-1)
        report = make_report(flat_nominal, flat_safe, feasible, start, "per-agent", worst)
        report["renegotiations"] = self.renegotiations
        report["neighbour_pairs"] = len(pairs)
        horizons = self.pair_horizons(pairs, slacks, confidence)
        report["pair_horizons"] = horizons
        report["horizon"] = float(horizons.min()) if horizons.size else math.inf
        if self.declared_bounds is not None:  # the env's declared error bounds, each agent's at its worst
            needed = np.broadcast_to(_needed_horizon(self.declared_bounds[:, None], confidence, self.subtracted),
                                     (self.n, self.n))  # each agent's bound needs the same on every measurement
            first, second = self._indices_of(pairs)
            report["bounds_covered"] = not bool(np.any(_beyond(needed, horizons, first, second)))
        # the step's claim (docs/guarantees.md): from a safe state, every pair's sampled condition holds for every
        # error within the env's declared bounds; without declared bounds the shield claims nothing
        report["certified"] = bool(feasible and report.get("bounds_covered", False)
                                   and all(value >= 0.0 for value in spec.values(state).tolist()))
        return flat_safe.astype(self.action_dtype), report

    def _solve_each(self, u_nom, measurements, pairs, agents, rows=None) -> tuple:
        """Agent by agent: each one's rows (:meth:`rows`) and QP (DAQP or closed form, the slack QP when they
        conflict), the executed action verified. Returns ``(u_safe, feasible, worst residual, slacks)``, the
        slacks an ``(n, n)`` array (NaN where an agent has no row for the other: :meth:`pair_horizons`)."""
        owners, neighbours, normals, offsets = self.rows(measurements, pairs) if rows is None else rows
        u_safe = np.clip(u_nom, self.low, self.high)
        feasible, worst, slacks = True, math.inf, np.full((self.n, self.n), np.nan)
        for agent in agents:
            qp = self.qps[agent]
            mine = owners == agent
            if not mine.any():  # nobody sensed: the nominal, in the bounds
                continue
            G, b, others = normals[mine], offsets[mine], neighbours[mine].tolist()
            u, status = qp.solve(u_nom[agent], G, b + self._ulp * np.abs(G).sum(axis=1))
            executed = execute(u, qp.low, qp.high, self.action_dtype).astype(np.float64)
            residual = G @ executed - b if len(b) else np.zeros(0)
            size = 1.0 + np.abs(G) @ np.abs(executed) + np.abs(b) if len(b) else np.zeros(0)
            ok = status.feasible and bool(np.all(residual >= ROUNDING_MARGIN * size))  # no tolerance below 0
            feasible &= ok
            if len(b):
                worst = min(worst, float(residual.min()))
            slacks[agent, others] = residual * self.dt  # in units of h: n'u dt + gamma_i h
            u_safe[agent] = executed
        return u_safe, feasible, worst, slacks

    def _solve_batched(self, u_nom, measurements, pairs) -> tuple:
        """Two-dimensional agents: every agent's QP (5.28) at once, exactly
        (:func:`shields.core.projection.project_two_inputs`, on the rows tightened by the float margin), each executed
        action verified on its rows with the rounding margin; the agents that fail (conflicting rows) go through
        :meth:`_solve_each`. The same rows as :meth:`rows`, for all agents in one pass."""
        rows = self.rows(measurements, pairs)
        agents, others, G, b = rows
        count = np.bincount(agents, minlength=self.n)
        width = int(count.max()) if len(agents) else 0
        start = np.concatenate([[0], np.cumsum(count)[:-1]])
        slot = np.arange(len(agents)) - start[agents]
        G_padded = np.zeros((self.n, width, 2))
        b_padded = np.full((self.n, width), -1.0)  # padding rows 0 u >= -1
        G_padded[agents, slot] = G
        b_padded[agents, slot] = b + self._ulp * np.abs(G).sum(axis=1)
        u, solved = project_two_inputs(u_nom, G_padded, b_padded, self.low, self.high)
        dtype = self.action_dtype
        u_safe = np.clip(u.astype(dtype), self.low.astype(dtype), self.high.astype(dtype)).astype(np.float64)
        applied = u_safe[agents]
        residual = (G * applied).sum(axis=1) - b
        size = 1.0 + (np.abs(G) * np.abs(applied)).sum(axis=1) + np.abs(b)
        failing = np.bincount(agents[residual < ROUNDING_MARGIN * size], minlength=self.n) > 0
        retry = np.flatnonzero(failing | ~solved)
        slacks = np.full((self.n, self.n), np.nan)
        slacks[agents, others] = residual * self.dt
        worst = float(residual.min()) if len(residual) else math.inf
        feasible = True
        if len(retry):  # conflicting rows: the agent's own DAQP and slack QP
            redo, feasible, redo_worst, redo_slacks = self._solve_each(u_nom, measurements, pairs, retry.tolist(),
                                                                       rows)
            u_safe[retry] = redo[retry]
            redone = ~np.isnan(redo_slacks)
            slacks[redone] = redo_slacks[redone]
            kept = ~np.isin(agents, retry)
            worst = min(float(residual[kept].min()) if kept.any() else math.inf, redo_worst)
        return u_safe, feasible, worst, slacks

    def rows(self, measurements, pairs) -> tuple:
        """``(agent, other, G, b)`` arrays: the rows ``G u_agent >= b`` (5.17), one per agent and sensed neighbour,
        each from the agent's own measurement, grouped by agent and ordered by neighbour. A pair measured at
        distance 0 has no direction and no row (the other agent's row handles it)."""
        if not pairs:
            return np.zeros(0, dtype=int), np.zeros(0, dtype=int), np.zeros((0, self.dim)), np.zeros(0)
        first, second = self._indices_of(pairs)
        agents, others = np.concatenate([first, second]), np.concatenate([second, first])
        shares = self._shares_of(pairs)
        own_share = np.concatenate([shares[:, 0], shares[:, 1]])
        order = np.lexsort((others, agents))
        agents, others, own_share = agents[order], others[order], own_share[order]
        measured = measurements[agents, others]
        distance = _norms(measured)
        seen = distance > 0.0
        agents, others, own_share, measured, distance = (agents[seen], others[seen], own_share[seen],
                                                         measured[seen], distance[seen])
        h = distance - self.safe_distance
        if self.allocation == "worst-case":
            h = h - cast(np.ndarray, self.error_bounds)[agents]
        gamma_agent = self._gamma * own_share / self.alpha
        return agents, others, measured / distance[:, None], -gamma_agent * h / self.dt

    @property
    def subtracted(self) -> np.ndarray | None:
        """The error bounds the rows already take off the measured distances (``"worst-case"``), else ``None``."""
        return self.error_bounds if self.allocation == "worst-case" else None

    def pair_horizons(self, pairs, slacks: np.ndarray, confidence: np.ndarray) -> np.ndarray:
        """``(n, n)`` info-gap horizons ``s*`` (5.24)-(5.25) of the step (module docstring): entry ``[i, j]`` is
        pair ``(i, j)``'s, symmetric; ``inf`` on the diagonal and for pairs with no rows (not neighbours).
        ``slacks[i, j]``: agent ``i``'s row slack on ``j`` in units of ``h``, NaN where it has no row."""
        horizons = np.full((self.n, self.n), math.inf)
        if not pairs:
            return horizons
        i, j = self._indices_of(pairs)
        v = slacks[i, j] + slacks[j, i]
        a_i, a_j = self._shares_of(pairs).T
        with np.errstate(divide="ignore", invalid="ignore"):  # a confidence of 0 (phi = inf), a share of 0
            phi = np.where(confidence > 0, 1.0 / confidence, math.inf)
            weight = self._gamma / self.alpha * (a_i * phi[i] + a_j * phi[j])
            horizon = np.where(weight > 0, v / weight, math.inf)
        both = ~np.isnan(v)  # each agent has its row on the other
        horizons[i[both], j[both]] = horizons[j[both], i[both]] = horizon[both]
        return horizons


def _norms(vectors: np.ndarray) -> np.ndarray:
    """The Euclidean norms over the last axis, its squares added in order: bit for bit ``np.linalg.norm(vectors,
    axis=-1)`` for fewer than 8 components (numpy sums those in order; tested), without a reduction over a short
    axis."""
    if not 0 < vectors.shape[-1] < 8:
        return np.linalg.norm(vectors, axis=-1)
    squares = vectors * vectors
    total = squares[..., 0]
    for k in range(1, vectors.shape[-1]):
        total = total + squares[..., k]
    return np.sqrt(total)


_TIE = 1e-9
"""Relative slack (and ``_TIE * 1e-3`` absolute) by which an error must exceed what covers it to count as beyond:
an error drawn exactly at its bound comes back from the norm a rounding above or below it, and a tie is covered."""


def _needed_horizon(errors: np.ndarray, confidence: np.ndarray, subtracted: np.ndarray | None) -> np.ndarray:
    """``(n, n)``: the horizon each agent's error on each measurement needs, ``c_i max(||e_ij|| - e_bar_i, 0)``
    (``e_bar`` the bounds the rows already subtract, ``"worst-case"``; 0 needs none, whatever the confidence)."""
    if subtracted is not None:
        errors = errors - subtracted[:, None] * (1 + _TIE) - _TIE * 1e-3
    return np.where(errors > 0, errors * confidence[:, None], 0.0)


def _beyond(needed: np.ndarray, pair_horizons: np.ndarray, i, j):
    """Whether pair ``(i, j)``'s errors need more than its horizon (a negative horizon covers no error); ``i``,
    ``j`` indices or arrays of them (then an array of answers)."""
    return np.maximum(needed[i, j], needed[j, i]) > np.maximum(pair_horizons[i, j], 0.0) * (1 + _TIE) + _TIE * 1e-3


def errors_beyond_horizon(spec: SafetySpec, pair_horizons: np.ndarray,
                          subtracted: np.ndarray | None = None) -> np.ndarray:
    """Which of ``spec.barriers`` a step's info-gap guarantee did not cover: ``(len(spec.barriers),)`` booleans.

    Judged with the simulator's truth, which no agent has: ``spec.state`` (the true positions) and
    ``spec.measurements`` at the state the step was certified at, ``pair_horizons`` from that step's report.
    A distance barrier between agents ``i`` and ``j`` is uncovered when one of their true errors
    ``e_i = dp_i - (p_i - p_j)`` needs a larger horizon than the pair had, ``max(c_i ||e_i||, c_j ||e_j||) >
    max(s*_ij, 0)`` (``c = 1/phi``, the confidence: ``||e|| <= phi s`` is the info-gap model's ball), less any
    bound ``subtracted`` the rows already took off (``"worst-case"``: ``||e_i|| - e_bar_i``). Exact measurements
    need no horizon and are always covered. Other barriers are covered (``False``).

    A simulation-side check (``safeshield stress`` uses it): it tells a violation within the stated guarantee,
    a defect, from one the guarantee never claimed to prevent.
    """
    if spec.measurements is None:
        raise ValueError("errors_beyond_horizon: the safety spec carries no measurements")
    relative = np.asarray(spec.measurements.relative, dtype=np.float64)
    confidence = np.asarray(spec.measurements.confidence, dtype=np.float64).reshape(-1)
    n, dim = relative.shape[0], relative.shape[2]
    positions = np.asarray(spec.state, dtype=np.float64).reshape(n, dim)
    true = positions[:, None, :] - positions[None, :, :]
    error = np.linalg.norm(relative - true, axis=2)  # [i, j]: agent i's error on its measurement of j
    needed = _needed_horizon(error, confidence, subtracted)
    uncovered = np.zeros(len(spec.barriers), dtype=bool)
    for k, barrier in enumerate(spec.barriers):
        if hasattr(barrier, "distance"):
            uncovered[k] = _beyond(needed, pair_horizons, barrier.i[0] // dim, barrier.j[0] // dim)
    return uncovered


class InfoGapCBFShield(ShieldWrapper, RecordConstructorArgs):
    """Wrap a multi-agent env in the info-gap distributed CBF (see module docstring).

    The env's action is the agents' velocities ``(N d,)`` (single integrators (5.6)). Reads of the env:
    ``barriers`` (its pairwise :class:`~safe_envs.spec.DistanceBarrier`, before reset: ``D_s`` and
    ``alpha_ij``), ``dt``, ``measurement_error_bounds`` (``"worst-case"`` only, unless ``error_bounds`` is
    given), at construction; ``safety.measurements`` (each agent's own noisy relative measurements and
    confidence, :class:`~safe_envs.spec.RelativeMeasurements`) every step; the action space.
    ``MultiRobotSwap-v0`` provides all of these.

    Args:
        env: the multi-agent env.
        allocation: ``"info-gap"`` (5.27, default), ``"equal"`` or ``"worst-case"``.
        alpha: ``alpha_ij`` (1/s); default the barriers' own (1 for ``MultiRobotSwap-v0``).
        sensing_radius: neighbour radius (m), default all agents.
        error_bounds: the known error bounds of ``"worst-case"``; default the env's ``measurement_error_bounds``.
        intervention_penalty, slack_weight, backup_action: as for :class:`~shields.CBFShield`.

    ``info["shield"]`` has :class:`~shields.CBFShield`'s keys (``feasible``: every agent's QP verified) plus
    ``renegotiations`` (share recomputations so far this episode), ``neighbour_pairs``, ``horizon`` (the
    smallest info-gap horizon ``s*`` of the step), ``pair_horizons`` (each pair's, ``(N, N)``) and, where the env
    declares its agents' error bounds (``measurement_error_bounds``), ``bounds_covered``: whether every pair's
    horizon covers errors at those bounds. With §5.4's errors and the info-gap split it is ``False`` at every step
    whose rows bind (the horizon is 0 there): the flag that those steps are not certified against the errors the
    env declares (``"worst-case"`` subtracts them and is). ``certified`` is the step's claim: feasible, the declared
    bounds covered, and every barrier non-negative at the state (``False`` where the env declares no bounds).
    """

    filter: InfoGapFilter

    def __init__(self, env: gym.Env, allocation: Allocation = "info-gap", alpha: float | None = None,
                 sensing_radius: float | None = None, error_bounds=None, intervention_penalty: float = 0.0,
                 slack_weight: float = 1e6, backup_action=None):
        RecordConstructorArgs.__init__(self, allocation=allocation, alpha=alpha, sensing_radius=sensing_radius,
                                       error_bounds=error_bounds, intervention_penalty=intervention_penalty,
                                       slack_weight=slack_weight, backup_action=backup_action)
        name = type(self).__name__
        ShieldWrapper.check_env(env, name)
        base_name = type(env.unwrapped).__name__
        static = read_contract(env, "barriers", name, required=False) or ()
        barriers = [b for b in static if hasattr(b, "distance")]
        if not barriers:
            raise TypeError(f"InfoGapCBFShield: {base_name} has no distance barriers in .barriers")
        distances = {float(b.distance) for b in barriers}
        if len(distances) != 1:
            raise ValueError(f"InfoGapCBFShield: the distance barriers disagree on D_s: {sorted(distances)}")
        dim = len(barriers[0].i)
        space = cast(gym.spaces.Box, env.action_space)
        size = int(np.prod(space.shape))
        if size % dim:
            raise ValueError(f"InfoGapCBFShield: the action ({size} entries) is not {dim}-D velocities per agent")
        if alpha is None:
            alpha = float(barriers[0].alpha) if barriers[0].alpha is not None else 1.0
        if allocation == "worst-case" and error_bounds is None:
            error_bounds = read_contract(env, "measurement_error_bounds", name, required=False)
            if error_bounds is None:
                raise TypeError("InfoGapCBFShield: allocation='worst-case' needs error_bounds")
        filter = InfoGapFilter(size // dim, dim, distances.pop(), float(read_contract(env, "dt", name)),
                               space.low, space.high, alpha=alpha, allocation=allocation,
                               sensing_radius=sensing_radius, error_bounds=error_bounds,
                               slack_weight=slack_weight, backup_action=backup_action, action_dtype=space.dtype)
        declared = read_contract(env, "measurement_error_bounds", name, required=False)
        if declared is not None:
            filter.declared_bounds = np.asarray(declared, dtype=np.float64).reshape(-1)
        # each robot a single integrator, as the filter's rows assume, unless the env declares its model
        model = read_contract(env, "model", name, required=False)
        if not isinstance(model, LinearModel):
            model = LinearModel(A=np.zeros((size, size)), B=np.eye(size), dt=float(read_contract(env, "dt", name)))
        ShieldWrapper.__init__(self, env, filter, intervention_penalty, certificate=no_certificate(
            "each robot's rows are built on its measured distances; the zero action satisfies them only where "
            "every measured distance is safe, which measurement errors make less than the whole safe set"),
            monitor=linear_monitor(model))
