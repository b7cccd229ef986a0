"""The object upsampling pipeline (paper section 2), composed from its stages:

    normalise -> seeds (2.1) -> projection (2.2) -> outliers (2.3) -> denormalise + thin (2.4)

`upsample(points, rate, projector, cfg)` returns exactly floor(rate * n) points for any real
rate >= 1. If too few projected points survive, the grid is refined and the stages re-run:
it never returns fewer points silently.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pipeline.config import UpsampleConfig
from pipeline.errors import InputError
from pipeline.io import validate_cloud
from pipeline.neighbours import build_tree
from pipeline.outliers import near_input_mask, outlier_mask
from pipeline.projector import UnitCube
from pipeline.sampling import estimate_area, fps, poisson_eliminate
from pipeline.seeds import sample_seeds
from pipeline.timing import StageTimer

MAX_TRIES = 5


@dataclass
class UpsampleResult:
    points: np.ndarray  # (N, 3) float32, input frame
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage
    seeds: int = 0  # seeds projected in the last try
    voxel: float = 0.0  # voxel side used (unit-cube frame)
    tries: int = 1


def target_count(n: int, rate: float) -> int:
    """N = floor(r * n), robust to float error in r * n (e.g. 2.2 * 2048 is 4505.6, 0.1 * 10 ...)."""
    return int(math.floor(rate * n + 1e-9))


def choose_grid(area: float, target: int, cfg: UpsampleConfig) -> tuple[float, tuple[float, float]]:
    """Voxel side and seed band so that about cfg.seed_ratio * target seeds are produced.

    Seeds ~ 2 A t / l^3 for a surface of area A, band width t and voxel l (a shell on both sides
    of the surface); `area` is A, estimated from the input's kNN density. The band keeps the paper's
    centre and is widened to at least one voxel, so a coarser grid still covers the shell.
    """
    base = (cfg.voxel, band_for(cfg.voxel, cfg.band))
    if cfg.seed_ratio <= 0:
        return base
    want = cfg.seed_ratio * target
    t0 = cfg.band[1] - cfg.band[0]
    voxel = (2 * area * t0 / want) ** (1 / 3)
    if voxel > t0:
        voxel = math.sqrt(2 * area / want)
    voxel = float(np.clip(voxel, cfg.voxel, cfg.band[0]))
    return voxel, band_for(voxel, cfg.band)


def refine_voxel(voxel: float, needed: int, got: int) -> float:
    """A finer voxel for a retry: seeds grow as l^-2 (band as wide as a voxel) to l^-3, so
    aim for 1.3x the shortfall with the l^-2 law (never overshooting too coarse)."""
    return voxel / math.sqrt(1.3 * needed / max(got, 1))


def band_for(voxel: float, band: tuple[float, float]) -> tuple[float, float]:
    lo, hi = band
    half = max(hi - lo, voxel) / 2
    mid = (lo + hi) / 2
    return (mid - half, mid + half)


def upsample(points: np.ndarray, rate: float, projector, cfg: UpsampleConfig | None = None) -> UpsampleResult:
    """Upsample (n, 3+) points to exactly floor(rate * n) points (N, 3) float32."""
    cfg = cfg or UpsampleConfig()
    if cfg.thinning not in ("poisson", "fps"):
        raise InputError(f"thinning must be 'poisson' or 'fps', got {cfg.thinning!r}")
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate >= 1):
        raise InputError(f"rate must be a number >= 1, got {rate!r}")
    points = validate_cloud(points, min_points=cfg.tri_neighbours, what="input cloud")[:, :3]
    if len(np.unique(points, axis=0)) < cfg.tri_neighbours:
        raise InputError(f"input cloud: fewer than {cfg.tri_neighbours} distinct points")
    target = target_count(len(points), rate)
    timer = StageTimer()

    with timer.stage("normalise"):
        frame = UnitCube.fit(points)
        cloud = frame.to_unit(points)
        tree = build_tree(cloud)
        area = estimate_area(cloud, tree=tree)  # unit-cube frame
        voxel, band = choose_grid(area, target, cfg)
        spacing = math.sqrt(area / len(cloud))

    for attempt in range(1, MAX_TRIES + 1):  # noqa: B007  (the try count is reported)
        with timer.stage("seeds"):
            seeds = sample_seeds(cloud, tree, voxel, band, cfg.tri_neighbours, cfg.jitter, cfg.seed)
        proj_times: dict[str, float] = {}
        projected = projector.project(
            seeds, cloud, tree, frame, batch_size=cfg.batch_size, timings=proj_times, progress=cfg.progress, k=cfg.k
        )
        timer.merge(proj_times)
        with timer.stage("outliers"):
            keep = outlier_mask(projected, cfg.outlier_k, cfg.outlier_lambda)
            keep &= near_input_mask(projected, tree, spacing, cfg.max_gap)
            kept = projected[keep]
        if len(kept) + (len(points) if cfg.with_input else 0) >= target:
            break
        voxel = refine_voxel(voxel, target, len(kept))
        band = band_for(voxel, cfg.band)
    else:
        raise InputError(
            f"only {len(kept)} surface points after {MAX_TRIES} refinements, {target} requested: "
            "the input is too degenerate for this rate"
        )

    with timer.stage("thin"):
        world = frame.from_unit(kept)
        if cfg.with_input:
            world = np.vstack([points.astype(np.float64), world])
        if cfg.thinning == "poisson":
            # 0.8: a safe under-estimate of the area (see poisson_eliminate)
            out = poisson_eliminate(world, target, 0.8 * estimate_area(points)).astype(np.float32)
        else:
            start = np.random.default_rng(cfg.seed).integers(len(world))
            out = world[fps(world, target, start=start)].astype(np.float32)
    return UpsampleResult(out, timer.seconds, seeds=len(seeds), voxel=voxel, tries=attempt)
