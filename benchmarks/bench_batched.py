"""Section 6: the batched shield against a loop of per-env filters."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import safe_envs  # noqa: F401  (registers the envs)
from benchmarks.harness import Row, Settings, compare_timings, section
from safe_envs.spec import SafetySpec
from shields import BatchCBFFilter
from shields.filters.cbf import CBFFilter


def bench_batched(rows, repeats, inner, counts):
    env = gym.make("LaneKeeping-v0")
    env.reset(seed=0)
    model, space = env.unwrapped.model, env.action_space
    per_env = CBFFilter(model, space.low.astype(float), space.high.astype(float))
    batch = BatchCBFFilter(CBFFilter(model, space.low.astype(float), space.high.astype(float)))
    numpy_batch = BatchCBFFilter(CBFFilter(model, space.low.astype(float), space.high.astype(float)), kernel="numpy")
    barriers = env.unwrapped.safety.barriers
    K = batch.filter.stacked(barriers).K
    for count in counts:
        rng = np.random.default_rng(count)
        states = np.stack([env.reset(seed=seed)[0] for seed in range(count)]).astype(np.float64)  # the env's starts
        actions = rng.uniform(space.low, space.high, size=(count, 1))
        sets = [barriers] * count
        gathered = batch.gather(sets)
        floor = lambda: states @ K.T  # noqa: E731 - one matrix product of the batch's size
        repeat_inner = max(1, inner // max(1, count // 8))
        if gathered is not None:
            arrays = compare_timings(lambda: batch.certify_affine(states, actions, *gathered, barrier_sets=sets), floor,
                                     repeats, repeat_inner)
            _, report = batch.certify_affine(states, actions, *gathered, barrier_sets=sets)
            corrected = int(report["intervened"].sum())
            kernel_name = "compiled" if batch._compiled else "numpy"
            rows.append(Row("6 batched shield", f"{count} envs ({corrected} corrected), us/env-step "
                            f"{arrays[0] / count:.3f}", f"certify_affine (arrays in, {kernel_name} kernel)",
                            "numpy states @ K.T", *arrays, repeats))
            if batch._compiled:  # the same call on the numpy kernel, and the compiled kernel alone
                stack, d, d_next = gathered
                kernel, u = batch.kernel(stack), actions[:, 0].astype(np.float32).astype(np.float64)
                alone = compare_timings(lambda: kernel.certify(states, u, d, d_next), floor, repeats, repeat_inner)
                rows.append(Row("6 batched shield", f"{count} envs, us/env-step {alone[0] / count:.3f}",
                                "the compiled kernel alone (rows to verified executed action, no report)",
                                "numpy states @ K.T", *alone, repeats))
                versus = compare_timings(lambda: batch.certify_affine(states, actions, *gathered, barrier_sets=sets),
                                         lambda: numpy_batch.certify_affine(states, actions, *gathered,
                                                                            barrier_sets=sets),
                                         repeats, repeat_inner)
                rows.append(Row("6 batched shield", f"{count} envs", "certify_affine, compiled kernel",
                                "certify_affine, numpy kernel", *versus, repeats))
        whole = compare_timings(lambda: batch.certify_batch(states, actions, sets), floor, repeats, repeat_inner)
        rows.append(Row("6 batched shield", f"{count} envs, us/env-step {whole[0] / count:.3f}",
                        "certify_batch (barrier objects in)", "numpy states @ K.T", *whole, repeats))
        specs = [SafetySpec(barriers, states[e]) for e in range(count)]
        loop = lambda: [per_env.certify(states[e], actions[e], specs[e]) for e in range(count)]  # noqa: E731
        looped = compare_timings(lambda: batch.certify_batch(states, actions, sets), loop, max(3, repeats // 3),
                                 max(1, inner // max(1, count)))
        rows.append(Row("6 batched shield", f"{count} envs", "certify_batch (barrier objects in)",
                        "per-env CBFFilter.certify loop", *looped, max(3, repeats // 3)))


@section("batched", "the batched shield against a loop of per-env filters", number=6)
def run(rows: list, settings: Settings) -> None:
    bench_batched(rows, settings.repeats, settings.inner, (1, 8, 64, 1024))
