"""The node's processing methods: name -> a function scan (N, 4) float32 -> (points (M, 4), timings).

`sapcu` is the product (pipeline.method.scan.upsample.upsample_scan with the neural projector). `midpoint` is the
training-free LiDAR baseline of pipeline.method.scan.baselines (midpoints of k-NN pairs thinned by FPS): a real
upsampler that needs no model and runs in milliseconds, so reliability, load and scale-out runs
have a known, fast processing step without mocks.
"""

from __future__ import annotations

import time

import numpy as np

from pipeline.errors import InputError
from pipeline.method.common.config import ScanConfig

METHODS = ("sapcu", "midpoint")


def make_upsampler(method: str, cfg: ScanConfig, projector=None, model: str = ""):
    """A callable (scan (N, 4) float32 (x, y, z metres, reflectance), rings (N,) from the data or
    None) -> ((M, 4) float32, or (M, 5) with a beam id column (sapcu, --seeding grid), {stage: s});
    `sapcu`'s also keeps `ring_source`, where the last scan's rings came from.

    Raises InputError (the node counts it as rejected) for a scan the method cannot take.
    """
    if method == "sapcu":
        return SapcuUpsampler(cfg, model, projector)
    if method == "midpoint":
        if cfg.rate != int(cfg.rate) or cfg.rate < 2:
            raise InputError(f"--method midpoint needs an integer rate >= 2, got {cfg.rate}")
        import pipeline.method.scan.baselines  # noqa: F401  (import now: not inside the first scan's latency)
        import pipeline.method.scan.upsample  # noqa: F401

        return lambda scan, rings=None: midpoint_scan(scan, cfg)  # kNN midpoints: no rings
    raise InputError(f"unknown method {method!r}; use one of {', '.join(METHODS)}")


class SapcuUpsampler:
    """The product's method with its model loaded once, then any number of scans: the one
    load-once wrapper, run by the node, the scale-out workers (make_upsampler) and `sapcu
    upsample-scan` (pipeline/app/scan_worker.py ScanUpsampler: one file, a dataset, Ray actors).

    cfg: the scan configuration (rate, region, seeding, device). model: a model file, or empty /
    None for the shipped one of cfg.seeding; projector: an already loaded one instead.
    """

    def __init__(self, cfg: ScanConfig, model: str | None = None, projector=None):
        from pipeline.method.scan.upsample import load_scan_projector

        self.cfg = cfg
        self.projector = load_scan_projector(cfg, model or None) if projector is None else projector
        self.ring_source = ""  # where the last scan's rings came from

    def upsample(self, scan: np.ndarray, rings: np.ndarray | None = None):
        """scan (N, C>=3) float32 (rings (N,): from the data, or None) -> pipeline.method.scan.upsample.ScanResult
        (points (M, 4) float32, timings s, ring_source)."""
        from pipeline.method.scan.upsample import upsample_scan

        res = upsample_scan(scan, self.cfg, self.projector, rings)
        self.ring_source = res.ring_source
        return res

    def __call__(self, scan: np.ndarray, rings: np.ndarray | None = None) -> tuple[np.ndarray, dict[str, float]]:
        """The node's form: ((M, 4) float32, or (M, 5) with each point's beam id (ScanResult.ring,
        whole numbers) as a fifth column where the seeding gives one; {stage: s} without the total)."""
        res = self.upsample(scan, rings)
        pts = res.points if res.ring is None else np.column_stack([res.points, res.ring.astype(np.float32)])
        return pts, {k: v for k, v in res.timings.items() if k != "total"}


def midpoint_scan(scan: np.ndarray, cfg: ScanConfig) -> tuple[np.ndarray, dict[str, float]]:
    """rate x the points of the region of interest (cfg ranges / fov) by the midpoint baseline;
    reflectance of new points interpolated from their input neighbours. (M, 4) float32."""
    from pipeline.method.common.neighbours import build_tree
    from pipeline.method.scan.baselines import LIDAR_K, lidar_midpoint
    from pipeline.method.scan.upsample import interpolate_reflectance, region_mask

    t0 = time.perf_counter()
    pts = scan[region_mask(scan, cfg)]
    if len(pts) < LIDAR_K + 1:
        raise InputError(f"scan: {len(pts)} points in the region of interest, midpoint needs at least {LIDAR_K + 1}")
    t1 = time.perf_counter()
    try:
        xyz = lidar_midpoint(pts[:, :3], up=int(cfg.rate)).astype(np.float32)
    except ValueError as exc:  # too few distinct midpoints for the rate (e.g. duplicate points)
        raise InputError(f"scan: {exc}") from None
    t2 = time.perf_counter()
    refl = interpolate_reflectance(build_tree(pts[:, :3]), pts[:, 3], xyz)
    out = np.hstack([xyz, refl[:, None]]).astype(np.float32)
    return out, {"region": t1 - t0, "midpoint": t2 - t1, "reflectance": time.perf_counter() - t2}
