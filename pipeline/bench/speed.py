"""`sapcu bench speed`: compute seconds per stage and peak RSS at the sensor's full resolution.

Each scan is upsampled at its full resolution (2-50 m, the LiDAR protocol's range) after one
warm-up run (model load and first-call costs excluded, as a running node pays them once); the
midpoint baseline (docs/benchmarks.md's, FPS-thinned) runs on the same points in the same process, and
the table gives sapcu's time as a ratio of it, and how far sapcu's new points are from the
scan's own surface (the zipper mesh of its full-resolution rings). Without ../shared a simulated full HDL-64E scan
(64 beams, 0.1728 deg) stands in, so the benchmark runs on a fresh machine too.

--scans takes scan files of any format (replay/scanfiles.py: KITTI .bin, nuScenes .pcd.bin, PCD),
timed with the rings their data carries, as upsample-scan and the node run them; --sensor NAME
times a simulated scan of that profile (replay/sensors.py) with its lasers as the data's rings,
as a driver's ring field gives them.
"""

from __future__ import annotations

import resource
import time

import numpy as np

from pipeline.bench.lidar import R_MAX, R_MIN, build_gt_mesh, load_scan, scan_files
from pipeline.bench.metrics import MeshDistance
from pipeline.errors import InputError
from pipeline.method.scan.rangeimage import ring_major


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def default_scans(data: str) -> list[tuple[str, np.ndarray]]:
    """The dev scans of DATA/kitti/full and fov, or a simulated full HDL-64E scan without them."""
    try:
        files = scan_files(data, None, ("full", "fov"))
    except InputError:  # no dev scans here (a fresh machine): the simulated one stands in
        from replay.simulate import Drive

        return [("simulated/hdl64e", Drive(n_frames=1, seed=0).scan(0), None)]
    return [(f"{f.parent.name}/{f.stem}", load_scan(f), None) for f in files]


def file_scan(path) -> tuple[str, np.ndarray, np.ndarray | None]:
    """(name, scan (N, 4) float32, rings (N,) from the data or None) of a scan file of any format."""
    from replay.datasets import scan_frame
    from replay.scanfiles import scan_suffix

    frame = scan_frame(str(path), 0, 0)
    stem = path.name[: -len(scan_suffix(path))]  # scan_frame took it: it has a scan suffix
    return f"{path.parent.name}/{stem}", frame.scan(), frame.rings()


def sensor_scan(name: str) -> tuple[str, np.ndarray, np.ndarray]:
    """(name, scan (N, 4) float32, its lasers (N,)) of a simulated drive's first scan by the
    sensor profile `name` at its full resolution."""
    from replay.sensors import sensor_profile
    from replay.simulate import Drive

    scan, laser = Drive(n_frames=1, seed=0, sensor=sensor_profile(name)).sweep(0)
    return f"simulated/{name}", scan, laser


def run_speed(
    scans,
    data: str,
    rate: float,
    repeat: int,
    seeding: str,
    model: str | None,
    device: str,
    midpoint: bool = True,
    log=print,
    sensor: str = "",
) -> dict:
    from pipeline.method.common.config import ScanConfig
    from pipeline.method.scan.baselines import lidar_midpoint
    from pipeline.method.scan.upsample import load_scan_projector, upsample_scan

    if sensor:
        items = [sensor_scan(sensor)]
    elif scans:
        items = [file_scan(p) for p in scan_files(data, scans, ())]
    else:
        items = default_scans(data)
    cfg = ScanConfig(rate=rate, min_range=R_MIN, max_range=R_MAX, seeding=seeding)
    cfg.upsample = cfg.upsample.replace(device=device)
    projector = load_scan_projector(cfg, model)
    rows = []
    for name, scan, rings in items:
        upsample_scan(scan, cfg, projector, rings)  # warm-up
        runs = []
        for _ in range(repeat):
            res = upsample_scan(scan, cfg, projector, rings)
            runs.append(res.timings)
        stages = {k: float(np.mean([r[k] for r in runs])) for k in runs[0]}
        row = dict(
            scan=name,
            n_in=res.kept_input,
            n_out=len(res.points),
            seeds=res.seeds,
            seconds=stages["total"],
            rings_from=res.ring_source,
            stages=stages,
            peak_rss_mib=_rss_mib(),
        )
        # Where the new points land: distance to the scan's own surface (its full-resolution
        # zipper mesh, docs/benchmarks.md's "GT mesh"), metres.
        # The mesh reads rings from the order: a column-major scan with data rings goes ring by ring.
        xyz = scan[:, :3] if rings is None else scan[ring_major(scan, rings)[0], :3]
        V, T = build_gt_mesh(xyz.astype(np.float64))
        dist = MeshDistance(V, T)(res.points[res.kept_input :, :3])
        row.update(surface_mean=float(dist.mean()), surface_p95=float(np.percentile(dist, 95)))
        if midpoint and float(rate).is_integer():
            r = np.linalg.norm(scan[:, :3], axis=1)
            pts = scan[(r >= R_MIN) & (r <= R_MAX), :3].astype(np.float64)
            t0 = time.perf_counter()
            lidar_midpoint(pts, up=int(rate))
            row["midpoint_seconds"] = time.perf_counter() - t0
            row["ratio"] = row["seconds"] / row["midpoint_seconds"]
        rows.append(row)
        log(
            f"{name}: {row['n_in']} -> {row['n_out']} in {row['seconds']:.3f} s (rings from {row['rings_from']})"
            + (f" (midpoint {row['midpoint_seconds']:.3f} s)" if "midpoint_seconds" in row else "")
        )
    return dict(rate=rate, seeding=seeding, repeat=repeat, device=str(getattr(projector, "device", device)), rows=rows)


def format_table(res: dict) -> str:
    stages = [k for k in res["rows"][0]["stages"] if k != "total"]
    head = (
        ["scan", "in", "out", "sapcu s"]
        + stages
        + ["midpoint s", "sapcu / midpoint", "peak RSS MiB", "new pts to surface, mean m", "p95 m"]
    )
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in res["rows"]:
        vals = [r["scan"], str(r["n_in"]), str(r["n_out"]), f"{r['seconds']:.3f}"]
        vals += [f"{r['stages'][k]:.3f}" for k in stages]
        vals += [
            f"{r['midpoint_seconds']:.3f}" if "midpoint_seconds" in r else "-",
            f"{r['ratio']:.2f}" if "ratio" in r else "-",
            f"{r['peak_rss_mib']:.0f}",
            f"{r['surface_mean']:.4f}",
            f"{r['surface_p95']:.4f}",
        ]
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines)
