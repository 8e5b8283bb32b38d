"""The training-mode study: what should SB3 train on under a shield? (docs/training_modes.md)

Run ``python examples/training_modes.py --out results/modes`` (about an hour on 2 cores). For
``LaneKeeping-v0`` and ``LinearExploration-v0`` and for SAC and PPO, it runs ``safeshield compare`` with
``--shield cbf --shield-mode proposed,executed,penalty --penalty 0.1,1,10`` over ``--seeds`` seeds at the
quick budgets (SAC 6,000 steps, PPO 30,720), into ``OUT/<env>-<algo>/``. Finished runs are skipped, so
re-running it only redraws. Then it prints one table of the four sweeps and draws
``OUT/training_modes.png``: per env and algorithm, the evaluation return with the shield, the violating
steps of the same policy evaluated without it, and the shield's interventions in training, one bar per
mode (mean over seeds, a line from the lowest to the highest seed).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from safeshield import CompareConfig, compare  # noqa: E402
from safeshield.run import shield_label  # noqa: E402
from safeshield.summary import load_runs  # noqa: E402

ENVS = ("LaneKeeping-v0", "LinearExploration-v0")
ALGOS = ("SAC", "PPO")
METRICS = (("eval_return", "eval return (with shield)"),
           ("eval_violations_unshielded", "eval violations without the shield"),
           ("interventions", "interventions in training"))


def run(out: Path, seeds: int, workers: int | None) -> None:
    for env_id in ENVS:
        for algo in ALGOS:
            compare(CompareConfig(env_id=env_id, algo=algo, shields=("cbf",), seeds=seeds, out=out / f"{env_id}-{algo}",
                                  shield_modes=("proposed", "executed", "penalty"), penalties=(0.1, 1.0, 10.0),
                                  workers=workers, quiet=True))


def per_seed(out: Path) -> dict:
    """``{(env, algo, label): {metric: [value per seed]}}`` from the runs' files."""
    table: dict = {}
    for env_id in ENVS:
        for algo in ALGOS:
            for record in load_runs(out / f"{env_id}-{algo}"):
                metrics = record.metrics()
                row = table.setdefault((env_id, algo, shield_label(record.config)), {m: [] for m, _ in METRICS})
                for metric, _ in METRICS:
                    row[metric].append(metrics[metric])
    return table


def labels_in_order(table: dict) -> list:
    order = ["none", "cbf", "cbf-executed"]
    penalties = sorted({key[2] for key in table if key[2].startswith("cbf-penalty")},
                       key=lambda label: float(label.removeprefix("cbf-penalty")))
    return [label for label in order + penalties if any(key[2] == label for key in table)]


def cell(metric: str, values: list) -> str:
    """Mean ± standard deviation over seeds: counts as whole numbers, returns to 3 significant digits."""
    mean, std = float(np.mean(values)), float(np.std(values))
    if metric == "eval_return":
        return f"{mean:.3g} ± {std:.2g}"
    return f"{mean:.0f} ± {std:.0f}"


def print_table(table: dict, out: Path) -> None:
    labels = labels_in_order(table)
    header = ["env", "algo", "mode", "seeds"] + [title for _, title in METRICS]
    lines = [header]
    for env_id in ENVS:
        for algo in ALGOS:
            for label in labels:
                row = table.get((env_id, algo, label))
                if row is None:
                    continue
                cells = [cell(metric, row[metric]) for metric, _ in METRICS]
                lines.append([env_id, algo, label, str(len(row[METRICS[0][0]]))] + cells)
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    text = "\n".join("  ".join(cell.ljust(w) for cell, w in zip(line, widths)).rstrip() for line in lines)
    print(text)
    with open(out / "training_modes.csv", "w", newline="") as handle:
        csv.writer(handle).writerows(lines)


def plot(table: dict, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [label for label in labels_in_order(table) if label != "none"]
    pairs = [(env_id, algo) for env_id in ENVS for algo in ALGOS]
    figure, axes = plt.subplots(len(METRICS), len(pairs), figsize=(3.4 * len(pairs), 2.6 * len(METRICS)),
                                squeeze=False)
    for column, (env_id, algo) in enumerate(pairs):
        for row_index, (metric, title) in enumerate(METRICS):
            axis = axes[row_index][column]
            for k, label in enumerate(labels):
                values = table.get((env_id, algo, label), {}).get(metric, [])
                if not values:
                    continue
                mean = float(np.mean(values))
                axis.bar(k, mean, color="#2471a3" if label == "cbf" else "#7fb3d5")
                axis.vlines(k, min(values), max(values), color="black", linewidth=1)
            if metric == "eval_violations_unshielded" and (env_id, algo, "none") in table:
                bare = float(np.mean(table[(env_id, algo, "none")][metric]))
                axis.axhline(bare, color="#c0392b", linestyle="--", linewidth=1, label="trained unshielded")
                axis.legend(fontsize=7, loc="best")
            axis.set_xticks(range(len(labels)))
            axis.set_xticklabels([label.removeprefix("cbf-") if label != "cbf" else "proposed" for label in labels],
                                 rotation=30, fontsize=7)
            if column == 0:
                axis.set_ylabel(title, fontsize=8)
            if row_index == 0:
                axis.set_title(f"{env_id} {algo}", fontsize=9)
    figure.tight_layout()
    path = out / "training_modes.png"
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results/modes"))
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--plot-only", action="store_true", help="draw from the runs already in OUT")
    args = parser.parse_args(argv)
    if not args.plot_only:
        run(args.out, args.seeds, args.workers)
    table = per_seed(args.out)
    if not table:
        raise SystemExit(f"no finished runs under {args.out}")
    print_table(table, args.out)
    print(f"figure: {plot(table, args.out)}")
    return table


if __name__ == "__main__":
    main()
