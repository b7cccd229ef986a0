"""Seeds sampling (paper 2.1): voxel centres whose approximate surface distance is in [D_l, D_u].

Frame: the unit cube the cloud is normalised into. The approximate distance of a centre c is the
minimum distance to the triangles (p1, p2, pm), m = 3..M, of its M nearest input points.
Like the reference code, only voxels reachable from the input points' voxels are visited: a
breadth-first flood fill over face neighbours that stops past D_u, one vectorised layer at a
time.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from pipeline.method.common.config import UpsampleConfig
from pipeline.method.common.geometry import point_triangle_distance
from pipeline.method.common.neighbours import knn

_BITS = 21  # per-axis bits of a packed voxel key
_BIAS = 1 << (_BITS - 1)


def approximate_distance(
    centres: np.ndarray, cloud: np.ndarray, tree: cKDTree, m: int, below: float = 0.0
) -> np.ndarray:
    """Approximate distance to the surface (Q,) of centres (Q, 3), from the M nearest inputs.

    Every triangle has the nearest input p1 as a vertex, so the distance is at most |c - p1|:
    where that is already below `below` (D_l, when only band membership matters) it is returned
    as is, and the triangles are skipped.
    """
    dist, idx = knn(tree, centres, m)
    out = dist[:, 0].astype(np.float32)
    todo = out >= below
    # float32 is exact enough (errors ~1e-7 of the unit cube) and 4x faster than float64 here.
    p = centres[todo].astype(np.float32)[:, None, :]
    tri = cloud.astype(np.float32)[idx[todo]]  # (Q, M, 3), near to far
    a, b, c = tri[:, :1], tri[:, 1:2], tri[:, 2:]
    out[todo] = point_triangle_distance(p, a, b, c).min(axis=1)
    return out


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


# Packed-key offsets of the 6 face neighbours. Face neighbours suffice: the shell
# {dist <= D_u} is several voxels thick, so it is 6-connected, and 6 instead of 26 candidates
# per voxel makes the fill 4x cheaper.
_STEPS = np.array([1 << (2 * _BITS), -(1 << (2 * _BITS)), 1 << _BITS, -(1 << _BITS), 1, -1], np.int64)


def sample_seeds(
    cloud: np.ndarray,
    tree: cKDTree,
    voxel: float,
    band: tuple[float, float],
    m: int,
    jitter: float = 0.0,
    salt: int = 0,
    region=None,
) -> np.ndarray:
    """Seeds (S, 3) float32: centres of voxels of side `voxel` with distance in `band`.

    cloud (n, 3) in the unit-cube frame (or a stack of them), tree over it, m = M of the paper.
    `jitter` > 0 moves each centre by a fixed pseudo-random offset (a fraction of the voxel):
    exact centres project onto an axis-aligned face as a regular grid that FPS cannot thin
    evenly (aliasing). `region`, a function (Q, 3) -> bool (Q,), restricts the fill to where it
    is True (the scan path: a patch's own part of the scene; elsewhere seeds would be wasted).

    Breadth-first by layers: a neighbour of layer L can only be in layer L - 1, L or new, so
    each step checks the two previous layers instead of a global visited set (O(F log F) per
    layer of F voxels, any grid size). A voxel farther than D_u is never expanded, so at worst
    it is evaluated twice; a voxel within D_u, hence every seed, is visited once.
    """
    d_lo, d_hi = band
    if np.abs(cloud).max() / voxel + 8 > _BIAS:
        raise ValueError(f"voxel {voxel} too fine for the key packing")
    prev = np.zeros(0, np.int64)
    layer = np.unique(_pack(np.floor(cloud / voxel).astype(np.int64)))
    seeds = []
    while len(layer):
        centres = voxel_points(layer, voxel, jitter, salt)
        if region is not None:
            inside = region(centres)
            layer, centres = layer[inside], centres[inside]
        dist = approximate_distance(centres, cloud, tree, m, below=d_lo)
        seeds.append(centres[(dist >= d_lo) & (dist <= d_hi)])
        grow = layer[dist <= d_hi]
        nxt = np.unique((grow[:, None] + _STEPS[None]).ravel())
        nxt = nxt[~np.isin(nxt, layer, assume_unique=True)]
        nxt = nxt[~np.isin(nxt, prev, assume_unique=True)]
        prev, layer = layer, nxt
    return np.concatenate(seeds).astype(np.float32) if seeds else np.zeros((0, 3), np.float32)


def choose_grid(area: float, target: int, cfg: UpsampleConfig) -> tuple[float, tuple[float, float]]:
    """Voxel side and seed band so that about cfg.seed_ratio * target seeds are produced.

    Seeds ~ 2 A t / l^3 for a surface of area A, band width t and voxel l (a shell on both sides
    of the surface); `area` is A, estimated from the input's kNN density. The band keeps the paper's
    centre and is widened to at least one voxel, so a coarser grid still covers the shell.
    """
    base = (cfg.voxel, band_for(cfg.voxel, cfg.band))
    if cfg.seed_ratio <= 0:
        return base
    want = cfg.seed_ratio * target
    t0 = cfg.band[1] - cfg.band[0]
    voxel = (2 * area * t0 / want) ** (1 / 3)
    if voxel > t0:
        voxel = math.sqrt(2 * area / want)
    voxel = float(np.clip(voxel, cfg.voxel, cfg.band[0]))
    return voxel, band_for(voxel, cfg.band)


def refine_voxel(voxel: float, needed: int, got: int) -> float:
    """A finer voxel for a retry: seeds grow as l^-2 (band as wide as a voxel) to l^-3, so
    aim for 1.3x the shortfall with the l^-2 law (never overshooting too coarse)."""
    return voxel / math.sqrt(1.3 * needed / max(got, 1))


def band_for(voxel: float, band: tuple[float, float]) -> tuple[float, float]:
    lo, hi = band
    half = max(hi - lo, voxel) / 2
    mid = (lo + hi) / 2
    return (mid - half, mid + half)
