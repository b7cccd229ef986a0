"""Seeds sampling (paper 2.1): voxel centres whose approximate surface distance is in [D_l, D_u].

Frame: the unit cube the cloud is normalised into. The approximate distance of a centre c is the
minimum distance to the triangles (p1, p2, pm), m = 3..M, of its M nearest input points.
Like the reference code, only voxels reachable from the input points' voxels are visited: a
breadth-first flood fill over face neighbours that stops past D_u, one vectorised
frontier at a time.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from pipeline.geometry import point_triangle_distance
from pipeline.neighbours import knn

# Face neighbours suffice: the shell {dist <= D_u} is several voxels thick, so it is
# 6-connected, and 6 instead of 26 candidates per voxel makes the fill 4x cheaper.
_OFFSETS = np.array([(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)], np.int64)
_BITS = 21  # per-axis bits of a packed voxel key
_BIAS = 1 << (_BITS - 1)


def approximate_distance(centres: np.ndarray, cloud: np.ndarray, tree: cKDTree, m: int) -> np.ndarray:
    """Approximate distance to the surface (Q,) of centres (Q, 3), from the M nearest inputs."""
    _, idx = knn(tree, centres, m)
    # float32 is exact enough (errors ~1e-7 of the unit cube) and 4x faster than float64 here.
    p = centres.astype(np.float32)[:, None, :]
    tri = cloud.astype(np.float32)[idx]                  # (Q, M, 3), near to far
    a, b, c = tri[:, :1], tri[:, 1:2], tri[:, 2:]
    return point_triangle_distance(p, a, b, c).min(axis=1)


def _pack(ijk: np.ndarray) -> np.ndarray:
    u = (ijk + _BIAS).astype(np.int64)
    return (u[:, 0] << (2 * _BITS)) | (u[:, 1] << _BITS) | u[:, 2]


def _unpack(keys: np.ndarray) -> np.ndarray:
    mask = (1 << _BITS) - 1
    return np.stack([(keys >> (2 * _BITS)) & mask, (keys >> _BITS) & mask, keys & mask], 1) - _BIAS


def _hash_uniform(keys: np.ndarray, salt: int) -> np.ndarray:
    """Three U[0, 1) numbers per key (K, 3) from splitmix64: deterministic, order-independent."""
    out = []
    with np.errstate(over="ignore"):
        for axis in range(3):
            z = keys.astype(np.uint64) + np.uint64((salt * 3 + axis + 1) * 0x9E3779B97F4A7C15 % (1 << 64))
            z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            z = z ^ (z >> np.uint64(31))
            out.append((z >> np.uint64(11)).astype(np.float64) / float(1 << 53))
    return np.stack(out, 1)


def voxel_points(keys: np.ndarray, voxel: float, jitter: float, salt: int) -> np.ndarray:
    """Seed position of each voxel (K, 3): its centre, moved by up to +-jitter/2 voxel per axis."""
    pos = _unpack(keys) + 0.5
    if jitter > 0:
        pos = pos + jitter * (_hash_uniform(keys, salt) - 0.5)
    return pos * voxel


def sample_seeds(
    cloud: np.ndarray, tree: cKDTree, voxel: float, band: tuple[float, float], m: int,
    jitter: float = 0.0, salt: int = 0,
) -> np.ndarray:
    """Seeds (S, 3) float32: centres of voxels of side `voxel` with distance in `band`.

    cloud (n, 3) in the unit-cube frame, tree over it, m = M of the paper. `jitter` > 0 moves
    each centre by a fixed pseudo-random offset (a fraction of the voxel): exact centres project
    onto an axis-aligned face as a regular grid that FPS cannot thin evenly (aliasing).
    The visited set is a dense boolean grid over the cloud's bounds plus the band, so each
    frontier step is O(frontier) with no sorting.
    """
    d_lo, d_hi = band
    pad = int(np.ceil(d_hi / voxel)) + 3
    lo = np.floor(cloud.min(0) / voxel).astype(np.int64) - pad
    dims = np.floor(cloud.max(0) / voxel).astype(np.int64) - lo + pad + 1
    if np.prod(dims) > 400_000_000:
        raise ValueError(f"voxel {voxel} too fine for a {dims.tolist()} grid")
    strides = np.array([dims[1] * dims[2], dims[2], 1], np.int64)
    steps = _OFFSETS @ strides                          # linear index offsets of the 6 neighbours
    visited = np.zeros(int(np.prod(dims)), bool)
    stamp = np.zeros(int(np.prod(dims)), np.int32)      # scratch for O(n) de-duplication

    def dedup_unvisited(lin: np.ndarray) -> np.ndarray:
        lin = lin[~visited[lin]]
        order = np.arange(len(lin), dtype=np.int32)
        stamp[lin] = order                               # last write wins: one survivor per voxel
        lin = lin[stamp[lin] == order]
        visited[lin] = True
        return lin

    frontier = dedup_unvisited((np.floor(cloud / voxel).astype(np.int64) - lo) @ strides)
    seeds = []
    while len(frontier):
        ijk = np.stack([frontier // strides[0], (frontier // strides[1]) % dims[1], frontier % dims[2]], 1) + lo
        centres = voxel_points(_pack(ijk), voxel, jitter, salt)
        dist = approximate_distance(centres, cloud, tree, m)
        seeds.append(centres[(dist >= d_lo) & (dist <= d_hi)])
        grow = frontier[dist <= d_hi]
        if not len(grow):
            break
        frontier = dedup_unvisited((grow[:, None] + steps[None]).ravel())
    return np.concatenate(seeds).astype(np.float32) if seeds else np.zeros((0, 3), np.float32)
