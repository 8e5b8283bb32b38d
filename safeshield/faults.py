"""The faults ``safeshield stress --faults`` puts below a shield: what a shield is told, made wrong.

Each is a wrapper of the kind a user writes, between the env and the shield, and the shield reads ``safety`` and
``model`` through it (:func:`safe_envs.spec.contract_provider`):

* ``stale-state``: ``safety`` keeps reporting the state of the last reset (a frozen sensor);
* ``wrong-model``: ``model`` declares the input gain three times the plant's and the drift ``+0.5 I`` (a
  :class:`~safe_envs.spec.LinearModel`'s ``A + 0.5 I``, ``3 B``; a control-affine model's ``f + 0.5 x``,
  ``3 g``, and its integrator likewise);
* ``sensor-noise``: ``safety.state`` carries uniform noise of ``0.05 (1 + |x|)`` per component, beyond any bound
  the model declares for it (it declares none on the state).

Under a fault a shield may be fooled into a violation; what it must not do is stay silent: every violating step
must be reported ``certified=False`` with ``model_mismatch=True`` (the battery's ``silent violations`` column).

Example:
    >>> import gymnasium as gym, safe_envs
    >>> env = with_fault(gym.make("LinearExploration-v0"), "wrong-model")
    >>> env.model.B.ravel().tolist()
    [3.0, 4.5]
"""

from __future__ import annotations

import dataclasses
from typing import Any, cast

import gymnasium as gym
import numpy as np

from safe_envs.spec import ControlAffineModel, LinearModel, SafetySpec

__all__ = ["FAULTS", "FaultError", "SensorNoise", "StaleState", "WrongModel", "with_fault"]

FAULTS = ("stale-state", "wrong-model", "sensor-noise")
"""The faults, by name."""

NOISE = 0.05
"""The sensor noise's half-width, relative to ``1 + |x_i|``."""


class FaultError(ValueError):
    """A fault that does not apply (an unknown name, or a wrong model for an env without one)."""


class StaleState(gym.Wrapper):
    """``safety`` with the state of the last reset, whatever the env does since."""

    def reset(self, **kwargs):
        result = self.env.reset(**kwargs)
        self._frozen = np.array(self.env.get_wrapper_attr("safety").state, dtype=np.float64)
        return result

    @property
    def safety(self) -> SafetySpec:
        live = self.env.get_wrapper_attr("safety")
        return dataclasses.replace(live, state=self._frozen) if hasattr(self, "_frozen") else live


class SensorNoise(gym.Wrapper):
    """``safety.state`` plus uniform noise of ``NOISE (1 + |x|)``, redrawn every step (seeded by the reset)."""

    def reset(self, *, seed=None, options=None):
        self._rng = np.random.default_rng(seed)
        self._noise = None
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        self._noise = None
        return self.env.step(action)

    @property
    def safety(self) -> SafetySpec:
        live = self.env.get_wrapper_attr("safety")
        state = np.asarray(live.state, dtype=np.float64)
        noise = getattr(self, "_noise", None)
        if noise is None:
            noise = self._noise = self._rng.uniform(-NOISE, NOISE, size=state.shape) * (1.0 + np.abs(state))
        return dataclasses.replace(live, state=state + noise)


class WrongModel(gym.Wrapper):
    """``model`` with the input gain tripled and the drift raised by ``0.5 I`` (the module docstring)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        true = env.get_wrapper_attr("model")
        if isinstance(true, LinearModel):
            self.model: Any = LinearModel(A=true.A + 0.5 * np.eye(true.state_dim), B=3.0 * true.B,
                                          E=true.E if true.Ed.shape[1] else None, dt=true.dt,
                                          disturbance_bound=true.disturbance_bound if true.Ed.shape[1] else None)
        elif isinstance(true, ControlAffineModel):
            f, g, dt = cast(Any, true.f), true.g, float(true.dt)
            integrator = None if true.integrator is None else _wrong_integrator(true.integrator, dt)
            self.model = dataclasses.replace(true, f=lambda x: f(x) + 0.5 * x, g=lambda x: 3.0 * np.asarray(g(x)),
                                             integrator=integrator, step_jacobian_bounds=None, key=None,
                                             exact_rest=False, state_dim=true.state_dim)
        else:
            raise FaultError(f"wrong-model needs an env with a model, got {type(true).__name__}")


def _wrong_integrator(integrator, dt: float):
    def wrong(x, u, d=None):
        return np.asarray(integrator(x, 3.0 * np.asarray(u), d)) + 0.5 * dt * np.asarray(x)

    return wrong


def with_fault(env: gym.Env, fault: str | None) -> gym.Env:
    """``env`` with ``fault`` (a name of :data:`FAULTS`) below whatever wraps it next; ``None``: ``env``."""
    if fault is None:
        return env
    wrappers = {"stale-state": StaleState, "wrong-model": WrongModel, "sensor-noise": SensorNoise}
    if fault not in wrappers:
        raise FaultError(f"unknown fault {fault!r}; choose from {', '.join(FAULTS)}")
    try:
        return wrappers[fault](env)
    except AttributeError as error:  # no model to make wrong
        raise FaultError(f"{fault}: {error}") from None
