"""Outlier removal: the paper's test (2.3) and a distance-to-input test.

* `outlier_mask`: drop projected points whose mean distance to their v nearest projected
  neighbours exceeds lambda times the mean of that figure over all points (paper).
* `near_input_mask`: drop projected points farther than max_gap input spacings from every
  input point. The surface passes through the inputs, so a point that far from all of them is
  a projection gone wrong (typically to the wrong side of a thin part). Both blue-noise
  thinnings (FPS, elimination) favour isolated candidates, so such points would be kept first.
"""

from __future__ import annotations

import numpy as np

from pipeline.method.common.neighbours import build_tree, knn


def outlier_mask(points: np.ndarray, v: int = 30, lam: float = 1.5) -> np.ndarray:
    """Boolean keep-mask (N,) for points (N, 3)."""
    if len(points) <= v:
        return np.ones(len(points), bool)
    dist, _ = knn(build_tree(points), points, v + 1)  # first neighbour is the point itself
    bias = dist[:, 1:].mean(axis=1)
    return bias <= lam * bias.mean()


def near_input_mask(points: np.ndarray, input_tree, spacing, max_gap: float) -> np.ndarray:
    """Boolean keep-mask (N,): nearest input point within max_gap * spacing (scalar or (N,))."""
    if max_gap <= 0:
        return np.ones(len(points), bool)
    gap, _ = knn(input_tree, points, 1)
    return gap[:, 0] <= max_gap * np.asarray(spacing)
