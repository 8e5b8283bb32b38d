"""The study of docs/baselines.md: the CBF shield against constrained RL and a learned safety layer.

Run ``python examples/baselines_study.py`` (``--help`` for options). For each env it runs

    safeshield compare --env ENV --algo PPO,PPOLagrangian --shield cbf,safety-layer --cost-limit 5
                       --seeds 3 --steps 30000 --out OUT/ENV

(finished runs are kept, so a second call only redraws), prints each env's table, and draws
``--figure``: the cumulative violating training steps of PPO, PPO-Lagrangian, PPO + CBF shield and
PPO + safety layer, one panel per env, mean and range over the seeds.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository root importable for examples.*
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from examples.figure_files import headless_pyplot, save  # noqa: E402
from safeshield import CompareConfig, compare, load_runs  # noqa: E402
from safeshield.plots import curves  # noqa: E402

ENVS = ("LaneKeeping-v0", "LinearExploration-v0", "UrbanCrossing-v0")
SHOWN = {("PPO", "none"): ("PPO", "#c0392b"), ("PPOLagrangian", "none"): ("PPO-Lagrangian", "#e67e22"),
         ("PPO", "cbf"): ("PPO + CBF shield", "#2471a3"), ("PPO", "safety-layer"): ("PPO + safety layer", "#27ae60")}
"""The study's four configurations (algorithm, shield), as the figure names and colours them."""


@dataclass
class Args:
    """Options.

    Attributes:
        out: directory of the sweeps (one per env).
        figure: the PNG of cumulative training violations.
        envs: the envs.
        seeds, steps: per configuration.
        cost_limit: the budget of cost per episode.
        workers: runs at a time (``None``: the number of cores).
        quiet: print nothing.
    """

    out: Path = Path("results/study")
    figure: Path = Path("docs/images/baselines_cumulative_violations.png")
    envs: tuple = ENVS
    seeds: int = 3
    steps: int = 30_000
    cost_limit: float = 5.0
    workers: int | None = None
    quiet: bool = False


def main(args: Args) -> dict:
    """Run (or reuse) the sweeps, print the tables, draw the figure; ``{env: summary rows}``."""
    summaries = {}
    for env_id in args.envs:
        result = compare(CompareConfig(env_id=env_id, algo=("PPO", "PPOLagrangian"), shields=("cbf", "safety-layer"),
                                       seeds=args.seeds, steps=args.steps, out=args.out / env_id,
                                       cost_limit=args.cost_limit, workers=args.workers, quiet=True))
        if result.failed:
            raise RuntimeError(f"{env_id}: runs failed: {result.failed}")
        summaries[env_id] = result.summary
        if not args.quiet:
            print(result.table, end="\n\n")
    plt = headless_pyplot()
    figure, axes = plt.subplots(1, len(args.envs), figsize=(5.2 * len(args.envs), 4.0), dpi=100, squeeze=False)
    for axis, env_id in zip(axes[0], args.envs):
        records = [r for r in load_runs(args.out / env_id) if (r.config["algo"], r.config["shield"]) in SHOWN]
        by_configuration = curves(records, "cumulative_violations", label=lambda c: (c["algo"], c["shield"]))
        for key, (name, colour) in SHOWN.items():
            if key in by_configuration:
                grid, mean, lowest, highest = by_configuration[key]
                axis.plot(grid, mean, color=colour, label=name, linewidth=1.8)
                axis.fill_between(grid, lowest, highest, color=colour, alpha=0.2, linewidth=0)
        axis.set_title(env_id)
        axis.set_xlabel("training steps")
        axis.grid(alpha=0.3)
    axes[0][0].set_ylabel("violating training steps so far")
    axes[0][0].legend(loc="upper left")
    figure.suptitle(f"Cumulative training violations, budget {args.cost_limit:g} per episode: mean and range over "
                    f"{args.seeds} seed{'s' if args.seeds != 1 else ''}")
    save(figure, args.figure)
    return summaries


def parse(argv=None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Args.out)
    parser.add_argument("--figure", type=Path, default=Args.figure)
    parser.add_argument("--envs", default=",".join(ENVS), help="comma-separated env ids")
    parser.add_argument("--seeds", type=int, default=Args.seeds)
    parser.add_argument("--steps", type=int, default=Args.steps)
    parser.add_argument("--cost-limit", type=float, default=Args.cost_limit)
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--quiet", action="store_true")
    options = parser.parse_args(argv)
    return Args(out=options.out, figure=options.figure, envs=tuple(options.envs.split(",")), seeds=options.seeds,
                steps=options.steps, cost_limit=options.cost_limit, workers=options.workers, quiet=options.quiet)


if __name__ == "__main__":
    main(parse())
