"""Joint telemetry history for the plots: per axis, the slave's stamp, commanded and measured position,
for the last `seconds` at up to `max_rate_hz` (older samples are overwritten; memory is fixed).

Every sample is written twice, at i and i + capacity, so the newest n ≤ capacity samples are always
one contiguous slice in time order: `window()` returns views, never copies, and does no per-sample
Python work however long the window.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from console.wire import protocol as p


WINDOW_S = 30.0  # what the plots show


class Window(NamedTuple):
    stamp: np.ndarray  # slave time, UNIX seconds, ascending
    commanded: np.ndarray
    measured: np.ndarray


class JointHistory:
    def __init__(self, axes: tuple[str, ...] = p.AXES, seconds: float = WINDOW_S, max_rate_hz: float = 1000.0):
        self.axes = axes
        self.capacity = int(seconds * max_rate_hz)
        self._column = {name: i for i, name in enumerate(axes)}
        # rows: stamp, then commanded and measured per axis; columns: the doubled ring
        self._data = np.full((1 + 2 * len(axes), 2 * self.capacity), np.nan)
        self._sample = np.full(1 + 2 * len(axes), np.nan)
        self.count = 0  # samples appended since creation (the newest is count - 1)

    @property
    def nbytes(self) -> int:
        return self._data.nbytes

    def append(self, js: p.JointState) -> None:
        if self.count and js.stamp < self._data[0, (self.count - 1) % self.capacity]:
            self.count = 0  # time went back (a replay seeked, the slave's clock was set back): start over
        row = self._sample
        row.fill(np.nan)  # an axis missing from the message reads as a gap
        row[0] = js.stamp
        for a in js.axes:
            i = self._column.get(a.name)
            if i is not None:
                row[1 + 2 * i] = a.commanded
                row[2 + 2 * i] = a.measured
        slot = self.count % self.capacity
        self._data[:, slot] = row
        self._data[:, slot + self.capacity] = row
        self.count += 1

    def __len__(self) -> int:
        return min(self.count, self.capacity)

    def window(self, axis: str, seconds: float) -> Window:
        """The samples of `axis` no older than `seconds` before the newest one, oldest first (views)."""
        i = self._column[axis]
        n = len(self)
        oldest = (self.count - n) % self.capacity
        end = oldest + n
        start = oldest
        if n:  # stamps ascend (the slave's clock): a binary search, not a scan
            stamps = self._data[0, oldest:end]
            start += int(np.searchsorted(stamps, stamps[-1] - seconds, side="left"))
        d = self._data
        return Window(d[0, start:end], d[1 + 2 * i, start:end], d[2 + 2 * i, start:end])
