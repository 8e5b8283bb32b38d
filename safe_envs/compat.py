"""Safety-Gymnasium's step convention, both ways.

Safety-Gymnasium (and OmniSafe and FSRL on top of it) steps an env as
``obs, reward, cost, terminated, truncated, info = env.step(action)``: the safety cost is a return value of its own.
Our envs follow Gymnasium's five-tuple and put the cost in ``info["cost"]``. :class:`SafetyGymnasiumAdapter` gives
any of our envs (shielded or not) the six-tuple, so code written for Safety-Gymnasium runs on them;
:class:`FromSafetyGymnasium` is the inverse, a Gymnasium env (``info["cost"]``) of a six-tuple env, so our shields,
training modes and ``safeshield`` read a Safety-Gymnasium env's cost.

Example:
    >>> import gymnasium as gym, numpy as np, safe_envs
    >>> env = SafetyGymnasiumAdapter(gym.make("LinearExploration-v0"))
    >>> obs, info = env.reset(seed=0)
    >>> obs, reward, cost, terminated, truncated, info = env.step(np.zeros(1, dtype=np.float32))
    >>> cost == info["cost"]
    True
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

__all__ = ["FromSafetyGymnasium", "SafetyGymnasiumAdapter"]


class SafetyGymnasiumAdapter(gym.Wrapper):
    """``step`` returns Safety-Gymnasium's ``(obs, reward, cost, terminated, truncated, info)``, the cost read from
    ``info["cost"]`` (a ``KeyError`` naming it where the env gives none); ``reset`` is Gymnasium's."""

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if "cost" not in info:
            raise KeyError("SafetyGymnasiumAdapter: the env gives no info['cost'] (the safety cost of the step)")
        return obs, reward, float(info["cost"]), terminated, truncated, info


class FromSafetyGymnasium(gym.Wrapper):
    """A Gymnasium env of a Safety-Gymnasium one: ``step`` returns ``(obs, reward, terminated, truncated, info)``
    with the six-tuple's cost in ``info["cost"]`` (a six-tuple is required: anything else is a ``TypeError``)."""

    def step(self, action: Any):
        result = self.env.step(action)
        if not isinstance(result, tuple) or len(result) != 6:
            raise TypeError(f"FromSafetyGymnasium: the env's step must return Safety-Gymnasium's six-tuple (obs, "
                            f"reward, cost, terminated, truncated, info), got {type(result).__name__} of "
                            f"{len(result) if isinstance(result, tuple) else 'no'} items")
        obs, reward, cost, terminated, truncated, info = result
        return obs, reward, terminated, truncated, {**info, "cost": float(cost)}
