"""Seeds on the sensor's own grid (`seeding="grid"`): the output is the scan a sensor with r
times the beams would make.

The range-image seeding (`pipeline.method.scan.seeds`) spreads seeds over the surface triangles
in proportion to the sensor samples they span, at low-discrepancy points inside them: a denser
sensor's range image stays patchy (on the 16 -> 64 beam benchmark 43 % of the missing rows'
pixels stay empty). Here each input point p spawns one seed on each of r - 1 virtual beams, at
p's azimuth and at elevations evenly spaced between p's ring and the ring above (above the top
ring: at the spacing of the top gap), so every pixel of the denser image gets a point.

A seed starts where its virtual beam crosses the zipper triangle of p and the two azimuth-nearest
points of the ring above (the chord); f_n / f_d project it onto the surface (paper 2.2); the
point then goes back onto its beam, where the beam meets the plane through the projected point
normal to the projection's direction (the tangent plane: f_n points along the surface normal).
Where the ring above has no point near p's azimuth (a hole in it, the sky, above the top ring),
p's seeds are hole seeds; where p's own ring has a hole, the points of the ring above it spawn
seeds downwards into that gap, so a gap is filled from whichever side has returns. A hole seed
does not go through the networks (the gap's far side has no surface to read): it starts where
the plane of p and the ring on its other side meets the beam, at p's range where that plane
runs off, and at p's range above the top ring. The seeds beyond the exact count floor(r n) - n
are dropped evenly along the rings, the ranges copied for want of a plane first.

Each point is on a beam of the denser sensor (`beam_of_ring`, GridSeeds.beam): its R r beams
numbered by elevation, top first, the r - 1 above the top ring 0 .. r - 2, input ring i (ring 0
the top) beam (i + 1) r - 1, the seed k (k = 0 .. r - 2, at (k + 1) / r of the gap) of ring i
(i + 1) r - 1 - (k + 1) upwards, (i + 1) r - 1 + (k + 1) downwards.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.method.common.config import beam_count
from pipeline.method.scan.kernels import grid_fill
from pipeline.method.scan.rangeimage import RangeImage
from pipeline.method.scan.seeds import along_ring_step, select

GOLDEN = 0.6180339887498949
HOLE_STEPS = 8.0  # the other ring's nearest point farther than this many along-ring steps: a hole
NEAR_STEPS = 1.5  # ... farther than this: no point of that ring at this azimuth (a short hole)
MAX_RANGE_CHANGE = 2.0  # a projection may change the seed's range by this factor at most


@dataclass
class GridSeeds:
    tri: np.ndarray  # (S, 3) int64: the spawning point, then two points of the neighbouring ring
    bary: np.ndarray  # (S, 3) float32 weights of the seed on tri (1, 0, 0 where that ring has a hole)
    ray: np.ndarray  # (S, 3) float64 unit direction of the seed's virtual beam
    start: np.ndarray  # (S, 3) float64 metres: on the chord (bary on tri), or extrapolated at a hole
    hole: np.ndarray  # (S,) bool: no ring on the far side (start extrapolates the near surface)
    key: np.ndarray  # (S,) float64 selection key: the smallest floor(r n) - n are kept
    beam: np.ndarray  # (S,) int64 the seed's beam of the denser sensor, top first (module docstring)


def grid_seeds(img: RangeImage, rate: float) -> GridSeeds:
    """Seeds of every virtual beam of the scan `img` at integer `rate` (module docstring): the
    (rate - 1) n upward seeds, plus downward ones above the holes of the ring below."""
    beams = beam_count(rate)
    nb = img.neighbours  # columns 4, 5: the ring above's two azimuth-nearest; 6, 7: below
    order = img.order  # range-image order: neighbouring seeds stay together, for even thinning
    top, bottom = img.ring == 0, img.ring == img.ring.max()
    step = np.maximum(along_ring_step(img)[img.ring], 1e-4)  # (N,) rad, each point's ring's
    above = _present(img, nb[:, 4], ~top, step)[order]
    below_gap = _gap_to(img, nb[:, 6], ~bottom)
    below, below_here = (below_gap <= HOLE_STEPS * step)[order], (below_gap <= NEAR_STEPS * step)[order]
    nb_up, nb_down = nb[order][:, 4:6], nb[order][:, 6:8]  # in range-image order, as the seeds
    up = _spawn(img, order, nb_up, above, nb_down, below, beams, upward=True)
    # Downward seeds only above the holes of the ring below (elsewhere that gap holds the ring
    # below's upward seeds), and none below the bottom ring: the extra beams lie between or above.
    # A short hole (the ring below has points within HOLE_STEPS, none at this azimuth) gets
    # chord seeds on the triangle with them: the ring below's seeds spawn at its own points'
    # azimuths only, so above its short holes the denser image stayed empty (16 -> 64 beams,
    # held-out full/000001: 88 % of the missing rows' empty pixels with a return in the full
    # scan lay above a hole of the kept row below, and had no seed).
    spawns = ~below_here & ~bottom[order]
    down = _spawn(img, order[spawns], nb_down[spawns], below[spawns], nb_up[spawns], above[spawns], beams, upward=False)
    tri, bary, ray, start, hole, copied = (np.concatenate(pair) for pair in zip(up, down))
    # Keys: golden-ratio steps in seed order (the smallest keys keep the same share of every
    # stretch of a ring), + 1 for the seeds with the least evidence, a hole's copied range, so
    # they are the first to go. Held-out dev scan full/000001, 16 -> 64 beams (before the top
    # ring's copy): MAE 1.37 m, IoU 0.250; with every hole seed last instead, 1.52 m, 0.251.
    key = (np.arange(len(tri)) * GOLDEN) % 1.0 + copied
    beam = np.concatenate([_seed_beams(img.ring[order], beams, 1), _seed_beams(img.ring[order[spawns]], beams, -1)])
    return GridSeeds(tri, bary, ray, start, hole, key, beam)


def beam_of_ring(ring: np.ndarray, beams: int) -> np.ndarray:
    """(N,) int64 beam of the denser sensor (beams virtual beams per ring, top first) of points
    on input rings ring (N,) (ring 0 the top): (ring + 1) (beams + 1) - 1, after the `beams`
    beams above the top ring (0 .. beams - 1) and those of each gap above the ring."""
    return (np.asarray(ring, np.int64) + 1) * (beams + 1) - 1


def _seed_beams(ring: np.ndarray, beams: int, up: int) -> np.ndarray:
    """(M * beams,) int64 beams of the seeds `_spawn` makes from points on rings ring (M,),
    point-major as it makes them: seed k at (k + 1) / (beams + 1) of the gap above (up = 1, a
    smaller beam id) or below (up = -1) the ring (grid_fill's elevations)."""
    k = np.arange(1, beams + 1)
    return (beam_of_ring(ring, beams)[:, None] - up * k[None]).ravel()


def _present(img: RangeImage, other: np.ndarray, ring_exists: np.ndarray, step: np.ndarray) -> np.ndarray:
    """(N,) bool: the neighbouring ring has a point within HOLE_STEPS along-ring steps (step (N,)
    rad) of each point's azimuth (`_gap_to`)."""
    return _gap_to(img, other, ring_exists) <= HOLE_STEPS * step


def _gap_to(img: RangeImage, other: np.ndarray, ring_exists: np.ndarray) -> np.ndarray:
    """(N,) float64 rad: from each point's azimuth to the neighbouring ring's azimuth-nearest
    point other (N,) (the point itself if none); inf where that ring does not exist or has none."""
    gap = np.abs((img.azimuth[other] - img.azimuth + np.pi) % (2 * np.pi) - np.pi)
    return np.where(ring_exists & (other != np.arange(len(other))), gap, np.inf)


def _spawn(
    img: RangeImage,
    pts: np.ndarray,
    other: np.ndarray,
    present: np.ndarray,
    back: np.ndarray,
    back_present: np.ndarray,
    beams: int,
    upward: bool,
) -> tuple[np.ndarray, ...]:
    """Seeds of the `beams` virtual beams between each point of pts (M,) and the ring above
    (upward) or below it, whose two azimuth-nearest points are other (M, 2) and which has a point
    near pts' azimuth where present (M,); back (M, 2), back_present (M,): the same of the ring on
    the other side, whose triangle a hole's seeds extrapolate. (tri, bary, ray, start, hole,
    copied) as in GridSeeds (copied: a hole's range copied for want of a plane), point-major
    order, M * beams seeds (the geometry: pipeline.method.scan.kernels.grid_fill)."""
    ring, el, last = img.ring[pts], img.ring_elevation, int(img.ring.max())
    if upward:  # ring 0 is the top ring: "above" is ring - 1; above the top, the top gap's spacing
        gap = np.where(ring > 0, el[np.maximum(ring - 1, 0)] - el[ring], el[0] - el[min(1, last)])
    else:
        gap = el[np.minimum(ring + 1, last)] - el[ring]
    # A hole between two rings: the surface of p and the ring behind it goes on (its plane meets
    # the beam); without that ring, or where the plane runs off (> MAX_RANGE_CHANGE x), p's range
    # is copied. Above the top ring p's range is always copied: what the top beams see is mostly
    # upright and faces the sensor (walls, trees), and the top rings' plane extrapolates it
    # badly (dev scans, 16 -> 64 beams: 769 vs 1443 of row 61-63's pixels within 0.1 m).
    return grid_fill(
        img.xyz,
        img.range,
        img.azimuth,
        el[ring],
        gap,
        pts,
        np.ascontiguousarray(other),
        present,
        np.ascontiguousarray(back),
        back_present,
        upward & (ring == 0),
        beams,
        MAX_RANGE_CHANGE,
    )


def choose(key: np.ndarray, n: int, error: np.ndarray | None = None) -> np.ndarray:
    """The exact count: sorted indices of the n seeds with the smallest keys (S,) (all < 2),
    those whose expected error (S,) metres is infinite (a ray the model expects to hold no
    return) only once every other seed is chosen."""
    if error is not None:
        key = key + 2.0 * ~np.isfinite(error)
    return np.sort(select(key, n))


def onto_rays(seed: np.ndarray, projected: np.ndarray, ray: np.ndarray) -> np.ndarray:
    """(S, 3) points on the virtual beams ray (S, 3) unit: where each beam meets the plane
    through projected (S, 3) normal to projected - seed (S, 3), metres. Where the projection did
    not move the seed (under 0.1 mm), or its plane is within 10 deg of the beam, the projected
    point's own distance along the beam; a range changed by more than MAX_RANGE_CHANGE x keeps
    the seed's range."""
    seed, projected = np.asarray(seed, np.float64), np.asarray(projected, np.float64)
    m = projected - seed
    m_len = np.linalg.norm(m, axis=1)
    along = (m * ray).sum(1)
    tangent = (m_len > 1e-4) & (np.abs(along) > np.sin(np.radians(10.0)) * m_len)
    rng = np.where(tangent, (projected * m).sum(1) / np.where(tangent, along, 1.0), (projected * ray).sum(1))
    seed_rng = np.linalg.norm(seed, axis=1)
    trusted = (rng > seed_rng / MAX_RANGE_CHANGE) & (rng < seed_rng * MAX_RANGE_CHANGE)
    return ray * np.where(trusted, rng, seed_rng)[:, None]
