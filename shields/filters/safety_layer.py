"""The safety layer of Dalal et al. (2018), "Safe exploration in continuous action spaces": a shield that needs no
model and certifies nothing.

It learns, for every barrier ``h_i`` of the env (``h_i >= 0`` safe), a linear model of the barrier's next value
in the action,

    h_i(x') ~ h_i(x) + d_i(x) + g_i(x)^T u,

with ``d`` and ``g`` one small torch network of the state (Dalal et al.'s form has no drift ``d``:
``drift=False``). The data come from transitions of a random exploration (:meth:`SafetyLayerShield.pretrain`)
or a buffer of the user's (:meth:`SafetyLayerShield.fit`), fitted by least squares on ``h(x') - h(x)``. Each
step it then solves

    u* = argmin ||u - u_nom||^2   s.t.   h_i(x) + d_i(x) + g_i(x)^T u >= (1 - alpha) h_i(x) + margin,
                                          low <= u <= high

which is Dalal et al.'s closed form when one row is active (a half-space projection) and the projection QP
when several are (:class:`~shields.core.qp.ProjectionQP`: closed form, else DAQP). ``alpha = 1`` asks only for
``h(x') >= 0``, Dalal et al.'s constraint; a smaller ``alpha`` also slows the approach to the boundary, as a
discrete-time CBF does.

What it guarantees: nothing. The rows are a regression's, fitted on the states the exploration visited. They
look one step ahead, so a barrier the action reaches only through the state's derivatives (relative degree 2,
such as a position under a force) is not kept by them. Every report says ``certified=False``, and ``feasible``
means only that the learned rows hold at the executed action. It is the field's model-free baseline for
comparison with the CBF shields, whose rows come from a known model (``docs/baselines.md`` gives the counts).

Example:
    >>> import gymnasium as gym, safe_envs
    >>> env = SafetyLayerShield(gym.make("LinearExploration-v0"))
    >>> fit = env.pretrain(steps=500, seed=0, epochs=10)
    >>> obs, info = env.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = env.step(env.action_space.high)
    >>> info["shield"]["certified"]
    False
"""

from __future__ import annotations

import math
import time
from typing import Any, cast

import gymnasium as gym
import numpy as np

from safe_envs.spec import SafetySpec
from shields.base import FilterInputCheck, ShieldReport, ShieldWrapper, float_margin, make_report, verified_action
from shields.core.errors import ShieldError
from shields.core.qp import ProjectionQP
from shields.core.types import Solver

__all__ = ["NotFittedError", "SafetyLayerFilter", "SafetyLayerShield"]


class NotFittedError(ShieldError, RuntimeError):
    """The safety layer was asked to correct an action before its rows were fitted (``pretrain`` or ``fit``)."""


def _checked(name: str, value: Any, low: float, high: float = math.inf, open_low: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value > high \
            or (value <= low if open_low else value < low):
        bound = f"in ({low}, {high}]" if open_low else f">= {low}"
        raise ValueError(f"SafetyLayerShield: {name} must be a finite number {bound}, got {value!r}")
    return float(value)


class SafetyLayerFilter:
    """The learned rows and their projection (module docstring); works without an env.

    Args:
        low, high: the action bounds.
        alpha: the rows ask ``h(x') >= (1 - alpha) h(x)``, ``alpha`` in ``(0, 1]``.
        hidden: the widths of the network's hidden layers (tanh).
        drift: learn the drift ``d_i(x)`` too (``False``: Dalal et al.'s ``h(x') ~ h(x) + g(x)^T u``).
        margin: the rows ask ``h(x') >= (1 - alpha) h(x) + margin``; ``"fit"``: the fit's RMS error of ``h(x')``
            on its own data (0: Dalal et al.'s rows).
        solver, dtype: as for :class:`~shields.CBFFilter`.
        seed: the network's initialization and the fit's minibatches.
    """

    learns = False

    def __init__(self, low, high, alpha: float = 1.0, hidden: tuple = (64, 64), drift: bool = True,
                 margin: float | str = "fit", solver: Solver = "auto", dtype: Any = np.float32, seed: int = 0):
        self.alpha = _checked("alpha", alpha, 0.0, 1.0, open_low=True)
        self.margin = margin if margin == "fit" else _checked("margin", margin, 0.0)
        if not hidden or not all(isinstance(w, int) and not isinstance(w, bool) and w > 0 for w in hidden):
            raise ValueError(f"SafetyLayerShield: hidden must be positive layer widths, got {hidden!r}")
        self.hidden = tuple(hidden)
        self.drift = bool(drift)
        self.qp = ProjectionQP(low, high, solver=solver)
        self.dtype = np.dtype(dtype)
        self.seed = int(seed)
        self.action_check = FilterInputCheck("SafetyLayerFilter", low, high)
        self._margin = float_margin(self.dtype, self.qp.low, self.qp.high)
        self.network: Any = None  # torch.nn.Sequential once fitted
        self.barrier_count = 0
        self.barrier_names: tuple = ()
        self.fit_error = math.nan  # the fit's root-mean-square error of h(x'), on its own data

    @property
    def fitted(self) -> bool:
        return self.network is not None

    def fit(self, states, actions, h, h_next, names=None, epochs: int = 60, batch_size: int = 256,
            lr: float = 1e-3) -> float:
        """Fit the rows on transitions ``(x, u) -> x'`` given as ``states (N, n)``, ``actions (N, m)`` and the barrier
        values ``h (N, nb)`` at ``x`` and ``h_next (N, nb)`` at ``x'``; the root-mean-square error of the fitted
        ``h(x')`` on them (also :attr:`fit_error`).

        ``names`` names the ``nb`` barriers (default ``"0"``, ``"1"``, ...): the env's barriers are matched by name at
        each step, so a barrier that is absent at some steps (a vehicle out of sight) is NaN in ``h`` or ``h_next``
        there and is left out of that transition's fit."""
        import torch

        arrays = [np.asarray(a, dtype=np.float64) for a in (states, actions, h, h_next)]
        states, actions, h, h_next = [a.reshape(len(a), -1) if a.ndim else a for a in arrays]
        count = len(states)
        if count < 2 or any(len(a) != count for a in (actions, h, h_next)) or h.shape != h_next.shape:
            raise ValueError(f"SafetyLayerShield.fit: need N >= 2 transitions with one row each in states, actions, "
                             f"h and h_next (h and h_next of one shape), got {[a.shape for a in arrays]}")
        if actions.shape[1] != len(self.qp.low):
            raise ValueError(f"SafetyLayerShield.fit: actions have {actions.shape[1]} components, the bounds "
                             f"{len(self.qp.low)}")
        if not (np.isfinite(states).all() and np.isfinite(actions).all()):
            raise ValueError("SafetyLayerShield.fit: the states or actions hold NaN or inf")
        if np.isinf(h).any() or np.isinf(h_next).any():
            raise ValueError("SafetyLayerShield.fit: h or h_next holds inf (NaN marks an absent barrier)")
        names = tuple(str(i) for i in range(h.shape[1])) if names is None else tuple(names)
        valid = np.isfinite(h) & np.isfinite(h_next)
        if len(names) != h.shape[1] or len(set(names)) != len(names) or not valid.any(axis=0).all():
            raise ValueError(f"SafetyLayerShield.fit: need one distinct name per barrier column ({h.shape[1]}, got "
                             f"{len(names)}) and, for each, a transition where it is present before and after")
        generator = torch.Generator().manual_seed(self.seed)
        torch.manual_seed(self.seed)
        self.barrier_names, inputs = names, states.shape[1]
        self._column = {name: i for i, name in enumerate(names)}  # each step's barriers, by name, to their rows
        self.barrier_count = len(names)
        self._mean, self._scale = states.mean(axis=0), states.std(axis=0) + 1e-8
        outputs = self.barrier_count * (len(self.qp.low) + int(self.drift))
        layers: list = []
        for width in self.hidden:
            layers += [torch.nn.Linear(inputs, width), torch.nn.Tanh()]
            inputs = width
        network = torch.nn.Sequential(*layers, torch.nn.Linear(inputs, outputs)).double()
        optimizer = torch.optim.Adam(network.parameters(), lr=lr)
        x = torch.as_tensor((states - self._mean) / self._scale)
        u = torch.as_tensor(actions)
        change = torch.as_tensor(np.where(valid, h_next - h, 0.0))
        weight = torch.as_tensor(valid.astype(np.float64))

        def mean_square(index) -> Any:
            error = (self._predicted_change(network, x[index], u[index]) - change[index]) * weight[index]
            return error.pow(2).sum() / weight[index].sum().clamp(min=1.0)

        for _ in range(int(epochs)):
            for index in torch.randperm(count, generator=generator).split(int(batch_size)):
                loss = mean_square(index)
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
        with torch.no_grad():
            self.fit_error = float(mean_square(torch.arange(count)).sqrt())
        self.network = network
        return self.fit_error

    def _predicted_change(self, network, x, u):
        """``d(x) + g(x)^T u`` per barrier, ``(N, nb)``, from the network's output."""
        d, g = self._split(network(x))
        return d + (g * u.unsqueeze(1)).sum(-1)

    def _split(self, out):
        """The network's output as ``(d (N, nb), g (N, nb, m))``; ``d`` zeros without drift."""
        m = len(self.qp.low)
        out = out.reshape(len(out), self.barrier_count, m + int(self.drift))
        g = out[..., :m]
        return (out[..., m] if self.drift else g[..., 0] * 0.0), g

    def rows(self, state, h, names=None) -> tuple[np.ndarray, np.ndarray]:
        """``(G, b)`` of the learned rows ``G u >= b`` at ``state`` for the barriers ``names`` (default: every fitted
        one, in order) with values ``h``; a barrier the fit never saw is a ``ValueError`` naming it."""
        import torch

        if not self.fitted:
            raise NotFittedError("SafetyLayerShield: its rows are not fitted yet; call pretrain(steps, seed) or "
                                 "fit(states, actions, h, h_next) first")
        h = np.asarray(h, dtype=np.float64).reshape(-1)
        names = self.barrier_names if names is None else tuple(names)
        columns = [self._column.get(name, -1) for name in names]
        if len(h) != len(names) or -1 in columns:
            raise ValueError(f"SafetyLayerShield: the step's barriers {list(names)} (values {h.tolist()}) are not "
                             f"those it was fitted on, {list(self.barrier_names)}")
        x = torch.as_tensor(((np.asarray(state, dtype=np.float64) - self._mean) / self._scale).reshape(1, -1))
        with torch.no_grad():
            d, g = self._split(self.network(x))
        margin = self.fit_error if self.margin == "fit" else self.margin
        return g[0].numpy()[columns], -self.alpha * h - d[0].numpy()[columns] + margin

    def certify(self, state, action, spec: SafetySpec) -> tuple[np.ndarray, ShieldReport]:
        return self.certify_checked(state, self.action_check(action), spec)

    def certify_checked(self, state, action: np.ndarray, spec: SafetySpec) -> tuple[np.ndarray, ShieldReport]:
        start = time.perf_counter()
        u_nominal = action.astype(self.dtype).astype(np.float64)
        G, b = self.rows(state, spec.values(np.asarray(state, dtype=np.float64)),
                         tuple(barrier.name for barrier in spec.barriers))
        u, feasible, solver = verified_action(self.qp, u_nominal, G, b, self._margin, self.dtype)
        u = u.astype(np.float64)
        residual = float((G @ u - b).min()) if len(b) else math.inf
        report = make_report(u_nominal, u, feasible, start, solver, residual)
        report["certified"] = False  # a regression's rows: no guarantee (module docstring)
        return u, report

    def reset(self) -> None:
        """Nothing depends on the episode."""

    def observe(self, state, action, next_spec) -> None:
        """Not a learning filter: the rows are fitted before use."""


class SafetyLayerShield(ShieldWrapper):
    """Dalal et al.'s safety layer as a shield (module docstring); ``info["shield"]["certified"]`` is always ``False``.

    Args:
        env: the env (with ``.safety``, the barriers; no model is read).
        alpha, hidden, drift, margin, solver, seed: as for :class:`SafetyLayerFilter`.
        intervention_penalty: ``k`` of ``reward - k ||u_safe - u_nom||^2``.
        pretrain_steps: fit at construction on this many steps of random exploration (``None``: call
            :meth:`pretrain` or :meth:`fit` before the first step; stepping sooner is a :class:`NotFittedError`).

    Raises:
        TypeError: as :class:`~shields.ShieldWrapper` (no ``.safety``, no Box actions), or an action wrapper below it.
    """

    def __init__(self, env: gym.Env, alpha: float = 1.0, hidden: tuple = (64, 64), drift: bool = True,
                 margin: float | str = "fit", solver: Solver = "auto", seed: int = 0, intervention_penalty: float = 0.0,
                 pretrain_steps: int | None = None):
        transform = ShieldWrapper.check_env(env, "SafetyLayerShield")
        if not transform.identity:
            raise TypeError("SafetyLayerShield: an action wrapper lies below it; put the shield below the action "
                            "wrappers (it learns in the env's own action units)")
        space = cast(gym.spaces.Box, env.action_space)  # a Box: check_env refuses any other
        layer = SafetyLayerFilter(space.low, space.high, alpha, hidden, drift, margin, solver, space.dtype, seed)
        super().__init__(env, layer, intervention_penalty, monitor=None)
        self.layer = layer
        if pretrain_steps is not None:
            self.pretrain(pretrain_steps, seed)

    def pretrain(self, steps: int = 5_000, seed: int = 0, epochs: int = 60) -> float:
        """Fit the rows on ``steps`` transitions of uniformly random actions from the env's resets (seeded from
        ``seed``, episodes restarted where they end), stepped below the shield; the fit's RMS error. Barriers are
        learned by name, each from the transitions where it is present (the env's set may change, as vehicles come
        into sight). The env is left mid-episode: reset it before use."""
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 2:
            raise ValueError(f"SafetyLayerShield.pretrain: steps must be an int >= 2, got {steps!r}")
        space = self.env.action_space
        space.seed(seed)
        states, actions, before, after = [], [], [], []
        self.env.reset(seed=seed)
        for _ in range(steps):
            spec = self.safety_spec
            states.append(spec.state)
            before.append(_by_name(spec))
            action = space.sample()
            actions.append(np.asarray(action, dtype=np.float64).reshape(-1))
            _, _, terminated, truncated, _ = self.env.step(action)
            after.append(_by_name(self.safety_spec))
            if terminated or truncated:
                self.env.reset()
        names = tuple(dict.fromkeys(name for values in before + after for name in values))
        h, h_next = ([[values.get(name, math.nan) for name in names] for values in side] for side in (before, after))
        return self.fit(states, actions, h, h_next, names=names, epochs=epochs)

    def fit(self, states, actions, h, h_next, names=None, epochs: int = 60) -> float:
        """Fit the rows on the user's transitions (:meth:`SafetyLayerFilter.fit`); the fit's RMS error."""
        return self.layer.fit(states, actions, h, h_next, names=names, epochs=epochs)


def _by_name(spec: SafetySpec) -> dict[str, float]:
    """The spec's barrier values by barrier name."""
    return dict(zip((barrier.name for barrier in spec.barriers), spec.values().tolist()))
