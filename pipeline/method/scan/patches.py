"""Split a LiDAR scan into overlapping local patches that all look alike to the networks.

Why: scan density falls with range by orders of magnitude, and points lie on rings (dense
along a ring, sparse between rings). Each patch gets its own frame:

1. Patches are chosen in a *view embedding* (viewing direction on the unit sphere, plus a
   little log range): the sensor samples angles uniformly, so equal-size patches there hold
   similar point counts whatever their range.
2. Inside a patch, points are stretched along the ring direction (the horizontal tangent of
   the azimuth circle) by alpha = gap between rings / spacing along a ring, measured from the
   data. A linear map keeps surfaces surfaces, so projecting in the stretched frame and mapping
   back lands on the real surface, and the networks see isotropic samples: the gaps between
   rings get filled instead of the rings getting thicker.
3. Each patch is normalised into the unit cube and the patches are laid side by side on a
   lattice of cells (the "stack"), so one KD-tree, one seed fill and one batched projection
   serve all patches at once, with no neighbour ever crossing between patches.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.method.common.neighbours import build_tree, knn
from pipeline.method.common.sampling import fps

CELL = 2.0  # lattice pitch of the stack (a patch spans [-0.5, 0.5]^3 plus the seed band)


def view_embedding(points: np.ndarray, range_weight: float = 0.15) -> np.ndarray:
    """(N, 3) points in metres -> (N, 3) embedding: direction * (1 + w * log range)."""
    rng = np.linalg.norm(points[:, :3], axis=1).clip(1e-3)
    return (points[:, :3] / rng[:, None]) * (1.0 + range_weight * np.log(rng))[:, None]


@dataclass
class Patches:
    """Overlapping patches, flattened: member m is point `index[m]` of the scan in patch `patch[m]`."""

    centres: np.ndarray  # (P, 3) embedding-space centres
    index: np.ndarray  # (T,) int64 point index per member
    patch: np.ndarray  # (T,) int64 patch id per member
    owner: np.ndarray  # (N,) int64 patch that owns each point (nearest centre)
    origin: np.ndarray  # (P, 3) float64 metres: patch centre
    axis: np.ndarray  # (P, 3) ring direction (unit)
    alpha: np.ndarray  # (P,) stretch along the ring direction
    scale: np.ndarray  # (P,) metres per unit after stretching
    cell: np.ndarray  # (P, 3) float64 lattice offset of each patch in the stack

    def stretch(self, x: np.ndarray, ids: np.ndarray, inverse: bool = False) -> np.ndarray:
        """Apply the ring stretch x + (alpha - 1)(x.e)e (or its inverse) to (M, 3) offsets."""
        e = self.axis[ids]
        a = self.alpha[ids]
        f = (1.0 / a - 1.0) if inverse else (a - 1.0)
        return x + (f * np.einsum("ij,ij->i", x, e))[:, None] * e

    def to_stack(self, pts: np.ndarray, ids: np.ndarray) -> np.ndarray:
        """Metres (M, 3) of patch ids (M,) -> stack coordinates (M, 3) float32."""
        local = self.stretch(pts[:, :3].astype(np.float64) - self.origin[ids], ids) / self.scale[ids, None]
        return (local + self.cell[ids]).astype(np.float32)

    def patch_of(self, stacked: np.ndarray) -> np.ndarray:
        """Patch id (M,) of stack points (M, 3), from their lattice cell."""
        g = self.grid
        ijk = np.floor(stacked / CELL + 0.5).astype(np.int64)
        return (ijk[:, 0] * g + ijk[:, 1]) * g + ijk[:, 2]

    def from_stack(self, stacked: np.ndarray) -> np.ndarray:
        """Stack coordinates (M, 3) -> metres (M, 3) float64."""
        ids = self.patch_of(stacked)
        local = (stacked.astype(np.float64) - self.cell[ids]) * self.scale[ids, None]
        return self.stretch(local, ids, inverse=True) + self.origin[ids]

    def owned(self, stacked: np.ndarray, margin: float = 1.0, world: np.ndarray | None = None) -> np.ndarray:
        """(M,) bool: stack points whose world position belongs to their own patch, i.e. their
        own centre is at most `margin` times as far (in the view embedding) as the nearest.
        `world`: the points in metres when the caller has them already."""
        ids = np.clip(self.patch_of(stacked), 0, len(self.centres) - 1)
        emb = view_embedding(self.from_stack(stacked) if world is None else world)
        nearest, _ = knn(self.centre_tree, emb, 1)
        own = np.linalg.norm(emb - self.centres[ids], axis=1)
        return own <= margin * nearest[:, 0] * (1 + 1e-5) + 1e-9  # knn distances are float32

    @property
    def centre_tree(self):
        if getattr(self, "_centre_tree", None) is None:
            self._centre_tree = build_tree(self.centres)
        return self._centre_tree

    @property
    def grid(self) -> int:
        return int(np.ceil(len(self.centres) ** (1 / 3) - 1e-9))

    # The projector interface's frame protocol (see pipeline.method.common.geometry.UnitCube).
    def from_unit(self, p: np.ndarray) -> np.ndarray:
        return self.from_stack(p)

    def to_unit(self, p: np.ndarray, ref: np.ndarray | None = None) -> np.ndarray:
        ids = self.patch_of(ref)
        return self.to_stack(p, ids)


def ring_stretch(
    points: np.ndarray,
    axis: np.ndarray,
    owner: np.ndarray,
    count: int,
    k: int = 160,
    max_alpha: float = 128.0,
    queries: int = 64,
) -> np.ndarray:
    """Per-patch anisotropy (count,): nearest 'across' neighbour distance / nearest 'along' one,
    geometric mean over up to `queries` points of each patch.

    'Along' = offset within ~25 deg of the patch's ring direction `axis` (N, 3, per point),
    'across' = more than 60 deg from it. On KITTI's ground the next ring can be 100 points
    away along the ring, hence the large k, affordable on a subsample. 1 where the sampling is
    isotropic (e.g. a random subset of a scan)."""
    n = len(points)
    rank = np.empty(n, np.int64)
    order = np.argsort(owner, kind="stable")
    sizes = np.bincount(owner, minlength=count)
    rank[order] = np.arange(n) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    q = np.flatnonzero(rank < queries)  # up to `queries` points per patch
    dist, idx = knn(build_tree(points), points[q], min(k + 1, n))
    off = points[idx[:, 1:]] - points[q, None, :3]
    d = dist[:, 1:]
    cos = np.abs(np.einsum("nkj,nj->nk", off, axis[q])) / np.maximum(d, 1e-9)
    along = np.where(cos > 0.9, d, np.inf).min(1)
    across = np.where(cos < 0.5, d, np.inf).min(1)
    across = np.where(np.isfinite(across), across, d[:, -1])  # gap beyond k: a lower bound
    along = np.where(np.isfinite(along), along, d[:, 0])
    ratio = np.log(np.clip(across / np.maximum(along, 1e-9), 1.0, max_alpha))
    per_patch = np.bincount(owner[q], ratio, minlength=count) / np.maximum(np.bincount(owner[q], minlength=count), 1)
    return np.exp(per_patch)


def split_patches(points: np.ndarray, patch_points: int = 1024, overlap: float = 1.3) -> Patches:
    """Split (N, 3) metres into ~N / patch_points overlapping patches; every point is in at
    least the patch that owns it. `overlap` = neighbourhood radius / ownership radius."""
    n = len(points)
    emb = view_embedding(points)
    count = max(1, int(np.ceil(n / patch_points)))
    centres = emb[fps(emb, count)]
    ctree = build_tree(centres)
    d_own, owner = knn(ctree, emb, 1)
    d_own, owner = d_own[:, 0], owner[:, 0]
    # Patch radius: the farthest owned point, times the overlap (covers every owned point).
    radius = np.zeros(count)
    np.maximum.at(radius, owner, d_own)
    radius = np.maximum(radius, 1e-6) * overlap
    members = build_tree(emb).query_ball_point(centres, radius, workers=-1)
    sizes = np.fromiter((len(m) for m in members), np.int64, count)
    index = np.concatenate([np.asarray(m, np.int64) for m in members])
    patch = np.repeat(np.arange(count), sizes)

    # Frames: origin = mean of members, ring axis = horizontal tangent of the azimuth circle.
    origin = np.zeros((count, 3))
    np.add.at(origin, patch, points[index, :3].astype(np.float64))
    origin /= sizes[:, None]
    axis = np.stack([-origin[:, 1], origin[:, 0], np.zeros(count)], 1)
    axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-9)
    alpha = ring_stretch(points[:, :3].astype(np.float64), axis[owner], owner, count)

    p = Patches(centres, index, patch, owner, origin, axis, alpha, np.ones(count), np.zeros((count, 3)))
    # Scale: max extent of the stretched patch, so it fits the unit cube like an object does.
    local = p.stretch(points[index, :3].astype(np.float64) - origin[patch], patch)
    lo = np.full((count, 3), np.inf)
    hi = np.full((count, 3), -np.inf)
    np.minimum.at(lo, patch, local)
    np.maximum.at(hi, patch, local)
    p.scale = np.maximum((hi - lo).max(1), 1e-6)
    p.origin = origin + p.stretch((lo + hi) / 2, np.arange(count), inverse=True)  # bbox centre
    g = p.grid
    ijk = np.stack([np.arange(count) // (g * g), (np.arange(count) // g) % g, np.arange(count) % g], 1)
    p.cell = ijk * CELL
    return p
