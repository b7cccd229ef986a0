"""Seeds of the scan path (issue 9): seeds only where output is needed, in the range image.

The paper (2.1) fills a voxel band around the whole surface and projects every voxel centre:
on a full scan that is ~500k seeds of which ~70 % are then thrown away. Here the scan's own
structure says where the surface was sampled: the zipper triangles between consecutive rings
(`pipeline.method.scan.rangeimage`). A triangle that passes three tests (it spans no gap, no occlusion edge,
and is not seen at a grazing angle) is a piece of surface, and it gets seeds in proportion to
the sensor samples it spans (its area in azimuth x rings), so the output follows the sensor's
own sampling, ring by ring. Each seed starts on the triangle (the chord between its three input
points); f_n / f_d then move it onto the surface.

Seeds are stratified: triangle t gets floor(c_t + u) seeds for an expected count c_t, at the
first points of a shifted low-discrepancy (R2) sequence inside the triangle, and each seed
carries a key (rank + u) / c_t. Taking the seeds with the smallest keys takes the same fraction
of every triangle, which is how the merge stage reaches an exact count in linear time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.method.common.config import TriangleTests
from pipeline.method.scan.rangeimage import RangeImage, candidate_triangles, group_median

# R2 sequence (Roberts 2018): the plastic-number lattice, even for every prefix length.
_G = 1.32471795724474602596
R2 = np.array([1 / _G, 1 / _G**2])


@dataclass
class Seeds:
    xyz: np.ndarray  # (S, 3) float32 metres, on the chord triangles
    tri: np.ndarray  # (S,) int64 triangle id
    bary: np.ndarray  # (S, 3) float32 barycentric weights on the triangle's vertices
    key: np.ndarray  # (S,) float32 stratified selection key (smaller = earlier)
    corners: np.ndarray  # (S, 3) int64 the triangle's vertices, T[tri]
    per: np.ndarray  # (K,) int64 seeds made so far in each triangle (for a continuation)

    def concat(self, more: Seeds) -> Seeds:
        """These seeds and a continuation's (`triangle_seeds(..., after=self.per)`)."""
        cat = lambda a, b: np.concatenate([a, b])  # noqa: E731
        return Seeds(
            cat(self.xyz, more.xyz),
            cat(self.tri, more.tri),
            cat(self.bary, more.bary),
            cat(self.key, more.key),
            cat(self.corners, more.corners),
            more.per,
        )


def surface_triangles(img: RangeImage, tests: TriangleTests) -> np.ndarray:
    """(T, 3) int64 vertex indices of the zipper triangles of `img` that pass the tests:
    gap (the triangle spans at most gap_factor x its rings' along-ring step in azimuth, or
    gap_metres at its range, and at most gap_factor x the typical ring step in elevation),
    grazing (its plane makes at least min_graze with the ray to each corner; min_graze_ground for
    ground-like triangles, whose normal is within 30 deg of vertical)."""
    from pipeline.method.scan.kernels import triangle_keep

    T = candidate_triangles(img.xyz, img.ring, img.order, img.azimuth)
    if len(T) == 0:
        return T
    k = np.minimum(img.ring[T[:, 0]], img.ring[T[:, 2]])  # the strip's upper ring
    along = along_ring_step(img)
    along_t = np.maximum(along[k], along[np.minimum(k + 1, len(along) - 1)])
    d_ring = np.abs(np.diff(img.ring_elevation))
    ring_step = float(np.nanmedian(d_ring)) if np.isfinite(d_ring).any() else np.pi
    keep = triangle_keep(
        img.xyz,
        img.range,
        img.azimuth,
        img.elevation,
        T,
        along_t,
        ring_step,
        tests.gap_factor,
        tests.gap_metres,
        np.sin(np.radians(tests.min_graze)),
        np.sin(np.radians(tests.min_graze_ground)),
        np.cos(np.radians(30.0)),
    )
    return T[keep]


def along_ring_step(img: RangeImage) -> np.ndarray:
    """(R,) median azimuth step between consecutive points of each ring, radians (0: no step)."""
    ring, az = img.ring[img.order], img.azimuth[img.order]
    same = ring[1:] == ring[:-1]
    return group_median(np.diff(az)[same], ring[1:][same], int(img.ring.max()) + 1, fill=0.0)


def sensor_area(img: RangeImage, T: np.ndarray) -> np.ndarray:
    """(T,) area of each triangle in the sensor's own grid, azimuth (rad) x rings: in proportion
    to the samples the sensor fires into it, since it fires every ring at the same azimuth steps,
    however far apart its rings are in elevation (HDL-64E: ~0.33 deg in the upper block, ~0.5 deg
    in the lower, which an angular area would give half as many points again)."""
    az, ring = img.azimuth[T], img.ring[T].astype(np.float64)
    daz = (az[:, 1:] - az[:, :1] + np.pi) % (2 * np.pi) - np.pi  # wrap across azimuth 0
    dr = ring[:, 1:] - ring[:, :1]
    return 0.5 * np.abs(daz[:, 0] * dr[:, 1] - daz[:, 1] * dr[:, 0])


def triangle_seeds(
    img: RangeImage,
    T: np.ndarray,
    count: float,
    unit: float | None = None,
    seed: int = 0,
    after: np.ndarray | None = None,
) -> Seeds:
    """About `count` seeds spread over the triangles T (K, 3) in proportion to `sensor_area`.

    Keys are (rank + u) / (unit x the triangle's share of the area), unit defaulting to count:
    the same for every call with the same seed, so `after` (the `per` of an earlier call with
    a smaller count) continues each triangle's sequence where that call stopped, and the two
    draws together are one draw of the larger count."""
    from pipeline.method.scan.kernels import fill_seeds

    rng = np.random.default_rng(seed)
    area = sensor_area(img, T)
    share = area / max(area.sum(), 1e-300)
    u = rng.random(len(T), dtype=np.float32)
    shift = rng.random((len(T), 2), dtype=np.float32)  # Cranley-Patterson shift per triangle
    per = (share * count + u).astype(np.int64)  # floor: stochastic rounding
    first = np.zeros(len(T), np.int64) if after is None else np.minimum(after, per)
    start = np.cumsum(per - first) - (per - first)
    unit_t = (share * (count if unit is None else unit)).astype(np.float32)
    tri, corners, bary, key, xyz = fill_seeds(img.xyz32, T, first, per, start, shift, u, unit_t, R2[0], R2[1])
    return Seeds(xyz, tri, bary, key, corners, per)


def select(key: np.ndarray, n: int) -> np.ndarray:
    """Indices of the n smallest keys (exactly n; linear time, in no particular order)."""
    if n >= len(key):
        return np.arange(len(key))
    if n <= 0:
        return np.zeros(0, np.int64)
    return np.argpartition(key, n - 1)[:n]
