"""A spinning LiDAR scan's own structure: rings from the firing order, the zipper triangulation
between consecutive rings, and each point's neighbours in the range image.

This is the one neighbour structure of the scan path (issue 9): it gives every stage its
neighbours in O(1) per point, so no KD-tree is built or queried per scan. The benchmark's GT mesh
(`pipeline.bench.lidar.build_gt_mesh`) uses the same rings and zipper.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def group_median(values: np.ndarray, group: np.ndarray, count: int, fill: float = np.nan) -> np.ndarray:
    """Median (count,) of values (M,) grouped by id group (M,) in 0..count-1 (upper median for
    even sizes), one sort for all groups; `fill` where a group is empty."""
    v = np.asarray(values, np.float64)
    lo, hi = (float(v.min()), float(v.max())) if len(v) else (0.0, 0.0)
    if np.isfinite(lo) and np.isfinite(hi):
        # one argsort of a single key (group, then value): ~3x faster than lexsort of two keys
        order = np.argsort(group * (hi - lo + 1.0) + (v - lo))
    else:
        order = np.lexsort((values, group))
    sizes = np.bincount(group, minlength=count)
    starts = np.cumsum(sizes) - sizes
    out = np.full(count, fill, dtype=np.float64)
    ok = sizes > 0
    out[ok] = values[order][(starts + sizes // 2)[ok]]
    return out


def estimate_rings(xyz: np.ndarray, T: float = 20.0, J: float = 5.0) -> np.ndarray:
    """(N,) int64 ring id per point (0 = top ring present), from the scan order.

    phi = atan2(y, x) mod 360 deg; a ring starts where phi jumps backwards by more than T deg,
    but such a jump only counts once the current ring holds a point with J <= phi <= 360 - J
    (first-point jitter around phi = 0 is ignored). Uses order and azimuth only, not elevation.
    """
    phi = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0])) % 360.0
    away = np.nonzero((phi >= J) & (phi <= 360.0 - J))[0]
    cand = np.nonzero(phi[1:] < phi[:-1] - T)[0] + 1
    # From a ring start s, the next start is the first backwards jump after the ring's first
    # 'away' point: one step per ring (same result as testing every jump in turn).
    starts, s = [], 0
    while True:
        ai = np.searchsorted(away, s, "left")
        if ai == len(away):
            break
        ci = np.searchsorted(cand, away[ai], "right")
        if ci == len(cand):
            break
        s = int(cand[ci])
        starts.append(s)
    ring = np.zeros(len(phi), np.int64)
    ring[np.asarray(starts, np.int64)] = 1
    return np.cumsum(ring)


def _zipper(ia, pa, ib, pb):
    """Triangles of the strip between two rings, both closed circles sorted by azimuth (deg).
    Walks both rings in azimuth order; each step advances the ring whose next point comes
    first and emits (current a, current b, newly reached point)."""
    ia2, pa2 = np.r_[ia, ia[:1]], np.r_[pa, pa[:1] + 360.0]
    ib2, pb2 = np.r_[ib, ib[:1]], np.r_[pb, pb[:1] + 360.0]
    ev = np.r_[pa2[1:], pb2[1:]]
    isa = np.r_[np.ones(len(pa2) - 1, bool), np.zeros(len(pb2) - 1, bool)]
    isa = isa[np.argsort(ev, kind="stable")]
    i = np.cumsum(isa) - isa              # a-advances before this step = current a position
    j = np.cumsum(~isa) - ~isa
    ta = np.stack([ia2[i], ia2[i + isa], ib2[j]], 1)
    tb = np.stack([ia2[i], ib2[j + ~isa], ib2[j]], 1)
    return np.where(isa[:, None], ta, tb)


def sorted_rings(P: np.ndarray, ring: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per ring id 0..max: (point indices sorted by azimuth, their azimuths in degrees [0, 360))."""
    phi = np.degrees(np.arctan2(P[:, 1], P[:, 0])) % 360.0
    order = np.lexsort((phi, ring))                       # one sort for all rings
    bounds = np.searchsorted(ring[order], np.arange(int(ring.max()) + 2))
    return [(order[a:b], phi[order[a:b]]) for a, b in zip(bounds[:-1], bounds[1:])]


def candidate_triangles(P: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """(T,3) int64: all zipper triangles between consecutive rings of the points P (M,3)."""
    if len(P) == 0:
        return np.zeros((0, 3), np.int64)
    rings = sorted_rings(P, ring)
    tris = [_zipper(*rings[k], *rings[k + 1]) for k in range(len(rings) - 1)   # per ring, not per point
            if len(rings[k][0]) and len(rings[k + 1][0])]
    return np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)


def rings_look_valid(ring: np.ndarray, n: int) -> bool:
    """True when the ring estimate describes a spinning scan in firing order: at least 2 rings,
    and rings that hold on average 8+ points. A shuffled cloud gives ~N/2 'rings' of 1-2 points."""
    count = int(ring.max()) + 1 if len(ring) else 0
    return count >= 2 and n >= 8 * count


@dataclass
class RangeImage:
    """A scan (N, 3) metres in firing order, seen as the sensor sees it.

    ring (N,) int64, azimuth (N,) rad in [0, 2 pi), elevation (N,) rad, range (N,) metres;
    ring_elevation (R,) median elevation per ring, rad.
    """

    xyz: np.ndarray
    ring: np.ndarray
    azimuth: np.ndarray
    elevation: np.ndarray
    range: np.ndarray
    ring_elevation: np.ndarray

    @staticmethod
    def from_points(xyz: np.ndarray, ring: np.ndarray | None = None) -> "RangeImage":
        xyz = np.asarray(xyz[:, :3], np.float64)
        ring = estimate_rings(xyz) if ring is None else ring
        rng = np.linalg.norm(xyz, axis=1)
        az = np.arctan2(xyz[:, 1], xyz[:, 0]) % (2 * np.pi)
        el = np.arctan2(xyz[:, 2], np.linalg.norm(xyz[:, :2], axis=1))
        return RangeImage(xyz, ring, az, el, rng, group_median(el, ring, int(ring.max()) + 1))

    @property
    def order(self) -> np.ndarray:
        """(N,) point indices sorted by (ring, azimuth), made once: the range image row by row."""
        if getattr(self, "_order", None) is None:
            self._order = np.lexsort((self.azimuth, self.ring))
        return self._order

    @property
    def xyz32(self) -> np.ndarray:
        """(N, 3) float32 copy of xyz, made once (seeds and networks read float32)."""
        if getattr(self, "_xyz32", None) is None:
            self._xyz32 = self.xyz.astype(np.float32)
        return self._xyz32


ALONG = (-2, -1, 1, 2)        # range-image neighbours of a point along its own ring...
ACROSS = (-1, 1)              # ... and in the rings above and below: the two nearest in azimuth


def range_neighbours(img: RangeImage) -> np.ndarray:
    """(N, 8) int64 neighbours of each point in the range image: 2 each side along its ring
    (clamped at a ring's ends), and the 2 azimuth-nearest points of each adjacent ring (the point
    itself where that ring is absent). All rings at once: one sort, one searchsorted."""
    n = len(img.ring)
    order = img.order
    ring_s = img.ring[order]
    count = int(img.ring.max()) + 1
    start = np.searchsorted(ring_s, np.arange(count + 1))
    pos = np.empty(n, np.int64)
    pos[order] = np.arange(n)
    lo, hi = start[img.ring], start[img.ring + 1] - 1
    cols = [order[np.clip(pos + d, lo, hi)] for d in ALONG]
    key = ring_s * 10.0 + img.azimuth[order]            # azimuth < 2 pi < 10: sorted by (ring, az)
    for dr in ACROSS:
        other = img.ring + dr
        ok = (other >= 0) & (other < count)
        other = np.clip(other, 0, count - 1)
        olo, ohi = start[other], start[other + 1] - 1
        ok &= ohi >= olo
        j = np.searchsorted(key, other * 10.0 + img.azimuth)
        for d in (-1, 0):
            at = np.minimum(np.clip(j + d, olo, np.maximum(ohi, olo)), n - 1)
            cols.append(np.where(ok, order[at], np.arange(n)))
    return np.stack(cols, 1)
