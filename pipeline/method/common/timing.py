"""Per-stage wall-clock timing with a one-line summary."""

from __future__ import annotations

import time
from contextlib import contextmanager


class StageTimer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - t0)

    def add(self, name: str, seconds: float) -> None:
        self.seconds[name] = self.seconds.get(name, 0.0) + seconds

    def merge(self, other: dict[str, float]) -> None:
        for k, v in other.items():
            self.add(k, v)


def format_timings(seconds: dict[str, float]) -> str:
    """'seeds 0.210 s | f_n 0.105 s | ... | total 0.530 s' (total = sum unless given)."""
    parts = [f"{k} {v:.3f} s" for k, v in seconds.items() if k != "total"]
    total = seconds.get("total", sum(v for k, v in seconds.items()))
    return " | ".join(parts + [f"total {total:.3f} s"])
