"""``compare``: train SB3 algorithms on one env with and without shields, over seeds, and report.

The sweep is every (algorithm, shield, seed) of a :class:`CompareConfig`. Finished runs on disk (same configuration,
files intact, see :mod:`safeshield.storage`) are skipped, so re-running the same command after an
interruption redoes only what is missing; the summary and plots are then rebuilt from disk. A failing run
is reported with its seed and error and does not stop the others.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import gymnasium as gym

from safeshield.backends import run_local, run_ray
from safeshield.hyperparams import (
    LAGRANGIANS,
    accepted_hyperparams,
    algorithm_class,
    default_env_kwargs,
    default_hyperparams,
    default_steps,
    validate_hyperparams,
)
from safeshield.plots import plot_directory
from safeshield.progress import SweepProgress
from safeshield.run import RunSpec, expected_steps
from safeshield.storage import commit_run, finished_manifest, remove_partials
from safeshield.summary import format_table, load_runs, summarize, write_summary
from shields.registry import check_applicable

__all__ = ["CompareConfig", "ConfigError", "SweepResult", "compare", "plan_runs"]


class ConfigError(ValueError):
    """A compare configuration that cannot run (unknown env, shield not applicable, bad numbers)."""


@dataclass
class CompareConfig:
    """What ``safeshield compare`` runs.

    Attributes:
        env_id: Gymnasium id of the env (``safe_envs`` ids need no prefix).
        algo: the algorithm (PPO, SAC, TD3, A2C, DDPG, PPOLagrangian, SACLagrangian), or a tuple of several: every
            one is trained under every shield.
        shields: shields to compare; ``"none"`` (the unshielded baseline) is always included.
        seeds: number of seeds, ``seed_start, seed_start + 1, ...``.
        steps: training steps per run (``None``: the table's quick budget for ``algo``).
        out: output directory.
        seed_start: first seed.
        eval_episodes: evaluation episodes per run.
        hyperparams: overrides of the table's SB3 hyperparameters (with several algorithms, each key goes to the
            algorithms that take it; a key none takes is an error).
        cost_limit: the comparison's budget of expected cost per episode: the Lagrangian algorithms' ``cost_limit``,
            and the budget against which every run's evaluation episodes are counted (``episodes over budget``).
            ``None``: the Lagrangians' own (5), and no budget for the others.
        env_kwargs: overrides of the table's env arguments.
        workers: runs at a time (local processes or Ray tasks); ``None``: the number of cores.
        backend: ``"local"`` or ``"ray"``.
        ray_address: passed to ``ray.init`` (``None``: ``RAY_ADDRESS``, a cluster on this machine, or a new one).
        deterministic: single-threaded deterministic torch: the same seed gives the same records, bit for bit.
        quiet: no progress bars.
        baselines: ``agents`` controllers (e.g. ``"lqr"``, ``"safe-off-policy"``) evaluated beside the trained
            policies, under every shield of the sweep and for every seed (no SB3 training).
        shield_modes: what the learner trains on under each shield (:mod:`shields.integrations.training_modes`): any of
            ``"proposed"`` (default), ``"executed"``, ``"penalty"``; each mode is its own configuration.
        penalties: the intervention penalties ``k`` that ``"penalty"`` sweeps, one configuration each.
        n_envs: sub-envs each run trains on at once (:func:`safeshield.run.make_train_env`).
    """

    env_id: str = "LaneKeeping-v0"
    algo: str | tuple = "PPO"
    shields: tuple = ("cbf",)
    seeds: int = 3
    steps: int | None = None
    out: Path = Path("results")
    seed_start: int = 0
    eval_episodes: int = 10
    hyperparams: dict = field(default_factory=dict)
    env_kwargs: dict = field(default_factory=dict)
    workers: int | None = None
    backend: str = "local"
    ray_address: str | None = None
    deterministic: bool = False
    quiet: bool = False
    baselines: tuple = ()
    shield_modes: tuple = ("proposed",)
    penalties: tuple = (0.1, 1.0, 10.0)
    n_envs: int = 1
    cost_limit: float | None = None

    @property
    def algorithms(self) -> tuple:
        """The algorithms of the sweep, in order, each once."""
        return tuple(dict.fromkeys((self.algo,) if isinstance(self.algo, str) else self.algo))


@dataclass
class SweepResult:
    """What a sweep did: run names by outcome, the summary rows, the files written."""

    ran: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    failed: dict = field(default_factory=dict)
    summary: list = field(default_factory=list)
    table: str = ""
    plots: list = field(default_factory=list)
    interrupted: bool = False


def _positive(name: str, value, allow_zero: bool = False) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < (0 if allow_zero else 1):
        raise ConfigError(f"{name} must be an integer >= {0 if allow_zero else 1}, got {value!r}")


def plan_runs(config: CompareConfig) -> list[RunSpec]:
    """Validate ``config`` and return its runs (raises :class:`ConfigError` naming what is wrong)."""
    import safe_envs  # noqa: F401 - registers the ids

    _positive("seeds", config.seeds)
    _positive("eval_episodes", config.eval_episodes)
    _positive("seed_start", config.seed_start, allow_zero=True)
    _positive("n_envs", config.n_envs)
    if config.steps is not None:
        _positive("steps", config.steps)
    if config.workers is not None:
        _positive("workers", config.workers)
    if config.backend not in ("local", "ray"):
        raise ConfigError(f"backend must be 'local' or 'ray', got {config.backend!r}")
    import importlib.util

    for module in ("stable_baselines3", "tensorboard", "matplotlib"):
        if importlib.util.find_spec(module) is None:
            raise ConfigError(f"compare needs {module}: pip install 'safe-cbf-shields[compare]'")
    hyperparams = _hyperparams(config)
    env_kwargs = {**default_env_kwargs(config.env_id), **config.env_kwargs}
    try:
        env = gym.make(config.env_id, **env_kwargs)
    except gym.error.Error as error:
        raise ConfigError(f"cannot make env {config.env_id!r}: {error}") from None
    except TypeError as error:
        raise ConfigError(f"bad env argument for {config.env_id}: {error}") from None
    try:
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ConfigError(f"{config.env_id} has action space {env.action_space}; compare needs a Box")
        shields = ("none",) + tuple(name for name in dict.fromkeys(config.shields) if name != "none")
        for name in shields:
            try:
                check_applicable(name, env)
            except ValueError as error:
                raise ConfigError(str(error)) from None
    finally:
        env.close()
    _check_training_modes(config, shields)
    from agents.registry import CONTROLLERS

    unknown = [name for name in config.baselines if name not in CONTROLLERS]
    if unknown:
        raise ConfigError(f"unknown baseline {', '.join(map(repr, unknown))}; known: {', '.join(CONTROLLERS)}")
    seeds = range(config.seed_start, config.seed_start + config.seeds)
    runs = [
        RunSpec(env_id=config.env_id, algo=algo, shield=shield, seed=seed,
                steps=config.steps if config.steps is not None else default_steps(algo),
                eval_episodes=config.eval_episodes, hyperparams=hyperparams[algo], env_kwargs=env_kwargs,
                shield_kwargs=shield_kwargs, shield_mode=mode, deterministic=config.deterministic,
                n_envs=config.n_envs, cost_limit=config.cost_limit)
        for algo in config.algorithms
        for shield in shields
        for mode, shield_kwargs in _training_modes(config, shield)
        for seed in seeds
    ]
    runs += [
        RunSpec(env_id=config.env_id, algo=name, shield=shield, seed=seed, steps=0, eval_episodes=config.eval_episodes,
                env_kwargs=env_kwargs)
        for name in dict.fromkeys(config.baselines)
        for shield in shields
        for seed in seeds
    ]
    return runs


def _hyperparams(config: CompareConfig) -> dict[str, dict]:
    """Each algorithm's hyperparameters: the table's, the overrides it takes, and the comparison's budget for the
    Lagrangians; :class:`ConfigError` for an unknown algorithm, a bad budget or an override no algorithm takes."""
    algorithms = config.algorithms
    if not algorithms:
        raise ConfigError("no algorithm given")
    limit = config.cost_limit
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, (int, float))
                              or not math.isfinite(limit) or limit < 0):
        raise ConfigError(f"cost_limit must be a finite number >= 0, got {limit!r}")
    out = {}
    try:
        for algo in algorithms:
            algorithm_class(algo)
            overrides = (config.hyperparams if len(algorithms) == 1 else
                         {k: v for k, v in config.hyperparams.items() if k in accepted_hyperparams(algo)})
            out[algo] = {**default_hyperparams(algo), **overrides}
            if limit is not None and algo in LAGRANGIANS:
                out[algo]["cost_limit"] = float(limit)
            validate_hyperparams(algo, out[algo])
    except ValueError as error:
        raise ConfigError(str(error)) from None
    taken = set().union(*(accepted_hyperparams(algo) for algo in algorithms))
    unused = sorted(set(config.hyperparams) - taken)
    if unused:
        raise ConfigError(f"no algorithm of {', '.join(algorithms)} takes the hyperparameter "
                          f"{', '.join(map(repr, unused))}")
    return out


def _training_modes(config: CompareConfig, shield: str) -> list[tuple[str, dict]]:
    """``(mode, shield_kwargs)`` of each configuration of ``shield`` (the unshielded baseline has one)."""
    if shield == "none":
        return [("proposed", {})]
    modes: list[tuple[str, dict]] = []
    for mode in dict.fromkeys(config.shield_modes):
        if mode == "penalty":
            modes += [("penalty", {"intervention_penalty": float(k)}) for k in dict.fromkeys(config.penalties)]
        else:
            modes.append((mode, {}))
    return modes


def _check_training_modes(config: CompareConfig, shields) -> None:
    from shields.registry import SHIELD_MODES, SHIELDS

    unknown = [mode for mode in config.shield_modes if mode not in SHIELD_MODES]
    if not config.shield_modes or unknown:
        raise ConfigError(f"unknown shield mode {', '.join(map(repr, unknown)) or '(none given)'}; "
                          f"choose from {', '.join(SHIELD_MODES)}")
    if "penalty" in config.shield_modes:
        bad = [k for k in config.penalties if not (isinstance(k, (int, float)) and not isinstance(k, bool)
                                                   and math.isfinite(k) and k > 0)]
        if not config.penalties or bad:
            raise ConfigError(f"penalties must be finite numbers > 0, got {list(config.penalties)!r}")
    if set(config.shield_modes) - {"proposed"}:
        passive = [name for name in shields if name != "none" and not SHIELDS[name].filters_actions]
        if passive:
            raise ConfigError(f"shield mode(s) {', '.join(m for m in config.shield_modes if m != 'proposed')} need "
                              f"a shield that changes the action; {', '.join(passive)} only shapes the reward")


def _workers(config: CompareConfig) -> int:
    return config.workers if config.workers is not None else max(1, os.cpu_count() or 1)


def compare(config: CompareConfig) -> SweepResult:
    """Run the sweep of ``config`` (skipping finished runs), then write ``summary.csv`` and the plots.

    Returns a :class:`SweepResult`; raises :class:`ConfigError` before any work on a bad config.
    ``KeyboardInterrupt`` stops the workers and returns with ``interrupted=True``; what finished is kept.
    """
    specs = plan_runs(config)
    out = Path(config.out)
    runs_dir = out / "runs"
    remove_partials(runs_dir)
    result = SweepResult()
    todo: list = []
    for spec in specs:
        manifest, _ = finished_manifest(runs_dir / spec.name, spec.config_hash)
        (result.skipped if manifest is not None else todo).append(spec if manifest is None else spec.name)
    workers = min(_workers(config), max(len(todo), 1))
    threads = max(1, (os.cpu_count() or 1) // workers)
    todo = [replace(spec, torch_threads=threads) for spec in todo]
    by_name = {spec.name: spec for spec in todo}
    progress = SweepProgress(sum(expected_steps(spec) for spec in todo), len(todo), quiet=config.quiet)
    for name in result.skipped:
        progress.write(f"skip {name}: finished earlier")

    def on_event(kind: str, name: str, payload) -> None:
        if kind == "start":
            progress.start(name, payload)
        elif kind == "progress":
            progress.advance(name, payload)
        elif kind == "done":
            spec = by_name[name]
            manifest = {"config": spec.config, "config_hash": spec.config_hash, "result": payload["result"],
                        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
            commit_run(runs_dir, name, payload["files"], manifest)
            progress.advance(name, expected_steps(spec))
            progress.finish(name)
            result.ran.append(name)
        elif kind == "failed":
            progress.finish(name)
            result.failed[name] = payload
            progress.write(f"FAILED {name} (seed {by_name[name].seed}): {payload}")

    try:
        if todo:
            if config.backend == "ray":
                run_ray(todo, workers, on_event, address=config.ray_address)
            else:
                run_local(todo, workers, on_event)
    except KeyboardInterrupt:
        result.interrupted = True
    finally:
        progress.close()
    records = load_runs(out, names={spec.name for spec in specs})
    result.summary = summarize(records)
    if records:
        write_summary(out, result.summary)
        result.plots = plot_directory(out, records)
    result.table = format_table(result.summary)
    return result
