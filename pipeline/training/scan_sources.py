"""Full-resolution training scans from the user's own data (issue 11): one path names one scan
file or a whole dataset, read through the replay dataloaders: `open_sources` is
`replay.datasets.open_path` (the layout recognised from the path alone: a scan file (KITTI .bin,
nuScenes .pcd.bin, PCD), a
rosbag2 bag, a KITTI raw drive or date folder, an odometry sequence or root, a folder of .bin
files) with its messages naming --scans.

`frames_of(source, n)` yields up to n frames of a source, evenly spaced over it, as (N, 3) float64
sensor-frame xyz and the rings the data carries (a ring field, an organised cloud's rows; None
where it has none): enough variety for training without reading a long drive.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from pipeline.errors import InputError


def open_sources(path: str) -> list[tuple[str, object]]:
    """[(a name for messages, a replay Dataset)] named by `--scans path`; InputError (one line)
    when the path is missing or holds nothing the dataloaders read."""
    from replay.datasets import open_path

    return open_path(path, label="--scans")


def pick(n_frames: int, n: int) -> np.ndarray:
    """Up to n frame indices (0 = all), evenly spaced over n_frames, first and last included."""
    if n <= 0 or n >= n_frames:
        return np.arange(n_frames)
    return np.unique(np.round(np.linspace(0, n_frames - 1, n)).astype(np.int64))


def frames_of(source, n: int) -> Iterator[tuple[int, np.ndarray, np.ndarray | None]]:
    """(frame index, (N, 3) float64 xyz, rings (N,) from the data or None) for up to n evenly
    spaced frames of a source from open_sources (a replay Dataset)."""
    want = pick(len(source), n)
    from replay.datasets import Bag

    if isinstance(source, Bag):  # a bag streams: one pass, keep the wanted frames
        wanted = set(want.tolist())
        for frame in source.iter(0, int(want[-1]) + 1):
            if frame.index in wanted:
                yield frame.index, *_xyz_rings(frame)
        return
    for i in want:
        yield int(i), *_xyz_rings(source.frame(int(i)))


def _xyz_rings(frame) -> tuple[np.ndarray, np.ndarray | None]:
    """((N, 3) float64 x, y, z, rings (N,) or None) of a replay Frame (columns named by its fields)."""
    try:
        xyz = np.asarray(frame.scan()[:, :3], np.float64)
    except ValueError:
        raise InputError(f"a frame with fields {list(frame.fields)} has no x, y, z") from None
    return xyz, frame.rings()
