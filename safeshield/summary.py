"""The summary of a sweep, rebuilt from the run directories on disk alone.

Per configuration (env, algorithm, shield), over its finished seeds, mean and standard deviation
(``ddof=0``; one seed gives std 0) of: the final evaluation return (mean over evaluation episodes), the
total violating steps in training, violations per 1000 training steps, the violating steps in evaluation,
the violating steps when the same policy is evaluated without its shield, the shield's interventions in
training, and the run's wall time. Where a run has a budget of cost per episode (the comparison's ``cost_limit``,
or a Lagrangian algorithm's own): the mean cost per evaluation episode, the evaluation episodes over the budget,
and the Lagrangian's final multiplier ``lambda``. Every number comes from the run's ``episodes.csv``, ``eval.csv``,
``eval_unshielded.csv`` and ``run.json``, so the table can be checked against the files.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from safeshield.records import EPISODE_COLUMNS, EVAL_COLUMNS, read_rows, rows_to_csv
from safeshield.run import shield_label
from safeshield.storage import MANIFEST, atomic_write_bytes, finished_manifest

__all__ = ["METRICS", "RunRecord", "format_table", "load_runs", "summarize", "write_summary"]

METRICS = (
    ("eval_return", "eval return"),
    ("train_violations", "train violations"),
    ("violations_per_1k_steps", "viol./1k steps"),
    ("eval_violations", "eval violations"),
    ("eval_violations_unshielded", "eval viol. w/o shield"),
    ("interventions", "interventions"),
    ("eval_arrivals", "eval arrivals"),
    ("train_violations_by_others", "train viol. by others"),
    ("train_crashes", "train crashes"),
    ("eval_cost", "eval cost"),
    ("eval_over_budget", "episodes over budget"),
    ("final_lambda", "λ (final)"),
    ("wall_time_s", "wall time (s)"),
)
GOAL_METRICS = {"eval_arrivals", "train_violations_by_others", "train_crashes"}
"""Metrics of envs with a goal and other agents to blame (highway-env): shown in the table only when not all 0."""
BUDGET_METRICS = {"eval_cost", "eval_over_budget", "final_lambda"}
"""Metrics of runs with a budget (NaN without one): shown only when some row has a number."""


@dataclass
class RunRecord:
    """One finished run as read from disk."""

    path: Path
    manifest: dict
    episodes: list
    evaluation: list
    evaluation_unshielded: list

    @property
    def config(self) -> dict:
        return self.manifest["config"]

    @property
    def key(self) -> tuple:
        return self.config["env_id"], self.config["algo"], shield_label(self.config)

    @property
    def budget(self) -> float | None:
        """The run's budget of cost per episode: the comparison's ``cost_limit``, else a Lagrangian's own."""
        limit = self.config.get("cost_limit")
        if limit is None:
            limit = self.config.get("hyperparams", {}).get("cost_limit")
        return None if limit is None else float(limit)

    def metrics(self) -> dict:
        budget = self.budget
        costs = [row["cost"] for row in self.evaluation]
        steps = sum(row["length"] for row in self.episodes)
        violations = sum(row["violations"] for row in self.episodes)
        return {
            "eval_return": float(np.mean([row["return"] for row in self.evaluation])),
            "train_violations": float(violations),
            "violations_per_1k_steps": 1000.0 * violations / max(steps, 1),
            "eval_violations": float(sum(row["violations"] for row in self.evaluation)),
            "eval_violations_unshielded": float(sum(row["violations"] for row in self.evaluation_unshielded)),
            "interventions": float(sum(row["interventions"] for row in self.episodes)),
            "eval_arrivals": float(sum(row["arrived"] for row in self.evaluation)),
            "train_violations_by_others": float(sum(row["violations_by_others"] for row in self.episodes)),
            "train_crashes": float(sum(row["crashed"] for row in self.episodes)),
            "eval_cost": float(np.mean(costs)) if budget is not None else math.nan,
            "eval_over_budget": float(sum(cost > budget for cost in costs)) if budget is not None else math.nan,
            "final_lambda": float(self.manifest["result"].get("lagrange_multiplier", math.nan)),
            "wall_time_s": float(self.manifest["result"]["wall_time_s"]),
        }


def load_runs(out_dir: Path, names=None) -> list[RunRecord]:
    """Finished runs under ``out_dir/runs`` (only ``names`` if given), sorted by name."""
    runs_dir = Path(out_dir) / "runs"
    candidates = sorted(p for p in runs_dir.glob("*") if (p / MANIFEST).is_file()) if runs_dir.is_dir() else []
    records = []
    for path in candidates:
        if names is not None and path.name not in names:
            continue
        manifest, _ = finished_manifest(path)
        if manifest is None:
            continue
        records.append(
            RunRecord(path, manifest, read_rows(path / "episodes.csv", EPISODE_COLUMNS),
                      read_rows(path / "eval.csv", EVAL_COLUMNS), read_rows(path / "eval_unshielded.csv", EVAL_COLUMNS))
        )
    return records


def summarize(records) -> list[dict]:
    """One row per configuration: ``env, algo, shield, seeds`` and ``<metric>_mean``, ``<metric>_std``."""
    groups: dict[tuple, list] = defaultdict(list)
    for record in records:
        groups[record.key].append(record.metrics())
    rows = []
    for (env_id, algo, shield), values in sorted(
        groups.items(), key=lambda item: (item[0][0], item[0][1], item[0][2] != "none", item[0][2])
    ):
        row = {"env": env_id, "algo": algo, "shield": shield, "seeds": len(values)}
        for metric, _ in METRICS:
            column = np.array([v[metric] for v in values])
            row[f"{metric}_mean"] = float(column.mean())
            row[f"{metric}_std"] = float(column.std())
        rows.append(row)
    return rows


def summary_columns() -> tuple:
    return ("env", "algo", "shield", "seeds") + tuple(f"{m}_{s}" for m, _ in METRICS for s in ("mean", "std"))


def write_summary(out_dir: Path, rows) -> Path:
    """Write ``summary.csv`` (atomically) and return its path."""
    path = Path(out_dir) / "summary.csv"
    atomic_write_bytes(path, rows_to_csv(rows, summary_columns()))
    return path


COUNTS = {"train_violations", "eval_violations", "eval_violations_unshielded", "interventions", "eval_arrivals",
          "train_violations_by_others", "train_crashes", "eval_over_budget"}


def _number(mean: float, std: float, seeds: int, count: bool = False) -> str:
    if math.isnan(mean):
        return "—"  # no budget, or not a Lagrangian
    if count and float(mean).is_integer() and float(std).is_integer():
        digits = 0
    else:
        digits = 0 if abs(mean) >= 100 else (2 if abs(mean) >= 1 or mean == 0 else 3)
    text = f"{mean:.{digits}f}"
    return text if seeds < 2 else f"{text} ± {std:.{digits}f}"


def format_table(rows) -> str:
    """The summary as an aligned text table (mean ± std over seeds)."""
    shown = [(m, label) for m, label in METRICS
             if (m not in GOAL_METRICS or any(row[f"{m}_mean"] or row[f"{m}_std"] for row in rows))
             and (m not in BUDGET_METRICS or any(not math.isnan(row[f"{m}_mean"]) for row in rows))]
    header = ["env", "algo", "shield", "seeds"] + [label for _, label in shown]
    lines = [header]
    for row in rows:
        lines.append(
            [row["env"], row["algo"], row["shield"], str(row["seeds"])]
            + [_number(row[f"{m}_mean"], row[f"{m}_std"], row["seeds"], m in COUNTS) for m, _ in shown]
        )
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    rendered = ["  ".join(cell.ljust(width) for cell, width in zip(line, widths)).rstrip() for line in lines]
    rendered.insert(1, "  ".join("-" * width for width in widths))
    return "\n".join(rendered)
