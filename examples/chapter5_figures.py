"""Chapter 5's figures: the info-gap distributed CBF (Algorithm 4) on the five-robot swap, Figs. 5.2-5.6.

Run ``python examples/chapter5_figures.py`` (``--help`` for options). On ``MultiRobotSwap-v0`` at dt = 0.01 s
(``alpha_ij = 1``, LQR nominal, the right-hand rule of :mod:`agents.info_gap_swarm` at close range) it writes:

* ``fig5_2_no_error.png``: trajectories and pairwise distances without measurement error (equal split).
* ``fig5_3_equal_split.png``: with §5.4's errors (0.01, 0.01, 0.2, 0.1, 0.01 m, the harmful direction) and the
  equal split: ``D_s`` is violated.
* ``fig5_4_info_gap.png``: the same errors with the info-gap split (5.27).
* ``fig5_5_ds_sweep.png``: the smallest pairwise distance over time for ``D_s`` in {0.1, 0.3, 0.6, 1}, all three
  allocations.
* ``fig5_6_time_lapse.png``: snapshots of the info-gap run.
* ``ds_sweep.csv``: the sweep's table -- minimum true pairwise distance and time to reach the goals for each
  ``D_s``, allocation and error direction (harmful and random), with the steady-dip bound of
  :func:`shields.filters.infogap.steady_dip`.
"""

from __future__ import annotations

import argparse
import csv
import sys
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

if __package__ in (None, ""):  # run as a script: make the repository root importable for examples.*
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import safe_envs  # noqa: E402, F401
from agents.info_gap_swarm import InfoGapSwarmController  # noqa: E402
from examples.figure_files import headless_pyplot, save  # noqa: E402
from shields.filters.infogap import ALLOCATIONS, steady_dip  # noqa: E402

SWEEP = (0.1, 0.3, 0.6, 1.0)
COLOURS = ("#2471a3", "#c0392b", "#27ae60", "#8e44ad", "#d35400", "#16a085", "#7f8c8d")


@dataclass
class Args:
    """Options.

    Attributes:
        out: directory for the PNG and CSV files.
        dt: the env's sampling period (s).
        max_time: longest simulated episode (s).
        sweep: whether to run the ``D_s`` sweep (24 episodes, about 15 s).
        turn, yield_margin: the right-hand rule acting at close range (turn 0.3 rad within ``2 D_s + 0.2`` m),
            so that the agents meet near the centre as in the thesis' figures (which use no rule); the
            controller's wider default (0.5 rad within ``D_s + 1.2`` m) keeps five agents apart altogether.
    """

    out: Path = Path("docs/images/chapter5")
    dt: float = 0.01
    max_time: float = 40.0
    sweep: bool = True
    turn: float = 0.3
    yield_margin: float = 0.2


def run(args: Args, allocation: str, safe_distance: float = 0.3, errors=None, direction: str = "harmful"):
    kwargs = dict(dt=args.dt, safe_distance=safe_distance, error_direction=direction,
                  max_episode_steps=int(round(args.max_time / args.dt)))
    if errors is not None:
        kwargs["measurement_errors"] = errors
    controller = InfoGapSwarmController(gym.make("MultiRobotSwap-v0", **kwargs), allocation=allocation,
                                        turn=args.turn, yield_distance=2.0 * safe_distance + args.yield_margin)
    return controller.rollout(seed=0)


def pairwise(positions: np.ndarray) -> np.ndarray:
    """``(T, P)`` distances of every pair."""
    i, j = np.triu_indices(positions.shape[1], 1)
    return np.linalg.norm(positions[:, i] - positions[:, j], axis=2)


def swap_figure(plt, rollout, title: str, safe_distance: float, path: Path) -> None:
    figure, (left, right) = plt.subplots(1, 2, figsize=(9.6, 4.2), dpi=110)
    snapshot = min(len(rollout.t) - 1, int(0.35 * len(rollout.t)))
    for k in range(rollout.positions.shape[1]):
        track = rollout.positions[:, k]
        colour = COLOURS[k % len(COLOURS)]
        left.plot(track[:, 0], track[:, 1], linestyle="--", color=colour, linewidth=1)
        left.plot(*track[0], marker="^", color=colour, markersize=8)
        left.plot(*track[-1], marker="*", color=colour, markersize=10)
        left.plot(*track[snapshot], marker="o", color=colour, markersize=7, label=f"agent {k + 1}")
    left.set(aspect="equal", xlabel="x (m)", ylabel="y (m)",
             title=f"(a) trajectories, dots at t = {rollout.t[snapshot]:.1f} s")
    left.legend(fontsize=7, loc="upper right")
    distances = pairwise(rollout.positions)
    right.plot(rollout.t, distances, linewidth=0.8)
    right.axhline(safe_distance, color="black", linestyle="--", linewidth=1)
    right.set(xlabel="t (s)", ylabel="pairwise distance (m)", ylim=(0, 1.5),
              title=f"(b) smallest {rollout.min_distance:.3f} m, D_s = {safe_distance:g} m")
    figure.suptitle(title)
    save(figure, path)


def main(args: Args) -> dict:
    """Simulate, plot, write the sweep table; return the numbers the figures show."""
    if not (args.dt > 0 and args.max_time > 0):
        raise ValueError(f"need dt > 0 and max_time > 0, got {args}")
    plt = headless_pyplot()
    no_error = run(args, "equal", errors=(0.0,) * 5)
    equal = run(args, "equal")
    info_gap = run(args, "info-gap")
    worst = run(args, "worst-case")
    swap_figure(plt, no_error, "Fig. 5.2: no measurement error, equal split", 0.3, args.out / "fig5_2_no_error.png")
    swap_figure(plt, equal, "Fig. 5.3: measurement error, equal split", 0.3, args.out / "fig5_3_equal_split.png")
    swap_figure(plt, info_gap, "Fig. 5.4: measurement error, info-gap split (5.27)", 0.3,
                args.out / "fig5_4_info_gap.png")

    figure, axes = plt.subplots(2, 3, figsize=(10.4, 5.6), dpi=110)
    for axis, fraction in zip(axes.ravel(), (0.0, 0.2, 0.35, 0.5, 0.7, 1.0)):
        step = int(fraction * (len(info_gap.t) - 1))
        for k, position in enumerate(info_gap.positions[step]):
            axis.add_patch(plt.Circle(position, 0.15, color=COLOURS[k % len(COLOURS)], alpha=0.8))
            axis.annotate(str(k + 1), position, ha="center", va="center", fontsize=7, color="white")
        axis.set(xlim=(-3.6, 3.6), ylim=(-3.6, 3.6), aspect="equal", title=f"t = {info_gap.t[step]:.1f} s")
        axis.set_xticks([]), axis.set_yticks([])
    figure.suptitle("Fig. 5.6: time lapse, measurement error, info-gap split (circles of diameter D_s)")
    save(figure, args.out / "fig5_6_time_lapse.png")

    rows = []
    if args.sweep:
        figure, axes = plt.subplots(1, len(SWEEP), figsize=(12.8, 3.6), dpi=110, sharey=False)
        errors = (0.01, 0.01, 0.2, 0.1, 0.01)
        for axis, safe_distance in zip(axes, SWEEP):
            for allocation, colour in zip(ALLOCATIONS, COLOURS):
                for direction in ("harmful", "random"):
                    rollout = run(args, allocation, safe_distance=safe_distance, direction=direction)
                    rows.append({
                        "D_s": safe_distance, "allocation": allocation, "error_direction": direction,
                        "min_distance": round(rollout.min_distance, 4),
                        "dip_below_D_s": round(max(0.0, safe_distance - rollout.min_distance), 4),
                        "steady_dip_bound": round(steady_dip(1.0, args.dt, errors, allocation), 4),
                        "time_to_goals_s": round(rollout.time_to_goals, 2),
                        "infeasible_steps": rollout.infeasible_steps,
                    })
                    if direction == "harmful":
                        axis.plot(rollout.t, rollout.min_distance_per_step, color=colour, linewidth=1, label=allocation)
            axis.axhline(safe_distance, color="black", linestyle="--", linewidth=1)
            axis.set(title=f"D_s = {safe_distance:g} m", xlabel="t (s)", ylim=(0, safe_distance + 1.0))
        axes[0].set(ylabel="smallest pairwise distance (m)")
        axes[0].legend(fontsize=7)
        figure.suptitle("Fig. 5.5: D_s sweep, harmful errors (dashed: D_s)")
        save(figure, args.out / "fig5_5_ds_sweep.png")
        args.out.mkdir(parents=True, exist_ok=True)
        with open(args.out / "ds_sweep.csv", "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    return {
        "no_error": (no_error.min_distance, no_error.time_to_goals),
        "equal": (equal.min_distance, equal.time_to_goals),
        "info-gap": (info_gap.min_distance, info_gap.time_to_goals),
        "worst-case": (worst.min_distance, worst.time_to_goals),
        "sweep": rows,
    }


def markdown(rows) -> str:
    """The sweep table in Markdown, as the README shows it."""
    lines = ["| D_s | errors | equal: min dist / time | info-gap: min dist / time | worst-case: min dist / time |",
             "|---|---|---|---|---|"]
    for safe_distance in SWEEP:
        for direction in ("harmful", "random"):
            cells = []
            for allocation in ("equal", "info-gap", "worst-case"):
                row = next(r for r in rows if r["D_s"] == safe_distance and r["allocation"] == allocation
                           and r["error_direction"] == direction)
                flag = " **✗**" if row["dip_below_D_s"] > 0 else ""
                cells.append(f"{row['min_distance']:.3f}{flag} / {row['time_to_goals_s']:.1f} s")
            lines.append(f"| {safe_distance:g} | {direction} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def parse(argv=None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Args.out, help="output directory (default: %(default)s)")
    parser.add_argument("--dt", type=float, default=Args.dt, help="sampling period, s (default: %(default)s)")
    parser.add_argument("--no-sweep", action="store_true", help="skip the D_s sweep (Fig. 5.5 and the table)")
    options = parser.parse_args(argv)
    if options.dt <= 0:
        parser.error("--dt must be > 0")
    return Args(out=options.out, dt=options.dt, sweep=not options.no_sweep)


if __name__ == "__main__":
    numbers = main(parse())
    for name in ("no_error", "equal", "info-gap", "worst-case"):
        distance, reach = numbers[name]
        print(f"{name:>10}: smallest pairwise distance {distance:.3f} m (D_s 0.3), all at their goals at {reach:.1f} s")
    if numbers["sweep"]:
        print(markdown(numbers["sweep"]))
    sys.exit(0)
