"""Section 1: the shields' per-step overhead against the bare env, and the physics floor."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the envs)
from benchmarks.harness import ENVS, Row, Settings, compare_timings, section, stepper
from shields import ARCBFShield, BarrierCost, CBFShield


def bench_physics_floor(rows, repeats, inner):
    """The single env's own cost: a bare step through ``gym.make`` against its plant's ZOH update ``Ad x + Bd u``
    (#18's target: at most 3x)."""
    for env_id, kwargs in ENVS[:2]:
        env = gym.make(env_id, **kwargs)
        env.reset(seed=0)
        space = env.action_space
        actions = np.random.default_rng(0).uniform(space.low, space.high, size=(997,) + space.shape).astype(space.dtype)
        model = env.unwrapped.model
        x, u = np.zeros(model.state_dim), np.zeros(model.action_dim)
        result = compare_timings(stepper(env, actions), lambda: model.Ad @ x + model.Bd @ u, repeats, inner)
        rows.append(Row("1 step overhead", f"{env_id} (target <= 3x)", "bare env step (gym.make)",
                        "physics floor Ad x + Bd u", *result, repeats))


def bench_step_overhead(rows, repeats, inner):
    for env_id, kwargs in ENVS:
        space = gym.make(env_id, **kwargs).action_space
        rng = np.random.default_rng(0)
        actions = rng.uniform(space.low, space.high, size=(997,) + space.shape).astype(space.dtype)
        bare = stepper(gym.make(env_id, **kwargs), actions)
        subjects = {
            "cbf (auto)": CBFShield(gym.make(env_id, **kwargs)),
            "cbf (keep=barriers)": CBFShield(gym.make(env_id, **kwargs), keep="barriers"),
            "cbf (osqp)": CBFShield(gym.make(env_id, **kwargs), solver="osqp"),
            "barrier-cost": BarrierCost(gym.make(env_id, **kwargs)),
        }
        if space.shape == (1,):  # the closed form, uncompiled (plain floats) beside the default compiled one
            subjects["cbf (auto, kernel=numpy)"] = CBFShield(gym.make(env_id, **kwargs), kernel="numpy")
        if getattr(gym.make(env_id, **kwargs).unwrapped, "model_prior", None) is not None:
            subjects["arcbf (learning)"] = ARCBFShield(gym.make(env_id, **kwargs))
        for name, env in subjects.items():
            result = compare_timings(stepper(env, actions), bare, repeats, inner)
            rows.append(Row("1 step overhead", env_id, f"shielded step, {name}", "bare env step", *result, repeats))


def bench_monitor(rows, repeats, inner):
    """The model monitor's check of one transition (``shields.monitor``): the linear monitor's plain-float path
    against the general numpy one, on the lane's 4 states."""
    from shields.monitor import LinearMonitor, ModelMonitor

    model = gym.make("LaneKeeping-v0").unwrapped.model
    monitor = LinearMonitor(model)
    x, u = np.array([0.1, 0.0, 0.05, 0.0]), np.array([0.01])
    following = model.step(x, u)
    result = compare_timings(lambda: monitor.assess(x, u, following),
                             lambda: ModelMonitor.assess(monitor, x, u, following), repeats, inner)
    rows.append(Row("1 step overhead", "LaneKeeping-v0, the model monitor", "LinearMonitor.assess (plain floats)",
                    "ModelMonitor.assess (numpy)", *result, repeats))


@section("step", "per-step overhead of each shield against the bare env, and the A_d x + B_d u floor", number=1)
def run(rows: list, settings: Settings) -> None:
    bench_physics_floor(rows, settings.repeats, settings.inner)
    bench_step_overhead(rows, settings.repeats, settings.inner)
    bench_monitor(rows, settings.repeats, settings.inner)
