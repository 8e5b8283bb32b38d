"""What every environment of the package does: stepping, ``info`` keys, seeding, rendering.

An env subclasses :class:`SafeEnv` and fills in the hooks:

* ``_reset_state()`` -- draw the initial state from ``self.np_random``;
* ``_advance(u)`` -- step the plant by ``dt`` under the (clipped) action ``u``, return the reward;
* ``_observation()`` -- the observation array;
* ``_barrier_values()`` -- the values ``h_i`` reported in ``info["h"]`` (``h >= 0`` safe);
* ``_safety_spec()`` -- the :class:`~safe_envs.spec.SafetySpec` shields read;
* ``_draw(canvas)`` -- draw a frame;
* optionally ``_diverged()`` and ``_extra_info()``.

An env with a state vector ``self._x`` and static barriers ``self._barriers`` subclasses
:class:`StaticBarriersEnv`, which fills in ``_barrier_values``, ``_safety_spec`` and the contract's ``barriers``.

At every step ``info`` carries ``"h"`` (float64 array), ``"cost"`` (1.0 if any barrier is violated this
step, the Safety-Gymnasium convention), ``"violation"`` (bool), ``"t"`` (s), and ``"diverged"`` (bool: the
state left the env's bounding region and the episode was truncated).
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np
import scipy.linalg

from safe_envs.canvas import Canvas
from safe_envs.spec import AffineBarrier, SafetySpec
from safe_envs.validation import ActionCheck, all_finite, is_positive

__all__ = ["InfoDict", "QuadraticStepCost", "SafeEnv", "StaticBarriersEnv", "ZOHStep", "any_negative",
           "check_finite_param", "float_row_values", "positive", "row_dots", "uniform_box"]


def positive(owner: str, name: str, value: float) -> None:
    """Raise ``ValueError`` naming the parameter ``owner.name`` unless ``value`` is a finite number ``> 0``."""
    if not is_positive(value):
        raise ValueError(f"{owner}.{name} must be a finite number > 0, got {value!r}")


def plain_params(params: Any) -> None:
    """Turn the numpy values of a frozen params dataclass into the plain Python its checks expect: a 0-d array or
    numpy scalar into its number, an array into nested tuples (``A=np.array(...)`` as ``A=((...), (...))``).
    Called first by every env's params ``__post_init__``, so every parameter that takes floats and tuples takes
    numpy scalars and arrays too."""
    for field in dataclasses.fields(params):
        value = getattr(params, field.name)
        if isinstance(value, (np.ndarray, np.generic)):
            object.__setattr__(params, field.name, _plain(value))
        elif isinstance(value, (tuple, list)) and any(isinstance(v, (np.ndarray, np.generic)) for v in value):
            object.__setattr__(params, field.name, tuple(_plain(v) for v in value))


def _plain(value: Any) -> Any:
    if isinstance(value, np.generic) or (isinstance(value, np.ndarray) and value.ndim == 0):
        return value.item()
    if isinstance(value, np.ndarray):
        return tuple(_plain(v) for v in value)
    return value


def check_finite_param(owner: str, name: str, value) -> None:
    """Raise ``ValueError`` naming the parameter ``owner.name`` unless every entry of ``value`` is finite."""
    if not np.all(np.isfinite(np.asarray(value, dtype=np.float64))):
        raise ValueError(f"{owner}.{name} must be finite, got {value!r}")


_IMMUTABLE = frozenset((bool, int, float, complex, str, type(None), np.bool_, np.float64, np.float32, np.int64))
"""The exact types whose values an :class:`InfoDict`'s deep copy shares (``copy.deepcopy`` shares them too)."""


class InfoDict(dict):
    """The ``info`` dict of every env of the package (and, as :class:`shields.InfoReport`, of every shield's report):
    a ``dict`` with a cheaper deep copy, because SB3's ``DummyVecEnv`` deep-copies every step's infos (the cost:
    docs/performance.md).

    The copy is what ``copy.deepcopy`` makes of a plain dict: immutable values shared, numeric arrays copied
    (one copy of an array that appears twice), anything else deep-copied (tested against ``copy.deepcopy``).
    It pickles as a plain ``dict``.
    """

    __slots__ = ()

    def __deepcopy__(self, memo: dict) -> InfoDict:
        copied = type(self)()
        memo[id(self)] = copied
        for key, value in self.items():
            if type(value) in _IMMUTABLE:
                copied[key] = value
            elif type(value) is np.ndarray and not value.dtype.hasobject:
                twin = memo.get(id(value))
                if twin is None:
                    twin = memo[id(value)] = value.copy(order="K")
                copied[key] = twin
            else:
                copied[key] = copy.deepcopy(value, memo)
        return copied

    def __copy__(self) -> InfoDict:
        return type(self)(self)

    def __reduce__(self):
        return dict, (dict(self),)


class QuadraticStepCost:
    """Exact integral of ``(x - x_goal)' Q (x - x_goal) + u' R u`` over one zero-order-hold step.

    With ``z = [x - x_goal; u; d]`` and ``z' = M z`` during the step (``u``, ``d`` held; ``A x_goal = 0``),
    the integral is ``z_k' W_d z_k`` with ``W_d = int_0^dt exp(M' s) W exp(M s) ds``, computed once by
    Van Loan's method (one matrix exponential).  Units: cost units times seconds.
    """

    def __init__(self, A, B, E, Q, R, dt: float):
        n, m = B.shape
        p = E.shape[1]
        size = n + m + p
        M = np.zeros((size, size))
        M[:n, :n], M[:n, n : n + m], M[:n, n + m :] = A, B, E
        W = np.zeros((size, size))
        W[:n, :n], W[n : n + m, n : n + m] = Q, R
        van_loan = np.zeros((2 * size, 2 * size))
        van_loan[:size, :size] = -M.T
        van_loan[:size, size:] = W
        van_loan[size:, size:] = M
        block = scipy.linalg.expm(van_loan * dt)
        Wd = block[size:, size:].T @ block[:size, size:]
        self.Wd = 0.5 * (Wd + Wd.T)

    def __call__(self, x_error: np.ndarray, u: np.ndarray, d: np.ndarray | None = None) -> float:
        z = np.concatenate((x_error, u) if d is None else (x_error, u, d))
        return float(z.dot(self.Wd).dot(z))


class ZOHStep:
    """One exact zero-order-hold step of a linear plant with its integrated cost, from one stacked vector.

    ``zoh(x, u, d)`` fills a reused buffer with ``z = [x; u; d]`` and returns ``(x_next, cost)``:
    ``x_next = model.step_matrix @ z`` (what :meth:`~safe_envs.spec.LinearModel.step` computes, bit for bit) and
    ``cost = z' Wd z`` (what :class:`QuadraticStepCost` computes, bit for bit, for a plant whose goal is the
    origin). Two products instead of five and no per-step concatenation: the single envs' step. The products
    are ``ndarray.dot`` (BLAS, as ``@`` is, and bit-equal to it; tested), which skips ``@``'s ufunc dispatch.
    ``d`` omitted is zero, as in ``LinearModel.step``. Units: the model's; the cost in cost units times seconds.
    """

    def __init__(self, model, cost: QuadraticStepCost):
        self.matrix = model.step_matrix
        self.Wd = cost.Wd
        if self.Wd.shape != (self.matrix.shape[1],) * 2:
            raise ValueError(f"ZOHStep: the cost's Wd {self.Wd.shape} does not match the plant's [x; u; d] "
                             f"({self.matrix.shape[1]} entries)")
        self._x_end = model.state_dim
        self._u_end = model.state_dim + model.action_dim
        self._z = np.zeros(self.matrix.shape[1])

    def __call__(self, x: np.ndarray, u: np.ndarray, d: float | np.ndarray | None = None) -> tuple[np.ndarray, float]:
        z = self._z
        z[: self._x_end] = x
        z[self._x_end : self._u_end] = u
        z[self._u_end :] = 0.0 if d is None else d
        return self.matrix.dot(z), float(z.dot(self.Wd).dot(z))


class SafeEnv(gym.Env):
    """Base class of the package's environments (see module docstring for the hooks)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}
    frame_size = (400, 300)

    def __init__(self, dt: float, terminate_on_violation: bool, render_mode: str | None = None):
        positive(type(self).__name__, "dt", dt)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"{type(self).__name__}: render_mode must be one of {self.metadata['render_modes']} or None, "
                f"got {render_mode!r}"
            )
        self.dt = float(dt)
        self.terminate_on_violation = bool(terminate_on_violation)
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": max(1, int(round(1.0 / self.dt)))}
        self._t = 0.0
        self._steps = 0
        self._has_reset = False

    # ----------------------------------------------------------------- hooks (filled in by each env)
    def _reset_state(self) -> None:
        raise NotImplementedError

    def _advance(self, u: np.ndarray) -> float:
        raise NotImplementedError

    def _set_state(self, x: np.ndarray) -> None:
        """Start from state ``x`` (``reset(options={"state": x})``); envs with a plain state vector override it."""
        raise ValueError(f"{type(self).__name__}.reset does not accept options['state']")

    def _set_vector_state(self, x: np.ndarray, size: int) -> None:
        if x.shape != (size,) or not np.all(np.isfinite(x)):
            raise ValueError(f"{type(self).__name__}.reset: options['state'] must be {size} finite numbers, got {x!r}")
        self._x = x.copy()

    def _observation(self) -> np.ndarray:
        raise NotImplementedError

    def _barrier_values(self) -> np.ndarray:
        raise NotImplementedError

    def _safety_spec(self) -> SafetySpec:
        raise NotImplementedError

    def _draw(self, canvas: Canvas) -> None:
        raise NotImplementedError

    def _canvas(self) -> Canvas:
        raise NotImplementedError

    def _diverged(self) -> bool:
        return False

    def _state_vector(self) -> np.ndarray | None:
        """The plant's state, checked to be finite after every step (``_x`` by default; ``None``: not checked)."""
        return self.__dict__.get("_x")

    def _non_finite_info(self) -> dict:
        """The ``info`` of a step that left the state NaN or infinite: every barrier NaN, a violation, diverged."""
        try:
            count = len(self._safety_spec().barriers)
        except (ValueError, TypeError, FloatingPointError):
            count = 1
        return InfoDict(h=np.full(count, np.nan), cost=1.0, violation=True, t=self._t, diverged=True)

    def _extra_info(self) -> dict:
        return {}

    # ----------------------------------------------------------------- gymnasium API
    @property
    def time(self) -> float:
        """Simulated time since reset (s)."""
        return self._t

    @property
    def safety(self) -> SafetySpec:
        """The barriers of the current step and the true state they take (see :mod:`safe_envs.spec`)."""
        if not self._has_reset:
            raise RuntimeError(f"{type(self).__name__}.safety is defined after reset()")
        return self._safety_spec()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; ``options={"state": x0}`` starts from ``x0`` where the env supports it."""
        unknown = set(options or {}) - {"state"}
        if unknown:
            raise ValueError(f"{type(self).__name__}.reset: unknown options {sorted(unknown)}; known: ['state']")
        super().reset(seed=seed)
        self._t = 0.0
        self._steps = 0
        self._reset_state()
        if options and options.get("state") is not None:
            self._set_state(np.asarray(options["state"], dtype=np.float64))
        self._has_reset = True
        return self._observation(), self._info(diverged=False)

    def step(self, action):
        if not self._has_reset:
            raise RuntimeError(f"{type(self).__name__}.step() called before reset()")
        u = self._validated_action(action)
        reward = self._advance(u)
        self._t = (self._steps + 1) * self.dt
        self._steps += 1
        state = self._state_vector()
        if state is not None and not all_finite(np.asarray(state, dtype=np.float64)):
            # a NaN or inf state: no barrier can say it is safe, and the episode cannot go on
            diverged, info = True, self._non_finite_info()
        else:
            diverged = self._diverged()
            info = self._info(diverged=diverged)
            if np.isnan(info["h"]).any():  # a barrier NaN at a finite state: unsafe too (+inf is an absent one)
                diverged = True
                info.update(violation=True, cost=1.0, diverged=True)
        terminated = bool(info["violation"] and self.terminate_on_violation)
        return self._observation(), float(reward), terminated, bool(diverged), info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        canvas = self._canvas()
        self._draw(canvas)
        return canvas.image

    # ----------------------------------------------------------------- shared helpers
    def _validated_action(self, action) -> np.ndarray:
        """The action as float64 in the action space's shape, clipped to its bounds; NaN/inf raise."""
        space = self.action_space
        check = self.__dict__.get("_action_check")
        if check is None or check[0] is not space:
            flat = len(space.shape or ()) == 1  # the check's flat answer is already in the space's shape
            check = self._action_check = (space, ActionCheck(type(self).__name__, space), flat)  # type: ignore[arg-type]
        u = check[1](action)
        return u if check[2] else u.reshape(space.shape)

    def _info(self, diverged: bool) -> dict:
        h = np.asarray(self._barrier_values(), dtype=np.float64)
        violation = any_negative(h)
        info = InfoDict(h=h, cost=1.0 if violation else 0.0, violation=violation, t=self._t, diverged=bool(diverged))
        info.update(self._extra_info())
        return info


def any_negative(values: np.ndarray) -> bool:
    """Whether some entry of ``values`` is ``< 0`` (NaN is not), as ``bool((values < 0).any())``: for a few values
    in plain floats, at a third of that cost."""
    if values.size <= 16:
        return any(value < 0.0 for value in values.ravel().tolist())
    return bool((values < 0.0).any())


def uniform_box(rng: np.random.Generator, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """``rng.uniform(low, high)`` for arrays ``low`` and ``high`` of one shape, draw for draw: ``low + (high - low) U``
    with ``U = rng.random(shape)``, the formula numpy's ``uniform`` evaluates (bit for bit, tested), without its
    broadcasting machinery."""
    return low + (high - low) * rng.random(low.shape)


def row_dots(normals: np.ndarray, states: np.ndarray) -> np.ndarray:
    """``c_i . x`` for every row ``c_i`` of ``normals`` ``(nb, n)`` and a state ``(n,)`` or states ``(E, n)``.

    As a product then a sum over the last (contiguous) axis, so one state and a batch of states round alike
    (the native vector envs are the single env bit for bit), and, for ``n < 8``, as ``c @ x`` does
    (:meth:`~safe_envs.spec.AffineBarrier.value`; both sum short vectors in order). A BLAS matrix product would
    not: it rounds differently in the last bit.
    """
    return (normals * states[..., None, :]).sum(axis=-1)


def _stack_affine(barriers) -> tuple | None:
    """``(normals (nb, n), offsets (nb,), rows)`` of static affine barriers, or ``None`` when one is of another kind;
    ``rows`` are ``(c, d)`` as plain floats for ``n < 8`` (:func:`float_row_values`), else ``None``."""
    if not barriers or not all(isinstance(b, AffineBarrier) and b.d_next is None for b in barriers):
        return None
    normals = np.array([b.c for b in barriers], dtype=np.float64)
    offsets = np.array([b.d for b in barriers], dtype=np.float64)
    rows = list(zip(normals.tolist(), offsets.tolist())) if normals.shape[1] < 8 else None
    return normals, offsets, rows


def float_row_values(rows: list, x: list) -> np.ndarray:
    """``c . x + d`` for each row ``(c, d)`` in plain floats, each product added in order from 0: the operations of
    ``row_dots(normals, x) + offsets`` for ``n < 8`` (numpy sums fewer than 8 terms in order), bit for bit
    (tested), at half its cost for the envs' few rows."""
    values = []
    for normal, offset in rows:
        total = 0.0
        for c_k, x_k in zip(normal, x):
            total += c_k * x_k
        values.append(total + offset)
    return np.array(values)


class StaticBarriersEnv(SafeEnv):
    """A :class:`SafeEnv` whose state is the vector ``self._x`` and whose barriers ``self._barriers`` do not move:
    they are the contract's ``barriers`` (readable before ``reset``), ``info["h"]`` and the spec's barriers."""

    _barriers: tuple = ()
    _x: np.ndarray

    def _barrier_values(self) -> np.ndarray:
        stacked = self.__dict__.get("_stacked_barriers")
        if stacked is None or stacked[0] is not self._barriers:
            stacked = self._stacked_barriers = (self._barriers, _stack_affine(self._barriers))
        if stacked[1] is None:  # some barrier is not affine: each one's own value
            return np.array([b.value(self._x) for b in self._barriers])
        normals, offsets, rows = stacked[1]
        if rows is not None:
            return float_row_values(rows, self._x.tolist())
        return row_dots(normals, self._x) + offsets

    @property
    def barriers(self) -> tuple:
        """The env's barriers (static: readable before ``reset``)."""
        return self._barriers

    def _safety_spec(self) -> SafetySpec:
        return SafetySpec(barriers=self._barriers, state=self._x)
