"""Training-free reference baselines of the object benchmark (`sapcu bench objects`, docs/benchmarks.md),
ported exactly from the benchmark's reference scripts so that the product's benchmark reproduces
their baseline rows: midpoint with open3d's EXACT farthest point sampling (the scan baselines,
pipeline.method.scan.baselines, thin by fpsample's bucket FPS instead: the two pick different point
sets, so each keeps its own).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def fps_exact(pts: np.ndarray, m: int, start: int = 0) -> np.ndarray:
    """(m,3) float64: exact farthest point sampling of pts (N,3) (open3d, C++), first pick pts[start]."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(pts, np.float64)))
    return np.asarray(pc.farthest_point_down_sample(int(m), start_index=start).points)


def object_midpoint(pts: np.ndarray, rate: int) -> np.ndarray:
    """(rate*n,3): the midpoints of each input point with its k = 2*rate nearest neighbours
    (itself included, so the input points are candidates too), thinned by exact FPS from candidate 0.
    Grad-PU's interpolation step without the learned refinement."""
    pts = np.asarray(pts, np.float64)
    k = int(2 * rate)
    _, idx = cKDTree(pts).query(pts, k=k, workers=-1)
    mids = 0.5 * (pts[:, None, :] + pts[idx])  # (n, k, 3)
    return fps_exact(mids.reshape(-1, 3), int(len(pts) * rate))


def object_midpoint_4x4x(pts: np.ndarray, rate: int) -> np.ndarray:
    """midpoint 4x, then midpoint (rate/4)x on its output (how Grad-PU builds 16x)."""
    if rate % 4 or rate < 4:
        raise ValueError("midpoint_4x4x needs a rate that is a multiple of 4")
    return object_midpoint(object_midpoint(pts, 4), rate // 4)


OBJECT_BASELINES = {"midpoint": object_midpoint, "midpoint_4x4x": object_midpoint_4x4x}
