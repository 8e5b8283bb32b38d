"""One episode bare and one shielded, the same agent and seed, each recorded as an MP4 (needs moviepy).

Run ``python examples/shield_video.py --env LaneKeeping-v0 --shield cbf --agent bang-bang/10 --out videos``.
It writes ``videos/none/`` and ``videos/<shield>/``, one ``rl-video-episode-0.mp4`` each (gymnasium's
``RecordVideo``), and prints each episode's steps and violating steps. The episodes do not end at the first
violation (``terminate_on_violation=False``), so the bare video shows where the agent takes the system.
``--agent`` takes any open-loop agent of the stress battery (:data:`safeshield.stress.OPEN_LOOP_AGENTS`).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

import safe_envs
from safeshield.stress import open_loop
from shields.registry import SHIELDS, make_shield


@dataclass
class Args:
    """Options: the env, the shield, the agent, the seed, the episode length and the output directory."""

    env: str = "LaneKeeping-v0"
    shield: str = "cbf"
    agent: str = "bang-bang/10"
    seed: int = 0
    steps: int = 200
    out: Path = Path("videos")


def record(args: Args, shield: str) -> dict:
    """Record one episode under ``shield`` (``"none"``: bare); return its file, steps and violating steps."""
    env = gym.make(args.env, render_mode="rgb_array", terminate_on_violation=False)
    if shield != "none":
        env = make_shield(shield, env)
    folder = args.out / shield
    env = gym.wrappers.RecordVideo(env, str(folder), episode_trigger=lambda episode: True, disable_logger=True)
    policy = open_loop(env, args.agent, np.random.default_rng(args.seed))
    env.reset(seed=args.seed)
    steps = violating = 0
    while steps < args.steps:
        action = np.asarray(policy(steps, env), dtype=env.action_space.dtype)
        _, _, terminated, truncated, info = env.step(action)
        steps += 1
        violating += int(info["violation"])
        if terminated or truncated:
            break
    env.close()
    return {"shield": shield, "file": folder / "rl-video-episode-0.mp4", "steps": steps, "violating": violating}


def main(args: Args) -> list[dict]:
    if args.env not in safe_envs.ENVIRONMENTS:
        raise ValueError(f"unknown env {args.env!r}; known: {sorted(safe_envs.ENVIRONMENTS)}")
    if args.shield not in SHIELDS or args.shield == "none":
        raise ValueError(f"unknown shield {args.shield!r}; known: {sorted(set(SHIELDS) - {'none'})}")
    rows = [record(args, "none"), record(args, args.shield)]
    for row in rows:
        print(f"{row['shield']:>8}: {row['steps']} steps, {row['violating']} violating -> {row['file']}")
    return rows


def parse(argv=None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    defaults = Args()
    parser.add_argument("--env", default=defaults.env)
    parser.add_argument("--shield", default=defaults.shield)
    parser.add_argument("--agent", default=defaults.agent)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--steps", type=int, default=defaults.steps)
    parser.add_argument("--out", type=Path, default=defaults.out)
    return Args(**vars(parser.parse_args(argv)))


if __name__ == "__main__":
    sys.exit(0 if main(parse()) else 1)
