"""Chapter 4's figures: the barrier-certified learning-enabled controller (Algorithm 3), Figs. 4.4-4.10.

Run ``python examples/chapter4_figures.py`` (``--help`` for options). On ``UrbanCrossing-v0`` (dt = 0.1 s) it
drives the LQR nominal through :class:`shields.LZCBFShield` (Table 4.1's initial weights, vehicle 2 -0.2 and
vehicle 3 0.1) and writes:

* ``fig4_4_positions.png``: scenario 1, the ``y`` of the ego and of vehicles 2 (the cross street, while it is in
  view) and 3: the ego slows for vehicle 2, then follows vehicle 3 and stops short of the origin.
* ``fig4_5_lqr_alone.png``: (a) the headways under the shield, (b) the LQR alone, which crashes.
* ``fig4_6_weights.png``: scenario 1, the identifier weights ``W_2``, ``W_3`` converge to 0 and -0.1.
* ``fig4_7_replay.png``: the set error ``|l(x, z_hat) - l(x, z)|`` for vehicle 3 with and without experience replay.
* ``fig4_8_scenario2.png``: scenario 2 (vehicle 3 at constant speed, which ``y' = W y`` cannot represent):
  the weight keeps moving, and there is no crash.
* ``fig4_9_scenario3.png``: scenario 3 (the agent of (4.41)): weight and positions, no crash.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

if __package__ in (None, ""):  # run as a script: make the repository root importable for examples.*
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import safe_envs  # noqa: E402, F401
from agents.barrier_certified import BarrierCertifiedController  # noqa: E402
from examples.figure_files import headless_pyplot, save  # noqa: E402


@dataclass
class Args:
    """Options.

    Attributes:
        out: directory for the PNG files.
        seed: seed of the ego's initial state.
    """

    out: Path = Path("docs/images/chapter4")
    seed: int = 0


def run(scenario: int, seed: int, shield: bool = True, **shield_kwargs):
    controller = BarrierCertifiedController(gym.make("UrbanCrossing-v0", scenario=scenario), shield=shield,
                                            shield_kwargs=shield_kwargs)
    return controller.rollout(seed=seed)


def positions(axis, result, title: str, vehicle_2: bool = True) -> None:
    axis.plot(result.t, result.ego[:, 0], label="ego y_e", color="#2471a3")
    if vehicle_2:
        in_view = np.abs(result.agents[:, 1, 0]) <= 17.0
        axis.plot(result.t[in_view], result.agents[in_view, 1, 1], label="vehicle 2 (cross street)", color="#d35400")
    axis.plot(result.t, result.agents[:, 2, 1], label="vehicle 3 / agent ahead", color="#c0392b")
    axis.axhline(0.0, color="grey", linestyle=":", linewidth=1)
    axis.set(xlabel="t (s)", ylabel="y (m)", title=title)
    axis.legend(fontsize=7)


def main(args: Args) -> dict:
    """Simulate the three scenarios, plot, return the numbers the figures show."""
    plt = headless_pyplot()
    first = run(1, args.seed)
    alone = run(1, args.seed, shield=False)
    no_replay = run(1, args.seed, replay=False)
    second = run(2, args.seed)
    third = run(3, args.seed)

    figure, axis = plt.subplots(figsize=(6.4, 3.8), dpi=110)
    positions(axis, first, "Fig. 4.4: scenario 1 under the L-ZCBF")
    save(figure, args.out / "fig4_4_positions.png")

    figure, (left, right) = plt.subplots(1, 2, figsize=(9.6, 3.8), dpi=110)
    for k, name in enumerate(("l2 (vehicle 2)", "l3 (vehicle 3)")):
        finite = np.isfinite(first.headways[:, k])
        left.plot(first.t[finite], first.headways[finite, k], label=name)
    left.axhline(0.0, color="black", linewidth=0.8)
    left.set(xlabel="t (s)", ylabel="headway (4.39) (m)", title="(a) headways with the L-ZCBF", ylim=(-2, 40))
    left.legend(fontsize=7)
    positions(right, alone, f"(b) LQR alone: {'crash' if alone.crashed else 'no crash'} at t = {alone.t[-1]:.1f} s")
    figure.suptitle("Fig. 4.5")
    save(figure, args.out / "fig4_5_lqr_alone.png")

    figure, axis = plt.subplots(figsize=(6.4, 3.6), dpi=110)
    for agent_id, target in ((2, 0.0), (3, -0.1)):
        if agent_id in first.weights:
            t, w = first.weights[agent_id].T
            axis.plot(t, w, label=f"W_{agent_id} (true {target:g})")
    axis.set(xlabel="t (s)", ylabel="identifier weight", title="Fig. 4.6: scenario 1 weights")
    axis.legend()
    save(figure, args.out / "fig4_6_weights.png")

    figure, axis = plt.subplots(figsize=(6.4, 3.6), dpi=110)
    for result, label in ((first, "with experience replay (4.29)"), (no_replay, "without replay")):
        t, e = result.set_errors[3].T
        axis.semilogy(t, np.maximum(np.abs(e), 1e-16), label=label)
    axis.set(xlabel="t (s)", ylabel="|set error| vehicle 3 (m)", title="Fig. 4.7: set error (4.25)")
    axis.legend()
    save(figure, args.out / "fig4_7_replay.png")

    scenes = ((second, "fig4_8_scenario2.png", "Fig. 4.8: scenario 2 (model cannot fit)", True),
              (third, "fig4_9_scenario3.png", "Figs. 4.9-4.10: scenario 3 (agent (4.41))", False))
    for result, name, title, vehicle_2 in scenes:
        figure, (left, right) = plt.subplots(1, 2, figsize=(9.6, 3.6), dpi=110)
        t, w = result.weights[3].T
        left.plot(t, w, color="#c0392b")
        left.set(xlabel="t (s)", ylabel="W_3", title="identifier weight of the agent ahead")
        positions(right, result, f"positions: {'crash' if result.crashed else 'no crash'}", vehicle_2)
        figure.suptitle(title)
        save(figure, args.out / name)

    def settle(result):
        t, w = result.weights[3].T
        return float(t[np.flatnonzero(np.abs(w + 0.1) > 1e-3)[-1]]) if np.any(np.abs(w + 0.1) > 1e-3) else 0.0

    return {
        "crashed": {1: first.crashed, 2: second.crashed, 3: third.crashed}, "lqr_alone_crashed": alone.crashed,
        "min_headway": {1: first.min_headway, 2: second.min_headway, 3: third.min_headway},
        "W3_final": float(first.weights[3][-1, 1]), "W2_final": float(first.weights[2][-1, 1]),
        "settle_time_replay": settle(first), "settle_time_no_replay": settle(no_replay),
        "ego_final": first.ego[-1].tolist(), "min_speed_before_cross": float(first.ego[first.ego[:, 0] < -30, 1].min()),
    }


def parse(argv=None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Args.out, help="output directory (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=Args.seed, help="initial-state seed (default: %(default)s)")
    options = parser.parse_args(argv)
    return Args(out=options.out, seed=options.seed)


if __name__ == "__main__":
    numbers = main(parse())
    print(f"crashes with the L-ZCBF: {numbers['crashed']}; LQR alone crashed: {numbers['lqr_alone_crashed']}")
    print(f"smallest headway (m): {', '.join(f'scenario {k}: {v:.3f}' for k, v in numbers['min_headway'].items())}")
    print(
        f"scenario 1 weights: W_2 -> {numbers['W2_final']:.4f} (true 0), W_3 -> {numbers['W3_final']:.4f} (true -0.1); "
        f"|W_3 + 0.1| < 1e-3 from t = {numbers['settle_time_replay']:.1f} s with replay, "
        f"{numbers['settle_time_no_replay']:.1f} s without"
    )
    print(
        f"ego: slowest {numbers['min_speed_before_cross']:.2f} m/s before the cross street, ends at "
        f"y = {numbers['ego_final'][0]:.2f} m, v = {numbers['ego_final'][1]:.2f} m/s"
    )
    sys.exit(0)
