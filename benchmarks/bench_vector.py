"""Section 13: the native vector envs and the batched shields on them."""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the envs)
from benchmarks.harness import Row, Settings, batch_stepper, compare_timings, section
from shields import BatchCBFFilter


def bench_vector(rows, repeats, inner, counts, quick=False):
    """Section 13: the native vector envs (safe_envs.vector, one numpy pass) against gymnasium's SyncVectorEnv over
    the single env, bare and under VectorCBFShield, per env-step."""
    from shields import VectorCBFShield

    for env_id, bound, kwargs, count in [(e, b, k, n) for e, b, k in (
            ("LinearExploration-v0", 5.0, {}), ("LaneKeeping-v0", 0.1, {"terminate_on_violation": False}),
            ("MultiRobotSwap-v0", 1.0, {}), ("UrbanCrossing-v0", 4.0, {"scenario": 1})) for n in counts]:
        rng = np.random.default_rng(0)
        size = gym.make(env_id).action_space.shape[0]
        actions = rng.uniform(-bound, bound, size=(97, count, size)).astype(np.float32)

        def make(mode, env_id=env_id, count=count, kwargs=kwargs):
            return gym.make_vec(env_id, num_envs=count, vectorization_mode=mode, **kwargs)

        for name, wrap in (("bare", lambda envs: envs), ("VectorCBFShield", VectorCBFShield)):
            result = compare_timings(batch_stepper(wrap(make("vector_entry_point")), actions),
                                     batch_stepper(wrap(make("sync")), actions), repeats, inner)
            per_env = tuple(value / count for value in result[:2]) + result[2:]
            rows.append(Row("13 vector", f"{env_id}, {count} envs, {name}", "native vector env",
                            "SyncVectorEnv of the single env", *per_env, repeats))

    bench_vector_shield_floor(rows, repeats, inner)

    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    from safe_envs.native_sb3 import make_native_vec_env

    torch.set_num_threads(1)

    def train(venv):
        PPO("MlpPolicy", venv, n_steps=256, batch_size=256, n_epochs=1, seed=0, device="cpu").learn(4096)

    runs = 3
    result = compare_timings(lambda: train(make_native_vec_env("LinearExploration-v0", 16, seed=0)),
                             lambda: train(make_vec_env("LinearExploration-v0", n_envs=16, seed=0)), runs, 1)
    rows.append(Row("13 vector", "LinearExploration-v0, PPO 4096 steps, 16 envs", "train on NativeVecEnv",
                    "train on make_vec_env (DummyVecEnv)", *result, runs))
    bench_vector_sb3_shield(rows, 3 if quick else 11, 16384 if quick else 65536)


def bench_vector_sb3_shield(rows, runs, steps, count=16):
    """SB3 throughput with the batched shield on the native vector env (``VecCBFShield`` over ``NativeVecEnv``,
    ``safeshield compare --n-envs``) over the same env bare, PPO, one warm-up run of each first (the compiled
    kernel's first call compiles it). The ratio is bare time / shielded time, per run, as section 3's."""
    import torch
    from stable_baselines3 import PPO

    from safe_envs.native_sb3 import make_native_vec_env
    from shields.integrations.sb3_vec_env import VecCBFShield

    torch.set_num_threads(1)
    for env_id in ("LinearExploration-v0", "LaneKeeping-v0"):
        def train(shielded, budget=steps, env_id=env_id):
            venv = make_native_vec_env(env_id, count, seed=0)
            model = PPO("MlpPolicy", VecCBFShield(venv) if shielded else venv, n_steps=256, batch_size=256,
                        n_epochs=1, seed=0, device="cpu")
            start = time.perf_counter()
            model.learn(budget)
            return time.perf_counter() - start

        train(False, 2048), train(True, 2048)
        times = {False: [], True: []}
        for _ in range(runs):
            for shielded in (False, True):
                times[shielded].append(train(shielded))
        ratios = np.array(times[False]) / np.array(times[True])
        q1, median, q3 = np.percentile(ratios, [25, 50, 75])
        bare_us, shielded_us = (float(np.median(times[k])) / steps * 1e6 for k in (False, True))
        rows.append(Row("13 vector", f"{env_id}, PPO {steps} steps, {count} envs (ratio: steps/s with / without)",
                        "train under VecCBFShield on NativeVecEnv", "train on NativeVecEnv", shielded_us, bare_us,
                        float(median), float(q3 - q1), runs))


def bench_vector_shield_floor(rows, repeats, inner, count=1024):
    """#18's batched-shield targets at 1024 native sub-envs, per env-step: the certification from the env's arrays
    (one input: target <= 0.05 us), against one matrix product of the batch's size, and a VectorCBFShield step
    against the bare native step; then the torch path against numpy on the same arrays."""
    from shields import TorchCBFFilter, VectorCBFShield

    for env_id, bound in (("LinearExploration-v0", 5.0), ("LaneKeeping-v0", 0.1)):
        kwargs = {"terminate_on_violation": False} if env_id == "LaneKeeping-v0" else {}
        shielded = VectorCBFShield(gym.make_vec(env_id, num_envs=count, vectorization_mode="vector_entry_point",
                                                **kwargs))
        shielded.reset(seed=0)
        core, stack = shielded._native.core, shielded._native.stack
        rng = np.random.default_rng(0)
        actions = rng.uniform(-bound, bound, size=(count, 1)).astype(np.float32)
        states = core.states.copy()
        offsets = core.barrier_offsets
        batch = shielded.batch
        sets = [core.barriers] * count

        def certify():
            batch.certify_batch(states, actions, sets, arrays=(stack, offsets, offsets))

        result = compare_timings(certify, lambda: stack.K @ states.T, repeats, inner)
        corrected = int(batch.certify_batch(states, actions, sets, arrays=(stack, offsets, offsets))[1]
                        ["intervened"].sum())
        rows.append(Row("13 vector", f"{env_id}, {count} envs ({corrected} corrected), certify us/env-step "
                        f"{result[0] / count:.3f} (target <= 0.05)", "VectorCBFShield certification (arrays in)",
                        "numpy K @ X.T", *result, repeats))
        bare = gym.make_vec(env_id, num_envs=count, vectorization_mode="vector_entry_point", **kwargs)
        moves = rng.uniform(-bound, bound, size=(97, count, 1)).astype(np.float32)
        result = compare_timings(batch_stepper(shielded, moves), batch_stepper(bare, moves), repeats, inner)
        rows.append(Row("13 vector", f"{env_id}, {count} envs, us/env-step {result[0] / count:.3f} shielded, "
                        f"{result[1] / count:.3f} bare", "VectorCBFShield step", "bare native step", *result, repeats))
        import torch

        torch_filter = TorchCBFFilter.from_env(gym.make(env_id, **kwargs))
        states_t, actions_t = torch.as_tensor(states), torch.as_tensor(actions)
        result = compare_timings(lambda: torch_filter.certify(states_t, actions_t), certify, repeats, inner)
        rows.append(Row("13 vector", f"{env_id}, {count} envs, CPU torch", "TorchCBFFilter.certify",
                        "VectorCBFShield certification (arrays in)", *result, repeats))
    bench_two_input_floor(rows, repeats, inner, count)


def bench_two_input_floor(rows, repeats, inner, count):
    """#18's multi-input target (<= 0.2 us per env-step at 1024 envs): a 2-input LinearExploration-v0 (B with
    cross terms), its box's 4 rows, certified from the native env's arrays, the corrected sub-envs by the batched
    active-set projection (shields.core.projection); against the numpy product ``K @ X.T``."""
    from shields import VectorCBFShield

    kwargs = {"B": ((1.0, 0.3), (0.2, 1.0))}
    shielded = VectorCBFShield(gym.make_vec("LinearExploration-v0", num_envs=count,
                                            vectorization_mode="vector_entry_point", **kwargs))
    shielded.reset(seed=0)
    native = shielded._native
    core, stack, batch = native.core, native.stack, shielded.batch
    states, offsets, sets = core.states.copy(), core.barrier_offsets, [core.barriers] * count
    numpy_batch = BatchCBFFilter(batch.filter, kernel="numpy")
    for label, bound in (("uniform in the bounds", 5.0), ("full actions", None)):
        rng = np.random.default_rng(0)
        actions = (rng.uniform(-bound, bound, size=(count, 2)) if bound else
                   np.where(rng.random((count, 2)) < 0.5, -5.0, 5.0)).astype(np.float32)
        for kernel_name, chosen in (("compiled", batch), ("numpy", numpy_batch)):
            if kernel_name == "compiled" and not batch._compiled:
                continue

            def certify(actions=actions, chosen=chosen):
                return chosen.certify_batch(states, actions, sets, arrays=(stack, offsets, offsets))

            corrected = int(certify()[1]["intervened"].sum())
            result = compare_timings(certify, lambda: stack.K @ states.T, repeats, inner)
            rows.append(Row("13 vector", f"LinearExploration-v0, 2 inputs, {count} envs, {label} ({corrected} "
                            f"corrected), certify us/env-step {result[0] / count:.3f} (target <= 0.2)",
                            f"VectorCBFShield certification (arrays in, {kernel_name} kernel)", "numpy K @ X.T",
                            *result, repeats))


@section("vector", "the native vector envs, the batched shields on them, and PPO under VecCBFShield", number=13)
def run(rows: list, settings: Settings) -> None:
    bench_vector(rows, settings.repeats, settings.inner // 20, (8, 256) if settings.quick else (8, 64, 256),
                 settings.quick)
