"""Nearest-neighbour queries and the per-seed neighbourhoods the networks read.

One function, `gather_neighbourhoods`, builds the network input at inference and in training,
so the two can never drift apart.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def build_tree(points: np.ndarray) -> cKDTree:
    """KD-tree over (N, 3) points (float64 internally)."""
    return cKDTree(np.asarray(points[:, :3], dtype=np.float64), balanced_tree=False, compact_nodes=False)


def knn(tree: cKDTree, queries: np.ndarray, k: int, workers: int = -1) -> tuple[np.ndarray, np.ndarray]:
    """k nearest tree points of each query: distances (Q, k) float32, indices (Q, k) int64."""
    k_eff = min(k, tree.n)
    dist, idx = tree.query(np.asarray(queries, dtype=np.float64), k=k_eff, workers=workers)
    if k_eff == 1:
        dist, idx = dist[:, None], idx[:, None]
    return dist.astype(np.float32), idx.astype(np.int64)


def gather_neighbourhoods(cloud: np.ndarray, seeds: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Network input for each seed: its k neighbours relative to the seed, scale-normalised.

    cloud (n, 3), seeds (S, 3), idx (S, k) neighbour indices into cloud.
    Returns offsets (S, k, 3) float32 = (p - c) / s and the scale s (S,) float32, the RMS
    neighbour distance. Dividing by s makes the networks blind to absolute size, so a near and a
    far LiDAR patch, or a 2048- and a 20k-point object, look alike; predicted distances are
    multiplied back by s.
    """
    offsets = cloud[idx].astype(np.float32) - seeds[:, None, :].astype(np.float32)
    scale = np.sqrt((offsets**2).sum(-1).mean(-1)).astype(np.float32)
    scale = np.maximum(scale, 1e-12)
    return offsets / scale[:, None, None], scale
