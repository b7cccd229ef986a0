"""Outlier removal (paper 2.3): drop projected points whose mean distance to their v nearest
projected neighbours exceeds lambda times the mean of that figure over all points."""

from __future__ import annotations

import numpy as np

from pipeline.neighbours import build_tree, knn


def outlier_mask(points: np.ndarray, v: int = 30, lam: float = 1.5) -> np.ndarray:
    """Boolean keep-mask (N,) for points (N, 3)."""
    if len(points) <= v:
        return np.ones(len(points), bool)
    dist, _ = knn(build_tree(points), points, v + 1)     # first neighbour is the point itself
    bias = dist[:, 1:].mean(axis=1)
    return bias <= lam * bias.mean()
