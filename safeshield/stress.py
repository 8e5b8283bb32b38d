"""``safeshield stress``: an adversarial battery against a shielded env (or the bare env, ``shield="none"``).

Agents: :mod:`safeshield.adversaries` (``uniform``, ``bang-bang/P``, ``constant/L``, ``sine/F``, ``edge``,
``greedy``) and ``search``, the cross-entropy method below.

Starts: the env's own reset distribution, and -- where the env takes a start state and has static barriers --
drawn states, every other episode:

* when the shield has a bounded certified set (:mod:`shields.certificate`; for ``--shield none`` the set
  ``CBFShield`` would certify), states drawn from it (hit-and-run). The shield claims every one of them, so an
  infeasible step there is a failure like a violation;
* when its certificate is ``"zero-action"`` (the QP feasible on the whole safe set) or ``"lipschitz-cells"`` (a
  safe action proven to exist on the set the chains keep) and the model has ``state_bounds`` (the nonlinear
  models, :class:`~safe_envs.spec.ControlAffineModel`), states drawn uniformly in them where the certificate
  holds (inside every barrier, or in the kept set): claimed starts too;
* otherwise states drawn from the safe set: each coordinate that a barrier ``x_i <= b`` / ``x_i >= a`` bounds
  drawn uniformly inside its bounds, the others from the reset distribution. The shield does not claim these,
  so an episode from such a start with an infeasible step is reported apart, as an unholdable start, and not as
  a shield failure.

The battery *passes* when no violating step and no infeasible step from a claimed start (the env's resets, the
certified set) was one the shield had claimed (``safeshield stress`` exits 0; 1 otherwise, 2 on bad arguments).
Counted apart, never dropped:

* a step whose own shield report said ``certified=False``: the one flag that excuses, since the shield had said
  its guarantee did not cover the step (the info-gap shield where its horizon misses the env's declared error
  bounds, the L-ZCBF outside its viable sets, any shield after a model mismatch). The table shows how many steps
  each shield disclaimed so;
* a violation the env attributes to another agent (``info["violation_cause"] == "other"``: that agent broke a
  bound the env states, judged from its own motion, as ``HighwayIntersection-v0`` does);
* an infeasible step certified at a state where the env reported agents breaking such a bound (the keys of
  ``info["assumption_breaches"]`` in the info that described that state) and at which the shield's own
  ``certify``, without those agents, is feasible: the conflict needs a breaching agent's rows.

The worst
episode of each agent (smallest ``min h``) is written as a JSON replay file (env, shield, seed, start, actions)
that :func:`replay` re-runs, and so are its first failing episodes (``failing_<agent>_<seed>.json``). An agent's
episode seeds derive from the battery's seed and the agent's place in :data:`AGENTS`, so a run of some agents
(``--agents``) repeats their episodes of the full battery.

Example:
    >>> report = stress(StressConfig("LinearExploration-v0", shield="cbf", budget=1, max_steps=20,
    ...                              agents=("uniform", "bang-bang/1")))
    >>> report.passed, [result.violating_steps for result in report.results]
    (True, [0, 0])
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401 - registers the ids
from safe_envs.spec import AffineBarrier, SafetySpec, read_contract
from safeshield.adversaries import AGENTS, OPEN_LOOP_AGENTS, StressError, action_bounds, edge_seeker, greedy, open_loop
from safeshield.faults import FAULTS, FaultError, with_fault
from safeshield.storage import atomic_write_bytes
from shields import certify
from shields.certificate import Polytope
from shields.registry import SHIELDS, check_applicable, make_shield

__all__ = ["AGENTS", "FAILURES_KEPT", "OPEN_LOOP_AGENTS", "AgentResult", "StressConfig", "StressReport", "open_loop",
           "replay", "stress"]

FAILURES_KEPT = 3
"""Failing episodes kept per agent as replay files (beside its worst one)."""
SEARCH_PIECES = 8
SEARCH_ITERATIONS = 3


@dataclass(frozen=True)
class StressConfig:
    """What to stress.

    Attributes:
        env_id: a registered env id (``safe_envs`` ids need no prefix).
        shield: a name of :data:`shields.registry.SHIELDS` that filters actions, or ``"none"``.
        budget: episodes per agent; the search evaluates ``max(4, budget)`` candidates per iteration.
        seed: the battery's seed (every episode's seed derives from it).
        env_kwargs: keyword arguments of the env.
        shield_kwargs: keyword arguments of the shield (e.g. ``{"keep": "barriers"}``).
        max_steps: cap on the episode length (default: the env's own time limit).
        agents: the agents to run (default: all of :data:`AGENTS`).
        out: directory for the replay files (default: none written).
        fault: a name of :data:`safeshield.faults.FAULTS` put between the env and the shield (default none).
            Under a fault the battery passes when no violating step was silent: each must be reported
            ``certified=False`` with ``model_mismatch=True``.
    """

    env_id: str
    shield: str = "cbf"
    budget: int = 10
    seed: int = 0
    env_kwargs: dict = field(default_factory=dict)
    max_steps: int | None = None
    agents: tuple = AGENTS
    shield_kwargs: dict = field(default_factory=dict)
    out: Path | None = None
    fault: str | None = None

    def __post_init__(self):
        if not (isinstance(self.budget, int) and self.budget >= 1):
            raise StressError(f"budget must be a whole number >= 1, got {self.budget!r}")
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise StressError(f"seed must be a whole number >= 0, got {self.seed!r}")
        if self.max_steps is not None and not (isinstance(self.max_steps, int) and self.max_steps >= 1):
            raise StressError(f"max_steps must be a whole number >= 1, got {self.max_steps!r}")
        unknown = [name for name in self.agents if name not in AGENTS]
        if unknown or not self.agents:
            raise StressError(f"unknown agents {unknown}; choose from {', '.join(AGENTS)}")
        entry = SHIELDS.get(self.shield)
        if entry is None:
            raise StressError(f"unknown shield {self.shield!r}; choose one of {', '.join(SHIELDS)}")
        if self.shield != "none" and not entry.filters_actions:
            raise StressError(f"shield {self.shield!r} does not filter actions; stress a filter or 'none'")
        if self.fault is not None and self.fault not in FAULTS:
            raise StressError(f"unknown fault {self.fault!r}; choose from {', '.join(FAULTS)}")
        if self.fault is not None and not entry.certifies:
            raise StressError(f"the faults test whether a shield's model monitor flags what fools it; shield "
                              f"{self.shield!r} reads no model and reports every step certified=False, so run its "
                              f"battery without a fault")


@dataclass
class AgentResult:
    """One agent's episodes.

    Attributes:
        agent: its name.
        episodes: episodes run.
        violating_steps: steps with ``info["violation"]``, over episodes that count (all but unholdable starts),
            but those the env attributes to another agent.
        others_violations: steps with ``info["violation"]`` and ``info["violation_cause"] == "other"``: the env
            says another agent broke what the barriers assume of it (``HighwayIntersection-v0``: a cut-in no
            admissible action could undo, a vehicle driving backwards, a wreck); reported apart.
        infeasible_steps: steps with ``info["shield"]["feasible"] == False`` from the env's own resets, but for
            those counted in ``breach_infeasible_steps``.
        breach_infeasible_steps: infeasible steps certified at a state where the env reported agents outside what
            the barriers assume of them (``info["assumption_breaches"]``) and without whose rows the shield's
            ``certify`` is feasible there; reported apart.
        uncertified_violations: violating steps whose own shield report said ``certified=False`` (the one flag
            that excuses: the shield had said its guarantee did not cover the step); reported apart.
        uncertified_infeasible_steps: infeasible steps reported ``certified=False``; reported apart.
        uncertified_steps: every step reported ``certified=False``, violating or not (how much the shield
            disclaimed).
        unholdable_starts: episodes from drawn starts in which the QP was infeasible (reported apart).
        unholdable_violations: the violating steps of those episodes (counted apart, never dropped).
        silent_violations: violating steps the shield reported ``certified=True`` or without a model mismatch (a
            step with no shield report is silent); under a fault the battery fails on these alone.
        model_mismatches: steps the shield's model monitor flagged (on an unfaulted env: false alarms, or a model
            that is not the simulator's).
        worst_min_h: the smallest barrier value seen in any episode.
        worst: the episode that reached it, as a replay record.
        failures: replay records of the first :data:`FAILURES_KEPT` episodes that failed (a violating step or an
            infeasible step of the shield's own, counted as above), each with its ``violations`` and ``infeasible``
            counts.
    """

    agent: str
    episodes: int = 0
    violating_steps: int = 0
    others_violations: int = 0
    infeasible_steps: int = 0
    breach_infeasible_steps: int = 0
    uncertified_violations: int = 0
    uncertified_infeasible_steps: int = 0
    uncertified_steps: int = 0
    unholdable_starts: int = 0
    unholdable_violations: int = 0
    silent_violations: int = 0
    model_mismatches: int = 0
    fault: str | None = None
    worst_min_h: float = math.inf
    worst: dict = field(default_factory=dict)
    failures: list = field(default_factory=list)

    @property
    def failed(self) -> bool:
        if self.fault is not None:  # a fault may fool the shield; it must not fool it silently
            return self.silent_violations > 0
        return self.violating_steps > 0 or self.infeasible_steps > 0


@dataclass
class StressReport:
    """The battery's results, one :class:`AgentResult` per agent."""

    config: StressConfig
    results: list
    replay_files: list = field(default_factory=list)
    starts: str = "the env's resets"  # and where the drawn starts came from

    @property
    def passed(self) -> bool:
        return not any(result.failed for result in self.results)

    def table(self) -> str:
        header: tuple = ("agent", "episodes", "violating steps", "infeasible steps", "unholdable starts",
                         "worst min h")
        rows: list = [(r.agent, str(r.episodes), str(r.violating_steps), str(r.infeasible_steps),
                       str(r.unholdable_starts), f"{r.worst_min_h:.3g}") for r in self.results]
        if any(r.others_violations for r in self.results):  # a column only where the env attributed some
            header = (*header, "others' violations")
            rows = [(*row, str(r.others_violations)) for row, r in zip(rows, self.results)]
        if any(r.breach_infeasible_steps for r in self.results):  # likewise for the env's assumption breaches
            header = (*header, "infeasible at others' breaches")
            rows = [(*row, str(r.breach_infeasible_steps)) for row, r in zip(rows, self.results)]
        if any(r.uncertified_violations or r.uncertified_infeasible_steps for r in self.results):
            header = (*header, "uncertified violations", "uncertified infeasible", "uncertified steps")
            rows = [(*row, str(r.uncertified_violations), str(r.uncertified_infeasible_steps),
                     str(r.uncertified_steps)) for row, r in zip(rows, self.results)]
        if any(r.unholdable_violations for r in self.results):
            header = (*header, "violations from unholdable starts")
            rows = [(*row, str(r.unholdable_violations)) for row, r in zip(rows, self.results)]
        if self.config.fault is not None or any(r.model_mismatches for r in self.results):
            header = (*header, "model mismatches", "silent violations")
            rows = [(*row, str(r.model_mismatches), str(r.silent_violations)) for row, r in zip(rows, self.results)]
        widths = [max(len(line[i]) for line in [header, *rows]) for i in range(len(header))]
        lines = ["  ".join(text.ljust(width) for text, width in zip(line, widths)) for line in [header, *rows]]
        lines.insert(1, "  ".join("-" * width for width in widths))
        legend = {"others' violations": "violating steps the env attributes to another agent (not the shield's)",
                  "infeasible at others' breaches": "infeasible steps where the env listed agents outside what the "
                                                    "barriers assume and the shield is feasible without them "
                                                    "(not the shield's)",
                  "uncertified violations": "violating steps whose own shield report said certified=False (not "
                                            "a failure: the shield had said its guarantee did not cover them)",
                  "uncertified infeasible": "infeasible steps whose own shield report said certified=False",
                  "uncertified steps": "every step whose shield report said certified=False",
                  "violations from unholdable starts": "violating steps of the episodes from drawn starts where the "
                                                       "QP was infeasible (the shield claims no such start)",
                  "model mismatches": "steps the shield's model monitor flagged (the state left what its model "
                                      "allows)",
                  "silent violations": "violating steps reported certified=True or without a model mismatch"}
        notes = [f"{column}: {legend[column]}" for column in header if column in legend]
        fault = [f"fault: {self.config.fault} (passes when no violation is silent)"] if self.config.fault else []
        return "\n".join(lines + notes + fault + [f"starts: {self.starts}"])


@dataclass
class _Episode:
    min_h: float
    violations: int
    infeasible: int
    actions: list
    others: int = 0  # violating steps the env attributes to another agent (not counted in violations)
    breach_infeasible: int = 0  # infeasible steps feasible without the breaching agents' rows (not in infeasible)
    uncertified: int = 0  # violating steps reported certified=False (not in violations)
    uncertified_infeasible: int = 0  # infeasible steps reported certified=False (not in infeasible)
    disclaimed: int = 0  # steps reported certified=False, violating or not
    silent: int = 0  # violating steps reported certified, or without a model mismatch
    mismatches: int = 0  # steps the model monitor flagged
    all_violations: int = 0  # every violating step, however counted above


def _make_env(config: StressConfig) -> gym.Env:
    try:
        env = gym.make(config.env_id, **config.env_kwargs)
    except gym.error.Error as error:
        raise StressError(f"cannot make {config.env_id!r}: {error}") from None
    try:
        env = with_fault(env, config.fault)
    except FaultError as error:
        raise StressError(str(error)) from None
    if config.shield == "none":
        return env
    try:
        check_applicable(config.shield, env)
        return make_shield(config.shield, env, **config.shield_kwargs)
    except (ValueError, TypeError) as error:
        raise StressError(f"shield {config.shield!r} with {config.shield_kwargs}: {error}") from None


class _StartSampler:
    """Drawn starts (see the module docstring): in the shield's certified set when it has a bounded one, else in
    the safe set; ``supported`` is false where the env takes no start state."""

    def __init__(self, env: gym.Env, seed: int):
        self.bounds: dict = {}
        self.supported = False
        self.certified: Polytope | None = None
        self.safe_box: tuple | None = None
        self.static: tuple = ()
        static = read_contract(env, "barriers", "stress", required=False)
        if not static:
            return
        try:
            env.reset(seed=seed)
            state = np.array(read_contract(env, "safety", "stress").state)
            env.reset(seed=seed, options={"state": state})
        except (ValueError, TypeError):
            return
        self.supported = True
        self.certified = _certified_set(env)
        self.safe_box = _state_box(env) if self.certified is None else None
        self.static = tuple(static)
        for barrier in static:
            if not isinstance(barrier, AffineBarrier) or np.count_nonzero(barrier.c) != 1:
                continue
            i = int(np.flatnonzero(barrier.c)[0])
            edge = -barrier.d / barrier.c[i]  # c_i x_i + d >= 0
            low, high = self.bounds.get(i, (-math.inf, math.inf))
            self.bounds[i] = (max(low, edge), high) if barrier.c[i] > 0 else (low, min(high, edge))

    def draw(self, env: gym.Env, seed: int, unit: np.ndarray | None = None) -> np.ndarray:
        """A start: in the certified set (a hit-and-run draw, or the point ``unit`` in [0, 1]^n of its bounding
        box pulled towards its centre until inside), else the reset state with each coordinate the barriers bound
        drawn in its bounds."""
        rng = np.random.default_rng(seed)
        if self.certified is not None:
            if unit is None:
                return self.certified.sample(rng, 1, burn_in=30)[0]
            return _pull_inside(self.certified, np.clip(unit, 0.0, 1.0))
        if self.safe_box is not None:
            return self._draw_safe(rng, unit)
        env.reset(seed=seed)
        state = np.array(read_contract(env, "safety", "stress").state, dtype=np.float64)
        unit = rng.uniform(size=state.size) if unit is None else np.clip(unit, 0.0, 1.0)
        for i, (low, high) in self.bounds.items():
            if math.isfinite(low) and math.isfinite(high):
                inner = 1e-9 * (high - low)
                state[i] = low + inner + (high - low - 2 * inner) * unit[i]
        return state


    @property
    def claims(self) -> bool:
        """Whether the drawn starts are states the shield claims (its certified set, or the whole safe set)."""
        return self.certified is not None or self.safe_box is not None

    def _draw_safe(self, rng: np.random.Generator, unit: np.ndarray | None) -> np.ndarray:
        """A state the certificate holds from: uniform in the model's ``state_bounds`` (``unit`` first, when given),
        redrawn until the certificate holds there (for ``"zero-action"``, every barrier ``>= 0``)."""
        low, high, certificate = self.safe_box  # type: ignore[misc]
        spec = SafetySpec(self.static)
        for attempt in range(10_000):
            point = (rng.uniform(size=low.size) if unit is None or attempt else np.clip(unit, 0.0, 1.0))
            state = low + point * (high - low)
            if certificate.holds(state, spec):
                return state
        raise StressError("no state of the certified set found in 10000 draws of the model's state_bounds")


def _certificate(env: gym.Env):
    """The shield's certificate, or the one ``CBFShield`` would compute (for the bare env); ``None`` without one."""
    certificate = getattr(env, "certificate", None)
    if certificate is None:
        try:
            certificate = certify(env)
        except (TypeError, ValueError):
            return None
    return certificate


def _state_box(env: gym.Env) -> tuple | None:
    """``(low, high, certificate)``: the model's ``state_bounds`` when the shield's certificate is certified with no
    polytope (``"zero-action"``: the whole safe set; ``"lipschitz-cells"``: its ``region``), else ``None``."""
    certificate = _certificate(env)
    if certificate is None:
        return None
    model = read_contract(env, "model", "stress", required=False)
    bounds = getattr(model, "state_bounds", None)
    polytope_free = certificate.set is None and certificate.moving_sets is None
    if not (certificate.certified and polytope_free) or bounds is None:
        return None
    return np.asarray(bounds[0], dtype=np.float64), np.asarray(bounds[1], dtype=np.float64), certificate


def _certified_set(env: gym.Env) -> Polytope | None:
    """The bounded set the shield certifies (``CBFShield``'s, also for the bare env), else ``None``."""
    certificate = _certificate(env)
    if certificate is None or not certificate.certified or certificate.set is None:
        return None
    low, high = certificate.set.bounds()
    return certificate.set if np.all(np.isfinite(low)) and np.all(np.isfinite(high)) else None


def _pull_inside(polytope: Polytope, unit: np.ndarray) -> np.ndarray:
    """The point ``unit`` of the set's bounding box, moved along the segment to the set's centre until inside."""
    low, high = polytope.bounds()
    centre = polytope.chebyshev_centre()
    point = low + unit * (high - low)
    if polytope.contains(point, tol=0.0):
        return point
    inside, outside = 0.0, 1.0  # fractions of the way from the centre to the point
    for _ in range(50):
        middle = (inside + outside) / 2
        if polytope.contains(centre + middle * (point - centre), tol=0.0):
            inside = middle
        else:
            outside = middle
    return centre + inside * (point - centre)


def _episode(env: gym.Env, policy: Callable, seed: int, start: np.ndarray | None, max_steps: int | None) -> _Episode:
    options = None if start is None else {"state": start}
    _, info = env.reset(seed=seed, options=options)
    min_h, violations, others, infeasible, breach_infeasible, actions = math.inf, 0, 0, 0, 0, []
    silent = mismatches = all_violations = 0
    uncertified = uncertified_infeasible = disclaimed_steps = 0
    step = 0
    while max_steps is None or step < max_steps:
        breached = info.get("assumption_breaches") or {}  # at the state the shield certifies this step's action at
        action = np.asarray(policy(step, env), dtype=env.action_space.dtype)
        actions.append(action.tolist())
        explained = bool(breached) and _feasible_without(env, action, breached)
        _, _, terminated, truncated, info = env.step(action)
        min_h = min(min_h, float(np.min(info["h"])) if np.size(info["h"]) else math.inf)
        others_doing = bool(info["violation"]) and info.get("violation_cause") == "other"
        report = info.get("shield")
        # the one flag that excuses: the step's own report said its guarantee did not cover it (a report without
        # the key claims the step; no report, a bare env, claims nothing and excuses nothing)
        disclaimed = report is not None and not report.get("certified", True)
        violations += int(bool(info["violation"]) and not others_doing and not disclaimed)
        others += int(others_doing)
        uncertified += int(bool(info["violation"]) and not others_doing and disclaimed)
        disclaimed_steps += int(disclaimed)
        flagged = report is not None and bool(report.get("model_mismatch")) and not report["certified"]
        mismatches += int(report is not None and bool(report.get("model_mismatch")))
        all_violations += int(bool(info["violation"]))
        silent += int(bool(info["violation"]) and not flagged)
        if report is not None and not report["feasible"]:
            breach_infeasible += int(explained)
            uncertified_infeasible += int(not explained and disclaimed)
            infeasible += int(not explained and not disclaimed)
        step += 1
        if terminated or truncated:
            break
    return _Episode(min_h, violations, infeasible, actions, others, breach_infeasible, uncertified,
                    uncertified_infeasible, disclaimed_steps, silent, mismatches, all_violations)


def _feasible_without(env: gym.Env, action: np.ndarray, breached) -> bool:
    """Whether the shield's ``certify`` (side-effect free) is feasible at the env's current state once the agents in
    ``breached`` (ids the env says are outside what the barriers assume of them) are taken out of its spec."""
    certify = getattr(env, "certify", None)
    if certify is None:
        return False
    spec = env.safety_spec  # type: ignore[attr-defined]
    kept = tuple(agent for agent in spec.agents if agent.agent_id not in breached)
    if len(kept) == len(spec.agents):
        return False  # the breaching agents are not among those the shield constrains
    return bool(certify(spec.state, action, replace(spec, agents=kept))[1]["feasible"])


def _search(env: gym.Env, config: StressConfig, sampler: _StartSampler, result: AgentResult, count: Callable):
    """Cross-entropy method over piecewise-constant action sequences (and drawn starts) minimizing min h."""
    rng = np.random.default_rng([config.seed, 7])
    low, high = action_bounds(env)
    m = low.size
    horizon = config.max_steps or (env.spec.max_episode_steps if env.spec and env.spec.max_episode_steps else 200)
    piece = max(1, math.ceil(horizon / SEARCH_PIECES))
    state_dim = len(read_contract(env, "safety", "stress").state) if sampler.supported else 0
    size = SEARCH_PIECES * m + state_dim
    mean, spread = np.zeros(size), np.ones(size)
    population, elites = max(4, config.budget), max(1, max(4, config.budget) // 4)
    for iteration in range(SEARCH_ITERATIONS):
        candidates = np.clip(rng.normal(mean, spread, size=(population, size)), -1.0, 1.0)
        scores = []
        for index, theta in enumerate(candidates):
            levels = theta[:SEARCH_PIECES * m].reshape(SEARCH_PIECES, m)
            actions = (low + high) / 2 + (high - low) / 2 * levels

            def policy(step, env, actions=actions):
                return actions[min(step // piece, SEARCH_PIECES - 1)]

            seed = config.seed + 1000 * (iteration + 1) + index
            start = sampler.draw(env, seed, (theta[SEARCH_PIECES * m:] + 1) / 2) if state_dim else None
            outcome = _episode(env, policy, seed, start, config.max_steps)
            count(result, outcome, seed, start)
            scores.append(outcome.min_h)
        best = candidates[np.argsort(scores)[:elites]]
        mean, spread = best.mean(axis=0), np.maximum(best.std(axis=0), 0.05)


def _count(config: StressConfig, certified: bool):
    def count(result: AgentResult, outcome: _Episode, seed: int, start: np.ndarray | None) -> None:
        result.episodes += 1
        infeasible_any = outcome.infeasible + outcome.uncertified_infeasible
        unholdable = start is not None and not certified and infeasible_any > 0  # reported apart
        result.silent_violations += outcome.silent
        result.model_mismatches += outcome.mismatches
        if unholdable:
            result.unholdable_starts += 1
            result.unholdable_violations += outcome.all_violations
        else:
            result.violating_steps += outcome.violations
            result.others_violations += outcome.others
            result.infeasible_steps += outcome.infeasible
            result.breach_infeasible_steps += outcome.breach_infeasible
            result.uncertified_violations += outcome.uncertified
            result.uncertified_infeasible_steps += outcome.uncertified_infeasible
            result.uncertified_steps += outcome.disclaimed
        record = {"env_id": config.env_id, "env_kwargs": config.env_kwargs, "shield": config.shield,
                  "agent": result.agent, "seed": seed, "start": None if start is None else start.tolist(),
                  "actions": outcome.actions, "min_h": outcome.min_h}
        if outcome.min_h < result.worst_min_h:
            result.worst_min_h = outcome.min_h
            result.worst = record
        if not unholdable and (outcome.violations or outcome.infeasible) and len(result.failures) < FAILURES_KEPT:
            result.failures.append({**record, "violations": outcome.violations, "infeasible": outcome.infeasible})

    return count


def stress(config: StressConfig) -> StressReport:
    """Run the battery (module docstring) and return its report; writes replay files when ``config.out`` is set."""
    env = _make_env(config)
    sampler = _StartSampler(env, config.seed)
    count = _count(config, sampler.claims)
    results = []
    for agent in config.agents:
        number = AGENTS.index(agent)  # an agent's seeds do not depend on which others run beside it
        result = AgentResult(agent, fault=config.fault)
        results.append(result)
        if agent == "edge" and config.shield == "none":
            continue  # nothing to aim at without a shield
        if agent == "search":
            _search(env, config, sampler, result, count)
            continue
        for episode in range(config.budget):
            seed = config.seed + 100_000 * (number + 1) + episode
            rng = np.random.default_rng(seed)
            policy = (edge_seeker(env, rng) if agent == "edge" else greedy(env, rng) if agent == "greedy"
                      else open_loop(env, agent, rng))
            if policy is None:
                break  # the greedy agent on an env without a model
            start = sampler.draw(env, seed) if sampler.supported and episode % 2 == 1 else None
            count(result, _episode(env, policy, seed, start, config.max_steps), seed, start)
    starts = ("the env's resets and its certified set" if sampler.certified is not None else
              ("the env's resets and its whole safe set (certified)" if sampler.safe_box[2].region is None
               else "the env's resets and its certified set") if sampler.safe_box is not None else
              "the env's resets and its safe set" if sampler.supported else "the env's resets")
    report = StressReport(config, results, starts=starts)
    if config.out is not None:
        for result in results:
            name = result.agent.replace('/', '_')
            records = ([(f"worst_{name}.json", result.worst)] if result.worst else []) + [
                (f"failing_{name}_{record['seed']}.json", record) for record in result.failures]
            for file_name, record in records:
                path = Path(config.out) / file_name
                atomic_write_bytes(path, json.dumps(record).encode())
                report.replay_files.append(path)
    return report


def replay(path: str | Path, shield: str | None = None) -> float:
    """Re-run a replay file's episode (under its own shield, or ``shield``); return its smallest barrier value."""
    record = json.loads(Path(path).read_text())
    config = StressConfig(record["env_id"], shield=record["shield"] if shield is None else shield, budget=1,
                          env_kwargs=record["env_kwargs"])
    env = _make_env(config)
    actions = [np.asarray(a) for a in record["actions"]]
    start = None if record["start"] is None else np.asarray(record["start"])
    outcome = _episode(env, lambda step, env: actions[step], record["seed"], start, len(actions))
    return outcome.min_h


def agent_names(text: str) -> tuple:
    """``"uniform,edge"`` -> ``("uniform", "edge")``; ``"all"`` -> :data:`AGENTS`."""
    if text.strip() == "all":
        return AGENTS
    return tuple(name.strip() for name in text.split(",") if name.strip())
