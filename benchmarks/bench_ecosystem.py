"""Sections 11 and 12: the ecosystem adapters (PettingZoo, training modes) and the nonlinear shield."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the envs)
from benchmarks.harness import Row, Settings, compare_timings, section, stepper
from shields import CBFShield, InfoGapCBFShield


def bench_ecosystem(rows, repeats, inner, quick):
    """Section 11: a PettingZoo step of the swap against a step of the Gymnasium env it wraps (bare and under the
    info-gap shield), and SB3 training in the executed-action mode against the default (proposed) mode."""
    import torch
    from stable_baselines3 import PPO, SAC

    from safe_envs.pettingzoo import multi_robot_swap_v0
    from shields.integrations.pettingzoo import InfoGapParallelShield
    from shields.integrations.training_modes import ExecutedActionCallback

    rng = np.random.default_rng(0)
    joint_actions = rng.uniform(-1, 1, size=(997, 10)).astype(np.float32)
    for name, parallel, joint in (
            ("bare", multi_robot_swap_v0.parallel_env(), gym.make("MultiRobotSwap-v0")),
            ("info-gap shield", InfoGapParallelShield(multi_robot_swap_v0.parallel_env()),
             InfoGapCBFShield(gym.make("MultiRobotSwap-v0")))):
        agents = parallel.possible_agents
        actions = [{a: row[2 * i: 2 * i + 2] for i, a in enumerate(agents)} for row in joint_actions]
        result = compare_timings(stepper(parallel, actions), stepper(joint, joint_actions), repeats, inner)
        rows.append(Row("11 ecosystem", f"MultiRobotSwap-v0, {name}", "PettingZoo parallel step",
                        "Gymnasium joint step", *result, repeats))

    torch.set_num_threads(1)
    steps = {"PPO": 1024 if quick else 2048, "SAC": 200 if quick else 400}
    for algo, cls in (("PPO", PPO), ("SAC", SAC)):
        extra = {"learning_starts": 50} if algo == "SAC" else {}

        def train(executed, cls=cls, algo=algo, extra=extra):
            model = cls("MlpPolicy", CBFShield(gym.make("LaneKeeping-v0")), seed=0, device="cpu", **extra)
            model.learn(steps[algo], callback=ExecutedActionCallback() if executed else None)

        runs = 2 if quick else 3
        result = compare_timings(lambda: train(True), lambda: train(False), runs, 1)
        rows.append(Row("11 ecosystem", f"LaneKeeping-v0 {algo} {steps[algo]} steps", "train, executed mode",
                        "train, proposed mode", *result, runs))


def _pd_stepper(env):
    """One closed-loop step per call of the pendulum under ``u = -8 theta - 2 theta_dot`` (from the observation
    ``(cos, sin, theta_dot)``), resetting at episode ends."""
    state = {"obs": env.reset(seed=0)[0]}

    def step():
        obs = state["obs"]
        action = np.array([-8.0 * math.atan2(obs[1], obs[0]) - 2.0 * obs[2]], dtype=np.float32)
        obs, _, terminated, truncated, _ = env.step(np.clip(action, -2.0, 2.0))
        state["obs"] = env.reset()[0] if terminated or truncated else obs

    return step


def bench_nonlinear(rows, repeats, inner):
    """Section 12: the CBF shield on the nonlinear envs (shields.filters.nonlinear) against their bare steps, for agents
    whose actions the shield mostly passes and mostly corrects, and the complex-step Jacobian of the rows against
    one evaluation of them (the autodiff's cost)."""
    cases = (("SafePendulum-v0", "PD agent", None),
             ("SafePendulum-v0", "torque at +-2 N m", lambda rng, n: np.where(rng.uniform(size=(n, 1)) < 0.5, -2, 2)),
             ("UnicycleObstacles-v0", "uniform (v, omega)", lambda rng, n: rng.uniform([-1, -2], [1, 2], (n, 2))),
             ("UnicycleObstacles-v0", "full speed ahead, into obstacle 0", lambda rng, n: np.tile([1.0, 0.0], (n, 1))))
    for env_id, agent, draw in cases:
        shielded = CBFShield(gym.make(env_id))
        if draw is None:  # a stabilizing agent, u = -8 theta - 2 theta_dot from the observation: the shield passes it
            result = compare_timings(_pd_stepper(shielded), _pd_stepper(gym.make(env_id)), repeats, inner)
        else:
            actions = draw(np.random.default_rng(0), 997).astype(np.float32)
            result = compare_timings(stepper(shielded, actions), stepper(gym.make(env_id), actions), repeats, inner)
        share = shielded.interventions / (repeats * inner)  # the shielded stepper took repeats * inner steps
        rows.append(Row("12 nonlinear", f"{env_id}, {agent} ({100 * share:.0f}% corrected)",
                        "shielded step, cbf (nonlinear)", "bare env step", *result, repeats))
        filter = shielded.filter
        spec = shielded.get_wrapper_attr("safety")
        residuals, _, _ = filter.rows_at(spec.state, spec)
        u = np.asarray(shielded.action_space.sample(), dtype=np.float64)
        arguments = residuals.arguments
        result = compare_timings(lambda: filter._jacobian(u, arguments), lambda: residuals(u), repeats, inner)
        rows.append(Row("12 nonlinear", env_id, f"rows' Jacobian in u ({filter.derivative_method})",
                        "one evaluation of the rows", *result, repeats))


@section("ecosystem", "the PettingZoo shields and the executed-action training mode", number=11)
def run_ecosystem(rows: list, settings: Settings) -> None:
    bench_ecosystem(rows, settings.repeats, settings.inner // 5, settings.quick)


@section("nonlinear", "the nonlinear shield on the pendulum and the unicycle", number=12)
def run_nonlinear(rows: list, settings: Settings) -> None:
    bench_nonlinear(rows, settings.repeats, settings.inner // 5)
