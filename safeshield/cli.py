"""safeshield: the command line of the shielded-versus-unshielded comparison.

Subcommands:

* ``safeshield compare``: train an SB3 algorithm with and without shields over seeds; write CSVs,
  TensorBoard logs, models, ``summary.csv``, plots; print the summary table.
* ``safeshield evaluate MODEL``: evaluate a saved SB3 model (``.zip``) or an ``agents`` controller by name
  (``lqr``), with or without a shield.
* ``safeshield plot DIR``: redraw the plots and the table of ``DIR`` from its CSV files.
* ``safeshield stress --env ID --shield NAME|none``: the adversarial battery of :mod:`safeshield.stress`.
* ``safeshield certify --env ID [--shield NAME]``: where the shield's QP is proven feasible
  (:mod:`safeshield.certify`), and whether the env's resets lie there; PNG slices with ``--out``.

Exit codes: 0 success, 1 some runs failed (``stress``: a violation, or an infeasible step from a claimed start;
``certify``: not certified, or a reset outside the certified set), 2 bad arguments (one line on stderr),
130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

from agents.registry import CONTROLLERS
from safeshield.hyperparams import ALGORITHMS, STEPS, HyperparameterError, parse_assignments
from shields.registry import SHIELD_MODES, SHIELDS

__all__ = ["build_parser", "main"]

EXIT_FAILED_RUNS, EXIT_USAGE, EXIT_INTERRUPTED = 1, 2, 130


class UsageError(Exception):
    """Bad command-line input: reported in one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(f"{self.prog}: error: {message}")


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _seed(text: str) -> int:
    value = int(text) if text.lstrip("-").isdigit() else None
    if value is None or value < 0:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 0, got {text!r}")
    return value


def _positive_list(text: str) -> tuple:
    """An argparse type: comma-separated finite numbers > 0."""
    try:
        values = tuple(float(item) for item in text.split(",") if item.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values or not all(math.isfinite(v) and v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected finite numbers > 0, got {text!r}")
    return values


def _name_list(kind: str, known):
    """An argparse type: comma-separated names, each one of ``known``."""

    def parse(text: str) -> tuple:
        names = tuple(name.strip() for name in text.split(",") if name.strip())
        unknown = [name for name in names if name not in known]
        if not names or unknown:
            shown = ", ".join(map(repr, unknown)) or repr(text)
            raise argparse.ArgumentTypeError(f"unknown {kind} {shown}; choose from {', '.join(known)}")
        return names

    return parse


def _add_env_options(parser) -> None:
    parser.add_argument("--env", default="LaneKeeping-v0", metavar="ID",
                        help="Gymnasium env id; safe_envs ids need no prefix, others as 'module:Id' "
                             "(default: %(default)s)")
    parser.add_argument("--env-kwarg", action="append", default=[], metavar="KEY=VALUE",
                        help="env constructor argument, a Python literal (repeatable), e.g. --env-kwarg dt=0.02")


def build_parser() -> argparse.ArgumentParser:
    shields_help = "; ".join(f"{name}: {entry.summary}" for name, entry in SHIELDS.items())
    parser = _Parser(prog="safeshield", description=__doc__.split("\n\n")[0],
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="COMMAND")

    compare = commands.add_parser(
        "compare", help="train with and without a shield over seeds; table, CSVs and plots",
        description="Train each --algo without a shield and with each --shield, for every seed; "
                    "evaluate each final policy as it was trained (with its shield); write per-episode CSVs, "
                    "TensorBoard logs, models, summary.csv and plots under --out; print the summary table. "
                    "Re-running the same command skips finished runs.")
    _add_env_options(compare)
    compare.add_argument("--algo", type=_name_list("algorithm", ALGORITHMS), default=("PPO",), metavar="NAME[,NAME]",
                         help=f"algorithm(s) to train, each under every shield: {', '.join(ALGORITHMS)} "
                              f"(default: PPO)")
    compare.add_argument("--shield", type=_name_list("shield", tuple(SHIELDS)), default=("cbf",), metavar="NAME[,NAME]",
                         help=f"shield(s) to compare with the unshielded baseline (default: cbf). {shields_help}")
    compare.add_argument("--seeds", type=_count, default=3, help="number of seeds per shield (default: %(default)s)")
    compare.add_argument("--seed-start", type=_seed, default=0, help="first seed (default: %(default)s)")
    quick = ", ".join(f"{algo} {steps}" for algo, steps in STEPS["quick"].items())
    compare.add_argument("--steps", type=_count, default=None,
                         help=f"training steps per run (default by algorithm: {quick})")
    compare.add_argument("--eval-episodes", type=_count, default=10,
                         help="evaluation episodes per trained policy (default: %(default)s)")
    compare.add_argument("--cost-limit", type=float, default=None, metavar="D",
                         help="the comparison's budget of expected cost per episode: the Lagrangian algorithms' "
                              "cost_limit, and the budget the table counts evaluation episodes over (eval cost, "
                              "episodes over budget)")
    compare.add_argument("--hp", action="append", default=[], metavar="KEY=VALUE",
                         help="SB3 hyperparameter override, a Python literal (repeatable), "
                              "e.g. --hp learning_rate=1e-4")
    compare.add_argument("--out", type=Path, default=None,
                         help="output directory (default: results/<env>-<algo>)")
    compare.add_argument("--workers", type=_count, default=None,
                         help=f"runs at a time (default: the number of cores, {os.cpu_count()})")
    compare.add_argument("--backend", choices=("local", "ray"), default="local",
                         help="local processes, or Ray tasks (pip install 'safe-cbf-shields[ray]') "
                              "(default: %(default)s)")
    compare.add_argument("--ray-address", default=None,
                         help="Ray cluster address for ray.init (default: RAY_ADDRESS, a cluster started on "
                              "this machine, or a new local one)")
    compare.add_argument("--deterministic", action="store_true",
                         help="single-threaded deterministic torch: the same seed gives bit-identical records")
    compare.add_argument("--baseline", type=_name_list("controller", tuple(CONTROLLERS)), default=(),
                         metavar="NAME[,NAME]",
                         help="also evaluate these agents controllers (lqr, safe-off-policy) under the same "
                              "shields and seeds, without SB3 training")
    compare.add_argument("--shield-mode", type=_name_list("shield mode", SHIELD_MODES), default=("proposed",),
                         metavar="MODE[,MODE]",
                         help="what the learner trains on under the shield: proposed (SB3's default), executed (the "
                              "executed action in its buffers), penalty (reward - k ||u_safe - u_nom||^2); several "
                              "comma-separated modes are several configurations (default: proposed)")
    compare.add_argument("--penalty", type=_positive_list, default=(0.1, 1.0, 10.0), metavar="K[,K]",
                         help="the intervention penalties k that --shield-mode penalty sweeps (default: 0.1,1,10)")
    compare.add_argument("--n-envs", type=_count, default=1, metavar="K",
                         help="train on K sub-envs at once: the env's native vector env where it has one (shield "
                              "none or cbf, batched by VecCBFShield), else a DummyVecEnv of K shielded envs; the "
                              "step budget counts the steps of all K (default: 1)")
    compare.add_argument("--quiet", action="store_true", help="no progress bars")

    evaluate = commands.add_parser(
        "evaluate", help="evaluate a saved model or an agents controller, with or without a shield",
        description="Evaluate MODEL (an SB3 .zip saved by compare or by you, or a controller of the agents "
                    "package by name: lqr) for --episodes seeded episodes and print its return and violations. "
                    "The env is made with the same table arguments as in compare (e.g. LaneKeeping-v0 with "
                    "terminate_on_violation=False), then --env-kwarg.")
    evaluate.add_argument("model", metavar="MODEL", help="path to an SB3 model .zip, or a controller name (lqr)")
    _add_env_options(evaluate)
    evaluate.add_argument("--shield", default="none", choices=tuple(SHIELDS),
                          help="shield to evaluate under (default: %(default)s)")
    evaluate.add_argument("--algo", choices=ALGORITHMS, default=None,
                          help="SB3 class of MODEL (default: read from the run.json beside it)")
    evaluate.add_argument("--episodes", type=_count, default=10, help="episodes (default: %(default)s)")
    evaluate.add_argument("--seed", type=_seed, default=0, help="seed of the first episode (default: %(default)s)")
    evaluate.add_argument("--csv", type=Path, default=None, help="also write the per-episode rows to this CSV")

    stress = commands.add_parser(
        "stress", help="adversarial battery against a shielded env (or the bare env with --shield none)",
        description="Uniform, bang-bang, constant, sinusoidal, edge-seeking, searching and greedy agents against the "
                    "env under the shield, from its resets and from states drawn in its certified set (else its safe "
                    "set). "
                    "Exit 0 when no episode violated and no step from a claimed start was infeasible, 1 otherwise.")
    _add_env_options(stress)
    stress.add_argument("--shield", default=None, choices=tuple(SHIELDS),
                        help="(default: the first filter that applies to the env: cbf, lzcbf on the highway)")
    stress.add_argument("--shield-kwarg", action="append", default=[], metavar="KEY=VALUE",
                        help="shield constructor argument, a Python literal or a plain string (repeatable), e.g. "
                             "--shield-kwarg keep=barriers")
    stress.add_argument("--budget", type=_count, default=10, help="episodes per agent (default: %(default)s)")
    stress.add_argument("--seed", type=_seed, default=0, help="the battery's seed (default: %(default)s)")
    stress.add_argument("--max-steps", type=_count, default=None, help="cap on the episode length")
    stress.add_argument("--agents", default="all", help="comma-separated agents, or all (default: %(default)s)")
    stress.add_argument("--out", type=Path, default=None, help="directory for the worst episodes' replay files")
    stress.add_argument("--faults", default="", metavar="FAULT,...",
                        help="run the battery once per fault put below the shield (stale-state, wrong-model, "
                             "sensor-noise; all: every one); each passes when every violating step was reported "
                             "certified=False with a model mismatch")

    certify = commands.add_parser(
        "certify", help="where the shield's QP is proven feasible, and whether the env's resets lie there",
        description="Compute the shield's certificate (shields.certificate): the set on which its QP is proven "
                    "feasible and which it keeps, or a counterexample state. Exit 0 when certified and every "
                    "drawn reset lies in the certified set, 1 otherwise.")
    _add_env_options(certify)
    certify.add_argument("--shield", default=None, choices=tuple(n for n in SHIELDS if n != "none"),
                         help="(default: the first filter that applies to the env: cbf, lzcbf on the highway)")
    certify.add_argument("--keep", default=None, choices=("auto", "barriers", "subset"),
                         help="what CBFShield keeps (default: its own default, auto); the same as "
                              "--shield-kwarg keep=...")
    certify.add_argument("--shield-kwarg", action="append", default=[], metavar="KEY=VALUE",
                         help="shield constructor argument, a Python literal or a plain string (repeatable), e.g. "
                              "--shield arcbf --shield-kwarg prior_bound=0.01")
    certify.add_argument("--resets", type=_count, default=200, help="reset states drawn (default: %(default)s)")
    certify.add_argument("--out", type=Path, default=None, help="directory for PNG slices of the certified set")

    plot = commands.add_parser("plot", help="redraw the plots and the table from a compare directory's CSVs",
                               description="Read DIR/runs/*/episodes.csv and eval.csv; write DIR/plots/*.png "
                                           "and DIR/summary.csv; print the table.")
    plot.add_argument("directory", type=Path, metavar="DIR")
    return parser


def _full_size_commands(args, out: Path) -> list[str]:
    """The full-size study's command, one per algorithm when their full budgets differ."""
    budgets: dict[int, list[str]] = {}
    for algo in args.algo:
        budgets.setdefault(STEPS["full"][algo], []).append(algo)
    full = out.parent / (out.name + "-full")
    return [_full_size_command(args, full, algos, steps) for steps, algos in budgets.items()]


def _full_size_command(args, out: Path, algos: list, steps: int) -> str:
    parts = ["safeshield compare", f"--env {args.env}", f"--algo {','.join(algos)}",
             f"--shield {','.join(args.shield)}", "--seeds 10", f"--steps {steps}", f"--out {out}"]
    parts += [f"--cost-limit {args.cost_limit:g}"] if args.cost_limit is not None else []
    parts += [f"--env-kwarg {item}" for item in args.env_kwarg] + [f"--hp {item}" for item in args.hp]
    parts += [f"--baseline {','.join(args.baseline)}"] if args.baseline else []
    parts += [f"--n-envs {args.n_envs}"] if args.n_envs != 1 else []
    if args.shield_mode != ("proposed",):
        parts.append(f"--shield-mode {','.join(args.shield_mode)}")
        if "penalty" in args.shield_mode:
            parts.append(f"--penalty {','.join(f'{k:g}' for k in args.penalty)}")
    return " ".join(parts)


def _compare(args) -> int:
    from safeshield.sweep import CompareConfig, ConfigError, compare

    try:
        hyperparams = parse_assignments(args.hp, "--hp")
        env_kwargs = parse_assignments(args.env_kwarg, "--env-kwarg")
    except HyperparameterError as error:
        raise UsageError(f"safeshield compare: error: {error}") from None
    if args.cost_limit is not None and not (math.isfinite(args.cost_limit) and args.cost_limit >= 0):
        raise UsageError(f"safeshield compare: error: --cost-limit must be a finite number >= 0, got "
                         f"{args.cost_limit}")
    out = args.out or Path("results") / f"{args.env.split(':')[-1]}-{'-'.join(args.algo)}"
    algo = args.algo[0] if len(args.algo) == 1 else args.algo
    config = CompareConfig(env_id=args.env, algo=algo, shields=args.shield, seeds=args.seeds,
                           steps=args.steps, out=out, seed_start=args.seed_start, eval_episodes=args.eval_episodes,
                           hyperparams=hyperparams, env_kwargs=env_kwargs, workers=args.workers,
                           backend=args.backend, ray_address=args.ray_address, deterministic=args.deterministic,
                           quiet=args.quiet, baselines=args.baseline, shield_modes=args.shield_mode,
                           penalties=args.penalty, n_envs=args.n_envs, cost_limit=args.cost_limit)
    try:
        result = compare(config)
    except ConfigError as error:
        raise UsageError(f"safeshield compare: error: {error}") from None
    print(result.table)
    print(f"\n{len(result.ran)} run(s) trained, {len(result.skipped)} finished earlier and skipped, "
          f"{len(result.failed)} failed. Results in {out}/ (summary.csv, runs/*/episodes.csv, plots/*.png).")
    for name, failure in result.failed.items():
        print(f"failed: {name}: {failure}", file=sys.stderr)
    if result.interrupted:
        print("interrupted: re-run the same command to finish the missing runs", file=sys.stderr)
        return EXIT_INTERRUPTED
    if args.steps is None and args.seeds < 10:
        commands = "\n  ".join(_full_size_commands(args, out))
        print(f"\nFull-size study (add --backend ray to run it on a Ray cluster):\n  {commands}")
    return EXIT_FAILED_RUNS if result.failed else 0


def _load_policy(args, env):
    from agents.registry import CONTROLLERS, make_controller
    from safeshield.hyperparams import algorithm_class

    if args.model in CONTROLLERS:
        try:
            return make_controller(args.model, env, seed=args.seed)
        except (AttributeError, TypeError, ValueError) as error:
            raise UsageError(f"safeshield evaluate: error: controller {args.model!r} does not fit {args.env}: "
                             f"{error}") from None
    path = Path(args.model)
    if not path.is_file():
        raise UsageError(f"safeshield evaluate: error: {args.model!r} is neither a model file nor a controller "
                         f"({', '.join(CONTROLLERS)})")
    algo = args.algo
    manifest = path.parent / "run.json"
    if algo is None and manifest.is_file():
        algo = json.loads(manifest.read_text())["config"]["algo"]
    if algo is None:
        raise UsageError("safeshield evaluate: error: no run.json beside the model; give its class with --algo")
    try:
        return algorithm_class(algo).load(path, device="cpu")
    except Exception as error:  # noqa: BLE001 - any load failure is a bad MODEL argument
        raise UsageError(f"safeshield evaluate: error: cannot load {path} as {algo}: "
                         f"{type(error).__name__}: {error}") from None


def _evaluate(args) -> int:
    import gymnasium as gym
    import numpy as np

    import safe_envs  # noqa: F401
    from safeshield.hyperparams import default_env_kwargs
    from safeshield.records import EVAL_COLUMNS, rows_to_csv
    from safeshield.run import RunSpec, evaluate_policy_rows, make_run_env
    from safeshield.storage import atomic_write_bytes
    from shields.registry import check_applicable

    try:
        env_kwargs = {**default_env_kwargs(args.env), **parse_assignments(args.env_kwarg, "--env-kwarg")}
        env = gym.make(args.env, **env_kwargs)
        check_applicable(args.shield, env)
    except (gym.error.Error, ValueError, TypeError) as error:
        raise UsageError(f"safeshield evaluate: error: {error}") from None
    policy = _load_policy(args, env)
    env.close()
    spec = RunSpec(env_id=args.env, algo=args.algo or "-", shield=args.shield, seed=args.seed, steps=1,
                   env_kwargs=env_kwargs)
    rows = evaluate_policy_rows(policy, lambda: make_run_env(spec), range(args.seed, args.seed + args.episodes))
    returns = np.array([row["return"] for row in rows])
    violating = sum(row["violations"] > 0 for row in rows)
    last_seed = args.seed + len(rows) - 1
    print(f"{args.model} on {args.env}, shield {args.shield}, {len(rows)} episodes (seeds {args.seed}..{last_seed}):")
    print(f"  return {returns.mean():.4g} ± {returns.std():.3g}; violating steps {sum(r['violations'] for r in rows)} "
          f"in {violating}/{len(rows)} episodes; interventions {sum(r['interventions'] for r in rows)}; "
          f"infeasible steps {sum(r['infeasible'] for r in rows)}")
    if args.csv is not None:
        atomic_write_bytes(args.csv, rows_to_csv(rows, EVAL_COLUMNS))
    return 0


def _plot(args) -> int:
    from safeshield.plots import plot_directory
    from safeshield.summary import format_table, load_runs, summarize, write_summary

    records = load_runs(args.directory)
    if not records:
        raise UsageError(f"safeshield plot: error: no finished runs under {args.directory}/runs")
    rows = summarize(records)
    write_summary(args.directory, rows)
    paths = plot_directory(args.directory, records)
    print(format_table(rows))
    print("\nwrote " + ", ".join(str(path) for path in paths))
    return 0


def _shield_or_default(command: str, args, env_kwargs: dict) -> str:
    """``--shield``, or when it was not given the first filter that applies to the env (:func:`default_shield`)."""
    if args.shield is not None:
        return args.shield
    import gymnasium as gym

    import safe_envs  # noqa: F401 - registers the ids
    from shields.registry import ShieldNotApplicableError, default_shield

    try:
        env = gym.make(args.env, **env_kwargs)
    except (gym.error.Error, TypeError, ValueError) as error:
        raise UsageError(f"safeshield {command}: error: cannot make {args.env!r}: {error}") from None
    try:
        return default_shield(env)
    except ShieldNotApplicableError as error:
        raise UsageError(f"safeshield {command}: error: {error}") from None
    finally:
        env.close()


def _stress(args) -> int:
    from safeshield.faults import FAULTS
    from safeshield.stress import StressConfig, StressError, agent_names, stress

    faults: list = [None]
    if args.faults:
        faults = list(FAULTS) if args.faults == "all" else [name.strip() for name in args.faults.split(",")]
    passed = True
    for fault in faults:
        try:
            env_kwargs = parse_assignments(args.env_kwarg, "--env-kwarg")
            config = StressConfig(args.env, shield=_shield_or_default("stress", args, env_kwargs),
                                  budget=args.budget, seed=args.seed, env_kwargs=env_kwargs, max_steps=args.max_steps,
                                  agents=agent_names(args.agents), out=args.out, fault=fault,
                                  shield_kwargs=parse_assignments(args.shield_kwarg, "--shield-kwarg"))
            report = stress(config)
        except (StressError, HyperparameterError) as error:
            raise UsageError(f"safeshield stress: error: {error}") from None
        under = f" with the fault {fault}" if fault else ""
        print(f"{config.env_id} under {config.shield}{under}: {config.budget} episode(s) per agent, seed "
              f"{config.seed}")
        print(report.table())
        for path in report.replay_files:
            print(f"replay: {path}")
        if fault:
            print("passed: every violating step was flagged (certified=False, model_mismatch)" if report.passed
                  else "FAILED: violating steps without a mismatch flag (silent violations above)")
        else:
            print("passed: no violation, no infeasible step from a claimed start" if report.passed else
                  "FAILED: see the violating and infeasible steps above")
        passed = passed and report.passed
    return 0 if passed else EXIT_FAILED_RUNS


def _certify(args) -> int:
    from safeshield.certify import CertifyError, certify_env

    try:
        env_kwargs = parse_assignments(args.env_kwarg, "--env-kwarg")
        shield = _shield_or_default("certify", args, env_kwargs)
        if args.keep is not None and shield != "cbf":
            raise UsageError("safeshield certify: error: --keep applies to --shield cbf only")
        shield_kwargs = parse_assignments(args.shield_kwarg, "--shield-kwarg")
        if args.keep is not None:
            shield_kwargs["keep"] = args.keep
        result = certify_env(args.env, shield, env_kwargs, shield_kwargs, resets=args.resets, out=args.out)
    except (CertifyError, HyperparameterError) as error:
        raise UsageError(f"safeshield certify: error: {error}") from None
    print(result.summary())
    return 0 if result.passed else EXIT_FAILED_RUNS


def main(argv=None) -> int:
    """Entry point of the ``safeshield`` console script; returns the exit code."""
    try:
        args = build_parser().parse_args(argv)
        commands = {"compare": _compare, "evaluate": _evaluate, "plot": _plot, "stress": _stress,
                    "certify": _certify}
        return commands[args.command](args)
    except UsageError as error:
        print(str(error).splitlines()[0], file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
