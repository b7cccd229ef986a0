"""The record every replay source yields (datasets, bags, the simulated drive) and replay publishes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from msgs.wire import DEFAULT_FIELDS


@dataclass
class Frame:
    """One scan to publish.

    points: (N, C) float32; x, y, z metres (+ reflectance 0..1 for the default 4 fields).
    stamp_ns: header stamp (int ns). clock_ns: the time used to pace a replay (bag log time for
    bags, the stamp otherwise). seq/topic: only set by sources that recorded them (bags).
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

    @property
    def pace_ns(self) -> int:
        return self.stamp_ns if self.clock_ns is None else self.clock_ns
