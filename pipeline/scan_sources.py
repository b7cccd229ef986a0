"""Full-resolution training scans from the user's own data (issue 11): one path names one scan
file or a whole dataset, read through the replay dataloaders (`replay.datasets`).

Recognised from the path alone (no --source flags needed):

* a KITTI ``.bin`` file (float32 N x 4): that one scan;
* a rosbag2 bag (a folder holding metadata.yaml / .mcap / .db3 files, or an .mcap / .db3 file):
  its PointCloud2 messages (`replay.datasets.Bag`);
* a KITTI raw drive folder ``<root>/<date>/<date>_drive_<id>_sync`` (`KittiRaw`, pykitti.raw; needs
  the drive's calibration files), or a date folder holding such drives: every drive;
* a KITTI odometry sequence folder ``<root>/sequences/<seq>`` (`KittiOdometry`), or an odometry
  root holding ``sequences/``: every sequence;
* any other folder of ``.bin`` files (`BinFolder`).

`frames_of(path, n)` yields up to n frames of a source, evenly spaced over it, as (N, 3) float64
sensor-frame xyz in firing order: enough variety for training without reading a long drive.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pipeline.errors import InputError

BAG_SUFFIXES = (".mcap", ".db3")
RAW_DRIVE = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_(\d{4})_(sync|extract)$")


def _is_bag(p: Path) -> bool:
    if p.is_file():
        return p.suffix.lower() in BAG_SUFFIXES
    return (p / "metadata.yaml").is_file() or any(p.glob("*.mcap")) or any(p.glob("*.db3"))


def open_sources(path: str) -> list[tuple[str, object]]:
    """[(a name for messages, a replay Dataset or a .bin file Path)] named by path; InputError
    (one line) when the path is missing or holds nothing this module reads."""
    from replay.datasets import Bag, BinFolder, KittiOdometry, KittiRaw

    p = Path(path)
    if not p.exists():
        raise InputError(f"--scans {path}: no such file or folder")
    if p.is_file() and p.suffix.lower() == ".bin":
        return [(str(p), p)]
    if _is_bag(p):
        return [(f"bag {p}", Bag(str(p)))]
    if p.is_file():
        raise InputError(f"--scans {path}: not a KITTI .bin scan nor a bag (.mcap/.db3)")
    m = RAW_DRIVE.match(p.name)
    if m and m.group(1) == p.parent.name:
        return [(f"KITTI raw {m.group(1)} drive {m.group(2)}", KittiRaw(str(p.parent.parent), m.group(1), m.group(2)))]
    drives = sorted(d for d in p.iterdir() if d.is_dir() and RAW_DRIVE.match(d.name)
                    and RAW_DRIVE.match(d.name).group(1) == p.name)
    if drives:
        return [s for d in drives for s in open_sources(str(d))]
    if p.parent.name == "sequences" and (p / "velodyne").is_dir():
        return [(f"KITTI odometry sequence {p.name}", KittiOdometry(str(p.parent.parent), p.name))]
    if (p / "sequences").is_dir():
        seqs = sorted(d for d in (p / "sequences").iterdir() if (d / "velodyne").is_dir())
        if not seqs:
            raise InputError(f"--scans {path}: {p / 'sequences'} holds no <seq>/velodyne folder")
        return [s for d in seqs for s in open_sources(str(d))]
    if any(p.glob("*.bin")):
        return [(f"folder {p}", BinFolder(str(p)))]
    raise InputError(f"--scans {path}: a folder with no .bin scans, bag, KITTI raw drive or odometry sequence")


def pick(n_frames: int, n: int) -> np.ndarray:
    """Up to n frame indices (0 = all), evenly spaced over n_frames, first and last included."""
    if n <= 0 or n >= n_frames:
        return np.arange(n_frames)
    return np.unique(np.round(np.linspace(0, n_frames - 1, n)).astype(np.int64))


def _xyz(frame) -> np.ndarray:
    """(N, 3) float64 x, y, z of a replay Frame (columns named by its fields)."""
    fields = list(frame.fields)
    try:
        cols = [fields.index(c) for c in ("x", "y", "z")]
    except ValueError:
        raise InputError(f"a frame with fields {fields} has no x, y, z") from None
    return np.asarray(frame.points[:, cols], np.float64)


def frames_of(source, n: int) -> Iterator[tuple[int, np.ndarray]]:
    """(frame index, (N, 3) float64 xyz) for up to n evenly spaced frames of a source from
    open_sources (a .bin Path: its one scan)."""
    if isinstance(source, Path):
        from pipeline.bench.lidar import load_scan

        yield 0, load_scan(source)[:, :3].astype(np.float64)
        return
    want = pick(len(source), n)
    from replay.datasets import Bag

    if isinstance(source, Bag):              # a bag streams: one pass, keep the wanted frames
        wanted = set(want.tolist())
        for frame in source.iter(0, int(want[-1]) + 1):
            if frame.index in wanted:
                yield frame.index, _xyz(frame)
        return
    for i in want:
        yield int(i), _xyz(source.frame(int(i)))
