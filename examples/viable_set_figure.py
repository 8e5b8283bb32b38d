"""The urban crossing's headway, as the shield keeps it: the viable set against the (4.39) set ``h >= 0``.

Run ``python examples/viable_set_figure.py [--out DIR]`` (about 10 s). It writes ``viable_set_urban.png``: in the
plane of the gap to vehicle 3 (m) and the ego's speed (m/s), the set ``h = gap - v/2 >= 0`` of (4.39), the
viable set ``CBFShield`` certifies and keeps by default (:mod:`shields.certificate.viable`, scenario 1), the continuous
braking bound ``gap >= v/2 + max(0, v - 2)^2 / 8`` of a still point, and the trajectory of the stress battery's
bang-bang/20 agent (seed 100002) under each: on the (4.39) rows (``keep="barriers"``) it crosses the viable
set's edge, its steps go infeasible (crosses) and the headway ends below 0; keeping the viable set it stays in.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np

if __package__ in (None, ""):  # run as a script: make the repository root importable for examples.*
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import safe_envs  # noqa: E402, F401
from examples.figure_files import headless_pyplot, save  # noqa: E402
from safeshield.stress import open_loop  # noqa: E402
from shields import CBFShield  # noqa: E402
from shields.certificate import UncertifiedShieldWarning  # noqa: E402

SEED = 100002
"""The bang-bang/20 episode of the 30-episode battery whose headway went negative on the (4.39) rows."""


def trajectory(keep: str) -> dict:
    """The gap to vehicle 3, the speed and the feasibility of each step of the bang-bang/20 agent."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UncertifiedShieldWarning)  # keep="barriers": refuted, as the figure shows
        env = CBFShield(gym.make("UrbanCrossing-v0", scenario=1), keep=keep)
    policy = open_loop(env, "bang-bang/20", np.random.default_rng(SEED))
    env.reset(seed=SEED)
    gaps, speeds, feasible, headways = [], [], [], []
    for step in range(400):
        _, _, terminated, truncated, info = env.step(np.asarray(policy(step, env), dtype=np.float32))
        core = env.unwrapped
        gaps.append(core._y3 - core._x[0])
        speeds.append(core._x[1])
        feasible.append(info["shield"]["feasible"])
        headways.append(float(info["h"][1]))
        if terminated or truncated:
            break
    return dict(gap=np.array(gaps), speed=np.array(speeds), feasible=np.array(feasible), h=np.array(headways),
                certificate=env.certificate)


def viable_edge(certificate, speeds: np.ndarray) -> np.ndarray:
    """The viable set's smallest gap to vehicle 3 at each speed (its halfspaces over ``(y, v, d)`` at ``y = 0``)."""
    polytope = certificate.moving_sets.polytope("l3 headway (4.39)")
    A, b = polytope.A, polytope.b
    edge = []
    for v in speeds:
        # A (0, v, d) <= b: rows with A[:, 2] < 0 bound d from below
        lower = A[:, 2] < 0
        inside_speed = np.all(A[~lower, 1] * v <= b[~lower] + 1e-9) if np.any(~lower) else True
        edge.append(np.max((b[lower] - A[lower, 1] * v) / A[lower, 2]) if inside_speed else np.nan)
    return np.array(edge)


def main(argv=None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("docs/images"))
    args = parser.parse_args(argv)
    plt = headless_pyplot()
    rows, kept = trajectory("barriers"), trajectory("auto")
    figure, axis = plt.subplots(figsize=(9.5, 4.6))
    speeds = np.linspace(-5.0, 20.0, 251)
    edge = viable_edge(kept["certificate"], speeds)
    all_speeds = np.linspace(-6.0, 33.0, 391)
    axis.fill_betweenx(all_speeds, np.maximum(all_speeds / 2, -2.0), 130, color="0.88",
                       label="(4.39): h = gap - v/2 >= 0")
    axis.fill_betweenx(speeds, edge, 130, color="#9ecae1", label="viable set (certified, kept by default)")
    braking = speeds / 2 + np.maximum(0.0, speeds - 2.0) ** 2 / 8.0
    axis.plot(braking, speeds, "k:", lw=1, label="braking bound of a still point")
    axis.plot(rows["gap"], rows["speed"], color="#d62728", lw=1.2, label="bang-bang/20, keep='barriers'")
    bad = ~rows["feasible"]
    axis.plot(rows["gap"][bad], rows["speed"][bad], "x", color="#d62728", ms=4, label="infeasible step")
    axis.plot(kept["gap"], kept["speed"], color="#08519c", lw=1.2, label="bang-bang/20, viable set kept")
    axis.set_xlim(-2, 130)
    axis.set_ylim(-6, 33)
    axis.set_xlabel("gap to vehicle 3, y3 - y_e (m)")
    axis.set_ylabel("ego speed v_e (m/s)")
    axis.set_title(f"UrbanCrossing-v0, scenario 1, seed {SEED}: min h {rows['h'].min():.2f} m on the rows, "
                   f"{kept['h'].min():.2g} m kept", fontsize=9)
    axis.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    path = args.out / "viable_set_urban.png"
    save(figure, path)
    print(f"wrote {path}")
    return path


if __name__ == "__main__":
    main()
