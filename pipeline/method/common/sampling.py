"""Thinning candidates to an exact count (paper 2.4).

* `fps`: farthest point sampling, the paper's choice, via fpsample's bucket FPS (kd-line): exact
  FPS is O(N * M), the bucket variant about O(N log N), which matters when 1M LiDAR candidates
  are thinned to 120k.
* `poisson_eliminate`: weighted sample elimination, the object path's default: on the oracle
  shapes its output's nearest-neighbour CV is 0.9-1.2x that of a Poisson-disk sample, against
  1.45-1.7x for FPS from the same candidates.
"""

from __future__ import annotations

import math

import fpsample
import numpy as np


def target_count(n: int, rate: float) -> int:
    """N = floor(r * n), robust to float error in r * n (e.g. 2.2 * 2048 is 4505.6, 0.1 * 10 ...)."""
    return int(math.floor(rate * n + 1e-9))


def fps(points: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    """Indices (n,) int64 of n farthest-point-sampled rows of points (N, 3); n <= N."""
    total = len(points)
    if n > total:
        raise ValueError(f"cannot pick {n} of {total} points")
    if n == total:
        return np.arange(total)
    if n == 0:
        return np.zeros(0, np.int64)
    pts = np.ascontiguousarray(points[:, :3], dtype=np.float32)
    h = int(min(7, max(1, np.log2(max(total, 2)) - 2)))
    idx = fpsample.bucket_fps_kdline_sampling(pts, n, h=h, start_idx=int(start) % total)
    return np.asarray(idx, dtype=np.int64)


def point_areas(kth_dist: np.ndarray, k: int = 10) -> np.ndarray:
    """Surface area per point (N,) float64, pi r_k^2 / k, from the distance to each point's
    k-th neighbour (itself not counted): the kNN density estimate."""
    return np.pi * np.asarray(kth_dist, np.float64) ** 2 / k


def estimate_area(points: np.ndarray, k: int = 10, tree=None) -> float:
    """Surface area (units^2) sampled by (n, 3) points: the sum of `point_areas`.
    Within ~5 % on Poisson-disk and uniform samples of spheres, tori and boxes.
    `tree`: a KD-tree over points, when the caller has one."""
    from pipeline.method.common.neighbours import build_tree, knn

    dist, _ = knn(tree if tree is not None else build_tree(points), points, k + 1)
    return float(point_areas(dist[:, -1], k).sum())


def poisson_eliminate(points: np.ndarray, n: int, area: float) -> np.ndarray:
    """n points (n, 3) float64 chosen from points (N, 3) by weighted sample elimination (Yuksel
    2015, open3d's Poisson-disk sampler run on our candidates): blue noise, noticeably more even
    than FPS. `area` sets the Poisson radius; an over-estimate breaks the elimination while an
    under-estimate only softens it, so pass a conservative value."""
    import open3d as o3d

    if n >= len(points):
        return np.asarray(points, np.float64)
    side = float(np.sqrt(2.0 * area))  # a right triangle of the given area carries the radius
    carrier = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.array([[0, 0, 0], [side, 0, 0], [0, side, 0]], np.float64)),
        o3d.utility.Vector3iVector(np.array([[0, 1, 2]], np.int32)),
    )
    cands = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points[:, :3], np.float64)))
    out = np.asarray(carrier.sample_points_poisson_disk(n, pcl=cands).points)
    if len(out) != n:
        raise RuntimeError(f"sample elimination returned {len(out)} of {n} points")
    return out
