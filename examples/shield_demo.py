"""Random and LQR agents, with and without the CBF shield, on every env: returns, violations, corrections.

Run ``python examples/shield_demo.py`` (``--help`` for options). Prints one table row per
(env, agent, shield) with the mean return and, over all seeded episodes, the episodes with a violation,
the violating steps, the shield's interventions and its mean correction ``||u_safe - u_nom||``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

import safe_envs
from agents import LQR
from safeshield.records import EpisodeRecorder
from shields import CBFShield

CASES = (
    ("LaneKeeping-v0", {}),
    ("LinearExploration-v0", {}),
    ("UrbanCrossing-v0", {"scenario": 1}),
    ("MultiRobotSwap-v0", {}),
)


@dataclass
class Args:
    """Options of the demo.

    Attributes:
        episodes: seeded episodes per (env, agent, shield).
        envs: env ids to run (default: every registered env).
        quiet: no progress bar.
    """

    episodes: int = 10
    envs: tuple = tuple(env_id for env_id, _ in CASES)
    quiet: bool = False


def run_episodes(env_id, kwargs, agent_name, shielded, episodes):
    """Seeded episodes of one (env, agent, shield); the per-episode counts come from ``EpisodeRecorder``."""
    rows = []
    for seed in range(episodes):
        env = EpisodeRecorder(CBFShield(gym.make(env_id, **kwargs)) if shielded else gym.make(env_id, **kwargs))
        rng = np.random.default_rng(seed)
        lqr = LQR.from_env(env)
        obs, _ = env.reset(seed=seed)
        while True:
            if agent_name == "random":
                action = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
            else:
                action = lqr.predict(obs)[0]
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
        rows.append(env.rows[-1])
    return {
        "return": [row["return"] for row in rows],
        "violating_episodes": sum(row["violations"] > 0 for row in rows),
        "violating_steps": sum(row["violations"] for row in rows),
        "steps": sum(row["length"] for row in rows),
        "interventions": sum(row["interventions"] for row in rows),
        "correction": sum(row["mean_correction"] * row["length"] for row in rows),
    }


def main(args: Args) -> list:
    """Run the sweep; return one dict per table row (and print the table)."""
    if args.episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {args.episodes}")
    unknown = set(args.envs) - set(safe_envs.ENVIRONMENTS)
    if unknown:
        raise ValueError(f"unknown env ids {sorted(unknown)}; choose from {sorted(safe_envs.ENVIRONMENTS)}")
    cases = [(env_id, kwargs) for env_id, kwargs in CASES if env_id in args.envs]
    jobs = [(e, k, a, s) for e, k in cases for a in ("random", "lqr") for s in (False, True)]
    try:
        from tqdm import tqdm

        progress = tqdm(jobs, disable=args.quiet, desc="runs", file=sys.stderr)
    except ImportError:
        progress = jobs
    rows = []
    for env_id, kwargs, agent, shielded in progress:
        t = run_episodes(env_id, kwargs, agent, shielded, args.episodes)
        rows.append({
            "env": env_id,
            "agent": agent,
            "shield": "cbf" if shielded else "none",
            "mean_return": float(np.mean(t["return"])),
            "violating_episodes": t["violating_episodes"],
            "episodes": args.episodes,
            "violating_steps": t["violating_steps"],
            "steps": t["steps"],
            "interventions": t["interventions"],
            "mean_correction": t["correction"] / max(t["steps"], 1),
        })
    header = f"{'env':<22}{'agent':<8}{'shield':<8}{'return':>10}{'viol. episodes':>16}{'viol. steps':>13}" \
             f"{'interventions':>15}{'mean corr.':>12}"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r['env']:<22}{r['agent']:<8}{r['shield']:<8}{r['mean_return']:>10.2f}"
              f"{str(r['violating_episodes']) + '/' + str(r['episodes']):>16}{r['violating_steps']:>13}"
              f"{r['interventions']:>15}{r['mean_correction']:>12.4f}")
    return rows


def parse(argv=None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    defaults = Args()
    parser.add_argument("--episodes", type=int, default=defaults.episodes, help="seeded episodes per row")
    parser.add_argument("--envs", nargs="+", default=list(defaults.envs), help="env ids to run")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    ns = parser.parse_args(argv)
    return dataclasses.replace(defaults, episodes=ns.episodes, envs=tuple(ns.envs), quiet=ns.quiet)


if __name__ == "__main__":
    main(parse())
