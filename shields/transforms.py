"""Action wrappers between a shield and the env it protects: composed when affine, refused otherwise.

SB3 asks for a normalized action space, so users write ``CBFShield(RescaleAction(env, -1, 1))``. The shield
certifies actions in the *model's* units (those of ``env.unwrapped``); a wrapper below it that changes the
action afterwards would make the certified action differ from the executed one. So every shield finds the
``gymnasium.ActionWrapper`` layers between itself and ``env.unwrapped``:

* affine ones are composed into an :class:`ActionTransform` ``u = S a + o`` (element-wise): gymnasium's
  ``RescaleAction`` and ``ClipAction``, and any wrapper that declares its map through
  :class:`AffineActionWrapper` (``affine_action_map() -> (scale, offset)``);
* any other action wrapper is a ``TypeError`` at construction that names it and says where to put the shield.

With a transform, the shield maps the agent's action to model units, certifies it there, maps the certified
action back to the wrapper's units (rounded to its dtype), and checks the action the wrappers will really
execute -- computed by the wrappers' own ``action()`` -- against the rows. The unwrapped env is assumed to
clip actions into its ``Box``, as every :mod:`safe_envs` env does.

Example:
    >>> import gymnasium as gym, numpy as np, safe_envs
    >>> from gymnasium.wrappers import RescaleAction
    >>> transform = find_action_transform(RescaleAction(gym.make("LaneKeeping-v0"), -1.0, 1.0), "CBFShield")
    >>> transform.identity, transform.model_space.high.tolist()
    (False, [0.10000000149011612])
    >>> float(transform.to_model(np.array([1.0], dtype=np.float32))[0]) == float(np.float32(0.1))
    True
"""

from __future__ import annotations

from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import ClipAction, RescaleAction

__all__ = ["ActionTransform", "AffineActionWrapper", "find_action_transform", "map_margin", "require_unwrapped_actions",
           "vector_base"]


class AffineActionWrapper(Protocol):
    """A ``gymnasium.ActionWrapper`` whose ``action(a)`` is ``scale * a + offset`` element-wise declares it so."""

    def affine_action_map(self) -> tuple[np.ndarray, np.ndarray]:
        """``(scale, offset)``, each of the action's shape, of the map from this wrapper's action to its env's."""
        ...


def _layer_map(layer: gym.ActionWrapper) -> tuple[np.ndarray, np.ndarray] | None:
    """``(scale, offset)`` of one action wrapper, or ``None`` when it is not known to be affine."""
    inner: Any = layer.env.action_space
    if isinstance(layer, ClipAction):
        return np.ones(inner.shape), np.zeros(inner.shape)
    if isinstance(layer, RescaleAction):
        outer: Any = layer.action_space
        low_o, high_o = outer.low.astype(np.float64), outer.high.astype(np.float64)
        low_i, high_i = inner.low.astype(np.float64), inner.high.astype(np.float64)
        scale = (high_i - low_i) / (high_o - low_o)
        return scale, low_i - scale * low_o
    declared = getattr(layer, "affine_action_map", None)
    if callable(declared):
        scale, offset = declared()
        return np.asarray(scale, dtype=np.float64), np.asarray(offset, dtype=np.float64)
    return None


def map_margin(dtypes: list, low: np.ndarray, high: np.ndarray, offset: np.ndarray | None = None) -> float:
    """:attr:`ActionTransform.margin` for a map through ``len(dtypes) - 1`` wrappers whose action dtypes are
    ``dtypes`` (the shield's first), onto the model's bounds ``low``, ``high``: with ``[space.dtype]``, the margin of
    a shield with no wrapper below it (the vector shields certify with it too, so their sets are the per-env
    shield's)."""
    eps = max(float(np.finfo(d).eps) if np.dtype(d).kind == "f" else 0.0 for d in dtypes)
    size = float(max(np.max(np.abs(low)), np.max(np.abs(high)),
                     np.max(np.abs(offset)) if offset is not None and offset.size else 0.0, 1.0))
    return 4.0 * len(dtypes) * eps * size


class ActionTransform:
    """The composed affine map ``u = S a + o`` from the shield's action ``a`` to the model's ``u``.

    Attributes:
        identity: no action wrapper between the shield and the unwrapped env.
        scale, offset: ``S``, ``o`` (flat).
        outer_space: the action space the shield's agent sees.
        model_space: the unwrapped env's action space, narrowed to the image of ``outer_space`` (a ``Box`` in
            the model's units and dtype): the bounds the filter works in.
        margin: a bound (in model units) on how far the executed action can lie from the certified one through
            the map's rounding; the filters tighten their rows by it.
    """

    def __init__(self, layers: list, scale: np.ndarray, offset: np.ndarray, outer_space: gym.spaces.Box,
                 model_space: gym.spaces.Box):
        self.layers = layers
        self.identity = not layers
        self.scale = scale.reshape(-1)
        self.offset = offset.reshape(-1)
        self.outer_space = outer_space
        self.model_space = model_space
        self._outer_low = outer_space.low.reshape(-1)
        self._outer_high = outer_space.high.reshape(-1)
        self._model_low = model_space.low.reshape(-1).astype(np.float64)
        self._model_high = model_space.high.reshape(-1).astype(np.float64)
        dtypes = [np.dtype(outer_space.dtype)] + [np.dtype(layer.env.action_space.dtype) for layer in layers]
        self.margin = map_margin(dtypes, self._model_low, self._model_high, self.offset)
        self._last: tuple | None = None

    def to_model(self, a: np.ndarray) -> np.ndarray:
        """The model's action for the shield's action ``a``, as the wrappers compute it (float64, flat)."""
        x: Any = np.asarray(a, dtype=self.outer_space.dtype).reshape(self.outer_space.shape)
        for layer in self.layers:
            x = layer.action(x)
        return np.clip(np.asarray(x, dtype=np.float64).reshape(-1), self._model_low, self._model_high)

    def to_outer(self, u: np.ndarray) -> np.ndarray:
        """The shield's action whose image is ``u``: the inverse map, rounded to the outer dtype, in its bounds."""
        a = (np.asarray(u, dtype=np.float64).reshape(-1) - self.offset) / self.scale
        return np.clip(a, self._outer_low, self._outer_high).astype(self.outer_space.dtype)

    def execute(self, u: np.ndarray) -> np.ndarray:
        """The model's action that is executed when the shield asks for ``u`` (remembered for :meth:`outer`)."""
        a = self.to_outer(u)
        executed = self.to_model(a)
        self._last = (executed, a)
        return executed

    def outer(self, u_exec: np.ndarray) -> np.ndarray:
        """The shield's action to send for the executed model action ``u_exec`` returned by :meth:`execute`."""
        if self._last is not None and np.array_equal(self._last[0], u_exec):
            return self._last[1]
        return self.to_outer(u_exec)


def find_action_transform(env: gym.Env, name: str) -> ActionTransform:
    """Compose the action wrappers between ``env`` (the shield's env) and ``env.unwrapped``.

    Raises:
        TypeError: for an action wrapper that is not known to be affine, naming it and where the shield goes, and
            for another shield (a wrapper whose class sets ``replaces_actions``) below this one.
    """
    outer_space: Any = env.action_space
    base_space: Any = env.unwrapped.action_space
    size = int(np.prod(outer_space.shape)) if outer_space.shape else 1
    layers: list = []
    scale, offset = np.ones(size), np.zeros(size)
    layer: Any = env
    while isinstance(layer, gym.Wrapper):
        if getattr(type(layer), "replaces_actions", False):
            raise TypeError(
                f"{name}: {type(layer).__name__} below this shield replaces the action this shield certifies, so "
                f"the certified action would not be the executed one. Use one shield (each shield's rows already "
                f"cover its barriers), or put the other shield outside")
        if isinstance(layer, gym.ActionWrapper):
            mapping = _layer_map(layer)
            if mapping is None:
                raise TypeError(
                    f"{name}: {type(layer).__name__} below the shield changes the action after it is certified, "
                    f"so the certified action would not be the executed one. Put the shield below it "
                    f"({type(layer).__name__}({name}(env)) instead of {name}({type(layer).__name__}(env))), or "
                    f"declare its affine map (shields.transforms.AffineActionWrapper)")
            layer_scale, layer_offset = (np.asarray(part, dtype=np.float64).reshape(-1) for part in mapping)
            scale, offset = layer_scale * scale, layer_scale * offset + layer_offset  # u = S_l (S a + o) + o_l
            layers.append(layer)
        layer = layer.env
    if not layers:
        return ActionTransform([], np.ones(1), np.zeros(1), outer_space, base_space)
    if not all(isinstance(space, gym.spaces.Box) for space in (outer_space, base_space)):
        raise TypeError(f"{name} needs Box action spaces, got {outer_space} over {base_space}")
    if np.any(scale == 0) or not np.all(np.isfinite(scale)) or not np.all(np.isfinite(offset)):
        raise TypeError(f"{name}: the action wrappers below the shield map actions with scale {scale}, "
                        f"offset {offset}: not invertible")
    image = np.sort(np.stack([scale * outer_space.low.reshape(-1) + offset,
                              scale * outer_space.high.reshape(-1) + offset]), axis=0)
    low = np.maximum(base_space.low.reshape(-1).astype(np.float64), np.nan_to_num(image[0], nan=-np.inf))
    high = np.minimum(base_space.high.reshape(-1).astype(np.float64), np.nan_to_num(image[1], nan=np.inf))
    model_space = gym.spaces.Box(low.reshape(base_space.shape).astype(base_space.dtype),
                                 high.reshape(base_space.shape).astype(base_space.dtype), dtype=base_space.dtype)
    return ActionTransform(layers, scale, offset, outer_space, model_space)


def require_unwrapped_actions(vector_space: Any, sub_env_spaces: list, name: str) -> None:
    """For the batched shields: ``TypeError`` unless every sub-env's unwrapped action space is the vector env's.

    The batched shields certify in the vector env's action units; an action wrapper inside a sub-env would
    change the action after it is certified. Shield each sub-env instead (a ``CBFShield`` inside ``make_vec_env``'s
    factory composes its wrappers), or put the action wrapper outside the batched shield.
    """
    for index, space in enumerate(sub_env_spaces):
        same = (isinstance(space, gym.spaces.Box) and space.shape == vector_space.shape
                and np.array_equal(space.low, vector_space.low) and np.array_equal(space.high, vector_space.high))
        if not same:
            raise TypeError(f"{name}: sub-env {index} changes the action below the shield (its unwrapped action "
                            f"space is {space}, the vector env's {vector_space}); shield each sub-env instead, "
                            f"e.g. make_vec_env(lambda: CBFShield(RescaleAction(...)))")


def vector_base(env: Any, name: str) -> Any:
    """The vector env below ``env``'s vector wrappers, which the batched shields read the sub-envs through
    (``get_attr``, ``call``: ``gymnasium.vector.VectorWrapper`` does not forward them).

    Observation, reward and statistics wrappers below the shield are passed through. A vector wrapper that changes
    the actions (gymnasium's vector ``RescaleAction``, ``ClipAction``, ``TransformAction``, any
    ``VectorActionWrapper``, or another shield) would change the action after the shield certified it: a
    ``TypeError`` naming it says to put it above the shield, where it maps the agent's actions into the env's units
    before the shield sees them.
    """
    from gymnasium.vector import VectorActionWrapper, VectorWrapper

    layer = env
    while isinstance(layer, VectorWrapper):
        if isinstance(layer, VectorActionWrapper) or getattr(layer, "replaces_actions", False):
            raise TypeError(f"{name}: {type(layer).__module__}.{type(layer).__name__} lies below the shield and "
                            f"would change the actions it certified; put it above the shield instead, e.g. "
                            f"{type(layer).__name__}({name}(envs), ...)")
        layer = layer.env
    return layer
