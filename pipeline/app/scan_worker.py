"""The one scan code path of `sapcu upsample-scan`: one model load, then any number of scans.

The single-file command, the local engine of pipeline/app/dataset_job.py and every Ray actor of
pipeline/app/ray_engine.py run ScanUpsampler, so their outputs are the same bytes.
"""

from __future__ import annotations

import os
import socket
import time

import numpy as np

from node.methods import SapcuUpsampler
from pipeline.errors import InputError
from pipeline.method.common.config import ScanConfig
from pipeline.method.common.options import apply_threads


class ScanUpsampler(SapcuUpsampler):
    """node.methods.SapcuUpsampler (one model load, then any number of scans) as a dataset worker:
    what the single-file command, the local engine and every Ray actor run.

    cfg: the scan configuration (rate, region, seeding, device; "auto" picks CUDA when this
    process sees a GPU). model: a model file, or None for the shipped one of cfg.seeding.
    threads: torch CPU threads (0 = leave torch's default).
    """

    def __init__(self, cfg: ScanConfig, model: str | None = None, threads: int = 0):
        apply_threads(threads)
        super().__init__(cfg, model)
        self.worker = f"{socket.gethostname()}:{os.getpid()}"

    def job(self, index: int, scan: np.ndarray, rings: np.ndarray | None = None) -> dict:
        """Upsample one dataset scan; never raises for a bad scan.

        Returns {"index", "input_points", "points" (M, 4) float32 or None, "seconds" (upsampling
        wall time), "worker" (host:pid), "error" (one line) or None}.
        """
        t0 = time.perf_counter()
        out = {"index": index, "input_points": int(len(scan)), "points": None, "error": None, "worker": self.worker}
        try:
            out["points"] = self.upsample(scan, rings).points
        except InputError as exc:
            out["error"] = str(exc)
        out["seconds"] = time.perf_counter() - t0
        return out

    def device(self) -> str:
        """Where this worker's networks run ("cpu", "cuda:0", ...)."""
        dev = getattr(self.projector, "device", None)
        return str(dev) if dev is not None else "cpu"


def read_error(index: int, error: str) -> dict:
    """The result record of a scan that could not be read (the driver reports it)."""
    return {"index": index, "input_points": 0, "points": None, "error": error, "seconds": 0.0, "worker": "driver"}
