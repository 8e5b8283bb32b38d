"""Per-episode records of training and evaluation, and their CSV files.

:class:`EpisodeRecorder` is the outermost wrapper of a run's env. For every episode it records the env's own
return (``info["env_reward"]`` when a wrapper shaped the reward, so shielded and unshielded returns compare),
the return the agent was trained on, the cost and violating steps (``info["cost"]``, ``info["violation"]``),
the shield's interventions, mean correction ``||u_safe - u_nom||`` and infeasible steps, whether the episode
reached its goal (``info["arrived"]``, highway-env's arrival), the violating steps the env attributes to
another agent (``info["violation_cause"] == "other"``), whether the ego crashed (``info["crashed"]``,
highway-env's collision flag), and the wall time. Floats are written with ``repr`` so a
file read back gives the same numbers, bit for bit.
"""

from __future__ import annotations

import csv
import io
import time
from pathlib import Path

import gymnasium as gym

__all__ = ["ADDED_COLUMNS", "EPISODE_COLUMNS", "EVAL_COLUMNS", "Episode", "EpisodeRecorder", "read_rows",
           "rows_to_csv"]

EPISODE_COLUMNS = (
    "episode",  # index from 0
    "total_steps",  # env steps of the run when the episode ended
    "length",  # steps in this episode
    "return",  # sum of the env's own rewards
    "agent_return",  # sum of the rewards the agent saw (after any shaping)
    "cost",  # sum of info["cost"]
    "violations",  # steps with info["violation"]
    "interventions",  # steps the shield changed the action
    "mean_correction",  # mean ||u_safe - u_nom|| over the episode's steps
    "infeasible",  # steps the CBF-QP had to fall back
    "arrived",  # 1 if some step's info["arrived"] was true (envs with a goal to reach), else 0
    "violations_by_others",  # violating steps with info["violation_cause"] == "other"
    "crashed",  # 1 if some step's info["crashed"] was true (highway-env's collision), else 0
    "complete",  # 1, or 0 for the episode cut by the end of the training budget
    "wall_time_s",  # seconds since the run started (the one column that differs between identical runs)
)
EVAL_COLUMNS = ("episode", "seed") + EPISODE_COLUMNS[2:EPISODE_COLUMNS.index("complete")]

ADDED_COLUMNS = ("arrived", "violations_by_others", "crashed")
"""Columns newer than some recorded runs: a file without them reads with 0 there (:func:`read_rows`)."""

_INT_COLUMNS = {"episode", "seed", "total_steps", "length", "violations", "interventions", "infeasible", "complete",
                "arrived", "violations_by_others", "crashed"}


class Episode:
    """The running sums of one episode (one sub-env's in :class:`safeshield.vec_records.VecEpisodeRecorder`)."""

    def __init__(self):
        self.length = 0
        self.env_return = 0.0
        self.agent_return = 0.0
        self.cost = 0.0
        self.violations = 0
        self.interventions = 0
        self.correction = 0.0
        self.infeasible = 0
        self.arrived = 0
        self.violations_by_others = 0
        self.crashed = 0

    def add(self, reward, info: dict) -> None:
        self.length += 1
        self.env_return += float(info.get("env_reward", reward))
        self.agent_return += float(reward)
        cost = float(info.get("cost", 0.0))
        self.cost += cost
        violated = bool(info.get("violation", cost > 0))
        self.violations += int(violated)
        self.violations_by_others += int(violated and info.get("violation_cause") == "other")
        self.arrived |= int(bool(info.get("arrived", False)))
        self.crashed |= int(bool(info.get("crashed", False)))
        report = info.get("shield")
        if report is not None:
            self.interventions += int(report["intervened"])
            self.correction += float(report["correction"])
            self.infeasible += int(not report["feasible"])

    def row(self, episode: int, total_steps: int, complete: int, start: float) -> dict:
        return {"episode": episode, "total_steps": total_steps, "length": self.length, "return": self.env_return,
                "agent_return": self.agent_return, "cost": self.cost, "violations": self.violations,
                "interventions": self.interventions, "mean_correction": self.correction / self.length,
                "infeasible": self.infeasible, "arrived": self.arrived,
                "violations_by_others": self.violations_by_others, "crashed": self.crashed, "complete": complete,
                "wall_time_s": time.perf_counter() - start}


class EpisodeRecorder(gym.Wrapper):
    """Record one row per episode (see :data:`EPISODE_COLUMNS`) in ``self.rows``.

    Example:
        >>> import gymnasium as gym, safe_envs
        >>> env = EpisodeRecorder(gym.make("LinearExploration-v0", max_episode_steps=3))
        >>> _ = env.reset(seed=0)
        >>> for _ in range(3): _ = env.step(env.action_space.sample())
        >>> env.rows[0]["length"], env.rows[0]["complete"]
        (3, 1)
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.rows: list[dict] = []
        self.total_steps = 0
        self._start = time.perf_counter()
        self._episode = Episode()

    def reset(self, **kwargs):
        if self._episode.length:
            self._finish(complete=0)
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.total_steps += 1
        self._episode.add(reward, info)
        if terminated or truncated:
            self._finish(complete=1)
        return obs, reward, terminated, truncated, info

    def _finish(self, complete: int) -> None:
        self.rows.append(self._episode.row(len(self.rows), self.total_steps, complete, self._start))
        self._episode = Episode()

    def finish_partial(self) -> None:
        """Record the episode in progress (``complete=0``), so the rows add up to every step taken."""
        if self._episode.length:
            self._finish(complete=0)


def _cell(value) -> str:
    return repr(float(value)) if isinstance(value, float) else str(value)


def rows_to_csv(rows, columns) -> bytes:
    """The CSV text of ``rows`` (dicts) with a header of ``columns``, floats exact (``repr``)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row[column]) for column in columns])
    return buffer.getvalue().encode()


def read_rows(path: Path, columns) -> list[dict]:
    """Read a CSV written by :func:`rows_to_csv`; raise ``ValueError`` if its header is not ``columns``.

    A file written before :data:`ADDED_COLUMNS` existed (its header is ``columns`` without them) reads with 0 in
    them, so older runs still summarize."""
    columns = tuple(columns)
    older = tuple(c for c in columns if c not in ADDED_COLUMNS)
    with open(path, newline="") as handle:
        reader = csv.reader(handle)
        header = tuple(next(reader, ()))
        if header not in (columns, older):
            raise ValueError(f"{path}: unexpected header {header}, expected {columns}")
        rows = []
        for line_number, values in enumerate(reader, start=2):
            if len(values) != len(header):
                raise ValueError(f"{path}:{line_number}: {len(values)} fields, expected {len(header)}")
            row = {c: (int(v) if c in _INT_COLUMNS else float(v)) for c, v in zip(header, values)}
            rows.append({c: row.get(c, 0) for c in columns})
    return rows
