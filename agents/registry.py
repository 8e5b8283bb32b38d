"""The ``agents`` controllers by name, for ``safeshield evaluate lqr ...`` and for baselines.

Each entry builds a controller from an env: ``CONTROLLERS["lqr"](env)`` is ``LQR.from_env(env)``.
"""

from __future__ import annotations

from agents.lqr import LQR

__all__ = ["CONTROLLERS", "make_controller"]

CONTROLLERS = {"lqr": LQR.from_env}


def make_controller(name: str, env):
    """The controller called ``name`` for ``env`` (``KeyError`` naming the known ones otherwise)."""
    if name not in CONTROLLERS:
        raise KeyError(f"unknown controller {name!r}; known: {', '.join(CONTROLLERS)}")
    return CONTROLLERS[name](env)
