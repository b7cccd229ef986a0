"""Merge, the voxel scan path's stage after the projection: the patches' projections become new
points in metres, each kept once.

    stack (unit cubes side by side) -> owning patch -> metres
      -> near the input (max_gap) and inside the patch that owns the location (ownership)
      -> de-duplicated against each other and against the input (DEDUP_EPS)

Overlapping patches give the projection context near patch borders, but must not double the
density there (seams): a point is kept only in the patch that owns its location. The gap test
keeps it only near the input: no extrapolation past the scanned part of a surface. The range-image
path needs none of this (its triangles partition the surface).
"""

from __future__ import annotations

import numpy as np

from pipeline.method.common.neighbours import build_tree, knn
from pipeline.method.common.outliers import near_input_mask
from pipeline.method.scan.patches import Patches

DEDUP_EPS = 1e-3  # metres: closer new points are duplicates


def merge_patches(
    projected: np.ndarray, patches: Patches, tree, spacing: np.ndarray, max_gap: float, input_tree
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The kept new points of one pass.

    projected (M, 3): projections in the stack, outliers removed; patches: the patches they were
    made in; tree: KD-tree of the stack's input points; spacing (P,): each patch's input spacing
    in the stack; max_gap: in those spacings (UpsampleConfig.max_gap); input_tree: KD-tree of the
    input points in metres.
    Returns (world (K, 3) float64 metres, stack (K, 3), patch ids (K,)) of the kept points.
    """
    ids = patches.patch_of(projected)
    ids = np.clip(ids, 0, len(patches.centres) - 1)
    world = patches.from_stack(projected)
    near = near_input_mask(projected, tree, spacing[ids], max_gap)
    mine = patches.owned(projected, world=world) & near
    world, projected, ids = world[mine], projected[mine], ids[mine]
    keep = dedup(world, DEDUP_EPS, against=input_tree)
    return world[keep], projected[keep], ids[keep]


def dedup(points: np.ndarray, eps: float, against=None) -> np.ndarray:
    """Indices of points (M, 3) to keep so that no two kept points, and no kept point and a
    point of `against` (a KD-tree), are closer than eps: of each close pair the later one goes."""
    drop = np.zeros(len(points), bool)
    pairs = build_tree(points).query_pairs(eps, output_type="ndarray")
    drop[pairs.max(axis=1) if len(pairs) else []] = True
    if against is not None and against.n:
        dist, _ = knn(against, points, 1)
        drop |= dist[:, 0] < eps
    return np.flatnonzero(~drop)
