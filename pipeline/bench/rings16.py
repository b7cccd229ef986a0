"""LiDAR super-resolution in the range-image protocol (docs/benchmarks.md "LiDAR, range-image protocol":
KITTI 4x, 16 -> 64 beams, TULIP's metric), ported from the benchmark's reference `lidar/rangeimage.py`.

Range image (64 x 1024): row = round((elevation deg + 24.8) / (26.8 / 63)), rows outside 0..63
dropped; col = 512 + trunc(phi' / (360 / 1024)), phi = atan2(y, x) in degrees, phi' = phi + 360
below -90 deg, col >= 1024 wraps; value = range in metres, > 120 m -> 0; several points in one
pixel: the last in scan order wins. Input: the scan points in rows 0, 4, ..., 60 (a 16-beam
sensor), in scan order; target 4x that many points. A prediction (any point set, metres) is
rasterised with the same binning, nearest range per pixel; empty pixels 0; rows 0, 4, ..., 60
overwritten with the input's own image; ranges > 80 m set to 0.

Metrics per frame, then the plain mean over frames: MAE (metres, all 65,536 pixels), CD (m^2,
squared NN distances both ways between the back-projected images, empty pixels at the origin),
IoU / P / R / F1 on 0.1 m voxels. Same figures as the reference scorer (the voxel sets are
sorted int64 keys here instead of Python sets of tuples; the row loops are array operations).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from pipeline.errors import InputError

H, W = 64, 1024  # rows (beams), columns (azimuth bins)
VSTEP, HSTEP, FOV_DOWN = 26.8 / 63, 360.0 / 1024, -24.8  # degrees
KEEP_EVERY = 4  # input rows 0, 4, ..., 60
UP = 4  # target: 4 x the input's points
GT_MAX_RANGE, PRED_MAX_RANGE = 120.0, 80.0  # metres
VOXEL = 0.1  # metres, IoU / P / R / F1 voxels
MISSING = np.arange(H) % KEEP_EVERY != 0  # (H,) bool: the rows a method must fill


def pixels(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """xyz (N, 3) metres (float64) -> row (N,) int64, col (N,) int64, range (N,) metres, valid (N,) bool."""
    r = np.linalg.norm(xyz, axis=1)
    elev = np.degrees(np.arctan2(xyz[:, 2], np.linalg.norm(xyz[:, :2], axis=1)))
    row = np.round((elev - FOV_DOWN) / VSTEP).astype(np.int64)
    phi = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
    phi = np.where(phi >= -90, phi, phi + 360)
    col = 512 + np.trunc(phi / HSTEP).astype(np.int64)
    col = np.where(col >= W, col - W, col)
    valid = (row >= 0) & (row < H) & (col >= 0) & (col < W)
    return row, col, r, valid


def gt_image(xyz: np.ndarray) -> np.ndarray:
    """(H, W) float64 range image of points xyz (N, 3) in scan order: the last point of a pixel
    wins, ranges > 120 m are 0, as are pixels without a point."""
    row, col, r, v = pixels(xyz)
    img = np.zeros((H, W))
    img[row[v], col[v]] = np.where(r[v] > GT_MAX_RANGE, 0, r[v])  # numpy assignment: the last one wins
    return img


def sparse_rows(scan: np.ndarray) -> np.ndarray:
    """Indices (scan order) of the 16-beam input: the points of scan (N, >=3) in rows 0, 4, ..., 60."""
    row, _, _, v = pixels(np.asarray(scan[:, :3], np.float64))
    return np.flatnonzero(v & (row % KEEP_EVERY == 0))


def pred_image(pred_xyz: np.ndarray, sparse_xyz: np.ndarray) -> np.ndarray:
    """(H, W) image of a prediction (P, 3) metres: nearest range per pixel, 0 where empty or
    beyond 80 m, the input rows replaced by the input's own image (of sparse_xyz (N, 3))."""
    row, col, r, v = pixels(np.asarray(pred_xyz, np.float64))
    img = np.full((H, W), np.inf)
    np.minimum.at(img, (row[v], col[v]), r[v])
    img[~np.isfinite(img)] = 0
    img[img > PRED_MAX_RANGE] = 0
    img[::KEEP_EVERY] = gt_image(sparse_xyz)[::KEEP_EVERY]
    return img


def back_project(img: np.ndarray) -> np.ndarray:
    """(H*W, 3) metres: every pixel of a range image (H, W) at its range along its beam (empty: the origin)."""
    rr, cc = np.mgrid[0:H, 0:W]
    e, p = np.radians(rr * VSTEP + FOV_DOWN), np.radians((cc + 1 - 512) * HSTEP)
    return np.stack([img * np.cos(e) * np.cos(p), img * np.cos(e) * np.sin(p), img * np.sin(e)], -1).reshape(-1, 3)


def _voxel_keys(X: np.ndarray, lo: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """Sorted unique int64 keys of the 0.1 m voxels holding the points X (M, 3) (grid origin lo)."""
    v = np.floor((X - lo) / VOXEL).astype(np.int64)
    return np.unique((v[:, 0] * dims[1] + v[:, 1]) * dims[2] + v[:, 2])


def score(pred_img: np.ndarray, gt_img: np.ndarray) -> dict:
    """TULIP's metrics of one frame from two (H, W) range images (metres):
    MAE (m), CD (m^2), IoU, P, R, F1 (0.1 m voxels), plus two diagnostics of the missing rows:
    empty_frac = share of their pixels with a return that the prediction leaves empty, and
    mae_empty = the MAE those pixels cost (their whole range, / H*W)."""
    out = {"MAE": float(np.abs(pred_img - gt_img).mean())}
    P, G = back_project(pred_img), back_project(gt_img)
    out["CD"] = float(
        (cKDTree(G).query(P, workers=-1)[0] ** 2).mean() + (cKDTree(P).query(G, workers=-1)[0] ** 2).mean()
    )
    lo = np.minimum(P.min(0), G.min(0))
    dims = np.floor((np.maximum(P.max(0), G.max(0)) - lo) / VOXEL).astype(np.int64) + 1
    vp, vg = _voxel_keys(P, lo, dims), _voxel_keys(G, lo, dims)
    inter = len(np.intersect1d(vp, vg, assume_unique=True))
    prec, rec = inter / len(vp), inter / len(vg)
    out.update(
        IoU=inter / (len(vp) + len(vg) - inter), P=prec, R=rec, F1=2 * prec * rec / (prec + rec) if prec + rec else 0.0
    )
    hole = (pred_img[MISSING] == 0) & (gt_img[MISSING] > 0)
    out["empty_frac"] = float(hole.sum() / max((gt_img[MISSING] > 0).sum(), 1))
    out["mae_empty"] = float(gt_img[MISSING][hole].sum() / gt_img.size)
    return out


# ------------------------------------------------------------------------------ baselines (images)
def nearest_image(sparse_xyz: np.ndarray) -> np.ndarray:
    """Each missing row copies the nearest kept row (ties to the even multiple, as Python's
    round; rows 61-63 copy row 60)."""
    inp = gt_image(sparse_xyz)
    src = np.minimum(60, KEEP_EVERY * np.round(np.arange(H) / KEEP_EVERY)).astype(np.int64)
    return inp[src]


def linear_image(sparse_xyz: np.ndarray) -> np.ndarray:
    """Each missing row interpolates the kept rows above and below it in range; where one of
    them is empty, the nearer one's value (0 if that one is empty); rows 61-63 copy row 60."""
    inp = gt_image(sparse_xyz)
    r = np.arange(H)
    a = KEEP_EVERY * (r // KEEP_EVERY)
    b = np.minimum(a + KEEP_EVERY, 60)
    t = ((r - a) / KEEP_EVERY)[:, None]
    ra, rb = inp[a], inp[b]
    near = np.where(t <= 0.5, ra, rb)
    img = np.where((ra > 0) & (rb > 0), (1 - t) * ra + t * rb, near)
    top = a + KEEP_EVERY > 60  # no kept row above: copy the one below
    img[top] = inp[a[top]]
    img[::KEEP_EVERY] = inp[::KEEP_EVERY]
    return img


# A point method maps the input's KITTI rows (N, 4) float32 to a prediction (P, 3) metres.
PointMethod = Callable[[np.ndarray], np.ndarray]
IMAGE_METHODS = {"nearest": nearest_image, "linear": linear_image}


def midpoint_points(sparse_rows_: np.ndarray) -> np.ndarray:
    """The reference's midpoint baseline at this protocol: k = 8, FPS to 4N (pipeline.method.scan.baselines)."""
    from pipeline.method.scan.baselines import lidar_midpoint

    return lidar_midpoint(np.asarray(sparse_rows_[:, :3], np.float64), k=8, up=UP)


# ------------------------------------------------------------------------------ the run
def frame_name(path: str | os.PathLike) -> str:
    """'full_000000' for .../full/000000.bin (the reference's names)."""
    p = Path(path)
    return f"{p.parent.name}_{p.stem}"


def resolve_scans(data: str | os.PathLike, scans: list[str] | None) -> list[Path]:
    """The scan files: --scans as files or names, default every .bin of DATA/kitti/full (the
    protocol is for 360-degree scans)."""
    from pipeline.bench.lidar import scan_files

    return scan_files(data, scans, ("full",))


def load_pred(d: str | os.PathLike, name: str) -> np.ndarray:
    """(P, 3) float64 from d/<name>_rings16.bin (KITTI float32 N x 4) or .npy (N x >=3)."""
    from pipeline.bench.lidar import load_pred_file

    return load_pred_file(d, f"{name}_rings16")


def emit_inputs(files: list[Path], out_dir: str | os.PathLike) -> list[dict]:
    """Write each scan's 16-beam input as out_dir/<frame>_rings16.bin (KITTI rows)."""
    from pipeline.bench.lidar import load_scan

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    man = []
    for f in files:
        scan = load_scan(f)
        sp = scan[sparse_rows(scan)]
        name = f"{frame_name(f)}_rings16.bin"
        sp.astype("<f4").tofile(out / name)
        man.append(dict(file=name, n_points=len(sp), n_target=UP * len(sp)))
    return man


def run_rings16(
    files: list[Path],
    methods: dict[str, PointMethod | str],
    pred_dirs: dict[str, str] | None = None,
    log: Callable[[str], None] = print,
) -> dict:
    """Score every (frame, method). methods: name -> a PointMethod, or the name of an image
    baseline ('nearest', 'linear'). Returns {"rows": [...], "summary": [...]} as the reference's JSON."""
    import time

    from pipeline.bench.lidar import load_scan

    pred_dirs = dict(pred_dirs or {})
    clash = sorted(set(pred_dirs) & set(methods))
    if clash:
        raise InputError(f"--pred-dir name(s) {' '.join(clash)} clash with --methods")
    for d in pred_dirs.values():  # fail before the long run
        for f in files:
            load_pred(d, frame_name(f))
    rows = []
    for f in files:
        scan = load_scan(f)
        stem = frame_name(f)
        sp = scan[sparse_rows(scan)]
        sx = sp[:, :3].astype(np.float64)
        gt = gt_image(scan[:, :3].astype(np.float64))
        for meth in list(methods) + list(pred_dirs):
            t0 = time.perf_counter()
            extra = {}
            if meth in pred_dirs:
                pred = load_pred(pred_dirs[meth], stem)
                img = pred_image(pred, sx)
                extra["n_pred"] = len(pred)
            elif isinstance(methods[meth], str):
                img = IMAGE_METHODS[methods[meth]](sx)
            else:
                pred = methods[meth](sp)
                img = pred_image(pred, sx)
                extra["n_pred"] = len(pred)
            dt = time.perf_counter() - t0
            s = score(img, gt)
            rows.append(dict(scan=stem, method=meth, n_sparse=len(sp), **extra, seconds=dt, **s))
            log(
                f"{stem:12s} {meth:9s} sparse={len(sp):6d} MAE={s['MAE']:.3f} CD={s['CD']:.3f} IoU={s['IoU']:.3f} "
                f"F1={s['F1']:.3f} empty={100 * s['empty_frac']:.1f}% t={dt:.2f}s"
            )
    return dict(rows=rows, summary=summarise(rows))


SUMMARY_KEYS = ("MAE", "CD", "IoU", "P", "R", "F1", "empty_frac", "mae_empty", "seconds")


def summarise(rows: list[dict]) -> list[dict]:
    """Plain means over frames per method."""
    out = []
    for m in dict.fromkeys(r["method"] for r in rows):
        sel = [r for r in rows if r["method"] == m]
        out.append(dict(method=m, n_frames=len(sel), **{k: float(np.mean([r[k] for r in sel])) for k in SUMMARY_KEYS}))
    return out


def format_table(res: dict) -> str:
    """Markdown table of the summary (docs/benchmarks.md's columns + the empty-pixel diagnostics)."""
    n = max((s["n_frames"] for s in res["summary"]), default=0)
    L = [
        f"LiDAR 4x range-image protocol (16 -> 64 beams), mean over {n} frames",
        "",
        "| method | MAE m | CD m² | IoU | P | R | F1 | empty missing px | MAE of empty px | s/frame |",
        "|---|" + "---|" * 9,
    ]
    for s in res["summary"]:
        L.append(
            f"| {s['method']} | {s['MAE']:.3f} | {s['CD']:.3f} | {s['IoU']:.3f} | {s['P']:.3f} | {s['R']:.3f} | "
            f"{s['F1']:.3f} | {100 * s['empty_frac']:.1f} % | {s['mae_empty']:.3f} | {s['seconds']:.2f} |"
        )
    return "\n".join(L)
