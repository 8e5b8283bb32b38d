"""Progress bars of a sweep: one over all runs' steps, one per active run (tqdm), silent when ``quiet``."""

from __future__ import annotations

import logging
import sys

__all__ = ["SweepProgress"]


class SweepProgress:
    """Feed it the backends' events; it draws the bars on stderr."""

    def __init__(self, total_steps: int, runs: int, quiet: bool = False):
        self.quiet = quiet
        self._bars: dict = {}
        self._done: dict[str, int] = {}
        if quiet:
            self._total = None
            return
        from tqdm.auto import tqdm

        self._tqdm = tqdm
        self._total = tqdm(total=total_steps, desc=f"sweep ({runs} runs)", unit="step", position=0,
                           dynamic_ncols=True, file=sys.stderr)
        self._free_positions = list(range(1, 64))

    def start(self, name: str, steps: int) -> None:
        self._done[name] = 0
        if self.quiet:
            return
        position = self._free_positions.pop(0)
        self._bars[name] = (self._tqdm(total=steps, desc=name, unit="step", position=position, leave=False,
                                       dynamic_ncols=True, file=sys.stderr), position)

    def advance(self, name: str, steps_done: int) -> None:
        previous = self._done.get(name, 0)
        if steps_done <= previous:
            return
        self._done[name] = steps_done
        if self.quiet:
            return
        if self._total is not None:
            self._total.update(steps_done - previous)
        if name in self._bars:
            bar, _ = self._bars[name]
            bar.update(steps_done - previous)

    def finish(self, name: str) -> None:
        if self.quiet or name not in self._bars:
            return
        bar, position = self._bars.pop(name)
        bar.close()
        self._free_positions.insert(0, position)
        self._free_positions.sort()

    def write(self, message: str) -> None:
        """A line above the bars; when quiet, a log record (the CLI prints failures at the end anyway)."""
        if self.quiet:
            logging.getLogger("safeshield").info(message)
        else:
            self._tqdm.write(message, file=sys.stderr)

    def close(self) -> None:
        for name in list(self._bars):
            self.finish(name)
        if self._total is not None:
            self._total.close()
