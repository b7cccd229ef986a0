"""The record every replay source yields (datasets, bags, the simulated drive) and replay publishes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from msgs.wire import DEFAULT_FIELDS, ring_column, scan_columns


@dataclass
class Frame:
    """One scan to publish.

    points: (N, C) float32 named by fields; x, y, z metres, intensity (reflectance 0..1), and
    where the data carries them `ring` (beam index) and `time` (s) (replay/scanfiles.py).
    stamp_ns: header stamp (int ns). clock_ns: the time used to pace a replay (bag log time for
    bags, the stamp otherwise). seq/topic: only set by sources that recorded them (bags).
    rings_from: where the ring column came from ("ring field", "rows" of an organised cloud),
    "" when there is none.
    """

    points: np.ndarray
    stamp_ns: int
    index: int
    fields: tuple[str, ...] = DEFAULT_FIELDS
    frame_id: str = "velodyne"
    seq: int | None = None
    topic: str | None = None
    clock_ns: int | None = None
    height: int = 1
    rings_from: str = ""

    @property
    def pace_ns(self) -> int:
        return self.stamp_ns if self.clock_ns is None else self.clock_ns

    def scan(self) -> np.ndarray:
        """(N, 4) float32 x, y, z metres, reflectance 0..1 (0 where the frame has no intensity)."""
        return scan_columns(self.points, self.fields)

    def rings(self) -> np.ndarray | None:
        """(N,) int64 ring ids of the points as the data gives them (any ids: the scan path
        ranks them by elevation), or None when the frame has no ring column."""
        return ring_column(self.points, self.fields)
