"""The ``agents`` controllers by name, for ``safeshield evaluate lqr ...`` and for baselines.

Each entry builds a controller from an env: ``CONTROLLERS["lqr"](env)`` is ``LQR.from_env(env)``;
``CONTROLLERS["safe-off-policy"](env)`` runs Algorithm 1 (:func:`agents.safe_off_policy.train_safe_off_policy`),
``CONTROLLERS["safe-stable-off-policy"](env)`` Algorithm 2 on a copy of ``env``'s spec.
"""

from __future__ import annotations

from agents.lqr import LQR
from agents.safe_off_policy import train_safe_off_policy
from agents.safe_stable_off_policy import train_safe_stable_off_policy

__all__ = ["CONTROLLERS", "make_controller"]

CONTROLLERS = {
    "lqr": lambda env, seed=0: LQR.from_env(env),
    # the discrete-time LQR for the env's dt (LaneKeeping-v0's continuous gain chatters at 0.05 s)
    "lqr-sampled": lambda env, seed=0: LQR.from_env(env, sampled=True),
    # Algorithm 1 trained on the spot (about a second): safe data (seeded), policy iteration, the learned policy
    "safe-off-policy": lambda env, seed=0: train_safe_off_policy(env, seed=seed),
    # Algorithm 2 on the spot (about a second): AR-CBF-shielded data, policy iteration (3.36), the learned gain
    "safe-stable-off-policy": lambda env, seed=0: train_safe_stable_off_policy(env, seed=seed),
}
"""Controllers by name: ``CONTROLLERS[name](env, seed=0)`` returns an object with SB3's ``predict``."""


def make_controller(name: str, env, seed: int = 0):
    """The controller called ``name`` for ``env`` (``KeyError`` naming the known ones otherwise)."""
    if name not in CONTROLLERS:
        raise KeyError(f"unknown controller {name!r}; known: {', '.join(CONTROLLERS)}")
    return CONTROLLERS[name](env, seed=seed)
