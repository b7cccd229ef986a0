"""Point-cloud files in and out, with the validation every entry point shares.

Formats: .xyz/.txt (whitespace text, >= 3 columns), .npy, KITTI .bin (float32 N x 4),
.ply / .pcd (open3d; xyz plus an `intensity` attribute when present). Arrays are
(N, C) float32, C = 3 (x, y, z) or 4 (x, y, z, reflectance); metres for scans.
"""

from __future__ import annotations

import contextlib
import os
import sys
import warnings
from pathlib import Path

import numpy as np

from pipeline.errors import InputError

FORMATS = (".xyz", ".txt", ".npy", ".bin", ".ply", ".pcd")


def _suffix(path: Path, writing: bool = False) -> str:
    if path.name.lower().endswith(".pcd.bin"):  # 5 float32 a point: not a KITTI .bin (replay/scanfiles.py)
        if writing:  # no nuScenes writer: .pcd keeps a grid output's ring (ScanResult.ring)
            raise InputError(f"{path}: .pcd.bin is nuScenes' 5-column sweep layout; write .bin, .pcd or .npy")
        raise InputError(f"{path}: a nuScenes sweep (.pcd.bin) is a scan: use sapcu upsample-scan")
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise InputError(f"{path}: unknown point-cloud format '{suffix or '(none)'}'; use one of {', '.join(FORMATS)}")
    return suffix


def read_points(path: str | os.PathLike, channels: int | None = None) -> np.ndarray:
    """Read a point cloud: (N, C) float32. `channels` = 3 or 4 pads/trims to that many columns
    (a missing reflectance column becomes 0). Raises InputError for anything unreadable."""
    path = Path(path)
    suffix = _suffix(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: file is empty")
    try:
        if suffix in (".xyz", ".txt"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # "input contained no data": handled below
                pts = np.loadtxt(path, dtype=np.float64, ndmin=2)
            if pts.size == 0:
                raise InputError(f"{path}: the cloud is empty (no numeric rows)")
        elif suffix == ".npy":
            pts = np.load(path, allow_pickle=False)
        elif suffix == ".bin":
            size = path.stat().st_size
            if size % 16:
                raise InputError(f"{path}: {size} bytes is not a whole number of KITTI points (16 bytes each)")
            pts = np.fromfile(path, dtype="<f4").reshape(-1, 4)
        else:
            pts = _read_open3d(path)
    except InputError:
        raise
    except Exception as exc:  # numpy / open3d parse errors -> one line
        raise InputError(
            f"{path}: cannot read {suffix} file ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"
        ) from None
    pts = np.asarray(pts)
    if pts.ndim != 2 or pts.shape[1] < 3 or not np.issubdtype(pts.dtype, np.number):
        raise InputError(f"{path}: expected an N x 3 (or more) numeric array, got shape {pts.shape} {pts.dtype}")
    pts = pts.astype(np.float32, copy=False)
    if channels is not None:
        pts = _with_channels(pts, channels)
    return pts


def _read_open3d(path: Path) -> np.ndarray:
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error), _quiet_stderr():
        cloud = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in cloud.point or len(cloud.point.positions) == 0:
        raise InputError(f"{path}: no points could be read (not a valid {path.suffix} file?)")
    xyz = cloud.point.positions.numpy().astype(np.float32)
    if "intensity" in cloud.point:
        inten = cloud.point.intensity.numpy().reshape(-1, 1).astype(np.float32)
        return np.hstack([xyz, inten])
    return xyz


@contextlib.contextmanager
def _quiet_stderr():
    """Silence C-level stderr (open3d's file readers print parse errors themselves); the
    InputError raised afterwards is the one line the user sees."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _with_channels(pts: np.ndarray, channels: int) -> np.ndarray:
    if pts.shape[1] >= channels:
        return np.ascontiguousarray(pts[:, :channels])
    pad = np.zeros((len(pts), channels - pts.shape[1]), np.float32)
    return np.hstack([pts, pad])


def write_points(path: str | os.PathLike, pts: np.ndarray, ring: np.ndarray | None = None) -> None:
    """Write (N, 3|4) points; .bin always gets 4 float32 columns (reflectance 0 if absent).
    ring (N,) uint16 beam ids (grid seeding's ScanResult.ring): a `ring` field in .pcd / .ply,
    the formats with named fields; the others take no ring."""
    path = Path(path)
    suffix = _suffix(path, writing=True)
    if path.parent and not path.parent.exists():
        raise InputError(f"{path}: output folder {path.parent} does not exist")
    pts = np.asarray(pts, dtype=np.float32)
    try:
        if suffix in (".xyz", ".txt"):
            np.savetxt(path, pts, fmt="%.6f")
        elif suffix == ".npy":
            np.save(path, pts)
        elif suffix == ".bin":
            _with_channels(pts, 4).astype("<f4").tofile(path)
        else:
            import open3d as o3d

            cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(pts[:, :3])))
            if pts.shape[1] > 3:
                cloud.point.intensity = o3d.core.Tensor(np.ascontiguousarray(pts[:, 3:4]))
            if ring is not None:
                cloud.point.ring = o3d.core.Tensor(np.asarray(ring, np.uint16).reshape(-1, 1))
            if not o3d.t.io.write_point_cloud(str(path), cloud):
                raise OSError("open3d refused to write it")
    except OSError as exc:
        raise InputError(f"{path}: cannot write ({exc})") from None


def validate_cloud(pts: np.ndarray, min_points: int = 1, what: str = "cloud") -> np.ndarray:
    """Check an (N, C>=3) array is a usable cloud: non-empty, finite, enough points.

    Returns it as float32. Raises InputError with a one-line reason otherwise.
    """
    pts = np.asarray(pts)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise InputError(f"{what}: expected an N x 3 array, got shape {pts.shape}")
    if len(pts) == 0:
        raise InputError(f"{what}: the cloud is empty")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)
        raise InputError(f"{what}: {bad.sum()} rows contain NaN or inf (first at row {rows[0]})")
    if len(pts) < min_points:
        raise InputError(f"{what}: {len(pts)} points, need at least {min_points}")
    return pts.astype(np.float32, copy=False)
