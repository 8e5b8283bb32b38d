"""The per-env table of training budgets and SB3 hyperparameters used by ``safeshield compare``.

Every entry is documented here and in the README; any value can be overridden from the command line
(``--hp learning_rate=1e-4``, ``--env-kwarg dt=0.02``). Values not listed are SB3's own defaults.

Choices (measured on 2 cores, see the README):

* ``terminate_on_violation=False`` for ``LaneKeeping-v0`` and ``UrbanCrossing-v0``. With the env default
  (an episode ends at the first violation) and a reward that is minus a cost, ending an episode early is
  *rewarded*: unshielded TD3 learned to leave the lane at once (eval return -0.14 against -5 for staying
  in it, 10/10 evaluation episodes violating). Without termination a violation keeps costing the agent,
  and violations are counted per step, the Safety-Gymnasium convention.
* Budgets: ``quick`` finishes the README's command in a few minutes on 2 cores; ``full`` is the size of
  the study the command prints at the end.
* ``PPOLagrangian``'s and ``SACLagrangian``'s budget is ``cost_limit=5`` per episode unless ``--cost-limit D`` (or
  ``--hp cost_limit=D``) says otherwise (the cost is ``info["cost"]``, 1 per violating step in every env of ours).
* TD3 gets Gaussian exploration noise of 0.1 of the action bound (SB3's TD3 has none by default);
  ``action_noise_std`` is that fraction.
"""

from __future__ import annotations

import ast
import inspect
from typing import Any

__all__ = [
    "ALGORITHMS",
    "ENV_KWARGS",
    "LAGRANGIANS",
    "HYPERPARAMS",
    "STEPS",
    "HyperparameterError",
    "accepted_hyperparams",
    "algorithm_class",
    "default_env_kwargs",
    "default_hyperparams",
    "default_steps",
    "parse_assignments",
    "validate_hyperparams",
]

ALGORITHMS = ("PPO", "SAC", "TD3", "A2C", "DDPG", "PPOLagrangian", "SACLagrangian")
"""The algorithms ``compare`` trains (``--algo``): SB3's, and :class:`agents.PPOLagrangian` and
:class:`agents.SACLagrangian`, the constrained-RL baselines (their budget per episode: ``--cost-limit D``)."""

LAGRANGIANS = ("PPOLagrangian", "SACLagrangian")
"""The algorithms that take a budget (``cost_limit``) and learn a Lagrange multiplier."""

ENV_KWARGS: dict[str, dict[str, Any]] = {
    "LaneKeeping-v0": {"terminate_on_violation": False},
    "UrbanCrossing-v0": {"terminate_on_violation": False},
}
"""Env constructor arguments used for training and evaluation, per env id (see the module docstring)."""

STEPS: dict[str, dict[str, int]] = {
    "quick": {"PPO": 30_000, "A2C": 30_000, "SAC": 6_000, "TD3": 6_000, "DDPG": 6_000, "PPOLagrangian": 30_000,
              "SACLagrangian": 6_000},
    "full": {"PPO": 300_000, "A2C": 300_000, "SAC": 100_000, "TD3": 100_000, "DDPG": 100_000,
             "PPOLagrangian": 300_000, "SACLagrangian": 100_000},
}
"""Training budgets (env steps per run) by size and algorithm."""

HYPERPARAMS: dict[str, dict[str, Any]] = {
    "PPO": {},
    "PPOLagrangian": {"cost_limit": 5.0},
    "SACLagrangian": {"learning_starts": 1_000, "buffer_size": 200_000, "cost_limit": 5.0},
    "A2C": {},
    "SAC": {"learning_starts": 1_000, "buffer_size": 200_000},
    "TD3": {"learning_starts": 1_000, "buffer_size": 200_000, "action_noise_std": 0.1},
    "DDPG": {"learning_starts": 1_000, "buffer_size": 200_000, "action_noise_std": 0.1},
}
"""SB3 keyword arguments per algorithm; ``action_noise_std`` becomes a ``NormalActionNoise``."""

EXTRA_KEYS = {"action_noise_std"}


class HyperparameterError(ValueError):
    """A hyperparameter or env argument given on the command line is unknown or malformed."""


def algorithm_class(name: str):
    """The class called ``name`` (one of :data:`ALGORITHMS`): SB3's, or one of :data:`LAGRANGIANS` of ``agents``."""
    if name not in ALGORITHMS:
        raise HyperparameterError(f"unknown algorithm {name!r}; choose one of {', '.join(ALGORITHMS)}")
    if name in LAGRANGIANS:
        import agents

        return getattr(agents, name)
    import stable_baselines3

    return getattr(stable_baselines3, name)


def _constructor_parameters(cls) -> list:
    """The parameters of ``cls``'s constructor and of each base's it passes ``**kwargs`` on to (``PPOLagrangian`` to
    PPO, ``SACLagrangian`` to SAC), nearest first."""
    found = []
    for klass in cls.__mro__:
        if "__init__" not in vars(klass):
            continue
        parameters = inspect.signature(klass.__init__).parameters
        found.append(parameters)
        if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
            break
    return found


def init_parameter(cls, name: str):
    """The ``inspect.Parameter`` ``name`` of ``cls``'s constructor, or of a base's it passes ``**kwargs`` on to;
    ``None`` where none takes it."""
    return next((parameters[name] for parameters in _constructor_parameters(cls) if name in parameters), None)


def _accepted(cls) -> set:
    """The keyword arguments ``cls`` takes: its own and, where it passes ``**kwargs`` on, its SB3 base's."""
    return {name for parameters in _constructor_parameters(cls) for name, p in parameters.items()
            if p.kind is not inspect.Parameter.VAR_KEYWORD}


def default_steps(algo: str, size: str = "quick") -> int:
    """Training budget for ``algo`` at ``size`` (``"quick"`` or ``"full"``)."""
    return STEPS[size][algo]


def default_hyperparams(algo: str) -> dict[str, Any]:
    """A copy of the table's hyperparameters for ``algo``."""
    return dict(HYPERPARAMS[algo])


def default_env_kwargs(env_id: str) -> dict[str, Any]:
    """A copy of the table's env arguments for ``env_id`` (empty for envs not in the table)."""
    return dict(ENV_KWARGS.get(env_id.split(":")[-1], {}))


def parse_assignments(items, what: str) -> dict[str, Any]:
    """``["a=1", "b=[64, 64]"]`` -> ``{"a": 1, "b": [64, 64]}``; values are Python literals or plain strings."""
    out: dict[str, Any] = {}
    for item in items or ():
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key.isidentifier():
            raise HyperparameterError(f"{what} must look like KEY=VALUE, got {item!r}")
        try:
            out[key] = ast.literal_eval(text.strip())
        except (ValueError, SyntaxError):
            out[key] = text.strip()
    return out


def accepted_hyperparams(algo: str) -> set:
    """The keys ``algo`` takes as hyperparameters (its constructor's and its SB3 base's, and ``action_noise_std``)."""
    return (_accepted(algorithm_class(algo)) - {"self", "policy", "env", "seed", "verbose"}) | EXTRA_KEYS


def validate_hyperparams(algo: str, hyperparams: dict[str, Any]) -> None:
    """Raise :class:`HyperparameterError` naming any key the SB3 class ``algo`` does not take."""
    unknown = sorted(set(hyperparams) - accepted_hyperparams(algo))
    if unknown:
        raise HyperparameterError(
            f"{algo} takes no hyperparameter {', '.join(map(repr, unknown))} (see the {algo} docs of stable-baselines3"
            f"{f', and agents.{algo}' if algo in LAGRANGIANS else ''})"
        )
    noise = hyperparams.get("action_noise_std")
    if noise is not None and not (isinstance(noise, (int, float)) and noise >= 0):
        raise HyperparameterError(f"action_noise_std must be a number >= 0, got {noise!r}")
