"""``VecEpisodeRecorder``: :class:`~safeshield.records.EpisodeRecorder` for an SB3 ``VecEnv`` (``--n-envs``)."""

from __future__ import annotations

import time

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from safeshield.records import Episode

__all__ = ["VecEpisodeRecorder"]


class VecEpisodeRecorder(VecEnvWrapper):
    """One row per sub-env episode (:data:`~safeshield.records.EPISODE_COLUMNS`) in ``self.rows``, in the order
    the episodes end; ``total_steps`` counts the steps of every sub-env. SB3 resets a sub-env in the step that
    ends its episode, so the ending step's ``info`` is that episode's."""

    def __init__(self, venv: VecEnv):
        super().__init__(venv)
        self.rows: list[dict] = []
        self.total_steps = 0
        self._start = time.perf_counter()
        self._episodes = [Episode() for _ in range(venv.num_envs)]

    def reset(self):
        self.finish_partial()
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        for e, info in enumerate(infos):
            self._episodes[e].add(rewards[e], info)
        self.total_steps += len(infos)
        for ended in np.flatnonzero(dones):
            self._finish(int(ended), complete=1)
        return obs, rewards, dones, infos

    def _finish(self, e: int, complete: int) -> None:
        self.rows.append(self._episodes[e].row(len(self.rows), self.total_steps, complete, self._start))
        self._episodes[e] = Episode()

    def finish_partial(self) -> None:
        """Record every episode in progress (``complete=0``), so the rows add up to every step taken."""
        for e, episode in enumerate(self._episodes):
            if episode.length:
                self._finish(e, complete=0)
