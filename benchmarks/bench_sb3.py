"""Section 3: SB3 throughput with and without a shield (3b: on every other env; 3c: its parts)."""

from __future__ import annotations

import math
import time

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the envs)
from benchmarks.harness import Row, Settings, compare_timings, section
from shields import CBFShield
from shields.base import InfoReport


def bench_sb3(rows, repeats, quick, runs=None):
    import torch
    from stable_baselines3 import PPO, SAC

    torch.set_num_threads(1)
    budgets = {"PPO": 2048 if quick else 4096, "SAC": 300 if quick else 600}
    for env_id in ("LaneKeeping-v0", "LinearExploration-v0"):
        kwargs = {"terminate_on_violation": False} if env_id.startswith("Lane") else {}
        for algo, cls in (("PPO", PPO), ("SAC", SAC)):
            steps = budgets[algo]
            extra = {"learning_starts": 100} if algo == "SAC" else {}

            def train(shielded, cls=cls, steps=steps, extra=extra):
                env = gym.make(env_id, **kwargs)
                env = CBFShield(env) if shielded else env
                model = cls("MlpPolicy", env, seed=0, device="cpu", verbose=0, **extra)
                model.learn(steps)

            runs = runs or (2 if quick else 3)
            # timing the bare run as the subject gives bare time / shielded time = the throughput ratio
            bare_us, shielded_us, ratio, spread = compare_timings(lambda: train(False), lambda: train(True), runs, 1)
            rows.append(Row("3 SB3 throughput", f"{env_id} {algo} {steps} steps (ratio: steps/s with / without)",
                            "train with CBF shield", "train without", shielded_us / steps, bare_us / steps, ratio,
                            spread, runs))


SB3_OTHER_ENVS = ("UrbanCrossing-v0", "MultiRobotSwap-v0", "SafePendulum-v0", "UnicycleObstacles-v0",
                  "HighwayIntersection-v0")
"""The envs section 3b trains on: every registered env but the two of section 3, each under its default shield."""


class StepClock:
    """The seconds an env instance spends in ``step``, summed: ``StepClock(env)`` times that instance's calls (its
    ``step`` attribute is replaced by a timed one), whoever calls it: SB3's ``Monitor`` on top, or a shield below."""

    def __init__(self, env: gym.Env):
        self.seconds, self.calls = 0.0, 0
        untimed = env.step

        def step(action):
            start = time.perf_counter()
            result = untimed(action)
            self.seconds += time.perf_counter() - start
            self.calls += 1
            return result

        env.step = step  # type: ignore[method-assign]


def bench_sb3_envs(rows, quick, runs=None, env_ids=SB3_OTHER_ENVS):
    """SB3 throughput with the env's default shield (``shields.registry.default_shield``) over without it, PPO and
    SAC, on every env section 3 does not train on, as registered (their defaults, resets and all).

    Only ``learn`` is timed: the shield's construction (its certificate: the pendulum's cell proof takes about
    0.65 s the first time; it is cached since, as the linear certificates are) would otherwise weigh on a short
    budget as it would not on a real one. The case names the slowest construction.

    Where the added time goes, from :class:`StepClock` s on the env and the shield (their cost is in both arms):
    the shield's own time (its step less the env's step beneath it) and the env's step on either arm's
    trajectories, which differ (a shielded episode runs longer: the highway's traffic grows with it)."""
    import torch
    from stable_baselines3 import PPO, SAC

    from shields.registry import default_shield, make_shield

    torch.set_num_threads(1)
    budgets = {"PPO": 1024 if quick else 2048, "SAC": 200 if quick else 400}
    runs = runs or (2 if quick else 5)
    for env_id in env_ids:
        shield = default_shield(gym.make(env_id))
        for algo, cls in (("PPO", PPO), ("SAC", SAC)):
            steps = budgets[algo]
            extra = {"learning_starts": 100} if algo == "SAC" else {}
            built, times = [], {False: [], True: []}
            env_us, own_us = {False: [], True: []}, []
            for _ in range(runs):
                for shielded in (False, True):
                    start = time.perf_counter()
                    inner = gym.make(env_id)
                    env_clock = StepClock(inner)
                    env = make_shield(shield, inner) if shielded else inner
                    shield_clock = StepClock(env) if shielded else None
                    model = cls("MlpPolicy", env, seed=0, device="cpu", verbose=0, **extra)
                    learning = time.perf_counter()
                    model.learn(steps)
                    times[shielded].append(time.perf_counter() - learning)
                    env_us[shielded].append(env_clock.seconds / env_clock.calls * 1e6)
                    if shield_clock is not None:
                        built.append(learning - start)
                        own_us.append((shield_clock.seconds - env_clock.seconds) / shield_clock.calls * 1e6)
            ratios = np.array(times[False]) / np.array(times[True])
            q1, median, q3 = np.percentile(ratios, [25, 50, 75])
            bare_us, shielded_us = (float(np.median(times[k])) / steps * 1e6 for k in (False, True))
            rows.append(Row("3b SB3 throughput, every env", f"{env_id} {algo} {steps} steps, shield {shield!r}, "
                            f"+{shielded_us - bare_us:.1f} us/step: the shield's own {np.median(own_us):.1f}, the "
                            f"env's step {np.median(env_us[True]):.1f} shielded vs {np.median(env_us[False]):.1f} "
                            f"bare (built in up to {max(built):.2f} s, untimed)",
                            "learn with the default shield", "learn without", shielded_us, bare_us, float(median),
                            float(q3 - q1), runs))


class InfoContractOnly(gym.Wrapper):
    """A wrapper that adds what a shield adds to a step's info (``env_reward``, ``executed_action``, an
    ``InfoReport`` with the report's keys) and certifies nothing: what the info contract alone costs under SB3,
    whose ``DummyVecEnv`` deep-copies every step's infos."""

    def step(self, action):
        sent = np.asarray(action, dtype=np.float32).reshape(self.action_space.shape)
        obs, reward, terminated, truncated, info = self.env.step(sent)
        info["env_reward"] = float(reward)
        info["executed_action"] = sent
        info["shield"] = InfoReport(u_nominal=sent.astype(np.float64), u_safe=sent.astype(np.float64),
                                    intervened=False, correction=0.0, feasible=True, solve_time_s=0.0, solver="none",
                                    min_residual=math.inf, interventions=0, infeasible_steps=0, certified=True)
        return obs, reward, terminated, truncated, info


def bench_sb3_parts(rows, quick, runs=None):
    """Where the shield's cost under PPO goes, on the box (``LinearExploration-v0``): an empty wrapper layer, the
    info contract alone (:class:`InfoContractOnly`), the CBF shield; each against the bare env in the same run."""
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    steps = 2048 if quick else 4096
    runs = runs or (2 if quick else 3)
    subjects = (("an empty gym.Wrapper", gym.Wrapper), ("the info contract alone, no certification", InfoContractOnly),
                ("the CBF shield", CBFShield))
    for name, wrap in subjects:
        def train(wrapped, wrap=wrap):
            env = gym.make("LinearExploration-v0")
            PPO("MlpPolicy", wrap(env) if wrapped else env, seed=0, device="cpu", verbose=0).learn(steps)

        bare_us, wrapped_us, ratio, spread = compare_timings(lambda: train(False), lambda: train(True), runs, 1)
        added = (wrapped_us - bare_us) / steps
        rows.append(Row("3 SB3 throughput", f"LinearExploration-v0 PPO {steps} steps, +{added:.1f} us/step",
                        f"train under {name}", "train without", wrapped_us / steps, bare_us / steps, ratio, spread,
                        runs))


@section("sb3", "SB3 throughput under the shield on the lane and the box, and what its parts cost", number=3)
def run(rows: list, settings: Settings) -> None:
    bench_sb3(rows, settings.repeats, settings.quick, settings.sb3_runs)
    bench_sb3_parts(rows, settings.quick, settings.sb3_runs)


@section("sb3-envs", "SB3 on every other env (about 15 minutes)", number=3.5, default=False)
def run_other_envs(rows: list, settings: Settings) -> None:
    bench_sb3_envs(rows, settings.quick, settings.sb3_runs, settings.sb3_envs or SB3_OTHER_ENVS)
