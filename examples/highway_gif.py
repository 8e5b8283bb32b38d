"""A GIF of ``HighwayIntersection-v0``: the same full-throttle agent without and with the L-ZCBF shield.

Run ``python examples/highway_gif.py`` (needs the ``highway`` extra). It drives one seeded episode each way,
renders highway-env's frames side by side (left: no shield, right: :class:`shields.LZCBFShield`, which waits for
the crossing traffic and then gets through) and writes
``docs/images/chapter4/intersection.gif`` with Pillow (installed with matplotlib).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401
from shields import LZCBFShield


@dataclass
class Args:
    """Options.

    Attributes:
        out: the GIF file.
        seed: the episode's seed (seed 3: the bare agent crashes; the shielded ego waits at the stop line for
            the crossing traffic, then gets through to the exit).
        fps: frames per second of the GIF.
    """

    out: Path = Path("docs/images/chapter4/intersection.gif")
    seed: int = 3
    fps: int = 5


def frames(shield: bool, seed: int):
    env = gym.make("HighwayIntersection-v0", render_mode="rgb_array")
    env = LZCBFShield(env) if shield else env
    env.reset(seed=seed)
    images, crashed = [env.render()], False
    while True:
        _, _, terminated, truncated, info = env.step(np.array([5.0], dtype=np.float32))
        crashed |= info["crashed"]
        images.append(env.render())
        if terminated or truncated:
            return images, crashed, info["arrived"]


def main(args: Args) -> dict:
    """Write the GIF; return whether each run crashed and the number of frames."""
    from PIL import Image

    bare, bare_crashed, _ = frames(False, args.seed)
    safe, safe_crashed, safe_arrived = frames(True, args.seed)
    length = max(len(bare), len(safe))
    pad = lambda images: images + [images[-1]] * (length - len(images))  # noqa: E731
    joined = [np.concatenate([a, np.full((a.shape[0], 8, 3), 255, np.uint8), b], axis=1)
              for a, b in zip(pad(bare), pad(safe))]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    pictures = [Image.fromarray(frame).resize((frame.shape[1] // 2, frame.shape[0] // 2)) for frame in joined]
    pictures[0].save(args.out, save_all=True, append_images=pictures[1:], duration=int(1000 / args.fps), loop=0)
    return {"bare_crashed": bare_crashed, "shielded_crashed": safe_crashed, "shielded_arrived": safe_arrived,
            "frames": length}


def parse(argv=None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Args.out, help="the GIF file (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=Args.seed, help="episode seed (default: %(default)s)")
    options = parser.parse_args(argv)
    return Args(out=options.out, seed=options.seed)


if __name__ == "__main__":
    numbers = main(parse())
    print(f"without the shield: {'crash' if numbers['bare_crashed'] else 'no crash'}; with the L-ZCBF: "
          f"{'crash' if numbers['shielded_crashed'] else 'no crash'}, "
          f"{'reached the exit' if numbers['shielded_arrived'] else 'did not reach the exit'} "
          f"({numbers['frames']} frames)")
    sys.exit(0)
