"""Scan files and foreign point layouts, one reader per format, all to one layout (issue 24).

Every reader returns a `Scan`: (N, C) float32 columns named x, y, z (metres), intensity
(reflectance 0..1, `scale_intensity`: the one place a sensor's scale becomes 0..1), then `ring`
(the sensor's beam index, a whole number) and `time` (seconds, the point's offset in the sweep)
where the data carries them. Formats, told apart by the file name's suffix alone:

* `.pcd.bin`: a nuScenes LIDAR_TOP sweep, 5 little-endian float32 a point (x, y, z, intensity
  0-255, ring index), points stored column by column (not ring by ring);
* `.bin`: a KITTI Velodyne scan, 4 float32 a point (x, y, z, reflectance 0..1), in firing order;
* `.pcd`: a PCL point cloud with any fields (ascii, binary or binary_compressed; pypcd4), x, y, z
  required; `intensity`, `ring`, `time` (or Ouster's `t`, ns) read where present. An organised
  cloud (HEIGHT > 1, as Ouster's) has its rows as beams: row r is ring r unless a ring field says
  otherwise.

A file whose size or layout does not fit its format is one InputError line, never read as
another format. Points without a return (non-finite, or exactly at the origin, as drivers mark
them in organised clouds) are dropped after an organised cloud's rows have given their rings.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import InputError

NUSCENES_SUFFIX = ".pcd.bin"
KITTI_SUFFIX = ".bin"
PCD_SUFFIX = ".pcd"
SCAN_SUFFIXES = (NUSCENES_SUFFIX, KITTI_SUFFIX, PCD_SUFFIX)
NUSCENES_INTENSITY_MAX = 255.0  # nuScenes stores the Velodyne's 0-255 intensity as a float
MAX_RING = 1024  # a ring index at or above it is not a beam of any spinning LiDAR
TIME_FIELDS = {"time": 1.0, "t": 1e-9}  # field name -> seconds per unit (Velodyne s, Ouster ns)


@dataclass
class Scan:
    """points (N, C) float32 named by fields (x, y, z, intensity[, ring][, time]);
    rings_from: "ring field", "rows" (an organised cloud's) or "" (the data gives none)."""

    points: np.ndarray
    fields: tuple[str, ...]
    rings_from: str = ""


def scan_suffix(path: str | os.PathLike) -> str | None:
    """The scan format of a file name: one of SCAN_SUFFIXES (".pcd.bin" before ".bin"), or None."""
    name = Path(path).name.lower()
    return next((s for s in SCAN_SUFFIXES if name.endswith(s)), None)


def is_scan_file(path: str | os.PathLike) -> bool:
    """True for a (non-hidden) file name of a scan format: hidden files are a writer's temporaries."""
    return scan_suffix(path) is not None and not Path(path).name.startswith(".")


def read_scan(path: str | os.PathLike) -> Scan:
    """The scan in a file, by its suffix (see the module docstring); InputError (one line) for a
    missing file, an unknown suffix, or a file that does not fit its format."""
    suffix = scan_suffix(path)
    if suffix is None:
        raise InputError(f"{path}: not a scan file ({', '.join(SCAN_SUFFIXES)})")
    if not Path(path).is_file():
        raise InputError(f"{path}: no such scan file")
    reader = {NUSCENES_SUFFIX: read_nuscenes, KITTI_SUFFIX: read_kitti, PCD_SUFFIX: read_pcd}[suffix]
    return reader(str(path))


def _floats(path: str, columns: int, what: str) -> np.ndarray:
    size = os.path.getsize(path)
    step = 4 * columns
    if size == 0 or size % step:
        raise InputError(f"{path}: {size} bytes is not a whole number of {what} points ({step} bytes each)")
    pts = np.fromfile(path, dtype="<f4").reshape(-1, columns)
    if not np.isfinite(pts).all():
        raise InputError(f"{path}: scan holds NaN or infinite values")
    return pts


def read_kitti(path: str) -> Scan:
    """A KITTI .bin: (N, 4) float32 x, y, z, reflectance 0..1 (kept as it is: KITTI's own scale)."""
    return Scan(_floats(path, 4, "KITTI"), ("x", "y", "z", "intensity"))


def read_nuscenes(path: str) -> Scan:
    """A nuScenes .pcd.bin sweep: 5 float32 a point, x, y, z, intensity 0-255, ring index; the
    ring column is kept (the sweep is column-major: the order gives no rings)."""
    raw = _floats(path, 5, "nuScenes (.pcd.bin)")
    inten, ring = raw[:, 3], raw[:, 4]
    if inten.min() < 0 or inten.max() > NUSCENES_INTENSITY_MAX:
        raise InputError(
            f"{path}: intensity column spans {inten.min():g}..{inten.max():g}, not nuScenes' 0..255 "
            "(not 5 float32 x, y, z, intensity, ring a point?)"
        )
    check_rings(ring, path)
    pts = np.column_stack([raw[:, :3], scale_intensity(inten, NUSCENES_INTENSITY_MAX), ring])
    return Scan(pts.astype(np.float32), ("x", "y", "z", "intensity", "ring"), "ring field")


def check_rings(ring: np.ndarray, where: str) -> None:
    """InputError unless ring (N,) holds whole numbers in 0..MAX_RING - 1 (beam indices)."""
    if len(ring) and (ring.min() < 0 or ring.max() >= MAX_RING or not np.all(ring == np.round(ring))):
        raise InputError(
            f"{where}: ring values {float(ring.min()):g}..{float(ring.max()):g} are not beam indices "
            f"(whole numbers 0..{MAX_RING - 1})"
        )


def scale_intensity(values: np.ndarray, full_scale: float | None = None) -> np.ndarray:
    """(N,) float32 reflectance 0..1 from a sensor's intensity values (N,): divided by the
    format's full scale where it has one (nuScenes 255, an integer field's largest value), else
    kept when already 0..1 (KITTI, sapcu's own), else divided by 255 (Velodyne drivers' float
    0-255) or, beyond that, 65535 (Ouster's 16-bit signal); clipped to 0..1. The one place a
    sensor's intensity scale becomes the product's."""
    v = np.asarray(values, np.float64)
    if full_scale is None:
        top = float(v.max()) if len(v) else 0.0
        full_scale = 1.0 if top <= 1.0 else 255.0 if top <= 255.0 else 65535.0
    return np.clip(v / full_scale, 0.0, 1.0).astype(np.float32)


def columns_to_scan(cols: dict[str, np.ndarray], height: int, where: str) -> Scan:
    """A Scan from a cloud's named fields cols (name -> (N,) array of its own dtype; N = height *
    width, row-major) as PCD files and PointCloud2 messages carry them: x, y, z required (float),
    intensity scaled (`scale_intensity`), ring from the ring field, else from the rows of an
    organised cloud (height > 1), time in seconds. Points without a return are dropped."""
    missing = [k for k in "xyz" if k not in cols]
    if missing:
        raise InputError(f"{where}: no {', '.join(missing)} field (fields: {', '.join(cols) or 'none'})")
    for k in "xyz":
        if cols[k].dtype.kind != "f":
            raise InputError(f"{where}: field {k} is {cols[k].dtype}, expected a float type")
    n = len(cols["x"])
    if height < 1 or n % height:
        raise InputError(f"{where}: {n} points do not fill {height} rows")
    out = {k: np.asarray(cols[k], np.float64) for k in "xyz"}
    inten = cols.get("intensity")
    if inten is not None:
        full = float(np.iinfo(inten.dtype).max) if inten.dtype.kind in "ui" else None
        out["intensity"] = scale_intensity(inten, full)
    else:
        out["intensity"] = np.zeros(n, np.float32)
    rings_from = ""
    if "ring" in cols:
        out["ring"], rings_from = np.asarray(cols["ring"], np.float64), "ring field"
    elif height > 1:
        out["ring"], rings_from = np.repeat(np.arange(height, dtype=np.float64), n // height), "rows"
    for name, unit in TIME_FIELDS.items():
        if name in cols:
            out["time"] = np.asarray(cols[name], np.float64) * unit
            break
    pts = np.column_stack(list(out.values()))
    xyz = pts[:, :3]
    returned = np.isfinite(pts).all(1) & (xyz != 0).any(1)  # NaN / origin: no return
    pts = pts[returned]
    if len(pts) == 0:
        raise InputError(f"{where}: no point with a return")
    if "ring" in out:
        check_rings(pts[:, list(out).index("ring")], where)
    return Scan(pts.astype(np.float32), tuple(out), rings_from)


def read_pcd(path: str) -> Scan:
    """A PCL .pcd file with any fields (ascii / binary / binary_compressed, read by pypcd4)."""
    from pypcd4 import PointCloud

    try:
        pc = PointCloud.from_path(path)
        data = pc.pc_data
        height = int(pc.metadata.height)
    except Exception as exc:  # pypcd4 raises plain errors of many types for a broken file
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise InputError(f"{path}: not a readable PCD file ({type(exc).__name__}: {first[:120]})") from None
    if data.dtype.names is None or len(data) == 0:
        raise InputError(f"{path}: the PCD file holds no points")
    if len(data) != int(pc.metadata.points):
        raise InputError(f"{path}: {len(data)} points read, header says POINTS {pc.metadata.points}")
    cols = {}
    for name in data.dtype.names:
        col = data[name]
        if col.ndim == 1:  # COUNT > 1 fields (descriptors) are not point attributes we read
            cols[name] = col
    return columns_to_scan(cols, height, path)
