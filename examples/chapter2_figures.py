"""Chapter 2's figures: safe off-policy RL (Algorithm 1) on lane keeping, Figs. 2.1-2.4 as PNG files.

Run ``python examples/chapter2_figures.py`` (``--help`` for options). It learns two policies from the same
safe data (straight road, dt = 0.005 s, see :func:`agents.safe_off_policy.train_safe_off_policy`): one with
the barrier term of (2.10) (``gamma = (0.95, 2)``, Table 2.1) and one with the plain quadratic cost. It then
drives both on the default road (the curvature steps to ``d = 0.1`` rad/s at t = 3 s) from the same initial
state and writes the figures below.

The model is the thesis' as printed (``printed_model=True``: no yaw-rate damping); ``--reference-model``
uses the env's default model instead. The closed loop is simulated at dt = 0.005 s: the learned policy is a
continuous-time state feedback, and at the env's default 0.05 s its fast closed-loop mode (about -110 rad/s)
is not resolved (sampled, the loop chatters against the steering limit). Files:

* ``fig2_1_lateral_displacement.png``: ``y(t)`` with both policies and the lane edges ``+-0.45`` m.
* ``fig2_2_states.png``: every state under the barrier policy. After the curvature step they settle at the
  disturbance's equilibrium ``(A + B P) x = -E d`` (not the origin: a constant ``d`` with a state feedback
  and no integral action leaves a steady offset); the script prints it next to the simulated end state.
* ``fig2_3_actor_weights.png``, ``fig2_4_critic_weights.png``: the weights over policy iterations.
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
from agents.safe_off_policy import train_safe_off_policy  # noqa: E402
from examples.figure_files import headless_pyplot, save  # noqa: E402

STATE_LABELS = ("y (m)", "v (m/s)", "phi (rad)", "psi (rad/s)")


@dataclass
class Args:
    """Options.

    Attributes:
        out: directory for the PNG files.
        seed: seed of the data collection.
        initial_state: the closed-loop runs' initial state ``[y, v, phi, psi]``.
        duration: closed-loop simulated time (s).
    """

    out: Path = Path("docs/images/chapter2")
    seed: int = 0
    initial_state: tuple = (0.2, 0.0, 0.0, 0.0)
    duration: float = 15.0
    printed_model: bool = True


SIMULATION_DT = 0.005


def simulate(policy, initial_state, duration, printed_model):
    env = gym.make("LaneKeeping-v0", dt=SIMULATION_DT, printed_model=printed_model, terminate_on_violation=False,
                   max_episode_steps=int(round(duration / SIMULATION_DT)))
    obs, _ = env.reset(seed=0, options={"state": initial_state})
    times, states = [0.0], [obs.astype(float)]
    while True:
        obs, _, terminated, truncated, info = env.step(policy.predict(obs)[0])
        times.append(info["t"])
        states.append(obs.astype(float))
        if terminated or truncated:
            return np.array(times), np.array(states), env.unwrapped.model


def main(args: Args) -> dict:
    """Learn, simulate, plot; return the numbers the figures show."""
    plt = headless_pyplot()

    env = gym.make("LaneKeeping-v0", printed_model=args.printed_model)
    safe = train_safe_off_policy(env, gamma=(0.95, 2.0), seed=args.seed)
    plain = train_safe_off_policy(env, gamma=None, seed=args.seed)
    t, safe_states, model = simulate(safe, args.initial_state, args.duration, args.printed_model)
    _, plain_states, _ = simulate(plain, args.initial_state, args.duration, args.printed_model)
    y_max = float(env.unwrapped.params.y_max)

    figure, axis = plt.subplots(figsize=(6.4, 3.6), dpi=110)
    axis.plot(t, safe_states[:, 0], label="with the CBF term (2.10)", color="#2471a3")
    axis.plot(t, plain_states[:, 0], label="without (quadratic cost)", color="#c0392b", linestyle="--")
    for edge in (y_max, -y_max):
        axis.axhline(edge, color="black", linewidth=0.8)
    axis.axvline(3.0, color="grey", linewidth=0.6, linestyle=":")
    axis.set(xlabel="t (s)", ylabel="lateral displacement y (m)", title="Fig. 2.1: curvature step at t = 3 s")
    axis.legend(loc="center right")
    save(figure, args.out / "fig2_1_lateral_displacement.png")

    d = 0.1
    equilibrium = np.linalg.solve(model.A + model.B @ safe.P, -model.E.ravel() * d)
    figure, axes = plt.subplots(2, 2, figsize=(7.2, 4.8), dpi=110, sharex=True)
    for k, axis in enumerate(axes.ravel()):
        axis.plot(t, safe_states[:, k], color="#2471a3")
        axis.axhline(equilibrium[k], color="grey", linestyle=":", linewidth=1)
        axis.set(ylabel=STATE_LABELS[k])
    for axis in axes[1]:
        axis.set(xlabel="t (s)")
    figure.suptitle("Fig. 2.2: states under the learned safe policy (dotted: equilibrium for d = 0.1)")
    save(figure, args.out / "fig2_2_states.png")

    actor = np.array([P.ravel() for P in safe.fit_result.actor_history])
    figure, axis = plt.subplots(figsize=(6.4, 3.6), dpi=110)
    for k in range(actor.shape[1]):
        axis.plot(range(1, len(actor) + 1), actor[:, k], marker="o", label=f"P{k + 1}")
    axis.set(xlabel="iteration", ylabel="actor weight", title="Fig. 2.3: actor weights")
    axis.legend(ncol=4)
    save(figure, args.out / "fig2_3_actor_weights.png")

    critic = np.array(safe.fit_result.critic_history)
    large = np.abs(critic[-1]) >= 1.0
    figure, axes = plt.subplots(1, 2, figsize=(8.4, 3.6), dpi=110)
    for axis, mask, title in ((axes[0], large, "|W| >= 1"), (axes[1], ~large, "|W| < 1")):
        for k in np.flatnonzero(mask):
            axis.plot(range(1, len(critic) + 1), critic[:, k], marker="o", label=f"W{k + 1}")
        axis.set(xlabel="iteration", title=title)
        axis.legend(fontsize=7, ncol=2)
    axes[0].set(ylabel="critic weight")
    figure.suptitle("Fig. 2.4: critic weights")
    save(figure, args.out / "fig2_4_critic_weights.png")

    return {
        "max_abs_y_with_barrier": float(np.abs(safe_states[:, 0]).max()),
        "max_abs_y_without": float(np.abs(plain_states[:, 0]).max()),
        "iterations": safe.fit_result.iterations,
        "actor": safe.P.ravel().tolist(),
        "equilibrium": equilibrium.tolist(),
        "final_state": safe_states[-1].tolist(),
    }


def parse(argv=None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Args.out, help="output directory (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=Args.seed, help="data seed (default: %(default)s)")
    parser.add_argument("--duration", type=float, default=Args.duration,
                        help="simulated seconds (default: %(default)s)")
    parser.add_argument("--reference-model", action="store_true",
                        help="the env's default model (with yaw damping) instead of the thesis' printed one")
    options = parser.parse_args(argv)
    if options.duration <= 3.0:
        parser.error(f"--duration must exceed the curvature step at 3 s, got {options.duration}")
    return Args(out=options.out, seed=options.seed, duration=options.duration,
                printed_model=not options.reference_model)


if __name__ == "__main__":
    numbers = main(parse())
    print(f"max |y|: {numbers['max_abs_y_with_barrier']:.3f} m with the CBF term, "
          f"{numbers['max_abs_y_without']:.3f} m without (lane edge 0.45 m)")
    print(f"policy iteration: {numbers['iterations']} iterations; learned u = P x with P = "
          f"{np.round(numbers['actor'], 3).tolist()}")
    print(f"equilibrium for d = 0.1: {np.round(numbers['equilibrium'], 4).tolist()}; "
          f"state at the end: {np.round(numbers['final_state'], 4).tolist()}")
    sys.exit(0)
