"""Training-free reference baselines of the scan benchmark (`sapcu bench lidar`, docs/benchmarks.md),
ported exactly from the benchmark's reference scripts so that the product's benchmark reproduces
their baseline rows: midpoint and mls thinned by fpsample 1.0.2 `bucket_fps_kdline_sampling(h=7,
start_idx=0)`, and `RangeInterpolation`, the range-image path without the networks. The object
baselines (exact FPS) are pipeline.method.objects.baselines: the two FPS flavours pick different
point sets, so each baseline keeps its own; swapping them changes the figures.
`pipeline.method.common.sampling.fps` (float32 input, h adapted to N) also picks a different set,
so it is not used here.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

LIDAR_K = 16  # neighbours of the LiDAR baselines
LIDAR_UP = 8  # LiDAR upsampling rate


def thin_fps(cand: np.ndarray, n: int) -> np.ndarray:
    """(n,3): exactly n of the candidates (C,3) by fpsample QuickFPS (h=7, start index 0)."""
    import fpsample

    if len(cand) <= n:
        raise ValueError(f"not enough candidates ({len(cand)}) to pick {n}")
    idx = fpsample.bucket_fps_kdline_sampling(np.ascontiguousarray(cand, dtype=np.float64), n, h=7, start_idx=0)
    return cand[np.asarray(idx)]


def lidar_sparse(sp: np.ndarray) -> np.ndarray:
    """The sparse input itself (accuracy 0 by construction, low recall)."""
    return np.array(sp, np.float64, copy=True)


def lidar_midpoint(sp: np.ndarray, k: int = LIDAR_K, up: int = LIDAR_UP) -> np.ndarray:
    """(up*N,3) metres: the sparse points plus the midpoints of each point with its k nearest
    neighbours (self excluded, duplicate pairs removed), thinned by FPS."""
    sp = np.asarray(sp, np.float64)
    _, nn = cKDTree(sp).query(sp, k=k + 1, workers=-1)
    i = np.repeat(np.arange(len(sp)), k)
    j = nn[:, 1:].reshape(-1)
    a, b = np.minimum(i, j), np.maximum(i, j)
    pairs = np.unique(a * len(sp) + b)
    a, b = pairs // len(sp), pairs % len(sp)
    cand = np.concatenate([sp, 0.5 * (sp[a] + sp[b])])
    return thin_fps(cand, up * len(sp))


def lidar_mls(
    sp: np.ndarray, k: int = LIDAR_K, up: int = LIDAR_UP, m: int = 16, rel_sigma: float = 0.5, seed: int = 0
) -> np.ndarray:
    """(up*N,3) metres, MLS-style plane projection: per sparse point, m Gaussian jitters
    (sigma = rel_sigma * mean distance to its k neighbours) plus the point itself, all projected
    onto the PCA plane of its k nearest neighbours (self included); thinned by FPS."""
    sp = np.asarray(sp, np.float64)
    dist, nn = cKDTree(sp).query(sp, k=k, workers=-1)
    nb = sp[nn]  # (N,k,3)
    c = nb.mean(1)
    X = nb - c[:, None]
    cov = np.einsum("nki,nkj->nij", X, X) / k
    _, V = np.linalg.eigh(cov)
    nrm = V[:, :, 0]  # normal = smallest eigenvector
    sigma = rel_sigma * dist[:, 1:].mean(1)
    rng = np.random.default_rng(seed)
    x = sp[:, None] + sigma[:, None, None] * rng.standard_normal((len(sp), m, 3))
    x = np.concatenate([sp[:, None], x], 1)  # (N,m+1,3), original first
    off = np.einsum("nmi,ni->nm", x - c[:, None], nrm)
    q = x - off[..., None] * nrm[:, None]
    return thin_fps(q.reshape(-1, 3), up * len(sp))


LIDAR_BASELINES = {"sparse": lidar_sparse, "midpoint": lidar_midpoint, "mls": lidar_mls}


class RangeInterpolation:
    """A projector that leaves every seed where it is: the product's range-image seeding with
    linear interpolation on the input's surface triangles instead of f_n / f_d. Not the product:
    the baseline that shows what the learned projection buys (`sapcu bench lidar --methods interp`)."""

    def encode(self, img):
        return None

    def project(self, img, feats, tri, seed_xyz, bary, batch_size=0):
        return np.asarray(seed_xyz, np.float32).copy(), np.zeros(len(seed_xyz), np.float32)
