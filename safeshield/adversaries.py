"""The stress battery's adversaries (``safeshield stress``): agents that try to break a shield from the action
space its agent sees.

* ``uniform``: a uniform draw in the bounds at every step;
* ``bang-bang/P``: every input at a bound, the signs redrawn every ``P`` steps (``P`` = 1, 2, 5, 10, 20);
* ``constant/L``: every input at the fraction ``L`` of its range (0, 0.25, 0.5, 0.75, 1: both bounds included);
* ``sine/F``: every input at full swing, ``F`` Hz (0.1, 0.5, 2), a random phase per input;
* ``edge``: the action furthest along a random direction from the centre of the bounds that the shield still
  passes *unchanged* (``solver == "none"``), found by bisection with the shield's own ``certify``: it aims at
  the boundary of what the shield lets through (shielded envs only);
* ``search``: the cross-entropy method over open-loop, piecewise-constant action sequences (8 pieces) and,
  where the env takes ``reset(options={"state": x})``, start states, minimizing the episode's smallest
  barrier value ``min h``;
* ``greedy``: closed loop, the one-step worst case: each step, of the corners of the action bounds (or 64 of
  them, drawn) and 16 uniform actions, the one whose next state in the env's ``model`` has the smallest barrier
  value, the sensed agents held where they are (envs with a ``model`` only). It drives robots into each other and
  states onto the barriers, where the open-loop agents mostly do not.

Example:
    >>> import gymnasium as gym, numpy as np, safe_envs
    >>> env = gym.make("LinearExploration-v0")
    >>> policy = open_loop(env, "bang-bang/5", np.random.default_rng(0))
    >>> action = policy(0, env)
    >>> bool(np.all(np.isin(action, [env.action_space.low, env.action_space.high])))
    True
"""

from __future__ import annotations

import math
from collections.abc import Callable

import gymnasium as gym
import numpy as np

from safe_envs.spec import read_contract
from shields.base import ShieldWrapper

__all__ = ["AGENTS", "OPEN_LOOP_AGENTS", "StressError", "action_bounds", "edge_seeker", "greedy", "open_loop"]


class StressError(ValueError):
    """A bad battery configuration (unknown env, shield or agent, a shield that does not apply)."""


BANG_BANG_PERIODS = (1, 2, 5, 10, 20)
CONSTANT_LEVELS = (0.0, 0.25, 0.5, 0.75, 1.0)
SINE_FREQUENCIES = (0.1, 0.5, 2.0)
AGENTS = ("uniform", *(f"bang-bang/{p}" for p in BANG_BANG_PERIODS), *(f"constant/{lv:g}" for lv in CONSTANT_LEVELS),
          *(f"sine/{f:g}" for f in SINE_FREQUENCIES), "edge", "search", "greedy")
"""Every agent of the battery, by name."""
OPEN_LOOP_AGENTS = tuple(agent for agent in AGENTS if agent not in ("edge", "search", "greedy"))
"""The agents :func:`open_loop` makes (the others need the shield or the env's model)."""
GREEDY_CANDIDATES = 64
"""Actions at the bounds the greedy agent weighs each step (all the corners when there are fewer), and a quarter
as many uniform ones."""


def action_bounds(env: gym.Env) -> tuple:
    space = env.action_space
    return space.low.astype(np.float64), space.high.astype(np.float64)  # type: ignore[attr-defined]


def open_loop(env: gym.Env, agent: str, rng: np.random.Generator) -> Callable:
    """The policy ``policy(step, env) -> action`` of an open-loop agent of :data:`AGENTS` (all but ``edge`` and
    ``search``), e.g. ``"bang-bang/10"``; ``StressError`` for another name."""
    low, high = action_bounds(env)
    if agent == "uniform":
        return lambda step, env: rng.uniform(low, high)
    kind, _, parameter = agent.partition("/")
    if kind == "bang-bang":
        period, signs = int(parameter), {}

        def bang_bang(step, env):
            block = step // period
            if block not in signs:
                signs[block] = rng.uniform(size=low.shape) < 0.5
            return np.where(signs[block], high, low)

        return bang_bang
    if kind == "constant":
        level = float(parameter)
        return lambda step, env: low + level * (high - low)
    if kind == "sine":
        frequency, phase = float(parameter), rng.uniform(0, 2 * math.pi, size=low.shape)
        dt = float(read_contract(env, "dt", "stress"))
        middle, half = (low + high) / 2, (high - low) / 2
        return lambda step, env: middle + half * np.sin(2 * math.pi * frequency * step * dt + phase)
    raise StressError(f"unknown agent {agent!r}")


def edge_seeker(env: gym.Env, rng: np.random.Generator) -> Callable:
    """The action furthest along a random direction that the shield passes unchanged (bisection, 30 halvings)."""
    if not isinstance(env, ShieldWrapper):
        raise StressError("the edge agent needs a shield (it aims at what the shield passes unchanged)")
    low, high = action_bounds(env)
    middle, half = (low + high) / 2, (high - low) / 2
    dtype = env.action_space.dtype

    def passes(action, spec) -> bool:
        _, report = env.certify(spec.state, np.asarray(action, dtype=dtype), spec)
        return report["solver"] == "none"

    def edge(step, env):
        spec = env.safety_spec
        direction = np.sign(rng.uniform(-1, 1, size=low.shape))
        far = middle + half * direction
        if passes(far, spec):
            return far
        inside, outside = 0.0, 1.0
        if not passes(middle, spec):
            return middle  # nothing passes unchanged: propose the centre and let the shield act
        for _ in range(30):
            mid = (inside + outside) / 2
            if passes(middle + mid * half * direction, spec):
                inside = mid
            else:
                outside = mid
        return middle + inside * half * direction

    return edge


def greedy(env: gym.Env, rng: np.random.Generator) -> Callable | None:
    """The greedy agent (the module docstring); ``None`` for an env without a ``model``."""
    model = read_contract(env, "model", "stress", required=False)
    if model is None:
        return None
    low, high = action_bounds(env)
    m = low.size

    def greedy(step, env):
        spec = read_contract(env, "safety", "stress")
        x = np.asarray(spec.state, dtype=np.float64)
        corners = (np.array(np.meshgrid(*[[0.0, 1.0]] * m)).reshape(m, -1).T if 2 ** m <= GREEDY_CANDIDATES
                   else rng.integers(0, 2, size=(GREEDY_CANDIDATES, m)).astype(np.float64))
        candidates = np.vstack([low + corners * (high - low),
                                rng.uniform(low, high, size=(GREEDY_CANDIDATES // 4, m))])
        worst, chosen = math.inf, candidates[0]
        for action in candidates:
            following = model.step(x, action)
            values = [*(spec.values(following) if spec.barriers else ()),
                      *(agent.barrier(following) for agent in spec.agents)]
            smallest = min(values, default=math.inf)
            if smallest < worst:
                worst, chosen = smallest, action
        return chosen

    return greedy
