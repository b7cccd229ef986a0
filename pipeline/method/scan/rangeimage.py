"""A spinning LiDAR scan's own structure: rings (from the firing order, or from the elevations
where the order does not give them), the zipper triangulation between consecutive rings, and each
point's neighbours in the range image.

This is the one neighbour structure of the scan path (issue 9): it gives every stage its
neighbours in O(1) per point, so no KD-tree is built or queried per scan. The benchmark's GT mesh
(`pipeline.bench.lidar.build_gt_mesh`) uses the same zipper on the order-based rings
(`estimate_rings`, the protocol's); the scan path uses `scan_rings`, which returns those same
rings whenever the firing order gives them.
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


def azimuth(xyz: np.ndarray) -> np.ndarray:
    """(N,) azimuth of each point xyz (N, 3) around the sensor's vertical axis, radians in [0, 2 pi)."""
    return np.arctan2(xyz[:, 1], xyz[:, 0]) % (2 * np.pi)


def elevation(xyz: np.ndarray) -> np.ndarray:
    """(N,) elevation of each point xyz (N, 3) above the sensor's horizontal plane, radians."""
    return np.arctan2(xyz[:, 2], np.linalg.norm(xyz[:, :2], axis=1))


def elevation_rings(
    xyz: np.ndarray,
    max_beams: int = 256,
    separation: float = 3.0,
    stray_deg: float = 0.05,
    stray_count: int = 3,
    elevation_rad: np.ndarray | None = None,
) -> np.ndarray | None:
    """(N,) int64 ring id per point (0 = top beam) of xyz (N, 3) metres from the elevations alone
    (`elevation_rad` (N,), if given, instead of computing them), or None when the elevations do
    not fall into separate beams. Ignores the order of the points.

    Elevations (degrees) are sorted; points with fewer than `stray_count` points (themselves
    included) within +-`stray_deg` deg are strays and do not shape the beams. The beams are split
    at the K-1 largest gaps between consecutive sorted elevations, K-1 <= `max_beams` - 1 chosen
    where the sorted gap sizes drop most (ratio of a gap to the next smaller one). The split is
    accepted as beams only if that drop is >= `separation` (smallest gap between beams >= 3x the
    largest gap inside one) and every beam's elevation extent is <= the smallest gap between
    beams (beams are narrow bands with wider empty bands between them). A 16-beam sensor, an
    elevation-cut 64-beam scan or a simulated sensor passes; a KITTI HDL-64E scan, whose lasers
    each scatter over ~1-2 deg (more than the ~0.4 deg between lasers), does not. Every point,
    strays included, gets the beam whose band (split at the gaps' midpoints) holds it.
    """
    el = np.degrees(elevation(np.asarray(xyz, np.float64)) if elevation_rad is None else elevation_rad)
    se = np.sort(el)
    # crowded: some run of stray_count consecutive sorted elevations holding the point lies within
    # +-stray_deg of it (= stray_count points, itself included, within +-stray_deg), O(N * count)
    c, n = max(int(stray_count), 1), len(se)
    crowd = np.zeros(n, bool)
    pad = np.r_[np.full(c - 1, -np.inf), se, np.full(c - 1, np.inf)]
    for j in range(c):  # run = sorted points i - j .. i - j + c - 1
        first, last = pad[c - 1 - j : c - 1 - j + n], pad[2 * c - 2 - j : 2 * c - 2 - j + n]
        crowd |= (se - first <= stray_deg) & (last - se <= stray_deg)
    bulk = se[crowd]
    if len(bulk) < 4:
        return None
    gaps = np.diff(bulk)  # deg, between consecutive bulk elevations
    m = min(int(max_beams), len(gaps))
    top = np.argpartition(-gaps, m - 1)[:m] if m < len(gaps) else np.arange(len(gaps))
    top = top[np.argsort(-gaps[top], kind="stable")]  # the m largest gaps, largest first
    if len(top) < 2:
        return None
    g = gaps[top]
    ratio = g[:-1] / np.maximum(g[1:], 1e-9)
    k = int(np.argmax(ratio))  # boundaries: the k + 1 largest gaps
    if ratio[k] < separation:
        return None
    cut = np.sort(top[: k + 1])  # bulk[cut] | bulk[cut + 1] is a boundary
    lo = np.r_[bulk[0], bulk[cut + 1]]  # (K,) each beam's lowest, highest elevation
    hi = np.r_[bulk[cut], bulk[-1]]
    if (hi - lo).max() > gaps[cut].min():
        return None
    band = np.searchsorted(0.5 * (bulk[cut] + bulk[cut + 1]), el)  # 0 = lowest beam
    return (len(cut) - band).astype(np.int64)


def ring_impurity(ring: np.ndarray, beam: np.ndarray) -> float:
    """Share of points (0..1) outside the beam that holds most of their ring: 0 when every ring
    of `ring` (N,) lies inside one beam of `beam` (N,), both int ids >= 0."""
    if len(ring) == 0:
        return 0.0
    pairs, count = np.unique(ring * (int(beam.max()) + 1) + beam, return_counts=True)
    owner = pairs // (int(beam.max()) + 1)
    best = np.zeros(int(ring.max()) + 1, np.int64)
    np.maximum.at(best, owner, count)
    return float(1.0 - best.sum() / len(ring))


MAX_IMPURITY = 0.05  # order-based rings straddling beams for more than 5 % of the points: wrong


RING_SOURCES = ("data", "firing order", "elevations")  # RangeImage.ring_source: where its rings came from


def scan_rings(xyz: np.ndarray, elevation_rad: np.ndarray | None = None) -> np.ndarray:
    """(N,) int64 ring id per point (0 = top ring present) of a scan xyz (N, 3) metres: the
    order-based rings (`estimate_rings`) where the firing order gives them, else the elevation
    beams (`elevation_rings`); `scan_rings_from` also says which."""
    return scan_rings_from(xyz, elevation_rad)[0]


def scan_rings_from(xyz: np.ndarray, elevation_rad: np.ndarray | None = None) -> tuple[np.ndarray, str]:
    """(rings as `scan_rings`, "firing order" or "elevations": which gave them) of a scan xyz
    (N, 3) metres. `elevation_rad` (N,): the points' elevations, rad, if already known.

    When the elevations fall into separate beams, those beams are the rows of the range image,
    and the order-based rings are kept only if they agree with them: they pass
    `rings_look_valid`, there are no more rings than beams, and at most 5 % of the points lie
    outside the beam that holds most of their ring. Otherwise they are fragments (a scan cut by
    elevation, such as the 16 rows of the range-image benchmark: each row holds pieces of several
    lasers, joined in firing order across rows), or no rings at all (an unordered or column-major
    cloud), and the beams are returned. When the elevations do not form beams (a KITTI HDL-64E
    scan: ~1-2 deg scatter per laser), the result is `estimate_rings(xyz)` itself. So scans in
    firing order keep their rings exactly.
    """
    xyz = np.asarray(xyz[:, :3], np.float64)
    order = estimate_rings(xyz)
    if len(xyz) == 0:
        return order, "firing order"
    beam = elevation_rings(xyz, elevation_rad=elevation_rad)
    if beam is None:
        return order, "firing order"
    agree = (
        rings_look_valid(order, len(xyz))
        and int(order.max()) <= int(beam.max())
        and ring_impurity(order, beam) <= MAX_IMPURITY
    )
    return (order, "firing order") if agree else (beam, "elevations")


def data_rings(ring: np.ndarray, elevation_rad: np.ndarray) -> np.ndarray:
    """(N,) int64 ring ids 0..R-1, 0 = the top ring, of ring ids as a sensor's data gives them
    (ring (N,) any whole numbers: a Velodyne driver counts from the bottom beam, nuScenes and
    Ouster rows from the top, a decimated scan skips ids), ranked by their median elevation
    (elevation_rad (N,)): the range image's rows, whatever the sensor's numbering."""
    ring = np.asarray(ring, np.int64)
    if len(ring) == 0:
        return ring
    ids, dense = np.unique(ring, return_inverse=True)
    med = group_median(elevation_rad, dense, len(ids))
    rank = np.empty(len(ids), np.int64)
    rank[np.argsort(-med, kind="stable")] = np.arange(len(ids))
    return rank[dense]


def ring_major(xyz: np.ndarray, ring: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(order (N,), its rings (N,)): the points xyz (N, 3) with data ring ids ring (N,) sorted
    ring by ring (`data_rings`, top first) and by azimuth within a ring, as a spinning sensor
    fires them, and their `data_rings` in that order. A column-major cloud (nuScenes) is stored
    the other way round."""
    xyz = np.asarray(xyz[:, :3], np.float64)
    ring = data_rings(ring, elevation(xyz))
    order = np.lexsort((azimuth(xyz), ring))
    return order, ring[order]


def candidate_triangles(
    P: np.ndarray, ring: np.ndarray, order: np.ndarray | None = None, az: np.ndarray | None = None
) -> np.ndarray:
    """(T,3) int64: all zipper triangles between consecutive rings of the points P (M,3)
    (`order`: the points sorted by (ring, azimuth), `az`: their `azimuth`, where already known,
    as RangeImage.order and .azimuth): each strip walks both rings in azimuth order, and each
    step advances the ring whose next point comes first and emits (current point of the upper
    ring, newly reached point, current point of the lower ring), the reached point taking the
    place of the ring it advanced (`pipeline.method.scan.kernels.zipper_triangles`, all strips
    in one pass)."""
    from pipeline.method.scan.kernels import zipper_triangles

    if len(P) == 0:
        return np.zeros((0, 3), np.int64)
    az = azimuth(P) if az is None else az
    order = np.lexsort((az, ring)) if order is None else order  # one sort for all rings
    start = np.searchsorted(ring[order], np.arange(int(ring.max()) + 2))
    size = np.diff(start)
    pairs = np.flatnonzero((size[:-1] > 0) & (size[1:] > 0))  # strips with points on both rings
    offset = np.r_[0, np.cumsum(size[pairs] + size[pairs + 1])]
    return zipper_triangles(order, az[order], start, pairs, offset)


def rings_look_valid(ring: np.ndarray, n: int) -> bool:
    """True when the ring estimate describes a spinning scan: at least 2 rings, and rings that
    hold on average 8+ points. A shuffled cloud's order-based estimate gives ~N/2 'rings' of 1-2
    points (`scan_rings` then uses its elevation beams, where it has some)."""
    count = int(ring.max()) + 1 if len(ring) else 0
    return count >= 2 and n >= 8 * count


@dataclass
class RangeImage:
    """A scan (N, 3) metres, seen as the sensor sees it: rings from the data where it gives
    them (`data_rings`), else from `scan_rings` (the firing order, or the elevations where the
    order does not give rings).

    ring (N,) int64, azimuth (N,) rad in [0, 2 pi), elevation (N,) rad, range (N,) metres;
    ring_elevation (R,) median elevation per ring, rad; ring_source: one of RING_SOURCES.
    """

    xyz: np.ndarray
    ring: np.ndarray
    azimuth: np.ndarray
    elevation: np.ndarray
    range: np.ndarray
    ring_elevation: np.ndarray
    ring_source: str = "firing order"

    @staticmethod
    def from_points(xyz: np.ndarray, ring: np.ndarray | None = None) -> RangeImage:
        """The range image of xyz (N, >=3) metres; ring (N,): ring ids from the data (any whole
        numbers, ranked by elevation: `data_rings`), None to find them (`scan_rings_from`)."""
        xyz = np.asarray(xyz[:, :3], np.float64)
        el = elevation(xyz)
        if ring is None:
            ring, source = scan_rings_from(xyz, el)
        else:
            ring, source = data_rings(ring, el), "data"
        rng = np.linalg.norm(xyz, axis=1)
        med = group_median(el, ring, int(ring.max()) + 1)
        return RangeImage(xyz, ring, azimuth(xyz), el, rng, med, source)

    @property
    def order(self) -> np.ndarray:
        """(N,) point indices sorted by (ring, azimuth), made once: the range image row by row."""
        if getattr(self, "_order", None) is None:
            self._order = np.lexsort((self.azimuth, self.ring))
        return self._order

    @property
    def neighbours(self) -> np.ndarray:
        """(N, 8) int64 `range_neighbours` of the scan, made once (encode and the seeds read them)."""
        if getattr(self, "_neighbours", None) is None:
            self._neighbours = range_neighbours(self)
        return self._neighbours

    @property
    def xyz32(self) -> np.ndarray:
        """(N, 3) float32 copy of xyz, made once (seeds and networks read float32)."""
        if getattr(self, "_xyz32", None) is None:
            self._xyz32 = self.xyz.astype(np.float32)
        return self._xyz32


ALONG = (-2, -1, 1, 2)  # range-image neighbours of a point along its own ring...
ACROSS = (-1, 1)  # ... and in the rings above and below: the two nearest in azimuth


def range_neighbours(img: RangeImage) -> np.ndarray:
    """(N, 8) int64 neighbours of each point in the range image: 2 each side along its ring
    (clamped at a ring's ends), and the 2 azimuth-nearest points of each adjacent ring (the point
    itself where that ring is absent). All rings at once, one pass
    (`pipeline.method.scan.kernels.range_neighbours`)."""
    from pipeline.method.scan.kernels import range_neighbours as kernel

    start = np.searchsorted(img.ring[img.order], np.arange(int(img.ring.max()) + 2))
    return kernel(img.order, img.ring, img.azimuth, start)
