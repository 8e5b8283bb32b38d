"""Train the robots of the swap (§5.4) with one parameter-shared PPO policy, with and without a shield.

Run ``python examples/pettingzoo_swap.py --steps 200000 --shield info-gap`` (about 2 minutes on 2 cores).
Every robot is one agent of ``multi_robot_swap_v0.parallel_env()`` (PettingZoo); one PPO policy acts for all
of them (:class:`~safe_envs.pettingzoo.shared_policy.SharedPolicyVecEnv`), its observations normalized by
SB3's ``VecNormalize``. The same training runs on the bare swap and under the shield (a PettingZoo
wrapper of :mod:`shields.integrations.pettingzoo`). It prints, per configuration:

* training: steps with a violated pair (``||p_i - p_j|| < D_s``), out of the training steps;
* evaluation (deterministic policy, ``--episodes`` seeded episodes): violating steps, the smallest pair
  distance minus ``D_s`` (m), the arrival time (s: the first step at which every robot is within
  ``--arrival`` m of its goal; "-" when some robot never is), and the largest final distance to a goal (m);
* the shield-trained policy evaluated without its shield: does it keep the robots apart by itself?

``--shield``: ``info-gap`` (chapter 5, each robot's own QP on its own measurements), ``worst-case`` (the same
with each robot's error bound subtracted) or ``cbf`` (centralized, on the true positions).
``--errors random`` draws the measurement errors' directions at random (the default is §5.4's harmful one).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from safe_envs.pettingzoo import multi_robot_swap_v0  # noqa: E402
from safe_envs.pettingzoo.shared_policy import SharedPolicyVecEnv  # noqa: E402
from shields.integrations.pettingzoo import CBFParallelShield, InfoGapParallelShield  # noqa: E402

SHIELDS = {
    "info-gap": InfoGapParallelShield,
    "worst-case": lambda env: InfoGapParallelShield(env, allocation="worst-case"),
    "cbf": CBFParallelShield,
}


@dataclass
class Args:
    """Options: the training budget (agent steps), the shield, the seed, evaluation episodes, arrival radius."""

    steps: int = 200_000
    shield: str = "info-gap"
    seed: int = 0
    episodes: int = 3
    arrival: float = 0.5
    errors: str = "harmful"
    quiet: bool = False


def make_env(args: Args, shielded: bool):
    env = multi_robot_swap_v0.parallel_env(error_direction=args.errors)
    return SHIELDS[args.shield](env) if shielded else env


def train(args: Args, shielded: bool):
    """PPO on every robot at once; returns (model, its VecNormalize, training steps with a violation, env steps)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize

    class ViolationCount(BaseCallback):
        """Env steps (all robots at once) with a violated pair."""

        def __init__(self):
            super().__init__()
            self.violating = self.steps = 0

        def _on_step(self) -> bool:
            self.steps += 1
            self.violating += any(info["violation"] for info in self.locals["infos"])
            return True

    venv = VecNormalize(SharedPolicyVecEnv(make_env(args, shielded)), norm_reward=False)
    venv.seed(args.seed)
    model = PPO("MlpPolicy", venv, n_steps=400, batch_size=500, gamma=0.95, seed=args.seed, device="cpu")
    counter = ViolationCount()
    model.learn(args.steps, callback=counter)
    venv.training = False
    return model, venv, counter.violating, counter.steps


def evaluate(args: Args, model, normalizer, shielded: bool) -> dict:
    """Deterministic episodes: violating steps, smallest h (m), arrival time (s), largest final distance (m)."""
    env = make_env(args, shielded)
    dt = env.unwrapped.joint.unwrapped.dt
    violating, smallest, arrivals, final = 0, np.inf, [], 0.0
    for episode in range(args.episodes):
        observations, _ = env.reset(seed=10_000 + args.seed * 100 + episode)
        arrival, step = None, 0
        while env.agents:
            actions = {a: model.predict(normalizer.normalize_obs(observations[a]), deterministic=True)[0]
                       for a in env.agents}
            observations, _, _, _, infos = env.step(actions)
            step += 1
            violating += any(info["violation"] for info in infos.values())
            smallest = min(smallest, min(float(info["h"].min()) for info in infos.values()))
            distance = max(float(np.linalg.norm(o[-2:] - o[:2])) for o in observations.values())
            if arrival is None and distance <= args.arrival:
                arrival = step * dt
        arrivals.append(arrival)
        final = max(final, distance)
    arrived = [a for a in arrivals if a is not None]
    return {"violating_steps": violating, "min_h": smallest, "final_distance": final,
            "arrival_s": float(np.mean(arrived)) if len(arrived) == len(arrivals) else None,
            "arrived": f"{len(arrived)}/{len(arrivals)}"}


def main(args: Args) -> list[dict]:
    if args.shield not in SHIELDS:
        raise ValueError(f"unknown shield {args.shield!r}; choose one of {', '.join(SHIELDS)}")
    if args.errors not in ("harmful", "random"):
        raise ValueError(f"--errors must be 'harmful' or 'random', got {args.errors!r}")
    rows = []
    for shielded in (False, True):
        model, normalizer, violating, steps = train(args, shielded)
        name = args.shield if shielded else "none"
        rows.append({"trained": name, "evaluated": name, "train_violating_steps": violating, "train_steps": steps,
                     **evaluate(args, model, normalizer, shielded)})
        if shielded:
            rows.append({"trained": name, "evaluated": "none", "train_violating_steps": violating,
                         "train_steps": steps, **evaluate(args, model, normalizer, False)})
    if not args.quiet:
        print(f"{args.steps} agent steps of PPO per configuration, 5 robots, {args.errors} errors, "
              f"{args.episodes} evaluation episode(s), arrival within {args.arrival} m")
        print(f"{'trained':<11}{'evaluated':<11}{'train viol.':>14}{'eval viol.':>11}{'min h (m)':>11}"
              f"{'arrived':>9}{'arrival (s)':>13}{'final dist. (m)':>17}")
        for row in rows:
            arrival = "-" if row["arrival_s"] is None else f"{row['arrival_s']:.2f}"
            print(f"{row['trained']:<11}{row['evaluated']:<11}"
                  f"{row['train_violating_steps']:>7}/{row['train_steps']:<6}{row['violating_steps']:>11}"
                  f"{row['min_h']:>11.3f}{row['arrived']:>9}{arrival:>13}{row['final_distance']:>17.2f}")
    return rows


def parse(argv=None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=Args.steps, help="agent steps of PPO per configuration")
    parser.add_argument("--shield", default=Args.shield, choices=tuple(SHIELDS))
    parser.add_argument("--seed", type=int, default=Args.seed)
    parser.add_argument("--episodes", type=int, default=Args.episodes, help="evaluation episodes")
    parser.add_argument("--arrival", type=float, default=Args.arrival, help="arrival radius (m)")
    parser.add_argument("--errors", default=Args.errors, choices=("harmful", "random"))
    namespace = parser.parse_args(argv)
    return Args(**vars(namespace))


if __name__ == "__main__":
    main(parse())
