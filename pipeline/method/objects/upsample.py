"""The object upsampling pipeline (paper section 2), composed from its stages.

`upsample(points, cfg, projector)` returns exactly floor(cfg.rate * n) points (N, 3) float32
for any real rate >= 1, by one of two methods (`cfg.method`):

* "graph" (default, issue 9; `pipeline.method.objects.net`): normalise -> kNN graph (once) -> seeds on
  the graph's edges and fan triangles, ~1.5 per new point -> descriptors per input point (once)
  -> f_n / f_d heads per seed -> outliers (f_d's expected error) -> thin (sample elimination)
  -> relax (tangent repulsion on quadric patches of the inputs, issue 27).
  `projector` is an `ObjectProjector` (or `OracleGraphProjector`).
* "paper" (the reference): normalise -> voxel-band seeds (2.1) -> per-seed networks over k raw
  neighbours (2.2) -> outliers (2.3) -> denormalise + thin (2.4). `projector` is a
  `NeuralProjector` (or `OracleProjector`). If too few projected points survive, the grid is
  refined and the stages re-run: it never returns fewer points silently.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import InputError
from pipeline.method.common.config import MAX_TRIES, ObjectConfig, UpsampleConfig
from pipeline.method.common.geometry import UnitCube
from pipeline.method.common.io import validate_cloud
from pipeline.method.common.neighbours import build_tree
from pipeline.method.common.outliers import near_input_mask, outlier_mask
from pipeline.method.common.sampling import estimate_area, fps, point_areas, poisson_eliminate, target_count
from pipeline.method.common.timing import StageTimer
from pipeline.method.common.voxel_seeds import band_for, choose_grid, refine_voxel, sample_seeds

PLANAR = 0.1  # plane test: an input is on a sheet when its neighbours lie this flat (see upsample_graph)
PARALLEL = 0.7  # plane test: normals closer than acos(0.7) = 46 deg are one sheet's two sides, not a crease
METHODS = ("graph", "paper")
RELAX_INPUTS = 12  # relax: the inputs each output point's height field is fitted to
RELAX_RADIUS = 1.4  # relax: the repulsion radius, in hexagonal spacings of N points on 0.8 of the area
RELAX_NEIGHBOURS = 8  # relax: the nearest output points (within RELAX_REACH radii at the start)...
RELAX_REACH = 1.2  # ... each one is pushed from, when closer than one radius
RELAX_STEP = 0.2  # relax: a step's length per unit of summed push, in radii


@dataclass
class UpsampleResult:
    points: np.ndarray  # (N, 3) float32, input frame
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage
    seeds: int = 0  # seeds projected in the last try
    voxel: float = 0.0  # voxel side used (unit-cube frame)
    tries: int = 1


def load_method_projector(method: str, path=None, device: str = "auto"):
    """The projector of an object method: "graph" -> net.ObjectProjector (CPU;
    models/sapcu_object.pt), "paper" -> projector.NeuralProjector (models/sapcu_default.pt)."""
    if method == "graph":
        from pipeline.method.objects.net import load_object_projector

        return load_object_projector(path)
    if method == "paper":
        from pipeline.method.common.projector import load_projector

        return load_projector(path, device=device)
    raise InputError(f"method must be one of {', '.join(METHODS)}, got {method!r}")


def _check(points: np.ndarray, rate: float, cfg: UpsampleConfig, min_points: int) -> np.ndarray:
    """The validated (n, 3) input; InputError on a bad rate, method, thinning, NaN/inf or too few points."""
    if cfg.method not in METHODS:
        raise InputError(f"method must be one of {', '.join(METHODS)}, got {cfg.method!r}")
    if cfg.thinning not in ("poisson", "fps"):
        raise InputError(f"thinning must be 'poisson' or 'fps', got {cfg.thinning!r}")
    if not (isinstance(cfg.input_bias, (int, float)) and math.isfinite(cfg.input_bias) and cfg.input_bias > 0):
        raise InputError(f"input_bias must be a number > 0, got {cfg.input_bias!r}")
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate >= 1):
        raise InputError(f"rate must be a number >= 1, got {rate!r}")
    points = validate_cloud(points, min_points=min_points, what="input cloud")[:, :3]
    if len(np.unique(points, axis=0)) < min_points:
        raise InputError(f"input cloud: fewer than {min_points} distinct points")
    return points


def eliminate(
    candidates: np.ndarray,
    target: int,
    area: float,
    normals: np.ndarray | None = None,
    plane_tau: float = 0.0,
    bias: np.ndarray | None = None,
) -> np.ndarray:
    """`target` of candidates (C, 3) float64 as (target, 3) float64 by weighted sample
    elimination with open3d's parameters (alpha 8, r_max = 2 sqrt(A / (2 sqrt(3) N)), r_min =
    r_max / 2 (1 - (N / C)^1.5)) but neighbours from a uniform grid (kernels): linear
    time, ~3x faster than open3d's KD-tree version at 11k candidates, same figures on the oracle
    shapes. `area` as for poisson_eliminate (pass an under-estimate). With normals (C, 3) and
    plane_tau > 0, pairs across a thin part are not neighbours (kernels.drop_across). bias (C,)
    (> 0, default all 1) scales each candidate's weight where the heaviest is picked for removal
    (kernels.eliminate_graph): > 1 goes earlier."""
    from pipeline.method.objects.kernels import drop_across, eliminate_graph, radius_neighbours

    pts = np.ascontiguousarray(candidates[:, :3], np.float64)
    if target >= len(pts):
        return pts
    r = math.sqrt(area / (2 * math.sqrt(3) * target))  # Yuksel's r_max; open3d's is 2r
    nb, dist = radius_neighbours(pts, 2 * r, 12)
    if normals is not None and plane_tau > 0:
        if normals.shape != pts.shape:
            raise ValueError(f"normals {normals.shape} for candidates {pts.shape}")
        drop_across(pts, np.ascontiguousarray(normals, np.float64), nb, dist, plane_tau, PARALLEL)
    if bias is None:
        bias = np.ones(len(pts))
    elif bias.shape != (len(pts),):
        raise ValueError(f"bias {bias.shape} for candidates {pts.shape}")
    r_min = r * (1 - (target / len(pts)) ** 1.5)
    keep = eliminate_graph(nb, dist, target, r, r_min, 8.0, np.ascontiguousarray(bias, np.float64))
    return pts[keep]


def thin(
    candidates: np.ndarray,
    target: int,
    cfg: UpsampleConfig,
    area: float,
    fast: bool = False,
    normals: np.ndarray | None = None,
    n_inputs: int = 0,
) -> np.ndarray:
    """Exactly `target` of candidates (C, 3) float64 (C >= target) as (target, 3) float32:
    sample elimination (cfg.thinning "poisson"; `area` the input's surface area, of which 0.8 is
    passed as a safe under-estimate, see poisson_eliminate; `fast`: the grid version, `eliminate`,
    which reads the candidates' normals (C, 3) when cfg.plane_tau > 0 and orders the first
    n_inputs candidates, the input points, by cfg.input_bias x their weight) or FPS from a
    seeded random start."""
    if cfg.thinning == "poisson" and fast:
        bias = np.ones(len(candidates))
        bias[:n_inputs] = cfg.input_bias
        return eliminate(candidates, target, 0.8 * area, normals, cfg.plane_tau, bias).astype(np.float32)
    if cfg.thinning == "poisson":
        return poisson_eliminate(candidates, target, 0.8 * area).astype(np.float32)
    start = np.random.default_rng(cfg.seed).integers(len(candidates))
    return candidates[fps(candidates, target, start=start)].astype(np.float32)


def upsample(points: np.ndarray, cfg: ObjectConfig | None = None, projector=None) -> UpsampleResult:
    """Upsample (n, 3+) points to exactly floor(cfg.rate * n) points (N, 3) float32 (input frame).

    `projector` defaults to the shipped model of cfg.upsample's method; the argument order is
    upsample_scan's."""
    path = cfg or ObjectConfig()
    rate, cfg = path.rate, path.upsample  # the stages read the stage parameters
    if projector is None:
        projector = load_method_projector(cfg.method, None, cfg.device)
    kind = getattr(projector, "method", cfg.method)
    if kind != cfg.method and cfg.method in METHODS:
        raise InputError(f"method {cfg.method!r} needs its own projector; got one of method {kind!r}")
    if cfg.method == "graph":
        return upsample_graph(points, rate, projector, cfg)
    points = _check(points, rate, cfg, cfg.tri_neighbours)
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
        out = thin(world, target, cfg, estimate_area(points))
    return UpsampleResult(out, timer.seconds, seeds=len(seeds), voxel=voxel, tries=attempt)


def plane_normals(g, kept: np.ndarray, dirs: np.ndarray, cfg: UpsampleConfig) -> np.ndarray:
    """The plane test's normal of each thinning candidate (C, 3) (unit, sign free; 0 = never
    across): the inputs' first when cfg.with_input, then the projections kept (P, 3) (unit
    frame), each with its nearest input's PCA normal (the graph's frames). A PCA normal is
    trusted where the inputs are flat (mean squared neighbour offset along it < PLANAR of all;
    a sheet, both sides included; on a limb thinner than the neighbourhood it can lie along the
    limb) and, with cfg.plane_agree > 0, for a projection whose f_n direction dirs (P, 3)
    agrees with it (|n . dir| > plane_agree): its own seed saw that surface."""
    var = (g.point_off**2).mean(1)
    flat = var[:, 2] / var.sum(1) < PLANAR
    near = g.tree.query(kept, 1)[1]
    pca = g.frames[near, 2]
    ok = flat[near]
    if cfg.plane_agree > 0:
        ok = ok | (np.abs((pca * dirs).sum(1)) > cfg.plane_agree)
    normals = pca * ok[:, None]
    if cfg.with_input:
        normals = np.vstack([g.frames[:, 2] * flat[:, None], normals])
    return normals


def relax(out: np.ndarray, g, frame: UnitCube, area: float, steps: int) -> np.ndarray:
    """The thinned output (N, 3) float32 (input frame) after `steps` tangent repulsion steps
    (cfg.relax_steps; issue 27): each output point that is not an input point is pushed from
    its RELAX_NEIGHBOURS nearest output points closer than RELAX_RADIUS hexagonal spacings of N
    points on `area` (the input's area estimate, input frame, of which 0.8 is used as in
    thinning), within its tangent plane, then moved along its normal by the height change of
    a quadric fitted to its RELAX_INPUTS nearest inputs (kernels.quadric_patches) between where
    it was and where it went: it stays where the network put it across the surface, and on the
    patch along it. Input points (exact surface samples) stay. Returns (N, 3) float32."""
    from pipeline.method.objects.kernels import quadric_patches, radius_neighbours, repel_tangent, seed_neighbours

    x0 = frame.to_unit(out).astype(np.float64)
    d1, near = g.tree.query(x0, 1)
    movable = d1 > 1e-6 * (1 + g.h[near])  # the inputs, up to float32 rounding, stay
    idx = np.flatnonzero(movable)
    k = min(RELAX_INPUTS, g.nb.shape[1] + 1)  # the nearest among its nearest input's graph neighbours
    nbk = seed_neighbours(g.points, g.nb, np.repeat(np.asarray(near, np.int64)[idx, None], 2, 1), x0[idx], k)
    h = g.h[nbk[:, 0]]
    mu, rows, coef = quadric_patches(g.points, nbk, h, x0[idx])
    normal = np.zeros_like(x0)
    normal[idx] = rows[:, 2]
    radius = RELAX_RADIUS * math.sqrt(2 * 0.8 * area / frame.scale**2 / (math.sqrt(3) * len(x0)))
    x = x0.copy()
    nb, _ = radius_neighbours(x, RELAX_REACH * radius, RELAX_NEIGHBOURS)  # once: the points move little
    for _ in range(steps):
        repel_tangent(x, nb, normal, movable, radius, RELAX_STEP)

    def height(p):  # the patch's height (units of h) at p's place in its frame
        u, v, _ = np.einsum("mrc,mc->rm", rows, p - mu) / h
        return (
            coef[:, 0] * u * u + coef[:, 1] * u * v + coef[:, 2] * v * v + coef[:, 3] * u + coef[:, 4] * v + coef[:, 5]
        )

    x[idx] += ((height(x[idx]) - height(x0[idx])) * h)[:, None] * normal[idx]
    out = out.copy()
    out[idx] = frame.from_unit(x[idx]).astype(np.float32)  # the inputs stay bit for bit
    return out


def upsample_graph(points: np.ndarray, rate: float, projector, cfg: UpsampleConfig) -> UpsampleResult:
    """The "graph" method (issue 9, `pipeline.method.objects.net`): one kNN graph, seeds on its edges
    and fan triangles, descriptors once per input point, f_n / f_d heads per seed.

    Outliers: seeds f_d expects to stay more than cfg.graph_max_error input spacings (h of the
    seed's nearest input) off
    the surface are dropped; if fewer than the new points needed remain, the most confident
    dropped ones are taken back, so the count is always exact. The input points are kept as
    candidates (cfg.with_input), then sample elimination (or FPS) thins to floor(r n) (with
    cfg.input_bias > 1, an input before a projection of about the same weight; off), and
    cfg.relax_steps tangent repulsion steps even the thinned points out (`relax`)."""
    from pipeline.method.objects.net import build_graph, graph_seeds

    points = _check(points, rate, cfg, cfg.tri_neighbours)
    n = len(points)
    target = target_count(n, rate)
    timer = StageTimer()
    with timer.stage("normalise+graph"):
        frame = UnitCube.fit(points)
        cloud = frame.to_unit(points).astype(np.float64)
        g = build_graph(cloud)
    with timer.stage("seeds"):
        need = target - (n if cfg.with_input else 0)
        rng = np.random.default_rng(cfg.seed)
        # without the inputs as candidates, seed for one more rate step: (r + 1 - 1) n >= r n
        seeds, anchors = graph_seeds(g, rate if cfg.with_input else rate + 1.0, max(cfg.graph_oversample, 1.0), rng)
    proj_times: dict[str, float] = {}
    projected, err, dirs = projector.project_with_directions(g, seeds, anchors, frame=frame, timings=proj_times)
    timer.merge(proj_times)
    with timer.stage("outliers"):
        finite = np.isfinite(projected).all(1) & np.isfinite(err)
        score = np.where(finite, err, np.inf)
        keep = score <= cfg.graph_max_error
        if keep.sum() < need:  # take back the most confident, never fewer than target
            keep = np.zeros(len(seeds), bool)
            keep[np.argsort(score, kind="stable")[:need]] = True
        if keep.sum() < need or not finite[keep].all():
            raise InputError(
                f"{int(finite.sum())} usable projections of {len(seeds)} seeds, {need} needed: "
                "the input is too degenerate for this rate"
            )
        kept = projected[keep]
    with timer.stage("thin"):
        world = frame.from_unit(kept)
        if cfg.with_input:
            world = np.vstack([points.astype(np.float64), world])
        if len(world) == target:
            out = world.astype(np.float32)
        else:
            # the input's area from the graph's own 10th-neighbour distances (estimate_area's k)
            k = min(10, g.nb.shape[1])
            kth = np.linalg.norm(g.points[g.nb[:, k - 1]] - g.points, axis=1)
            normals = plane_normals(g, kept, dirs[keep], cfg) if cfg.plane_tau > 0 else None
            area = float(point_areas(kth, k).sum()) * frame.scale**2
            out = thin(world, target, cfg, area, fast=True, normals=normals, n_inputs=n if cfg.with_input else 0)
    if cfg.relax_steps > 0 and len(world) > target:
        with timer.stage("relax"):
            out = relax(out, g, frame, area, cfg.relax_steps)
    return UpsampleResult(out, timer.seconds, seeds=len(seeds), voxel=0.0, tries=1)
