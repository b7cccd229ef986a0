"""The scan pipeline: a LiDAR scan in, r times its points out, on the scanned surfaces.

Default (`seeding="rangeimage"`, issue 9), one stage per module:

    region of interest -> range image (rings from firing order; pipeline.method.scan.rangeimage)
      -> surface triangles + seeds in proportion to the sensor samples (pipeline.method.scan.seeds)
      -> encode once, f_n / f_d per seed in batches (pipeline.method.scan.net)
      -> outliers (seeds whose projection f_d itself expects to be off the surface)
      -> exact count by stratified keys (linear time) -> reflectance from the triangle corners

The triangles partition the scanned surface, so there are no overlaps to de-duplicate and no
seams; a batch of consecutive seeds is a tile of the range image (the patches of the design).

Sensor grid (`seeding="grid"`, pipeline.method.scan.grid): the scan a sensor with r times the
beams would make, r - 1 virtual beams per ring, one seed per input point and beam, projected by
the same networks and put back on its beam; for range-image outputs (16 -> 64 beams). With a
sensor-image model (`--model models/sapcu_image.pt`, pipeline.method.scan.image_model) the
denser sensor is that model's grid, whose CNN fills the rows the input lacks (upsample_image):
on the 16 -> 64 beam benchmark the one that pays (docs/scan_context.md).

Reference (`seeding="voxel"`, the paper's seeding over patches, issue 4):

    region of interest -> patches (view embedding, ring stretch, unit cubes, stacked)
      -> seeds (one flood fill over the stack) -> projection (all patches in one batched pass)
      -> outliers -> back to metres, keep points in their owning patch (removes overlap seams)
      -> de-duplicate -> thin new points by FPS in the stack -> reflectance from input neighbours

The input points are kept (they are measurements); both paths add exactly floor(r * n) - n new
points, whose density follows the input's (near ground stays denser than far walls), as the
sensor's would.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from pipeline.errors import InputError
from pipeline.method.common.config import MAX_TRIES, SEEDINGS, ScanConfig, beam_count
from pipeline.method.common.io import validate_cloud
from pipeline.method.common.neighbours import build_tree, knn
from pipeline.method.common.outliers import outlier_mask
from pipeline.method.common.sampling import fps, point_areas, target_count
from pipeline.method.common.timing import StageTimer
from pipeline.method.common.voxel_seeds import band_for, choose_grid, refine_voxel, sample_seeds
from pipeline.method.scan.merge import merge_patches
from pipeline.method.scan.patches import split_patches
from pipeline.method.scan.rangeimage import RangeImage, group_median, ring_major, rings_look_valid
from pipeline.method.scan.seeds import select, surface_triangles, triangle_seeds

SEED_CAP = 16  # seeds per new point at most, whatever the outlier test keeps

if TYPE_CHECKING:  # scan.net imports torch: only for the annotation
    from pipeline.method.scan.net import SeedProjector


@dataclass
class ScanResult:
    points: np.ndarray  # (M, 4) float32: x, y, z metres, reflectance
    timings: dict[str, float] = field(default_factory=dict)
    kept_input: int = 0  # input points in the region of interest
    seeds: int = 0
    patches: int = 0  # patches (voxel path) or surface triangles (range image)
    ring_source: str = ""  # range-image paths: where the rings came from (rangeimage.RING_SOURCES)
    # (M,) uint16 beam of each point on the denser sensor, top first (grid seeding: grid.beam_of_ring),
    # None for the other seedings (their new points lie on no beam) or past 65536 beams
    ring: np.ndarray | None = None


def region_mask(scan: np.ndarray, cfg: ScanConfig) -> np.ndarray:
    """Points (N,) inside the range limits and azimuth window of cfg."""
    rng = np.linalg.norm(scan[:, :3], axis=1)
    keep = np.ones(len(scan), bool)
    if cfg.min_range > 0:
        keep &= rng >= cfg.min_range
    if cfg.max_range > 0:
        keep &= rng <= cfg.max_range
    if cfg.fov_deg is not None:
        az = np.degrees(np.arctan2(scan[:, 1], scan[:, 0]))
        lo, hi = cfg.fov_deg
        keep &= (az >= lo) & (az <= hi) if lo <= hi else (az >= lo) | (az <= hi)
    return keep


def patch_median(values: np.ndarray, patch: np.ndarray, count: int) -> np.ndarray:
    """Median (count,) of values (M,) grouped by patch id (M,); 1 for an empty patch."""
    return group_median(values, patch, count, fill=1.0)


def interpolate_reflectance(src_tree, values: np.ndarray, dst: np.ndarray, k: int = 3) -> np.ndarray:
    """Inverse-distance reflectance (M,) at dst (M, 3) from the k nearest source points
    (`src_tree`, a KD-tree over them; values (n,) their reflectance)."""
    dist, idx = knn(src_tree, dst, k)
    w = 1.0 / np.maximum(dist, 1e-6)
    return ((values[idx] * w).sum(1) / w.sum(1)).astype(np.float32)


def load_scan_projector(cfg: ScanConfig, model: str | None = None):
    """The projector the configured seeding reads: for "rangeimage" and "grid", the encode-once
    per-seed networks of pipeline.method.scan.net (models/sapcu_scan.pt) by default, or the file
    `model` names, whichever kind it holds (those networks, or a scene-context range model of
    pipeline.method.scan.context, e.g. models/sapcu_context.pt, or a sensor-image model of
    pipeline.method.scan.image_model, models/sapcu_image.pt, for "grid": selectable, as each fits
    one kind of output, docs/scan_context.md); for "voxel" the paper's per-seed networks."""
    if cfg.seeding == "voxel":
        from pipeline.method.common.projector import load_projector

        return load_projector(model or None, device=cfg.upsample.device)
    from pipeline.method.common.networks import model_format
    from pipeline.method.scan import context, image_model, net

    if model and model_format(model) == context.FORMAT:
        return context.load_context_projector(model, device=cfg.upsample.device)
    if model and model_format(model) == image_model.FORMAT:
        return image_model.load_image_projector(model, device=cfg.upsample.device)
    return net.load_scan_net(model or None, device=cfg.upsample.device)


def upsample_scan(scan: np.ndarray, cfg: ScanConfig | None = None, projector=None, rings=None) -> ScanResult:
    """Upsample a scan (N, 4) float32 (x, y, z metres, reflectance) to (floor(r * n), 4), n the
    points in the region of interest. `projector` defaults to the shipped model of cfg.seeding.
    rings (N,): ring ids from the data (a ring field, an organised cloud's rows), None to find
    them; with them the points are taken ring by ring (`rangeimage.ring_major`), in any order."""
    cfg = cfg or ScanConfig()
    if cfg.seeding not in SEEDINGS:
        raise InputError(f"seeding must be one of {', '.join(SEEDINGS)}, got {cfg.seeding!r}")
    if not (math.isfinite(cfg.rate) and cfg.rate >= 1):
        raise InputError(f"rate must be >= 1, got {cfg.rate!r}")
    if projector is None:
        projector = load_scan_projector(cfg)
    image = getattr(projector, "image_model", False)
    if image and cfg.seeding != "grid":
        raise InputError(f"a sensor-image model fills a denser sensor's grid: use --seeding grid, not {cfg.seeding!r}")
    if cfg.seeding == "grid" and not image:
        beam_count(cfg.rate)  # a whole number of virtual beams per ring, before any work
    scan = validate_cloud(scan, min_points=1, what="scan")
    if scan.shape[1] < 4:
        scan = np.hstack([scan[:, :3], np.zeros((len(scan), 1), np.float32)])
    timer = StageTimer()
    t_start = time.perf_counter()
    with timer.stage("region"):
        keep = region_mask(scan, cfg)
        pts = scan[keep]
        if rings is not None:
            order, rings = ring_major(pts, np.asarray(rings)[keep])
            pts = pts[order]
        n = len(pts)
        if n < cfg.upsample.tri_neighbours + 2:
            raise InputError(
                f"scan: {n} points in the region of interest, need at least {cfg.upsample.tri_neighbours + 2}"
            )
        target_new = target_count(n, cfg.rate) - n
    path = {"rangeimage": upsample_rangeimage, "grid": upsample_grid, "voxel": upsample_voxel}[cfg.seeding]
    path = upsample_image if image else path
    res = path(pts, target_new, cfg, projector, timer, rings)
    res.timings["total"] = time.perf_counter() - t_start
    return res


def upsample_rangeimage(
    pts: np.ndarray, target_new: int, cfg: ScanConfig, projector: SeedProjector, timer: StageTimer, rings=None
) -> ScanResult:
    """The default path on the points of the region of interest pts (n, 4), in firing order
    (rings (n,): their rings from the data, or None)."""
    from pipeline.method.scan.kernels import assemble, threads_for

    n = len(pts)
    with timer.stage("rings"), threads_for(n):
        img = _range_image(pts, rings)
        img.neighbours  # noqa: B018 -- made here, on threads_for's threads; encode reads them
    with timer.stage("triangles"), threads_for(n):
        T = surface_triangles(img, cfg.tests)
        if len(T) == 0 and target_new > 0:
            raise InputError("scan: no surface triangles between its rings (too sparse or all occlusion edges)")
    with timer.stage("encode"):
        feats = projector.encode(img)  # once per scan, whatever the tries
    seeds = projected = error = None
    count = cfg.oversample * target_new
    for _ in range(MAX_TRIES):  # one retry loop: more seeds if too few survive
        with timer.stage("seeds"), threads_for(int(count)):
            # A retry continues every triangle's sequence: only the extra seeds are projected.
            more = triangle_seeds(
                img, T, count, unit=target_new, seed=cfg.upsample.seed, after=None if seeds is None else seeds.per
            )
        with timer.stage("f_n+f_d"):
            p, e = projector.project(img, feats, more.corners, more.xyz, more.bary, batch_size=cfg.upsample.batch_size)
        if seeds is None:
            seeds, projected, error = more, p, e
        else:
            seeds, projected, error = seeds.concat(more), np.concatenate([projected, p]), np.concatenate([error, e])
        with timer.stage("outliers"):
            # inf: the model expects no return there (a scan-context projector's absence)
            keep = np.flatnonzero(np.isfinite(error) & (error <= cfg.max_error))
        if len(keep) >= target_new:
            break
        grown = min(count * min(4.0, 1.1 * target_new / max(len(keep), 1)), SEED_CAP * max(target_new, 1))
        if grown <= count:
            break
        count = grown
    if len(keep) < target_new:
        # Short even at the seed cap (a model unsure of most of a sparse scan): the surest of the
        # other seeds fill the count, so the count stays exact.
        if len(error) < target_new:
            raise InputError(f"scan: only {len(error)} seeds after {MAX_TRIES} tries, {target_new} needed")
        rest = np.setdiff1d(np.arange(len(error)), keep)
        keep = np.sort(np.r_[keep, rest[np.argsort(error[rest], kind="stable")[: target_new - len(keep)]]])
    with timer.stage("thin"), threads_for(len(error)):
        # The smallest keys: the same fraction of every triangle, less where f_d is unsure of its
        # seeds (key + confidence x expected error / max_error); in seed order (a mask, not a
        # sort: linear time), so the gathers below run in memory order.
        scale = cfg.max_error if np.isfinite(cfg.max_error) else 1.0
        key = seeds.key[keep] + cfg.confidence * np.maximum(error[keep], 0) / scale
        mask = np.zeros(len(error), bool)
        mask[keep[select(key, target_new)]] = True
        out = assemble(pts, projected, np.flatnonzero(mask), seeds.corners, seeds.bary)  # + reflectance
    return ScanResult(out, timer.seconds, n, len(seeds.xyz), len(T), img.ring_source)


def upsample_grid(
    pts: np.ndarray, target_new: int, cfg: ScanConfig, projector: SeedProjector, timer: StageTimer, rings=None
) -> ScanResult:
    """The sensor-grid path (pipeline.method.scan.grid) on the region's points pts (n, 4): r - 1
    virtual beams per ring, one point per input point and beam. No outlier test: a denser
    sensor's pixel gets its point whatever f_d expects of it, unless the projector sees the
    scene (pipeline.method.scan.context): then every seed goes through it first, and those on
    rays it expects to hold no return are the last chosen for the exact count. Each point
    keeps its beam of the denser sensor (ScanResult.ring, pipeline.method.scan.grid.beam_of_ring)."""
    from pipeline.method.scan.grid import beam_of_ring, choose, grid_seeds, onto_rays
    from pipeline.method.scan.kernels import assemble

    n = len(pts)
    context = getattr(projector, "sees_context", False)
    with timer.stage("rings"):
        img = _range_image(pts, rings)
    with timer.stage("seeds"):
        seeds = grid_seeds(img, cfg.rate)
    with timer.stage("encode"):
        feats = projector.encode(img)
    with timer.stage("f_n+f_d"):
        if context:  # hole seeds too: the model sees the scene around them
            start = seeds.start.astype(np.float32)
            p, err = projector.project(img, feats, seeds.tri, start, seeds.bary, batch_size=cfg.upsample.batch_size)
            # A hole seed keeps its start (the near surface's plane, or its range): the model
            # decides whether its ray holds a return, but its range there measured worse than
            # the plane (docs/scan_context.md, "What the context model buys on the grid").
            p[seeds.hole] = start[seeds.hole]
            chosen = choose(seeds.key, target_new, err)
            projected = p[chosen].astype(np.float64)
        else:  # seeds between two rings; a hole's seeds stay where they start
            chosen = choose(seeds.key, target_new)  # seeds kept in range-image order
            on = np.flatnonzero(~seeds.hole[chosen])
            projected = seeds.start[chosen]
            tri_on = seeds.tri[chosen][on]
            projected[on], _ = projector.project(
                img,
                feats,
                tri_on,
                projected[on].astype(np.float32),
                seeds.bary[chosen][on],
                batch_size=cfg.upsample.batch_size,
            )
    with timer.stage("thin"):  # the name the other paths give their last stage
        tri, bary, ray, start = (a[chosen] for a in (seeds.tri, seeds.bary, seeds.ray, seeds.start))
        out = assemble(pts, onto_rays(start, projected, ray), np.arange(target_new), tri, bary)
        beams = beam_count(cfg.rate)
        ring = np.concatenate([beam_of_ring(img.ring, beams), seeds.beam[chosen]])
        ring = ring.astype(np.uint16) if len(img.ring_elevation) * (beams + 1) <= 65536 else None
    return ScanResult(out, timer.seconds, n, len(seeds.key), len(img.ring_elevation), img.ring_source, ring)


def upsample_image(
    pts: np.ndarray, target_new: int, cfg: ScanConfig, projector, timer: StageTimer, rings=None
) -> ScanResult:
    """The grid seeding with a sensor-image model (pipeline.method.scan.image_model) on the
    region's points pts (n, 4): the model's grid is the denser sensor, its pixels in the rows
    the input does not cover are the seeds; the exact count goes to those it expects to hold a
    return (`place_points`). Each point's ring is its row of that grid, top first; reflectance
    from the 3 nearest input points. The data's rings are not needed (the grid bins by elevation)."""
    from pipeline.method.scan.image_model import place_points

    grid = projector.grid
    with timer.stage("encode"):
        pred = projector.predict(pts[:, :3])
    with timer.stage("seeds"):
        xyz, row = place_points(pred, grid, target_new)
    with timer.stage("thin"):  # the name the other paths give their last stage
        refl = interpolate_reflectance(build_tree(pts[:, :3]), pts[:, 3], xyz)
        out = np.vstack([pts, np.hstack([xyz, refl[:, None]]).astype(np.float32)])
        in_row = grid.pixels(pts[:, :3])[0]
        ring = (grid.rows - 1 - np.clip(np.r_[in_row, row], 0, grid.rows - 1)).astype(np.uint16)
    return ScanResult(out, timer.seconds, len(pts), int(pred.fill.sum()), 0, "sensor grid", ring)


def _range_image(pts: np.ndarray, rings=None) -> RangeImage:
    """The range image of the region's points pts (n, >=3) (rings (n,) from the data, or None),
    or one clear InputError when they hold no rings (not a spinning scan in firing order, nor
    elevation beams)."""
    img = RangeImage.from_points(pts[:, :3], rings)
    if not rings_look_valid(img.ring, len(pts)):
        raise InputError(
            f"scan: {int(img.ring.max()) + 1} rings found in {len(pts)} points: not a spinning "
            "LiDAR scan in firing order; use --seeding voxel for unordered clouds"
        )
    return img


def upsample_voxel(
    pts: np.ndarray, target_new: int, cfg: ScanConfig, projector, timer: StageTimer, rings=None
) -> ScanResult:
    """The paper's seeding over patches (the reference) on the region's points pts (n, 4); it
    reads no rings (`rings` is ignored)."""
    ucfg = cfg.upsample
    n = len(pts)
    with timer.stage("patches"):
        patches = split_patches(pts[:, :3], cfg.patch_points, cfg.patch_overlap)
        stack = patches.to_stack(pts[patches.index], patches.patch)
        tree = build_tree(stack)
        # Each patch's input spacing in the stack: sqrt of the area per input point (kNN
        # density). It is the unit of the thinning space, where every patch has the same input
        # density, and of the gap test; unlike the nearest-neighbour distance it is not fooled
        # by rings (dense along, sparse across).
        nn, _ = knn(tree, stack, 11)
        areas = point_areas(nn[:, -1], 10)
        spacing = np.maximum(np.sqrt(patch_median(areas, patches.patch, len(patches.centres))), 1e-9)
        # Seeds are only made in each patch's own part, ~n / members of the stack's surface.
        voxel, band = choose_grid(float(areas.sum()), max(int(target_new * len(patches.index) / n), 1), ucfg)
        input_tree = build_tree(pts[:, :3])  # for de-duplication and reflectance

    for _ in range(MAX_TRIES):
        with timer.stage("seeds"):
            # Fill only (a little beyond) each patch's own part: the rest would be dropped below.
            seeds = sample_seeds(
                stack,
                tree,
                voxel,
                band,
                ucfg.tri_neighbours,
                ucfg.jitter,
                ucfg.seed,
                region=lambda c: patches.owned(c, margin=1.15),
            )
        proj_times: dict[str, float] = {}
        projected = projector.project(
            seeds,
            stack,
            tree,
            patches,
            batch_size=ucfg.batch_size,
            timings=proj_times,
            progress=ucfg.progress,
            k=ucfg.k,
        )
        timer.merge(proj_times)
        with timer.stage("merge"):
            projected = projected[outlier_mask(projected, ucfg.outlier_k, ucfg.outlier_lambda)]  # outliers (2.3)
            # ownership, max_gap, de-duplication (pipeline.method.scan.merge)
            world, projected, ids = merge_patches(projected, patches, tree, spacing, ucfg.max_gap, input_tree)
        if len(world) >= target_new:
            break
        voxel = refine_voxel(voxel, target_new, len(world))
        band = band_for(voxel, ucfg.band)
    else:
        raise InputError(f"scan: only {len(world)} new points after {MAX_TRIES} refinements, {target_new} needed")

    with timer.stage("thin"):
        # Thinning space: each patch in units of its own input spacing, patches far apart, so
        # FPS gives every patch new points in proportion to its input points.
        local = (projected - patches.cell[ids]) / spacing[ids, None]
        thin_space = local + patches.cell[ids] * (4.0 / spacing.min())
        start = int(np.random.default_rng(ucfg.seed).integers(max(len(projected), 1)))
        chosen = fps(thin_space, target_new, start=start)
        new_xyz = world[chosen].astype(np.float32)
        refl = interpolate_reflectance(input_tree, pts[:, 3], new_xyz)
        out = np.vstack([pts, np.hstack([new_xyz, refl[:, None]])]).astype(np.float32)
    return ScanResult(out, timer.seconds, kept_input=n, seeds=len(seeds), patches=len(patches.centres))
