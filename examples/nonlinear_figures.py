"""The nonlinear shield's two envs, bare against shielded, as pictures and counts.

Run ``python examples/nonlinear_figures.py`` (``--help`` for options). It writes, under ``--out``:

* ``nonlinear_pendulum.png``: ``SafePendulum-v0`` (Gymnasium's Pendulum-v1 with ``|theta| <= 0.3`` rad) under a
  bang-bang agent (``+-2`` N m, the sign flipped every 10 steps): the angle, bare and through ``CBFShield``;
  and the torque the shield executed against the one proposed.
* ``nonlinear_unicycle.png``: ``UnicycleObstacles-v0`` under an agent that drives at full speed at each obstacle
  in turn (2, 1, 0, 6 s each): the paths, bare (through the discs) and shielded (around them, stopping at their edge).

and prints, for ``--episodes`` seeded episodes each, the violating and infeasible steps of both agents, the mean
correction and the share of steps standing still, bare and shielded (the numbers the README's table shows).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

if __package__ in (None, ""):  # run as a script: make the repository root importable for examples.*
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import safe_envs  # noqa: E402, F401
from examples.figure_files import headless_pyplot, save  # noqa: E402
from shields import CBFShield  # noqa: E402


@dataclass
class Args:
    """Options.

    Attributes:
        out: directory for the PNG files.
        episodes: seeded episodes per env, agent and shield for the counts.
        quiet: print nothing.
    """

    out: Path = Path("docs/images")
    episodes: int = 20
    quiet: bool = False


def bang_bang(obs, step):
    return np.array([2.0 if (step // 10) % 2 else -2.0], dtype=np.float32)


SEEK_ORDER = (2, 1, 0)


def obstacle_seeker(obs, step):
    """Full speed at the centre of obstacle 2, then 1, then 0, 60 steps each (observation: its offset at 6 + 3k)."""
    k = SEEK_ORDER[(step // 60) % 3]
    offset = obs[6 + 3 * k: 8 + 3 * k]
    heading = math.atan2(obs[3], obs[2])
    error = (math.atan2(offset[1], offset[0]) - heading + math.pi) % (2 * math.pi) - math.pi
    return np.array([1.0, np.clip(4.0 * error, -2.0, 2.0)], dtype=np.float32)


def episode(env, policy, seed: int, steps: int):
    """The states (from ``safety``), the executed and proposed actions, and the counts of one episode."""
    obs, _ = env.reset(seed=seed)
    states = [np.array(env.get_wrapper_attr("safety").state)]
    proposed, executed = [], []
    violations = infeasible = 0
    for step in range(steps):
        action = policy(obs, step)
        obs, _, terminated, truncated, info = env.step(action)
        states.append(np.array(env.get_wrapper_attr("safety").state))
        proposed.append(action.copy())
        executed.append(info.get("executed_action", action))
        violations += int(info["violation"])
        infeasible += int("shield" in info and not info["shield"]["feasible"])
        if terminated or truncated:
            break
    return np.array(states), np.array(proposed), np.array(executed), violations, infeasible


STILL = 1e-3
"""A step stands still when no state component moves by more than this (m, rad): the robot stopped, not turning."""


def counts(env_id: str, policy, episodes: int, steps: int) -> dict:
    """Violating and infeasible steps over ``episodes`` seeded episodes, bare and shielded; the mean correction
    ``|executed - proposed|`` per step and the share of steps that stand still (:data:`STILL`)."""
    result = {}
    for name, env in (("bare", gym.make(env_id)), ("cbf", CBFShield(gym.make(env_id)))):
        runs = [episode(env, policy, seed, steps) for seed in range(episodes)]
        corrections = np.concatenate([np.linalg.norm(np.asarray(run[2], float) - run[1], axis=1) for run in runs])
        still = np.concatenate([np.abs(np.diff(run[0], axis=0)).max(axis=1) <= STILL for run in runs])
        result[name] = {"violating_steps": sum(run[3] for run in runs), "infeasible_steps": sum(run[4] for run in runs),
                        "violating_episodes": sum(run[3] > 0 for run in runs), "episodes": episodes,
                        "steps": steps, "mean_correction": float(corrections.mean()),
                        "standing_still": float(still.mean())}
    return result


def main(args: Args) -> dict:
    """Draw both figures; return the counts."""
    if args.episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {args.episodes}")
    plt = headless_pyplot()
    numbers = {"pendulum": counts("SafePendulum-v0", bang_bang, args.episodes, 200),
               "unicycle": counts("UnicycleObstacles-v0", obstacle_seeker, args.episodes, 300)}

    bare = episode(gym.make("SafePendulum-v0"), bang_bang, 0, 200)
    shielded = episode(CBFShield(gym.make("SafePendulum-v0")), bang_bang, 0, 200)
    t = np.arange(len(shielded[0])) * 0.05
    figure, (top, bottom) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    top.plot(np.arange(len(bare[0])) * 0.05, bare[0][:, 0], color="tab:red", label="bare")
    top.plot(t, shielded[0][:, 0], color="tab:blue", label="CBFShield")
    for limit in (-0.3, 0.3):
        top.axhline(limit, color="k", linestyle="--", linewidth=1)
    top.set_ylim(-1.0, 1.0)
    top.set_ylabel("theta (rad)")
    top.set_title("SafePendulum-v0, bang-bang agent (+-2 N m every 10 steps)")
    top.legend(loc="lower left")
    bottom.step(t[1:], shielded[1][:, 0], color="tab:gray", where="post", label="proposed")
    bottom.step(t[1:], shielded[2][:, 0], color="tab:blue", where="post", label="executed (shield)")
    bottom.set_ylabel("torque (N m)")
    bottom.set_xlabel("t (s)")
    bottom.legend(loc="lower left")
    save(figure, args.out / "nonlinear_pendulum.png")

    env = gym.make("UnicycleObstacles-v0")
    figure, axis = plt.subplots(figsize=(7, 4.2))
    for ox, oy, r in env.unwrapped.obstacles:
        axis.add_patch(plt.Circle((ox, oy), r, color="tab:red", alpha=0.35))
    paths = {"bare": episode(env, obstacle_seeker, 0, 300)[0],
             "CBFShield": episode(CBFShield(gym.make("UnicycleObstacles-v0")), obstacle_seeker, 0, 300)[0]}
    for (name, path), colour in zip(paths.items(), ("tab:red", "tab:blue")):
        axis.plot(path[:, 0], path[:, 1], color=colour, label=name)
    axis.plot(*paths["bare"][0, :2], "ko", label="start")
    axis.set_aspect("equal")
    axis.set_xlim(-5, 3)
    axis.set_ylim(-3, 2)
    axis.set_title("UnicycleObstacles-v0, an agent driving at each obstacle in turn")
    axis.legend(loc="upper left")
    save(figure, args.out / "nonlinear_unicycle.png")
    if not args.quiet:
        for env_name, by_shield in numbers.items():
            for shield, c in by_shield.items():
                print(f"{env_name:9s} {shield:5s} violating steps {c['violating_steps']:5d} "
                      f"({c['violating_episodes']}/{c['episodes']} episodes), infeasible {c['infeasible_steps']}, "
                      f"mean correction {c['mean_correction']:.3f}, standing still {100 * c['standing_still']:.0f} %")
    return numbers


def parse(argv=None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Args.out)
    parser.add_argument("--episodes", type=int, default=Args.episodes)
    parser.add_argument("--quiet", action="store_true")
    options = parser.parse_args(argv)
    return Args(out=options.out, episodes=options.episodes, quiet=options.quiet)


if __name__ == "__main__":
    main(parse())
