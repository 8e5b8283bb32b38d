"""The shield contract: one wrapper, one filter protocol, one report.

A shield is :class:`ShieldWrapper` around an :class:`ActionFilter`. The wrapper is the one place that

* finds what the filter reads of the env (:mod:`safe_envs.spec`'s contract, through the wrapper stack),
* validates the agent's action (finite, of the action space's size, clipped into its bounds),
* asks the filter to certify it at the current state, steps the env with the *certified* action, lets a
  learning filter observe the transition, counts interventions and infeasible steps,
* puts the filter's :class:`ShieldReport` in ``info["shield"]`` (with the running counts, and ``certified``:
  whether the shield's :class:`~shields.certificate.Certificate` holds from the step's state on), the env's
  own reward in ``info["env_reward"]`` and the action it sent below it, in its own action space (the agent's
  units), in ``info["executed_action"]`` (what :mod:`shields.integrations.training_modes` trains on).

A filter does the maths and works without an env: ``certify(state, action, spec) -> (u_safe, report)`` with a
:class:`~safe_envs.spec.SafetySpec`, ``reset()`` at every episode, ``observe(state, action, next_spec)`` after
every step when ``learns`` is true. Every filter executes its action in the action space's dtype and checks
the *executed* action against its rows (:func:`verified_action`): when it fails, the slack QP, and failing
that the backup action, and ``feasible=False`` in the report.

Example:
    >>> import gymnasium as gym, numpy as np, safe_envs
    >>> from shields import CBFFilter
    >>> env = gym.make("LinearExploration-v0")
    >>> space = env.action_space
    >>> shield = ShieldWrapper(env, CBFFilter(env.unwrapped.model, space.low, space.high))
    >>> obs, info = shield.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = shield.step(np.array([5.0], dtype=np.float32))
    >>> sorted(info["shield"]) == sorted(REPORT_KEYS)
    True
"""

from __future__ import annotations

import math
import time
import warnings
from typing import Any, NotRequired, Protocol, TypedDict, cast

import gymnasium as gym
import numpy as np

from safe_envs.base import InfoDict
from safe_envs.spec import SafetySpec, contract_provider, read_contract
from safe_envs.validation import ActionCheck, clip_into
from shields.certificate import Certificate, UncertifiedShieldWarning, no_certificate
from shields.core.errors import InvalidActionError
from shields.core.qp import ProjectionQP, holds
from shields.core.tolerances import SOLUTION_MARGIN
from shields.monitor import ModelMismatchWarning, ModelMonitor, model_monitor
from shields.transforms import ActionTransform, find_action_transform

__all__ = [
    "ActionFilter",
    "FilterInputCheck",
    "BatchShieldReport",
    "REPORT_KEYS",
    "InfoReport",
    "ShieldReport",
    "ShieldWrapper",
    "checked_penalty",
    "execute",
    "float_margin",
    "make_report",
    "report_row",
    "report_rows",
    "verified_action",
    "warn_uncertified",
]


class ShieldReport(TypedDict):
    """``info["shield"]``: what a shield did at one step. The same keys from every shield (:data:`REPORT_KEYS`).

    The learning and multi-agent shields add the keys marked ``NotRequired`` (their docstrings say which).
    """

    u_nominal: np.ndarray  # the agent's action, after clipping into the bounds and rounding to the dtype
    u_safe: np.ndarray  # the executed action
    intervened: bool  # u_safe != u_nominal
    correction: float  # ||u_safe - u_nominal||
    feasible: bool  # every row holds at the executed action, with the rounding margin, checked after rounding
    solve_time_s: float  # wall time of the certification (s)
    solver: str  # the path that produced u_safe: "none" (nominal passed), "closed-form", "daqp", ...
    min_residual: float  # min over rows of G u_safe - b (inf without rows)
    interventions: NotRequired[int]  # running count of the wrapper (set by ShieldWrapper)
    infeasible_steps: NotRequired[int]  # running count of the wrapper (set by ShieldWrapper)
    certified: NotRequired[bool]  # the shield's certificate holds from this step's state on (set by ShieldWrapper)
    rate_bound_ok: NotRequired[bool]  # between_samples: the step kept the declared rate bound (filters.between_samples)
    model_residual: NotRequired[float]  # the env's next state against the model's prediction (shields.monitor)
    model_mismatch: NotRequired[bool]  # model_residual > 1: beyond the declared bound (or not finite)
    model_mismatches: NotRequired[int]  # running count of the wrapper's mismatching steps
    # CBFShield on a nonlinear model (shields.filters.nonlinear)
    iterations: NotRequired[int]
    # ARCBFShield
    clf_relaxation: NotRequired[float]
    bound: NotRequired[str]
    error_bound: NotRequired[float]
    identifier_rank: NotRequired[int]
    identifier_rank_ok: NotRequired[bool]
    identifier_stack: NotRequired[int]
    identifier_sigma_min: NotRequired[float]
    # LZCBFShield
    agents: NotRequired[dict]
    watched: NotRequired[list]
    relaxed: NotRequired[list]  # agents whose (4.14) rows were dropped for their viable sets' rows
    unmet: NotRequired[list]  # on an infeasible step, the agents whose rows the executed action does not meet
    # InfoGapCBFShield
    renegotiations: NotRequired[int]
    neighbour_pairs: NotRequired[int]
    horizon: NotRequired[float]
    pair_horizons: NotRequired[np.ndarray]  # (N, N): each pair's horizon; inf for pairs with no rows
    bounds_covered: NotRequired[bool]  # every pair's horizon covers the env's declared error bounds


REPORT_KEYS = ("u_nominal", "u_safe", "intervened", "correction", "feasible", "solve_time_s", "solver",
               "min_residual", "interventions", "infeasible_steps", "certified", "model_residual", "model_mismatch",
               "model_mismatches")
"""The keys every shield's ``info["shield"]`` has, the vector shields' included."""


class BatchShieldReport(TypedDict):
    """The batched shields' report: :class:`ShieldReport`'s keys, each an array over the sub-envs."""

    u_nominal: np.ndarray
    u_safe: np.ndarray
    intervened: np.ndarray
    correction: np.ndarray
    feasible: np.ndarray
    solve_time_s: np.ndarray
    solver: np.ndarray
    min_residual: np.ndarray


class InfoReport(InfoDict):
    """A :class:`ShieldReport` as the shields put it in ``info["shield"]``: a ``dict`` with a cheaper deep copy
    (SB3's ``DummyVecEnv`` deep-copies every step's infos). It is a :class:`safe_envs.base.InfoDict`, as the envs' own
    ``info`` is, and copies as one: immutable values shared, numeric arrays copied (one copy of an array that appears
    twice), anything else deep-copied; it pickles as a plain ``dict``.
    """

    __slots__ = ()


def checked_penalty(owner: str, value: Any) -> float:
    """The intervention penalty ``k`` as a float; ``ValueError`` naming ``owner`` unless it is a finite number >= 0."""
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise ValueError(f"{owner}: intervention_penalty must be >= 0, got {value!r}")
    return float(value)


def make_report(u_nominal: np.ndarray, u_safe: np.ndarray, feasible: bool, start: float, solver: str,
                min_residual: float) -> ShieldReport:
    """The report of one certification (``start`` is the ``perf_counter`` at the call)."""
    difference = (u_safe - u_nominal).ravel()
    correction = math.sqrt(float(difference.dot(difference)))  # np.linalg.norm's own sum, without its wrapper
    return {
        "u_nominal": u_nominal,
        "u_safe": u_safe,
        "intervened": bool(correction > 0.0),
        "correction": correction,
        "feasible": bool(feasible),
        "solve_time_s": time.perf_counter() - start,
        "solver": solver,
        "min_residual": min_residual,
    }


def report_rows(batch: BatchShieldReport, interventions: np.ndarray, infeasible_steps: np.ndarray,
                certified: np.ndarray, residuals: np.ndarray | None = None, mismatches: np.ndarray | None = None,
                mismatch_counts: np.ndarray | None = None) -> list[ShieldReport]:
    """Every sub-env's :func:`report_row` at once: each field read out of its array in one call (``tolist``, or
    iteration for the per-env action rows), the same values and types as indexing it per sub-env. The model
    monitor's columns default to no monitor (NaN, ``False``, 0)."""
    count = len(batch["feasible"])
    residuals = np.full(count, np.nan) if residuals is None else residuals
    mismatches = np.zeros(count, dtype=bool) if mismatches is None else mismatches
    mismatch_counts = np.zeros(count, dtype=np.int64) if mismatch_counts is None else mismatch_counts
    columns = zip(batch["u_nominal"], batch["u_safe"], batch["intervened"].tolist(), batch["correction"].tolist(),
                  batch["feasible"].tolist(), batch["solve_time_s"].tolist(), batch["solver"].tolist(),
                  batch["min_residual"].tolist(), np.asarray(interventions).tolist(),
                  np.asarray(infeasible_steps).tolist(), np.asarray(certified).tolist(),
                  np.asarray(residuals).tolist(), np.asarray(mismatches).tolist(), np.asarray(mismatch_counts).tolist())
    return [cast(ShieldReport, InfoReport({
        "u_nominal": u_nominal, "u_safe": u_safe, "intervened": bool(intervened), "correction": float(correction),
        "feasible": bool(feasible), "solve_time_s": float(solve_time), "solver": str(solver),
        "min_residual": float(residual), "interventions": int(count), "infeasible_steps": int(infeasible),
        "certified": bool(held), "model_residual": float(model_residual), "model_mismatch": bool(mismatch),
        "model_mismatches": int(mismatch_count)}))
        for (u_nominal, u_safe, intervened, correction, feasible, solve_time, solver, residual, count, infeasible,
             held, model_residual, mismatch, mismatch_count) in columns]


def report_row(batch: BatchShieldReport, e: int, interventions: int, infeasible_steps: int,
               certified: bool, residual: float = math.nan, mismatch: bool = False,
               mismatch_count: int = 0) -> ShieldReport:
    """Sub-env ``e``'s :class:`ShieldReport` from a batched one, with its running counts and the model monitor's
    keys (an :class:`InfoReport`, as the single shields give it)."""
    return cast(ShieldReport, InfoReport({
        "u_nominal": batch["u_nominal"][e],
        "u_safe": batch["u_safe"][e],
        "intervened": bool(batch["intervened"][e]),
        "correction": float(batch["correction"][e]),
        "feasible": bool(batch["feasible"][e]),
        "solve_time_s": float(batch["solve_time_s"][e]),
        "solver": str(batch["solver"][e]),
        "min_residual": float(batch["min_residual"][e]),
        "interventions": int(interventions),
        "infeasible_steps": int(infeasible_steps),
        "certified": bool(certified),
        "model_residual": float(residual),
        "model_mismatch": bool(mismatch),
        "model_mismatches": int(mismatch_count),
    }))


class ActionFilter(Protocol):
    """What a shield's filter does; every filter of :mod:`shields` is one, and works without an env."""

    learns: bool
    """Whether :meth:`observe` must be called after every step (the learning filters)."""

    def certify(self, state: Any, action: np.ndarray, spec: SafetySpec) -> tuple[np.ndarray, ShieldReport]:
        """The safe action nearest ``action`` (flat, finite, inside the bounds) and the step's report."""
        ...

    def reset(self) -> None:
        """Forget what depends on the episode (warm starts, negotiated shares, per-episode learning)."""
        ...

    def observe(self, state: Any, action: np.ndarray, next_spec: SafetySpec) -> None:
        """The transition from ``state`` under the executed ``action`` to ``next_spec`` (learning filters)."""
        ...


class FilterInputCheck:
    """What every public filter checks of the action it is given, as :class:`ShieldWrapper` checks the agent's:
    finite and of the bounds' size (:class:`~shields.InvalidActionError` otherwise), then clipped into the bounds.
    A filter's ``certify`` checks and calls its ``certify_checked``; the wrapper, which has checked the action
    already, calls ``certify_checked`` itself. (A NaN state is not refused: the filters flag it infeasible and never
    pass its action, as tested.)"""

    def __init__(self, owner: str, low: np.ndarray, high: np.ndarray):
        low = np.asarray(low, dtype=np.float64).reshape(-1)
        high = np.asarray(high, dtype=np.float64).reshape(-1)
        self.action = ActionCheck(owner, gym.spaces.Box(low, high, dtype=np.float64), InvalidActionError)

    def __call__(self, action: Any) -> np.ndarray:
        return self.action(action)


def float_margin(dtype: Any, low: np.ndarray, high: np.ndarray) -> float:
    """Two ulps of ``dtype`` at the size of the action bounds: the rows are tightened by this (times ``|G|``) so
    that the action still satisfies them once rounded to the dtype it is executed in."""
    dtype = np.dtype(dtype)
    eps = float(np.finfo(dtype).eps) if dtype.kind == "f" else 0.0
    return max(2.0 * eps * float(max(np.max(np.abs(low)), np.max(np.abs(high)), 1.0)), SOLUTION_MARGIN)


def execute(u: np.ndarray, low: np.ndarray, high: np.ndarray, dtype: Any) -> np.ndarray:
    """``u`` as executed: rounded to ``dtype`` and clipped into the bounds in that dtype (``low``, ``high`` already
    in ``dtype`` skip their rounding)."""
    typed = u.astype(dtype)
    if low.dtype != typed.dtype:
        low, high = low.astype(typed.dtype), high.astype(typed.dtype)
    return clip_into(typed, low, high)


def verified_action(qp: ProjectionQP, u_nominal: np.ndarray, G: np.ndarray, b: np.ndarray, margin: float,
                    dtype: Any, executor: ActionTransform | None = None) -> tuple[np.ndarray, bool, str]:
    """Check, solve, tighten, re-verify: ``(u_exec, feasible, solver)`` for the rows ``G u >= b``.

    The nominal action passes unchanged when its rows hold with the rounding margin
    (:func:`shields.core.qp.holds`: no tolerance on the unsafe side); otherwise the QP is solved on rows
    tightened by ``margin |G|`` (see :func:`float_margin`), its answer executed in ``dtype`` and checked
    again against the untightened rows. The QP itself falls back to the slack QP and the backup action.
    With an ``executor`` (action wrappers below the shield, :mod:`shields.transforms`), "executed" is what
    the wrappers make of the action: that is what is checked, and returned (float64, model units).
    """
    low, high = qp.bounds_in(dtype)

    def executed(u: np.ndarray) -> np.ndarray:
        return execute(u, low, high, dtype) if executor is None else executor.execute(u)

    passed = executed(u_nominal)  # the nominal is already in the dtype: without wrappers this is a no-op
    if holds(passed.astype(np.float64), G, b, qp.low, qp.high):
        return passed, True, "none"
    u, status = qp.solve(u_nominal, G, b + margin * np.abs(G).sum(axis=1))
    u_exec = executed(u)
    return u_exec, status.feasible and holds(u_exec.astype(np.float64), G, b, qp.low, qp.high), status.solver


def warn_uncertified(name: str, certificate: Certificate) -> None:
    """Emit the :class:`~shields.certificate.UncertifiedShieldWarning` when ``certificate`` is refuted (a proof
    was attempted and failed, or a sample found a state without a safe action); nothing for a certified one, a
    sample that found none, or no certificate at all."""
    if certificate.method == "none" or certificate.certified or (certificate.method == "sampled"
                                                                   and certificate.counterexample is None):
        return
    where = ("" if certificate.counterexample is None else
             f" at the state {np.array2string(certificate.counterexample, precision=4)} (rows in conflict: "
             f"{'; '.join(certificate.conflicting_rows)})")
    warnings.warn(f"{name}: the QP is not proven feasible on the set the shield keeps: {certificate.reason}{where}. "
                  f"info['shield']['certified'] is False; see shields.certify and shields.certified_gains",
                  UncertifiedShieldWarning, stacklevel=4)


def _check_shieldable(env: gym.Env, name: str) -> tuple[Any, ActionTransform]:
    """The layer that provides ``safety`` and the action transform below the shield; ``TypeError`` unless ``env``
    has ``safety``, a Box action space and only affine action wrappers below the shield."""
    source = contract_provider(env, "safety", name)
    if not isinstance(env.action_space, gym.spaces.Box):
        raise TypeError(f"{name} needs a Box action space, got {env.action_space}")
    return source, find_action_transform(env, name)


class ShieldWrapper(gym.Wrapper):
    """Any :class:`ActionFilter` as a shield around any env with ``.safety`` (see the module docstring).

    Args:
        env: the env to protect (its ``safety`` may come from any layer of its wrapper stack).
        filter: the filter that certifies each action.
        intervention_penalty: ``k`` in ``reward - k ||u_safe - u_nom||^2``, default 0 (reward unchanged).
        certificate: where the filter's QP is proven feasible (:mod:`shields.certificate`); default: none.
            A refuted one (a counterexample found) raises :class:`~shields.certificate.UncertifiedShieldWarning`.
        monitor: what checks each next state the env reports against the model (:mod:`shields.monitor`);
            default: the monitor of the filter's ``model`` when it has one, else none (``model_residual`` is
            then NaN and ``model_mismatch`` ``False``).

    Action wrappers below the shield (``RescaleAction``, ``ClipAction``, :mod:`shields.transforms`) are
    composed: build the filter on :meth:`check_env`'s ``model_space`` (the model's units), and the wrapper maps
    the agent's action into it and the certified action back; ``info["shield"]``'s actions are in model units.

    Raises:
        TypeError: when no layer of ``env`` has ``.safety``, the action space is not a ``Box``, an action
            wrapper below the shield is not affine, or another shield lies below it.
        ValueError: on a NaN, inf or wrong-shaped action (naming the shield and showing the action).
    """

    replaces_actions = True
    """A shield below another would replace the action the outer one certified: shields refuse that
    (:func:`shields.transforms.find_action_transform`)."""

    def __init__(self, env: gym.Env, filter: ActionFilter, intervention_penalty: float = 0.0,
                 certificate: Certificate | None = None, monitor: ModelMonitor | None = None):
        name = type(self).__name__
        self._safety_source, self.transform = _check_shieldable(env, name)
        gym.Wrapper.__init__(self, env)
        penalty = checked_penalty(name, intervention_penalty)
        self.filter = filter
        if not self.transform.identity:
            if not hasattr(filter, "executor"):
                raise TypeError(f"{name}: {type(filter).__name__} cannot work through action wrappers; put the "
                                f"shield below them")
            composable = cast(Any, filter)  # the filters of shields: CBFFilter, ARCBFFilter, LZCBFFilter
            composable.executor = self.transform
            composable._ulp = max(float(composable._ulp), self.transform.margin)
        self.intervention_penalty = penalty
        self.action_check = ActionCheck(name, env.action_space, InvalidActionError)  # type: ignore[arg-type]
        self._action_shape = env.action_space.shape  # as the action check, fixed at construction
        self.interventions = 0
        self.infeasible_steps = 0
        self.model_mismatches = 0
        self.monitor = monitor if monitor is not None else model_monitor(
            getattr(filter, "model", None), read_contract(env, "model_error", name, required=False))
        self._mismatch = False  # the last step's next state left the model's bound: certified=False until back
        self._warned_mismatch = False  # one ModelMismatchWarning per episode
        self.certificate = certificate or no_certificate(f"{type(filter).__name__} has no feasibility certificate")
        warn_uncertified(name, self.certificate)

    @staticmethod
    def check_env(env: gym.Env, name: str) -> ActionTransform:
        """The action transform below the shield (its ``model_space`` is where the filter works); raises
        ``TypeError`` unless ``env`` can be shielded at all (``.safety``, a Box action space, affine wrappers)."""
        return _check_shieldable(env, name)[1]

    @property
    def safety_spec(self) -> SafetySpec:
        """The env's current :class:`~safe_envs.spec.SafetySpec` (from the layer that provides it)."""
        return self._safety_source.safety

    def certify(self, state: Any, action: Any, spec: SafetySpec | None = None) -> tuple[np.ndarray, ShieldReport]:
        """Validate ``action`` and certify it at ``state`` (``spec`` default: the env's current one).

        The action is in the shield's units; the answer in the model's (see the class docstring).
        """
        return self._filter_certify()(state, self._to_model(self.action_check(action)),
                                      self.safety_spec if spec is None else spec)

    def _filter_certify(self):
        """The filter's certification of an action this wrapper has checked already: its ``certify_checked`` where
        it has one (its ``certify`` would check the action again), else its ``certify``."""
        return getattr(self.filter, "certify_checked", self.filter.certify)

    def _to_model(self, action: np.ndarray) -> np.ndarray:
        return action if self.transform.identity else self.transform.to_model(action)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self.filter.reset()
        self._mismatch = self._warned_mismatch = False
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        spec = self._safety_source.safety
        state = spec.state
        u_safe, report = self._filter_certify()(state, self._to_model(self.action_check(action)), spec)
        self.interventions += int(report["intervened"])
        self.infeasible_steps += int(not report["feasible"])
        report["interventions"] = self.interventions
        report["infeasible_steps"] = self.infeasible_steps
        if "certified" not in report:  # a filter that tracks its own certificate's conditions reports them itself
            report["certified"] = self.certificate.holds(state, spec)
        if self._mismatch:  # the model was contradicted and has not been confirmed since
            report["certified"] = False
        sent = u_safe if self.transform.identity else self.transform.outer(u_safe)
        if sent.shape != self._action_shape:
            sent = sent.reshape(self._action_shape)
        obs, reward, terminated, truncated, info = self.env.step(sent)
        next_spec = self._safety_source.safety if self.filter.learns or self.monitor is not None else None
        if self.filter.learns:
            self.filter.observe(state, u_safe, cast(SafetySpec, next_spec))
        self._monitor(report, state, u_safe, next_spec)
        info.setdefault("env_reward", float(reward))
        info["executed_action"] = sent
        if self.intervention_penalty:
            reward = float(reward) - self.intervention_penalty * report["correction"] ** 2
        info["shield"] = InfoReport(report)
        return obs, reward, terminated, truncated, info

    def _monitor(self, report: ShieldReport, state: np.ndarray, u_safe: np.ndarray,
                 next_spec: SafetySpec | None) -> None:
        """The model monitor's keys of ``report`` for the step just taken (:mod:`shields.monitor`)."""
        if self.monitor is None or next_spec is None:
            report["model_residual"], report["model_mismatch"] = math.nan, False
            report["model_mismatches"] = self.model_mismatches
            return
        residual, informative = self.monitor.assess(state, u_safe, next_spec.state)
        contradicted = not residual <= 1.0
        # a contradicted model stays flagged until an informative step agrees with it: a step the model predicts
        # to stand still agrees with a frozen sensor as well as with the truth (ModelMonitor.assess)
        mismatch = contradicted or (self._mismatch and not informative)
        if mismatch:
            self.model_mismatches += 1
            report["certified"] = False
        if contradicted:
            if not self._warned_mismatch:
                self._warned_mismatch = True
                predicted = self.monitor.predict(np.asarray(state, dtype=np.float64),
                                                 np.asarray(u_safe, dtype=np.float64))[0]
                warnings.warn(f"{type(self).__name__}: the env's next state {np.asarray(next_spec.state).tolist()} "
                              f"left what its model allows ({self.monitor.description}) from the state "
                              f"{np.asarray(state).tolist()} under {np.asarray(u_safe).tolist()}: predicted "
                              f"{predicted.tolist()}, residual {residual:.3g} times the bound. A wrong model, "
                              f"unmodelled dynamics or a stale state: info['shield']['certified'] is False until "
                              f"the states agree with the model again (warned once per episode)",
                              ModelMismatchWarning, stacklevel=2)
        self._mismatch = mismatch
        report["model_residual"], report["model_mismatch"] = residual, mismatch
        report["model_mismatches"] = self.model_mismatches
