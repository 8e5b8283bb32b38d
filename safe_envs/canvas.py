"""A tiny RGB raster canvas in world coordinates, for ``render_mode="rgb_array"`` frames.

Drawing with numpy keeps rendering free of a plotting dependency and fast enough to record videos
with ``gymnasium.wrappers.RecordVideo``.
"""

from __future__ import annotations

import numpy as np

WHITE = (255, 255, 255)
GREY = (160, 160, 160)
DARK = (60, 60, 60)
RED = (220, 40, 40)
GREEN = (40, 170, 70)
BLUE = (40, 90, 220)
ORANGE = (240, 150, 30)


class Canvas:
    """An ``(height, width, 3)`` uint8 image mapping the world box ``xlim x ylim`` (m) to pixels."""

    def __init__(self, width: int, height: int, xlim, ylim, background=WHITE):
        self.width, self.height = int(width), int(height)
        self.xlim, self.ylim = (float(xlim[0]), float(xlim[1])), (float(ylim[0]), float(ylim[1]))
        self.image = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self.image[:] = background

    def _col(self, x: float) -> float:
        return (x - self.xlim[0]) / (self.xlim[1] - self.xlim[0]) * (self.width - 1)

    def _row(self, y: float) -> float:
        return (self.ylim[1] - y) / (self.ylim[1] - self.ylim[0]) * (self.height - 1)

    def rect(self, x0: float, y0: float, x1: float, y1: float, color) -> None:
        """Fill the axis-aligned world rectangle ``[x0, x1] x [y0, y1]``."""
        c0, c1 = sorted((self._col(x0), self._col(x1)))
        r0, r1 = sorted((self._row(y0), self._row(y1)))
        c0, c1 = max(int(np.floor(c0)), 0), min(int(np.ceil(c1)) + 1, self.width)
        r0, r1 = max(int(np.floor(r0)), 0), min(int(np.ceil(r1)) + 1, self.height)
        if c0 < c1 and r0 < r1:
            self.image[r0:r1, c0:c1] = color

    def circle(self, x: float, y: float, radius: float, color) -> None:
        """Fill a disc of ``radius`` (m) centred at ``(x, y)``; at least one pixel wide."""
        col, row = self._col(x), self._row(y)
        r_px = max(radius / (self.xlim[1] - self.xlim[0]) * (self.width - 1), 1.0)
        c0, c1 = max(int(col - r_px), 0), min(int(col + r_px) + 2, self.width)
        r0, r1 = max(int(row - r_px), 0), min(int(row + r_px) + 2, self.height)
        if c0 >= c1 or r0 >= r1:
            return
        rows, cols = np.ogrid[r0:r1, c0:c1]
        mask = (rows - row) ** 2 + (cols - col) ** 2 <= r_px**2
        self.image[r0:r1, c0:c1][mask] = color

    def hline(self, y: float, color, thickness: int = 1) -> None:
        """A horizontal line across the canvas at world height ``y``."""
        row = int(round(self._row(y)))
        lo, hi = max(row - thickness // 2, 0), min(row + thickness - thickness // 2, self.height)
        if lo < hi:
            self.image[lo:hi, :] = color

    def vline(self, x: float, color, thickness: int = 1) -> None:
        """A vertical line across the canvas at world abscissa ``x``."""
        col = int(round(self._col(x)))
        lo, hi = max(col - thickness // 2, 0), min(col + thickness - thickness // 2, self.width)
        if lo < hi:
            self.image[:, lo:hi] = color
