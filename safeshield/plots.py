"""Plots of a sweep from its CSV files alone: learning curves and cumulative violations, mean and band over seeds.

For each (env, algorithm) in the output directory, two PNG files in ``plots/``:

* ``<env>__<algo>__learning_curves.png``: the env's own episode return against training steps, one line
  per shield: the mean over seeds, and a band from the lowest to the highest seed. Each seed's returns are
  smoothed by a running mean over ``window`` episodes, then interpolated onto a common grid of steps.
* ``<env>__<algo>__cumulative_violations.png``: violating steps so far against training steps, same
  layout (not smoothed). A shield that keeps training safe stays at zero.
* ``<env>__<algo>__training_cost.png``, where the runs have a budget (``--cost-limit``, or a Lagrangian's own):
  the episode cost against training steps, smoothed as the returns, with the budget as a dashed line.

With several algorithms in the directory, ``<env>__all__cumulative_violations.png`` (and ``__all__training_cost``
where there is a budget) put every algorithm and shield on one figure, labelled ``algorithm + shield``.

When the curves span more than two orders of magnitude, the y axis is symmetric-logarithmic (and says so).
"""

from __future__ import annotations

import io
from collections import defaultdict
from pathlib import Path

import numpy as np

from safeshield.run import shield_label
from safeshield.storage import atomic_write_bytes
from safeshield.summary import load_runs

__all__ = ["curves", "plot_directory"]

COLORS = {"none": "#c0392b", "cbf": "#2471a3", "barrier-cost": "#7d3c98"}
OTHER_COLORS = ("#e67e22", "#27ae60", "#17a589", "#b7950b", "#5d6d7e", "#a93226", "#1abc9c", "#6c3483")
"""Colours of the configurations COLORS does not name (other shields, training modes), in order of appearance:
none of them is the default cycle's blue, which is hard to tell from cbf's."""


def _running_mean(values: np.ndarray, window: int) -> np.ndarray:
    cumulative = np.cumsum(np.insert(values, 0, 0.0))
    index = np.arange(1, len(values) + 1)
    start = np.maximum(index - window, 0)
    return (cumulative[index] - cumulative[start]) / (index - start)


def _algorithm_and_shield(config: dict) -> str:
    return f"{config['algo']} + {shield_label(config)}"


def curves(records, metric: str, grid_points: int = 200, window: int = 5, label=None):
    """``{label: (steps_grid, mean, lowest, highest)}`` over seeds of ``metric``, one entry per configuration.

    ``metric`` is ``"return"``, ``"cost"`` (both smoothed per episode) or ``"cumulative_violations"``; ``label``
    names a run's configuration from its config (default: its shield, :func:`~safeshield.run.shield_label`).
    """
    label = label or shield_label
    by_shield = defaultdict(list)
    for record in records:
        if record.episodes:  # baselines (agents controllers) have no training episodes
            by_shield[label(record.config)].append(record.episodes)
    out = {}
    for shield, runs in by_shield.items():
        last = min(run[-1]["total_steps"] for run in runs if run)
        grid = np.linspace(0, last, grid_points)
        series = []
        for run in runs:
            steps = np.array([row["total_steps"] for row in run], dtype=float)
            if metric in ("return", "cost"):
                complete = [row for row in run if row["complete"]] or run
                steps = np.array([row["total_steps"] for row in complete], dtype=float)
                values = _running_mean(np.array([row[metric] for row in complete]), window)
                series.append(np.interp(grid, steps, values))
            else:
                values = np.cumsum([row["violations"] for row in run]).astype(float)
                series.append(np.interp(grid, np.insert(steps, 0, 0.0), np.insert(values, 0, 0.0)))
        stacked = np.vstack(series)
        out[shield] = (grid, stacked.mean(axis=0), stacked.min(axis=0), stacked.max(axis=0))
    return out


def _figure(curve_set, title: str, ylabel: str, budget: float | None = None, legend: str = "shield") -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    others = iter(OTHER_COLORS * (1 + len(curve_set) // len(OTHER_COLORS)))
    for shield, (grid, mean, lowest, highest) in curve_set.items():
        color = COLORS.get(shield) or next(others)
        axis.plot(grid, mean, label=shield, color=color, linewidth=1.8)
        axis.fill_between(grid, lowest, highest, color=color, alpha=0.2, linewidth=0)
    if budget is not None:
        axis.axhline(budget, color="black", linestyle="--", linewidth=1.2, label=f"budget {budget:g}")
    means = np.concatenate([np.abs(mean) for _, mean, _, _ in curve_set.values()])
    nonzero = means[means > 0]
    if nonzero.size and nonzero.max() > 100 * np.percentile(nonzero, 5):
        # returns spanning orders of magnitude (a diverging unshielded run next to a safe one): a linear axis
        # would flatten the small ones to a line at zero
        axis.set_yscale("symlog", linthresh=float(np.percentile(nonzero, 5)))
        ylabel += " (symlog scale)"
    axis.set_title(title)
    axis.set_xlabel("training steps")
    axis.set_ylabel(ylabel)
    axis.grid(alpha=0.3)
    axis.legend(title=legend)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    plt.close(figure)
    return buffer.getvalue()


def _budget(group) -> float | None:
    """The runs' common budget of cost per episode (``None`` when they have none, or not one alike)."""
    budgets = {record.budget for record in group}
    return budgets.pop() if len(budgets) == 1 else None


def plot_directory(out_dir: Path, records=None) -> list[Path]:
    """Draw the plots (module docstring) of the finished runs in ``out_dir``; return the PNG paths."""
    out_dir = Path(out_dir)
    records = load_runs(out_dir) if records is None else records
    groups = defaultdict(list)
    for record in records:
        groups[(record.config["env_id"], record.config["algo"])].append(record)
    written = []

    def draw(group, stem: str, title: str, label=None, legend: str = "shield", learning: bool = True) -> None:
        budget = _budget(group)
        plots: list[tuple[str, str, str, float | None]] = [
            ("cumulative_violations", "cumulative_violations", "violating steps so far", None)]
        if learning:
            plots.insert(0, ("return", "learning_curves", "episode return (env reward)", None))
        if budget is not None:
            plots.append(("cost", "training_cost", "episode cost (info['cost'])", budget))
        for metric, name, ylabel, line in plots:
            path = out_dir / "plots" / f"{stem}__{name}.png"
            atomic_write_bytes(path, _figure(curves(group, metric, label=label), title, ylabel, line, legend))
            written.append(path)

    for (env_id, algo), group in sorted(groups.items()):
        if not any(record.episodes for record in group):
            continue
        seeds = len({record.config["seed"] for record in group})
        draw(group, f"{env_id.split(':')[-1]}__{algo}",
             f"{env_id}, {algo}: mean and range over {seeds} seed{'s' if seeds != 1 else ''}")
    by_env: dict[str, list] = defaultdict(list)
    for (env_id, _), group in groups.items():
        by_env[env_id] += [record for record in group if record.episodes]
    for env_id, group in sorted(by_env.items()):
        if len({record.config["algo"] for record in group}) > 1:
            draw(group, f"{env_id.split(':')[-1]}__all", f"{env_id}: every algorithm, mean and range over seeds",
                 label=_algorithm_and_shield, legend="algorithm + shield", learning=False)
    return written
