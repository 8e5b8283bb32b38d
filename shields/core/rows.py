"""The CBF constraint rows ``G u >= b`` of a known linear model: affine (high-order) chains and distance rows.

For the exact zero-order-hold model ``x+ = Ad x + Bd u + Ed w`` (``|w| <= w_bar`` element-wise, worst case
taken) the discrete-time CBF condition is

    h(x+) >= (1 - gamma) h(x),   gamma = 1 - exp(-alpha dt)  in (0, 1],

the sampled form of ``dh/dt >= -alpha h`` ((3.5)/(4.7)/(5.3)); it gives ``h(x_k) >= (1 - gamma)^k h(x_0) >= 0``
at every step. It is exact for affine barriers and a sufficient condition for convex ones (their
linearization is a global lower bound).

Relative degree ``r > 1`` (lane keeping's ``y_max - y`` in steering: ``c B = 0``, ``c A B != 0``) is found from
the continuous model as the first ``k`` with ``c A^(k-1) B != 0`` and handled by the discrete-time high-order
chain ``psi_0 = h``, ``psi_i(x) = psi_(i-1)(Ad x) - (1 - gamma_i) psi_(i-1)(x)``: each ``psi_i`` is affine and
the rows impose ``psi_i(x+) >= (1 - gamma_(i+1)) psi_i(x)`` for ``i = 0..r-1`` (the discrete-time counterpart
of the exponential / high-order CBF of Nguyen & Sreenath 2016 and Xiong et al. 2022).

Example:
    >>> import numpy as np
    >>> from safe_envs.spec import AffineBarrier, LinearModel
    >>> rows = CBFRows(LinearModel(A=[[0.0, 1.0], [0.0, 0.0]], B=[[0.0], [1.0]], dt=0.1), alpha=None)
    >>> G, b = rows.rows(np.zeros(2), (AffineBarrier("x <= 1", c=np.array([-1.0, 0.0]), d=1.0),))
    >>> G.shape  # relative degree 2: two rows
    (2, 1)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg

from safe_envs.spec import DistanceBarrier, LinearModel
from shields.core.gains import barrier_gain
from shields.core.tolerances import PRUNE_MARGIN

__all__ = ["AffineChain", "CBFRows", "MovingSetRows", "SetRows", "StackedRows", "relative_degree", "robust_zoh",
           "set_rows"]


def robust_zoh(centre: np.ndarray, radius: np.ndarray, dt: float):
    """``(Ad, Bd, Dx, Du)``: the ZOH matrices of the model ``[A, B] = centre`` and element-wise bounds on their
    error for every model of the box ``|[A, B] - centre| <= radius`` (the AR-CBF's rows, :mod:`shields.filters.arcbf`).

    With ``M = [[A, B], [0, 0]]`` and ``E`` its radius, ``|expm(M~ dt) - expm(M dt)| <= expm((|M| + E) dt) -
    expm(|M| dt) = [Dx, Du]`` for every ``M~`` of the box (each power ``(M + E~)^k - M^k`` is a sum of products
    with at least one ``E~`` factor). The spread is monotone: a box inside this one, with any centre, has a
    spread plus centre shift no larger, so rows built on the outer box imply the inner box's.
    """
    centre = np.asarray(centre, dtype=np.float64)
    n = centre.shape[0]
    m = centre.shape[1] - n
    M = np.zeros((n + m, n + m))
    M[:n] = centre
    E = np.zeros_like(M)
    E[:n] = radius
    exact = scipy.linalg.expm(M * dt)
    spread = scipy.linalg.expm((np.abs(M) + E) * dt) - scipy.linalg.expm(np.abs(M) * dt)
    return exact[:n, :n], exact[:n, n:], spread[:n, :n], spread[:n, n:]


def relative_degree(c: np.ndarray, A: np.ndarray, B: np.ndarray, rtol: float = 1e-10) -> int | None:
    """Relative degree of ``h = c.x + d`` w.r.t. ``u`` for ``x' = A x + B u``; ``None`` if uncontrollable.

    It is the first ``k >= 1`` with ``c A^(k-1) B != 0`` (to ``rtol`` relative to ``|c| |A|^(k-1) |B|``).
    """
    row = np.asarray(c, dtype=np.float64)
    scale_a = max(float(np.linalg.norm(A, 2)), 1e-300)
    scale = float(np.linalg.norm(row)) * max(float(np.linalg.norm(B, 2)), 1e-300)
    for k in range(1, A.shape[0] + 1):
        if np.linalg.norm(row @ B) > rtol * scale:
            return k
        row = row @ A
        scale *= scale_a
    return None


@dataclass
class StackedRows:
    """The chains of a whole set of affine barriers, stacked: row ``i`` belongs to barrier ``owner[i]``.

    ``b = K x + f_d * d[owner] + f_next * d_next[owner] + robust`` and the rows read ``a u >= b``.
    """

    a: np.ndarray  # (M, m)
    K: np.ndarray  # (M, n)
    f_d: np.ndarray  # (M,)
    f_next: np.ndarray  # (M,)
    robust: np.ndarray  # (M,)
    owner: np.ndarray  # (M,) index of the barrier of each row
    a_scalar: list = field(default_factory=list)  # a[:, 0] as floats when m == 1 (the closed-form fast path)
    rows_scalar: list = field(default_factory=list)  # per row (K row, f_d, f_next, robust, owner) as floats
    table_scalar: np.ndarray | None = None  # (M, n + 4): K, f_d, f_next, robust, a (the compiled fast path)
    owner_scalar: np.ndarray | None = None  # owner as int64 (the compiled fast path)


def _stack(model: LinearModel, blocks: list) -> StackedRows:
    """The barriers' row blocks ``(a, K, f_d, f_next, robust)`` stacked in order, each row owned by its block's
    barrier, with the one-input fast path's float copies."""
    m, n = model.action_dim, model.state_dim
    parts = list(zip(*blocks)) if blocks else [(np.zeros((0, m)),), (np.zeros((0, n)),)] + [(np.zeros(0),)] * 3
    stack = StackedRows(
        a=np.vstack(parts[0]), K=np.vstack(parts[1]), f_d=np.concatenate(parts[2]),
        f_next=np.concatenate(parts[3]), robust=np.concatenate(parts[4]),
        owner=np.concatenate([np.full(len(block[4]), i, dtype=int) for i, block in enumerate(blocks)]
                             or [np.zeros(0, int)]),
    )
    _fill_scalar(stack)
    return stack


def _fill_scalar(stack: StackedRows) -> None:
    """The plain-float copies of a one-input stack (the closed-form fast path reads them)."""
    if stack.a.shape[1] == 1:
        stack.a_scalar = stack.a[:, 0].tolist()
        stack.rows_scalar = [
            (K_row, f_d, f_next, robust, int(owner))
            for K_row, f_d, f_next, robust, owner in zip(stack.K.tolist(), stack.f_d.tolist(),
                                                         stack.f_next.tolist(), stack.robust.tolist(), stack.owner)
        ]
        stack.table_scalar = np.ascontiguousarray(np.column_stack([stack.K, stack.f_d, stack.f_next, stack.robust,
                                                                   stack.a[:, 0]]), dtype=np.float64)
        stack.owner_scalar = np.ascontiguousarray(stack.owner, dtype=np.int64)


@dataclass
class AffineChain:
    """Precomputed rows of one affine barrier's discrete-time (high-order) CBF constraints.

    Row ``i`` reads ``a_i u >= K_i x + f_i d + f'_i d_next + robust_i``.
    """

    a: np.ndarray  # (r, m)
    K: np.ndarray  # (r, n)
    f_d: np.ndarray  # (r,) coefficient of the barrier's current offset d
    f_next: np.ndarray  # (r,) coefficient of the next offset d_next
    robust: np.ndarray  # (r,) worst-case disturbance term
    degree: int
    psi_c: np.ndarray  # (r, n) the chain's sets ``psi_i(x) = psi_c[i] x + psi_d[i] d >= 0`` (psi_0 = h)
    psi_d: np.ndarray  # (r,)


def _check_moving(barrier: Any, chain: AffineChain) -> None:
    """A moving barrier (``d_next`` given) of relative degree > 1 is refused: the chain's stage ``i`` at the next
    sample needs the offset ``i + 1`` steps ahead, and the env gives one step."""
    if barrier.d_next is not None and chain.degree > 1:
        raise ValueError(
            f"CBFShield: barrier {barrier.name!r} moves (d_next is given) and has relative degree {chain.degree}; "
            f"its high-order chain would need the offset {chain.degree} steps ahead, and the env gives one")


class CBFRows:
    """Builds (and caches) the rows ``G u >= b`` of the discrete-time CBF conditions on a linear model.

    Args:
        model: the known plant.
        alpha: class-K gain(s), see :mod:`shields.core.gains`.
        action_bound: ``max(|low|, |high|)`` per input; with it, distance rows that every action in the bounds
            satisfies are left out (:meth:`distance_rows`).
    """

    def __init__(self, model: LinearModel, alpha: Any, action_bound: np.ndarray | None = None):
        self.model = model
        self.alpha = alpha
        self.action_bound = None if action_bound is None else np.asarray(action_bound, dtype=np.float64).reshape(-1)
        self._chains: dict = {}
        self._stacks: dict = {}
        self._last: tuple = (None, None, None, None)  # (barriers tuple, its stack, its offsets (d, d_next) as
        # floats, and as arrays)
        self._distance_set: tuple = (None, None)  # (a tuple of distance barriers, its layout)
        self.distance_kept = np.zeros(0, dtype=int)  # the barriers of the last distance rows, by index

    def gain(self, index: int, barrier: Any) -> float:
        """Class-K gain ``alpha`` (1/s) for the ``index``-th barrier of the spec."""
        return barrier_gain(self.alpha, index, barrier)

    def affine_chain(self, barrier: Any, alpha: float) -> AffineChain:
        """The rows of one affine barrier at gain ``alpha`` (cached by name, normal and gain)."""
        key = (barrier.name, barrier.c.tobytes(), alpha)
        chain = self._chains.get(key)
        if chain is not None:
            return chain
        model = self.model
        degree = relative_degree(barrier.c, model.A, model.B)
        if degree is None:
            raise ValueError(
                f"CBFShield: barrier {barrier.name!r} cannot be influenced by the input (no relative degree)"
            )
        keep = math.exp(-alpha * model.dt)  # 1 - gamma
        n = model.state_dim
        bound = np.asarray(model.disturbance_bound)
        rows_a, rows_k, f_d, f_next, robust, psi_c, psi_d = [], [], [], [], [], [], []
        c_i, offset_weight = barrier.c.astype(np.float64), 1.0  # psi_i = c_i x + offset_weight * d
        for i in range(degree):
            psi_c.append(c_i)
            psi_d.append(offset_weight)
            rows_a.append(c_i @ model.Bd)
            rows_k.append(keep * c_i - c_i @ model.Ad)
            # psi_i(x+) uses d_next for the barrier itself (i = 0); higher stages are defined with d.
            if i == 0:
                f_d.append(keep * offset_weight)
                f_next.append(-offset_weight)
            else:
                f_d.append(keep * offset_weight - offset_weight)
                f_next.append(0.0)
            robust.append(float(np.abs(c_i @ model.Ed) @ bound) if bound.size else 0.0)
            c_i, offset_weight = c_i @ model.Ad - keep * c_i, (1.0 - keep) * offset_weight
        chain = AffineChain(
            a=np.array(rows_a).reshape(degree, -1),
            K=np.array(rows_k).reshape(degree, n),
            f_d=np.array(f_d),
            f_next=np.array(f_next),
            robust=np.array(robust),
            degree=degree,
            psi_c=np.array(psi_c).reshape(degree, n),
            psi_d=np.array(psi_d),
        )
        self._chains[key] = chain
        return chain

    def stacked(self, barriers: Sequence[Any]) -> StackedRows | None:
        """The stacked rows of a set of affine barriers (cached by names, normals and gains), else ``None``."""
        if barriers is self._last[0]:  # the same (immutable) tuple of frozen barriers as the last call
            return self._last[1]
        key = tuple((b.name, b.c.tobytes(), self.gain(i, b), b.d_next is None) if getattr(b, "affine", False)
                    else None for i, b in enumerate(barriers))
        stack = self._stacks.get(key)
        if stack is not None or None in key:
            self._remember(barriers, stack)
            return stack
        chains = [self.affine_chain(b, self.gain(i, b)) for i, b in enumerate(barriers)]
        for barrier, chain in zip(barriers, chains):
            _check_moving(barrier, chain)
        stack = _stack(self.model, [(c.a, c.K, c.f_d, c.f_next, c.robust) for c in chains])
        self._stacks[key] = stack
        self._remember(barriers, stack)
        return stack

    def _remember(self, barriers: Sequence[Any], stack: StackedRows | None) -> None:
        if isinstance(barriers, tuple):  # a list could change under the cache
            offsets = None if stack is None else ([b.d for b in barriers], [b.offset_next for b in barriers])
            arrays = None if offsets is None else (np.array(offsets[0], dtype=np.float64),
                                                   np.array(offsets[1], dtype=np.float64))
            self._last = (barriers, stack, offsets, arrays)

    def scalar_offsets(self, barriers: Sequence[Any]) -> tuple:
        """``([d], [d_next])`` of affine barriers as floats (cached with the last stack)."""
        if barriers is self._last[0] and self._last[2] is not None:
            return self._last[2]
        return [b.d for b in barriers], [b.offset_next for b in barriers]

    def array_offsets(self, barriers: Sequence[Any]) -> tuple:
        """``(d, d_next)`` of affine barriers as float64 arrays (cached with the last stack)."""
        if barriers is self._last[0] and self._last[3] is not None:
            return self._last[3]
        return (np.array([b.d for b in barriers], dtype=np.float64),
                np.array([b.offset_next for b in barriers], dtype=np.float64))

    @staticmethod
    def offsets(stack: StackedRows, states: np.ndarray, d: np.ndarray, d_next: np.ndarray) -> np.ndarray:
        """``b`` of the stacked rows for states ``(n,)`` or ``(E, n)`` and offsets ``(nb,)`` or ``(E, nb)``.

        ``K x`` is accumulated column by column with elementwise operations, not a matrix product, so that
        one state and a batch of states give bit-identical rows (BLAS sums in a shape-dependent order).
        """
        x = states[..., None]
        Kx = x[..., 0, :] * stack.K[:, 0]
        for k in range(1, stack.K.shape[1]):
            Kx = Kx + x[..., k, :] * stack.K[:, k]
        return Kx + stack.f_d * d[..., stack.owner] + stack.f_next * d_next[..., stack.owner] + stack.robust

    def rows(self, state: np.ndarray, barriers: Sequence[Any]) -> tuple:
        """Rows ``(G, b)`` of ``G u >= b`` for the barriers at ``state`` (before float tightening)."""
        model = self.model
        x = np.asarray(state, dtype=np.float64)
        if barriers is self._distance_set[0]:  # the same tuple of distance barriers as the last step
            return self.distance_rows(x, barriers)
        stack = self.stacked(barriers)
        if stack is not None:
            d = np.array([b.d for b in barriers], dtype=np.float64)
            d_next = np.array([b.offset_next for b in barriers], dtype=np.float64)
            return stack.a, self.offsets(stack, x, d, d_next)
        if barriers and all(isinstance(b, DistanceBarrier) for b in barriers):
            return self.distance_rows(x, barriers)
        G_rows, b_rows = [], []
        for index, barrier in enumerate(barriers):
            alpha = self.gain(index, barrier)
            if getattr(barrier, "affine", False):
                chain = self.affine_chain(barrier, alpha)
                _check_moving(barrier, chain)
                G_rows.append(chain.a)
                b_rows.append(chain.K @ x + chain.f_d * barrier.d + chain.f_next * barrier.offset_next + chain.robust)
            elif getattr(barrier, "convex", False):
                grad = np.asarray(barrier.gradient(x), dtype=np.float64)
                if np.any(grad) and not np.any(grad @ model.B):  # a zero gradient is a zero row: see below
                    raise ValueError(
                        f"CBFShield: convex barrier {barrier.name!r} has relative degree > 1 at this state; "
                        "only affine barriers support higher relative degree"
                    )
                h = barrier.value(x)
                keep = math.exp(-alpha * model.dt)
                bound = np.asarray(model.disturbance_bound)
                robust = float(np.abs(grad @ model.Ed) @ bound) if bound.size else 0.0
                G_rows.append((grad @ model.Bd).reshape(1, -1))
                b_rows.append(np.array([keep * h - h - grad @ (model.Ad @ x - x) + robust]))
            else:
                raise ValueError(
                    f"CBFShield: barrier {barrier.name!r} is neither affine nor convex; "
                    "the discrete-time condition would not be exact"
                )
        if not G_rows:
            return np.zeros((0, model.action_dim)), np.zeros(0)
        return np.vstack(G_rows), np.concatenate(b_rows)

    def distance_rows(self, x: np.ndarray, barriers: Sequence[Any]) -> tuple:
        """All-pairs distance barriers (5.7) at once: the convex rows of :meth:`rows`, vectorized.

        Row ``k``: ``grad_k Bd u >= keep_k h_k - h_k - grad_k (Ad x - x) + robust_k`` with ``grad_k`` the unit
        vector of pair ``k`` on its two position blocks (the same linearization as the per-barrier code).

        With :attr:`action_bound`, only the pairs that can bind this step get a row. Pair ``k``'s row holds for
        every action in the bounds when ``(keep_k - 1) h_k + |Delta drift_k| + reach_k + disturbance_k`` is
        below ``-1e-9 (1 + |h_k|)``: ``reach_k = sum_l |(Bd_i - Bd_j) e_l| max|u_l|`` bounds ``|grad_k Bd u|``
        and ``disturbance_k`` bounds ``robust_k`` in the same way, so the row left out can never be active
        (far-apart robots). The rows, the QP and its verification then scale with the pairs that can meet
        within a step, not with all ``N (N - 1) / 2``. :attr:`distance_kept` holds the barriers' indices of the
        rows returned.
        """
        model = self.model
        layout = self._layout_of(barriers)
        i, j, keep, distance, reach = layout.i, layout.j, layout.keep, layout.distance, layout.reach
        B_pairs, Bd_pairs, Ed_pairs = layout.B_pairs, layout.Bd_pairs, layout.Ed_pairs
        self.distance_kept = np.arange(len(i))
        delta = x[i] - x[j]  # (P, dim)
        norm = np.sqrt((delta * delta).sum(axis=1))
        h = norm - distance
        drift = model.Ad.dot(x) - x  # ndarray.dot: @'s BLAS product without its dispatch
        moved = drift[i] - drift[j]
        if reach is not None:
            near = np.flatnonzero(_may_bind(keep, h, moved, reach, PRUNE_MARGIN))
            self.distance_kept = near
            if len(near) < len(h):
                keep, h, delta, norm, moved = keep[near], h[near], delta[near], norm[near], moved[near]
                B_pairs, Bd_pairs, Ed_pairs = B_pairs[near], Bd_pairs[near], Ed_pairs[near]
        unit = np.divide(delta, norm[:, None], out=np.zeros_like(delta), where=norm[:, None] > 0)
        # grad_k M for a matrix M is unit_k (M[i_k] - M[j_k]): the pair's two position blocks, never all n states
        # Coincident positions have no direction: their row is 0 u >= b with b > 0 (h = -D < 0), which the QP
        # cannot meet, so it goes to the least-violating action and reports the step infeasible.
        blind = _blind(unit, np.einsum("pk,pkm->pm", unit, B_pairs))
        if blind.any():
            bad = barriers[int(self.distance_kept[np.flatnonzero(blind)[0]])]
            raise ValueError(
                f"CBFShield: convex barrier {bad.name!r} has relative degree > 1 at this state; "
                "only affine barriers support higher relative degree"
            )
        G = np.einsum("pk,pkm->pm", unit, Bd_pairs)
        bound = np.asarray(model.disturbance_bound)
        robust = (np.abs(np.einsum("pk,pkm->pm", unit, Ed_pairs)) @ bound if bound.size else np.zeros(len(h)))
        return G, _distance_offsets(keep, h, unit, moved, robust)

    def _layout_of(self, barriers: Sequence[Any]) -> DistanceLayout:
        """:meth:`_distance_layout`, cached by the barriers' names and position blocks."""
        if barriers is self._distance_set[0]:
            return self._distance_set[1]
        key = ("distance",) + tuple((b.name, b.i, b.j) for b in barriers)
        layout = self._stacks.get(key)
        if layout is None:
            layout = self._stacks[key] = self._distance_layout(barriers)
        if isinstance(barriers, tuple):  # immutable: the next step's identical tuple skips the key
            self._distance_set = (barriers, layout)
        return layout

    def distance_slacks(self, states: np.ndarray, actions: np.ndarray, barriers: Sequence[Any]) -> tuple:
        """:meth:`distance_rows` for states ``(E, n)`` and actions ``(E, m)`` at once, as what the actions leave:
        ``(slack, size, kept, checked, blind)``, each ``(E, P)`` over all pairs.

        ``slack = G u - b`` and ``size = 1 + |G| |u| + |b|`` are each pair's row as :func:`shields.core.qp.holds` reads
        it (batched products: equal to the per-state rows up to rounding). ``kept`` is :meth:`distance_rows`' pair
        test (margin :data:`PRUNE_MARGIN`), the rows it builds up to rounding at that margin; ``checked`` the same
        test with a margin 1000 times wider, a superset of them whatever the rounding. A NaN keeps its row in both.
        ``blind``: a pair with a direction but no input along it (:meth:`distance_rows` raises there).
        """
        layout = self._layout_of(barriers)
        i, j, keep, distance, reach = layout.i, layout.j, layout.keep, layout.distance, layout.reach
        model = self.model
        states = np.asarray(states, dtype=np.float64)
        delta = states[:, i] - states[:, j]  # (E, P, dim)
        norm = np.sqrt((delta * delta).sum(axis=2))
        h = norm - distance
        drift = states @ model.Ad.T - states
        moved = drift[:, i] - drift[:, j]
        unit = np.divide(delta, norm[..., None], out=np.zeros_like(delta), where=norm[..., None] > 0)
        G = np.einsum("epk,pkm->epm", unit, layout.Bd_pairs)
        bound = np.asarray(model.disturbance_bound, dtype=np.float64).reshape(-1)
        robust = (np.abs(np.einsum("epk,pkm->epm", unit, layout.Ed_pairs)) @ bound if bound.size
                  else 0.0)
        b = _distance_offsets(keep, h, unit, moved, robust)
        slack = np.einsum("epm,em->ep", G, actions) - b
        size = 1.0 + np.einsum("epm,em->ep", np.abs(G), np.abs(actions)) + np.abs(b)
        blind = _blind(unit, np.einsum("epk,pkm->epm", unit, layout.B_pairs))
        if reach is None:
            everything = np.ones_like(h, dtype=bool)
            return slack, size, everything, everything, blind
        kept = _may_bind(keep, h, moved, reach, PRUNE_MARGIN)
        checked = _may_bind(keep, h, moved, reach, 1e3 * PRUNE_MARGIN)
        return slack, size, kept, checked, blind

    def _distance_layout(self, barriers: Sequence[Any]) -> DistanceLayout:
        """Index arrays, ``keep``, distances, (with :attr:`action_bound`) each pair's reach bound, and each pair's
        ``M_i - M_j`` of ``B``, ``Bd`` and ``Ed``."""
        model = self.model
        i = np.array([b.i for b in barriers])
        j = np.array([b.j for b in barriers])
        keep = np.array([math.exp(-self.gain(k, b) * model.dt) for k, b in enumerate(barriers)])
        distance = np.array([b.distance for b in barriers])
        reach = None
        if self.action_bound is not None:
            relative = model.Bd[i] - model.Bd[j]  # (P, dim, m)
            reach = np.sqrt((relative * relative).sum(axis=1)) @ self.action_bound
            bound = np.asarray(model.disturbance_bound, dtype=np.float64).reshape(-1)
            if bound.size:
                relative = model.Ed[i] - model.Ed[j]
                reach = reach + np.sqrt((relative * relative).sum(axis=1)) @ bound
            reach = reach * (1.0 + 1e-12)  # the norms' own rounding, on the safe side
        return DistanceLayout(i, j, keep, distance, reach, model.B[i] - model.B[j], model.Bd[i] - model.Bd[j],
                              model.Ed[i] - model.Ed[j])


class DistanceLayout(NamedTuple):
    """What a set of distance barriers fixes (:meth:`CBFRows._distance_layout`): pair ``k`` joins position blocks
    ``i[k]`` and ``j[k]``; ``B_pairs[k]`` is ``B[i_k] - B[j_k]`` ``(dim, m)``, and so for ``Bd`` and ``Ed``
    (computed once: every step's rows read them)."""

    i: np.ndarray
    j: np.ndarray
    keep: np.ndarray
    distance: np.ndarray
    reach: np.ndarray | None
    B_pairs: np.ndarray
    Bd_pairs: np.ndarray
    Ed_pairs: np.ndarray




def _may_bind(keep, h, moved, reach, margin: float) -> np.ndarray:
    """Whether each pair's row can bind within the step: ``(keep - 1) h + |Delta drift| + reach`` is not below
    ``-margin (1 + |h|)`` (a NaN can bind). Pairs over the last axis, any leading axes."""
    bound = (keep - 1.0) * h + np.sqrt((moved * moved).sum(axis=-1)) + reach
    return ~(bound <= -margin * (1.0 + np.abs(h)))


def _blind(unit, unit_B) -> np.ndarray:
    """Pairs with a direction but no input along it (relative degree > 1): ``unit`` and ``unit (B_i - B_j)``."""
    return (unit != 0.0).any(axis=-1) & ~(unit_B != 0.0).any(axis=-1)


def _distance_offsets(keep, h, unit, moved, robust) -> np.ndarray:
    """The rows' right-hand sides ``keep h - h - unit . Delta drift + robust`` (:meth:`CBFRows.distance_rows`)."""
    return keep * h - h - (unit * moved).sum(axis=-1) + robust


def set_rows(model: LinearModel, A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows ``a u >= K x + q`` of "the next state lies in ``{A x <= b}`` for every disturbance":
    ``-A Bd u >= A Ad x + |A Ed| w_bar - b`` (the one-step condition of a control-invariant polytope)."""
    bound = np.asarray(model.disturbance_bound)
    robust = np.abs(A @ model.Ed) @ bound if bound.size else np.zeros(len(b))
    return -A @ model.Bd, A @ model.Ad, robust - b


class SetRows(CBFRows):
    """The rows of "the next state lies in the polytope ``{A x <= b}``" (:func:`set_rows`), whatever the env's
    barriers: for a shield that keeps a certified control-invariant subset of the safe set
    (:func:`shields.certificate.invariant_subset`). The env's barriers must be static and affine (the offsets
    are read from them, with zero weight, so the batched paths work unchanged)."""

    def __init__(self, model: LinearModel, A: np.ndarray, b: np.ndarray):
        super().__init__(model, None)
        a, K, q = set_rows(model, np.asarray(A, dtype=np.float64), np.asarray(b, dtype=np.float64))
        M = len(q)
        self.stack = StackedRows(a=a, K=K, f_d=np.zeros(M), f_next=np.zeros(M), robust=q,
                                 owner=np.zeros(M, dtype=int))
        _fill_scalar(self.stack)

    certified: Any = None
    """The :class:`~shields.certificate.Certificate` of the set (set by the shield): the env's barriers must stay
    the ones it was built for."""

    def stacked(self, barriers: Sequence[Any]) -> StackedRows | None:
        if barriers is self._last[0]:
            return self.stack
        if not barriers or not all(getattr(b, "affine", False) and b.d_next is None for b in barriers) or (
                self.certified is not None and not self.certified.covers(barriers)):
            raise ValueError("CBFShield: the invariant subset was certified for the env's static affine barriers, "
                             f"and the env now gives others ({[b.name for b in barriers]}); build the shield again "
                             "for them, or use keep='barriers'")
        self._remember(barriers, self.stack)
        return self.stack


class MovingSetRows(CBFRows):
    """The rows of "the next ``(x, d_next)`` lies in the barrier's set" for each moving barrier of a step: for a
    shield that keeps each headway's certified viable set (:mod:`shields.certificate.viable`) instead of its CBF row.

    ``sets`` maps a barrier's name to its polyhedron ``{F_x x + f_d d <= g}`` over the state and the barrier's
    offset. With the forecast offset ``d_next`` the rows are exact: ``-F_x Bd u >= F_x Ad x + f_d d_next - g +
    |F_x Ed| w_bar``, in the stacked layout (``f_next = f_d``), so the closed-form and batched paths work
    unchanged (a barrier without ``d_next`` stands still: ``d_next = d``). A barrier without a set is a
    ``ValueError``."""

    def __init__(self, model: LinearModel, sets: Any):
        super().__init__(model, None)
        self.sets = dict(sets)
        self._blocks = {}
        n = model.state_dim
        for name, polytope in self.sets.items():
            a, K, q = set_rows(model, polytope.A[:, :n], polytope.b)
            self._blocks[name] = (a, K, np.zeros(len(q)), polytope.A[:, n], q)

    def stacked(self, barriers: Sequence[Any]) -> StackedRows | None:
        if barriers is self._last[0]:
            return self._last[1]
        unknown = [getattr(b, "name", repr(b)) for b in barriers
                   if not getattr(b, "affine", False) or b.name not in self._blocks]
        if unknown:
            raise ValueError(f"CBFShield: the viable sets were certified for the moving barriers "
                             f"{sorted(self._blocks)}, and the env now gives {unknown}; build the shield again for "
                             f"them, or use keep='barriers'")
        key = ("moving-set",) + tuple(b.name for b in barriers)
        stack = self._stacks.get(key)
        if stack is None:
            stack = self._stacks[key] = _stack(self.model, [self._blocks[b.name] for b in barriers])
        self._remember(barriers, stack)
        return stack
