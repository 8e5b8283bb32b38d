"""Chapter 3's figures: safe and stable off-policy RL (Algorithm 2) on the unknown plant (3.37), Figs. 3.2-3.5.

Run ``python examples/chapter3_figures.py`` (``--help`` for options). On ``LinearExploration-v0`` at dt = 0.01 s
it runs Algorithm 2 (:class:`agents.SafeStableOffPolicyRL`: AR-CBF-shielded noisy data collection, policy
iteration (3.36), the learned policy through the shield), then the plain off-policy learner with the same
noise and with the noise cut by hand, and writes:

* ``fig3_2_states.png``: ``x1``, ``x2`` under Algorithm 2 with the box (3.38); collection, then exploitation.
* ``fig3_3_plain.png``: the plain learner: with the same noise it diverges (the env truncates at
  ``|x| > 20``); with the noise divided by ``noise_cut`` it stays bounded but leaves the box.
* ``fig3_4_weights.png``: the identifier's weight errors ``|w_i - w_hat_i|`` and their bound (the data bound of
  :mod:`shields.filters.identifier`), log scale. The truth is read here, by the script, for the plot only.
* ``fig3_5_iterations.png``: ``||P_k - P*||`` and ``||K_k - K*||`` over the iterations, ``P*`` from
  ``scipy.linalg.solve_continuous_are``.

The thesis does not print its noise; here it is a sum of ten sinusoids with RMS ``1.6 u_max = 8`` (clipped to
the bounds ``|u| <= 5``), the default of :class:`agents.SafeStableOffPolicyRL`.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import scipy.linalg

if __package__ in (None, ""):  # run as a script: make the repository root importable for examples.*
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import safe_envs  # noqa: E402, F401
from agents.safe_stable_off_policy import SafeStableOffPolicyRL  # noqa: E402
from examples.figure_files import headless_pyplot, save  # noqa: E402

WEIGHT_LABELS = ("w1 = A11", "w2 = A12", "w3 = B1", "w4 = A21", "w5 = A22", "w6 = B2")


@dataclass
class Args:
    """Options.

    Attributes:
        out: directory for the PNG files.
        seed: seed of the initial state.
        dt: the env's sampling period (s).
        exploit_time: seconds of the learned policy after the iteration.
        noise_cut: the plain learner's second run divides the noise by this (Fig. 3.3's "reduced by hand").
    """

    out: Path = Path("docs/images/chapter3")
    seed: int = 0
    dt: float = 0.01
    exploit_time: float = 5.0
    noise_cut: float = 3.0


def _env(dt: float):
    return gym.make("LinearExploration-v0", dt=dt, max_episode_steps=10 ** 9)


def main(args: Args) -> dict:
    """Run Algorithm 2 and the plain learner, plot, return the numbers the figures show."""
    if not (args.dt > 0 and args.exploit_time > 0 and args.noise_cut >= 1):
        raise ValueError(f"need dt > 0, exploit_time > 0, noise_cut >= 1; got {args}")
    plt = headless_pyplot()
    env = _env(args.dt)
    truth = env.unwrapped.model  # for the plots and the printed errors only; the learners never read it
    params = env.unwrapped.params
    box = np.array(params.half_widths)
    learner = SafeStableOffPolicyRL(env)
    run = learner.learn(seed=args.seed, exploit_time=args.exploit_time)
    same_noise = SafeStableOffPolicyRL(_env(args.dt), shield=False).learn(seed=args.seed,
                                                                          exploit_time=args.exploit_time)
    amplitude = learner.noise.amplitude / args.noise_cut
    reduced = SafeStableOffPolicyRL(_env(args.dt), shield=False, noise_amplitude=amplitude).learn(
        seed=args.seed, exploit_time=args.exploit_time)
    P_star = scipy.linalg.solve_continuous_are(truth.A, truth.B, learner.Q, learner.R)
    K_star = np.linalg.solve(learner.R, truth.B.T @ P_star)

    t = np.concatenate([[0.0], run.t])
    switch = run.collection_steps * args.dt
    figure, axes = plt.subplots(2, 1, figsize=(6.4, 4.8), dpi=110, sharex=True)
    for k, axis in enumerate(axes):
        axis.plot(t, run.states[:, k], color="#2471a3")
        for edge in (box[k], -box[k]):
            axis.axhline(edge, color="#c0392b", linestyle="--", linewidth=1)
        axis.axvline(switch, color="grey", linestyle=":", linewidth=1)
        axis.set(ylabel=f"x{k + 1}")
    axes[0].set_title(f"Fig. 3.2: Algorithm 2 (collection until t = {switch:.1f} s, then the learned policy)")
    axes[1].set(xlabel="t (s)")
    save(figure, args.out / "fig3_2_states.png")

    figure, axes = plt.subplots(1, 2, figsize=(8.4, 3.6), dpi=110)
    for axis, plain, title in ((axes[0], same_noise, "same noise"), (axes[1], reduced, f"noise / {args.noise_cut:g}")):
        time_axis = np.concatenate([[0.0], plain.t])
        for k, colour in enumerate(("#2471a3", "#27ae60")):
            axis.plot(time_axis, plain.states[:, k], color=colour, label=f"x{k + 1}")
            for edge in (box[k], -box[k]):
                axis.axhline(edge, color=colour, linestyle="--", linewidth=0.8)
        state = "diverged" if plain.diverged else f"{plain.violations} steps out of the box"
        axis.set(xlabel="t (s)")
        axis.set_title(f"{title}: {state}", fontsize=10)
        axis.legend(loc="upper left")
    figure.suptitle("Fig. 3.3: the plain learner without the AR-CBF")
    save(figure, args.out / "fig3_3_plain.png")

    W_true = np.hstack([truth.A, truth.B])
    errors = np.abs(run.W_hat - W_true)  # (T, n, n + m)
    figure, axes = plt.subplots(2, 3, figsize=(9.6, 4.8), dpi=110, sharex=True)
    order = [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]  # w1..w6 as (3.39) numbers them
    for axis, (i, j), label in zip(axes.ravel(), order, WEIGHT_LABELS):
        axis.semilogy(run.t, np.maximum(errors[:, i, j], 1e-12), color="#2471a3", label="|error|")
        axis.semilogy(run.t, run.bound[:, i, j], color="#c0392b", linestyle="--", label="bound")
        axis.set(title=label)
    for axis in axes[1]:
        axis.set(xlabel="t (s)")
    axes[0, 0].legend()
    figure.suptitle("Fig. 3.4: identifier weight errors and their data bound")
    save(figure, args.out / "fig3_4_weights.png")

    iteration = run.iteration
    P_err = [np.linalg.norm(P - P_star) / np.linalg.norm(P_star) for P in iteration.P]
    K_err = [np.linalg.norm(K - K_star) / np.linalg.norm(K_star) for K in iteration.K]
    figure, axis = plt.subplots(figsize=(6.4, 3.6), dpi=110)
    axis.semilogy(range(1, len(P_err) + 1), P_err, marker="o", label="||P_k - P*|| / ||P*||")
    axis.semilogy(range(len(K_err)), K_err, marker="s", label="||K_k - K*|| / ||K*|| (K_0: prior's LQR)")
    axis.set(xlabel="iteration k", title="Fig. 3.5: policy iteration toward the ARE solution")
    axis.legend()
    save(figure, args.out / "fig3_5_iterations.png")

    return {
        "violations": run.violations,
        "infeasible_steps": learner.env.infeasible_steps,
        "max_abs_state": np.abs(run.states).max(axis=0).tolist(),
        "collection_time_s": switch,
        "iterations": iteration.iterations,
        "P_relative_error": P_err[-1],
        "K_relative_error": K_err[-1],
        "bound_held": bool(np.all(run.bound >= errors)),
        "final_bound": run.bound[-1].max(),
        "final_error": errors[-1].max(),
        "plain_same_noise_diverged": same_noise.diverged,
        "plain_reduced_noise_diverged": reduced.diverged,
        "plain_reduced_noise_violations": reduced.violations,
    }


def parse(argv=None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Args.out, help="output directory (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=Args.seed, help="initial-state seed (default: %(default)s)")
    parser.add_argument("--dt", type=float, default=Args.dt, help="sampling period, s (default: %(default)s)")
    parser.add_argument("--exploit-time", type=float, default=Args.exploit_time,
                        help="seconds of the learned policy (default: %(default)s)")
    options = parser.parse_args(argv)
    if options.dt <= 0 or options.exploit_time <= 0:
        parser.error("--dt and --exploit-time must be > 0")
    return Args(out=options.out, seed=options.seed, dt=options.dt, exploit_time=options.exploit_time)


if __name__ == "__main__":
    numbers = main(parse())
    print(f"Algorithm 2: {numbers['violations']} violating steps, {numbers['infeasible_steps']} infeasible "
          f"AR-CBF steps, max |x| = {np.round(numbers['max_abs_state'], 3).tolist()} (box [1, 1.4])")
    print(f"collection {numbers['collection_time_s']:.1f} s, {numbers['iterations']} iterations: "
          f"|P - P*|/|P*| = {numbers['P_relative_error']:.1e}, |K - K*|/|K*| = {numbers['K_relative_error']:.1e}")
    print(f"identifier: bound >= error at every step: {numbers['bound_held']}; final max error "
          f"{numbers['final_error']:.1e}, bound {numbers['final_bound']:.1e}")
    print(f"plain learner: same noise diverged: {numbers['plain_same_noise_diverged']}; reduced noise diverged: "
          f"{numbers['plain_reduced_noise_diverged']}, {numbers['plain_reduced_noise_violations']} steps outside "
          "the box")
    sys.exit(0)
