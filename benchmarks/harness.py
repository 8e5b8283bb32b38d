"""The benchmarks' harness: same-run timing ratios, steppers, the result row and the registry of sections.

Every figure is a *ratio taken in the same run* against a reference measured alongside it (these machines are
noisy; absolute times do not carry): each repeat times the reference and the subject back to back, the ratio is
taken per repeat, and the table gives the median ratio and its spread (the interquartile range over repeats).

A section is a function ``run(rows, settings)`` in one of the ``bench_*`` modules, registered with
:func:`section`; :mod:`benchmarks.run` runs the ones asked for, in the order of their numbers.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

ENVS = (("LaneKeeping-v0", {"terminate_on_violation": False}), ("LinearExploration-v0", {}),
        ("UrbanCrossing-v0", {"scenario": 3, "terminate_on_violation": False}), ("MultiRobotSwap-v0", {}))



@dataclass
class Row:
    section: str
    case: str
    subject: str
    reference: str
    subject_us: float
    reference_us: float
    ratio: float
    spread: float
    repeats: int


def compare_timings(subject, reference, repeats: int, inner: int):
    """Median ratio (and IQR) of ``subject`` to ``reference`` seconds, each timed ``inner`` calls, per repeat."""
    ratios, subject_times, reference_times = [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            reference()
        t1 = time.perf_counter()
        for _ in range(inner):
            subject()
        t2 = time.perf_counter()
        reference_times.append((t1 - t0) / inner)
        subject_times.append((t2 - t1) / inner)
        ratios.append(subject_times[-1] / reference_times[-1])
    q1, median, q3 = np.percentile(ratios, [25, 50, 75])
    return float(np.median(subject_times)) * 1e6, float(np.median(reference_times)) * 1e6, float(median), float(q3 - q1)


def stepper(env, actions):
    """A callable doing one env step per call over a fixed action sequence (resetting at episode ends); ``env``
    is a Gymnasium env or a PettingZoo parallel env (its actions then dicts by agent)."""
    state = {"k": 0}
    env.reset(seed=0)
    parallel = hasattr(env, "possible_agents")

    def step():
        k = state["k"] % len(actions)
        state["k"] += 1
        result = env.step(actions[k])
        if (not env.agents) if parallel else (result[2] or result[3]):
            env.reset()

    return step


def batch_stepper(envs, actions):
    """A callable doing one step of a vector env per call over a fixed sequence of batched actions (the vector env
    resets its sub-envs itself)."""
    state = {"k": 0}
    envs.reset(seed=0)

    def step():
        envs.step(actions[state["k"] % len(actions)])
        state["k"] += 1

    return step



def render(rows) -> str:
    header = ["section", "case", "subject", "reference", "subject (us)", "reference (us)", "ratio", "IQR"]
    table = [header] + [[r.section, r.case, r.subject, r.reference, f"{r.subject_us:.2f}", f"{r.reference_us:.2f}",
                         f"{r.ratio:.3f}", f"{r.spread:.3f}"] for r in rows]
    widths = [max(len(line[i]) for line in table) for i in range(len(header))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(line, widths)).rstrip() for line in table]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)



@dataclass(frozen=True)
class Settings:
    """What every section reads of the command line."""

    quick: bool
    repeats: int
    inner: int
    sb3_runs: int | None = None
    sb3_envs: tuple[str, ...] = ()


@dataclass(frozen=True)
class Section:
    name: str
    help: str
    number: float
    default: bool
    run: Callable[[list, Settings], None]


SECTIONS: dict[str, Section] = {}
"""Every registered section by name (the ``--only`` names)."""


def section(name: str, help: str, number: float, default: bool = True):
    """Register ``run(rows, settings)`` as section ``name``: run by default unless ``default=False`` (the long
    ones, asked for by name), in the order of ``number``."""
    def register(run: Callable[[list, Settings], None]) -> Callable[[list, Settings], None]:
        if name in SECTIONS:
            raise ValueError(f"benchmark section {name!r} is registered twice")
        SECTIONS[name] = Section(name, help, number, default, run)
        return run

    return register
