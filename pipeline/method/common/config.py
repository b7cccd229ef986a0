"""The one config object of the upsampler: every stage reads its parameters from here.

Lengths of the object path are in the unit-cube frame the cloud is normalised into (paper 2.1);
lengths of the scan path are in metres. Defaults are the paper's values unless noted.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from pipeline.errors import InputError

SEEDINGS = ("rangeimage", "grid", "voxel")  # ScanConfig.seeding's choices (pipeline.method.scan.upsample)
MAX_TRIES = 5  # tries of a seeding when too few of its seeds survive (more or finer seeds each time)


@dataclass
class TriangleTests:
    """Which zipper triangles of the input are surface (angles in degrees, lengths in metres)."""

    # Chosen on the 4 dev scans x 2 protocols with plain interpolation (no network), e.g.
    # min_graze_ground 0.5 -> 3 deg took new-point accuracy from 11.7 to 6.9 cm (beams) and
    # 5.1 to 2.0 cm (random) at the same F@0.1 (0.697 -> 0.707, 0.811 -> 0.829). gap_factor 4 -> 8
    # with the networks (f_d's error test drops the seeds it cannot place) on held-out dev scans:
    # random F@0.1 0.813 -> 0.831 (new points 1.5 -> 1.7 cm off), beams unchanged (0.657); 12
    # and looser grazing limits gained nothing more.
    gap_factor: float = 8.0  # extent <= gap_factor x the input's angular step (along / across rings)...
    gap_metres: float = 0.5  # ... or, in azimuth, <= gap_metres at the triangle's range
    min_graze: float = 6.0  # plane vs ray to each vertex, non-ground triangles
    min_graze_ground: float = 3.0  # the same for triangles whose normal is within 30 deg of up


def beam_count(rate: float) -> int:
    """Virtual beams per gap between rings, r - 1, for an integer rate r >= 2."""
    if not (rate >= 2 and float(rate).is_integer()):
        raise InputError(f"seeding grid: rate must be a whole number >= 2 (virtual beams per ring), got {rate!r}")
    return int(rate) - 1


@dataclass
class UpsampleConfig:
    # Object method: "graph" (issue 9, pipeline.method.objects.net: seeds on the input's kNN graph,
    # descriptors once per input point, small f_n / f_d heads per seed; models/sapcu_object.pt)
    # or "paper" (the reference: voxel-band seeds, per-seed networks over k raw neighbours;
    # models/sapcu_default.pt). Scans do not read it (ScanConfig.seeding).
    method: str = "graph"
    # graph: seeds per new point, and the outlier limit on f_d's expected error (units of the
    # local input spacing h, the RMS distance to 16 neighbours). Scans read neither (theirs:
    # ScanConfig.oversample, ScanConfig.max_error).
    graph_oversample: float = 1.5
    graph_max_error: float = 0.25
    # graph: sample elimination ignores candidate pairs with near-parallel normals whose offset
    # leaves both tangent planes by more than plane_tau of its length (the two sides of a thin
    # sheet, objects.kernels.drop_across; normals only where the inputs are locally flat,
    # objects.upsample.PLANAR); 0 = off, every pair within the radius counts (issue 27: 0.5 chosen on the
    # tune split; docs/object_experiments.md).
    plane_tau: float = 0.5
    # graph: a projected candidate's PCA normal also counts for that test where it agrees with
    # the seed's own learned projection direction f_n (|n . f_n| > plane_agree), not only where
    # the inputs are flat (objects.upsample.plane_normals); 0 = off, the flatness gate alone.
    # Issue 27: 0.98 gained 4x CD on both splits, lost 16x CD on report (docs/object_experiments.md).
    plane_agree: float = 0.0
    # graph: tangent repulsion steps on the thinned output (objects.upsample.relax): each
    # projected point is pushed from its nearer output neighbours within its tangent plane and
    # kept on a quadric fitted to its nearest inputs; the inputs stay. 0 = off (issue 27: 5 steps
    # of radius 1 spacing, then 3 of radius 1.4 (upsample.RELAX_RADIUS), chosen on the tune
    # split, confirmed on report; docs/object_experiments.md).
    relax_steps: int = 3
    # graph: the order of sample elimination: an input candidate's weight counts input_bias times
    # when the heaviest candidate is picked for removal (its neighbours' weights are not changed),
    # so with > 1, where an input and a projection are about as crowded, the input goes first.
    # 1 = off (Yuksel's order). Issue 27: 1.5 (a plateau from 1.2 to 4 on the tune split) keeps
    # ~1500 of the 2048 inputs at 4x instead of ~1850, thins thin parts less and gained 4x CD on
    # tune (-1.4 %, mostly m32), not on report (-0.1 %, P2F +7 %): off (docs/object_experiments.md).
    input_bias: float = 1.0
    # Seeds sampling (paper 2.1), unit-cube frame.
    voxel: float = 0.004  # l: finest voxel side (paper value)
    band: tuple[float, float] = (0.011, 0.015)  # [D_l, D_u]
    tri_neighbours: int = 10  # M: nearest inputs forming the triangles (p1, p2, pm)
    # Seeds per output point. The paper's fixed l makes 88k-148k seeds per shape whatever r is
    # (10-20x the 4x target); a coarser l chosen so seeds ~ seed_ratio * N keeps the cost in
    # step with N. 0 = always the paper's l.
    seed_ratio: float = 4.0
    # Each seed moves by a fixed pseudo-random offset of up to +-jitter/2 voxel per axis. Exact
    # centres (0, the paper) alias on axis-aligned planes (CAD faces, LiDAR ground): their
    # projections form a regular grid that FPS cannot thin evenly.
    jitter: float = 1.0
    # Surface projection (paper 2.2): neighbourhood size k read by f_n / f_d; 0 = the k stored
    # with the model (the shipped one was trained on k in [20, 40] and stores 32).
    k: int = 0
    # Outlier removal (paper 2.3).
    outlier_k: int = 30  # v
    outlier_lambda: float = 1.5  # lambda
    # Also drop projections farther than max_gap input spacings (sqrt of the area per input
    # point) from every input point; 0 = off (the paper has no such test).
    max_gap: float = 0.5
    # The input points join the projected ones as candidates for thinning: they are exact
    # surface samples (the paper keeps only projections).
    with_input: bool = True
    # Thinning to exactly N (paper 2.4): "poisson" (sample elimination, more uniform) or "fps".
    thinning: str = "poisson"
    # Execution.
    device: str = "auto"  # "auto" (CUDA when present), "cpu", "cuda", "cuda:1"
    batch_size: int = 32768  # seeds per network batch
    seed: int = 0  # RNG seed: same input + seed -> same output
    progress: bool = False  # tqdm bar over projection batches

    def replace(self, **changes) -> UpsampleConfig:
        return dataclasses.replace(self, **changes)


@dataclass
class ObjectConfig:
    """Object path (pipeline.method.objects.upsample): the rate and the stages' parameters."""

    rate: float = 4.0  # output = floor(rate * input points), any real rate >= 1
    upsample: UpsampleConfig = field(default_factory=UpsampleConfig)

    def replace(self, **changes) -> ObjectConfig:
        return dataclasses.replace(self, **changes)


@dataclass
class ScanConfig:
    """LiDAR scan path: region of interest in metres, seeding, and the stages' parameters."""

    rate: float = 8.0  # output = floor(rate * input points in range)
    # Seeding (issue 9): "rangeimage" (default) = seeds on the surface triangles of the scan's
    # own range image, projected by the encode-once networks of pipeline.method.scan.net
    # (pipeline/models/sapcu_scan.pt); "grid" = the same networks on the virtual beams of a
    # sensor with `rate` times the beams (pipeline.method.scan.grid; whole-number rates; for
    # range-image outputs such as 16 -> 64 beams); "voxel" = the paper's voxel-band seeds over
    # patches, projected by the per-seed networks (pipeline/models/sapcu_default.pt), the reference.
    seeding: str = "rangeimage"
    tests: TriangleTests = field(default_factory=TriangleTests)  # which triangles are surface
    # Outliers: drop seeds whose projection f_d expects to be more than max_error metres off the
    # surface (its second output, in units of the seed's spacing, times that spacing); oversample
    # seeds per new point make up for them. 0.1 m is the benchmark's tolerance (F@0.1). On held-out
    # dev scans (a model trained on full/000000 + fov/000003, scored on full/000001 + fov/002155):
    # beams F@0.1 0.666 / new points 4.6 cm off, random 0.814 / 1.8 cm, against interpolation on
    # the same seeds 0.665 / 7.0 cm and 0.807 / 2.7 cm; 0.12-0.15 m gain <= 0.002 F for 0.3-0.7 cm
    # worse new points, 0.05 m loses 0.03 F (beams) for 1 cm better.
    # oversample / confidence on the held-out dev scans (the shipped recipe at width 48, seeds by
    # sensor area), beams F@0.1 / new points off, random the same: 1.3 / 1.0: 0.6701 / 4.11 cm,
    # 0.8389 / 1.67 cm; 1.3 / 1.5: 0.6698 / 4.07, 0.8392 / 1.49; 1.6 / 1.0: 0.6687 / 3.92, 0.8385 /
    # 1.64; 1.6 / 1.5 (the default): 0.6666 / 3.76, 0.8380 / 1.42. 23 % more seeds projected.
    oversample: float = 1.6
    max_error: float = 0.1
    # Thinning prefers the seeds f_d is surest of: selection key + confidence x expected error /
    # max_error (0 = the same fraction of every triangle, whatever f_d expects). Held-out dev
    # scans, width-32 model: new points 4.5 -> 4.2 cm off (beams), 1.9 -> 1.5 cm (random), for
    # F@0.1 -0.003 and -0.001 (confidence 1 against 0). Cross-validated over the 4 dev scans with
    # the --mix 0.8 recipe, mean of seeds 0-4 (beams F@0.1 / new points off; random the same):
    # 1.5: 0.7280 / 3.00 cm, 0.8600 / 1.27 cm; 1.75: 0.7261 / 2.92, 0.8589 / 1.20; 2 (the default):
    # 0.7238 / 2.85, 0.8578 / 1.14; 2.5: 0.7196 / 2.76, 0.8552 / 1.04. 2 is the lowest with beams'
    # new points <= 3 cm by a margin, and still above interpolation on either half (>= 0.012 F
    # under beams, >= 0.0025 under random, every seed).
    confidence: float = 2.0
    min_range: float = 0.0  # metres; 0 = no limit
    max_range: float = 0.0  # metres; 0 = no limit
    fov_deg: tuple[float, float] | None = None  # azimuth window (deg, atan2(y, x)); None = 360
    # The voxel path's patches (view embedding, ring stretch, unit cubes).
    patch_points: int = 256  # points owned per patch
    patch_overlap: float = 1.3  # patch radius / ownership radius (context at borders)
    # Stage parameters for scans: the object ones, with more seeds per output point: after the
    # ownership, outlier and max_gap tests only ~30 % of a scan's seeds remain, and at
    # seed_ratio 4 a full scan needed a second, finer try (330k + 504k seeds projected instead
    # of one pass). max_gap 1.0 instead of 0.5 fills more of the
    # gaps between rings but costs accuracy (dev, 4 scans: beams F@0.1 0.550 vs 0.510, new-point
    # accuracy 9.3 vs 6.1 cm; random F@0.1 0.795 vs 0.804, 6.2 vs 3.4 cm). Scans always thin by
    # FPS, whose bucket variant scales to a million candidates, so `thinning` is not read here.
    # Entry points start from these defaults (ScanConfig().upsample.replace(...)).
    upsample: UpsampleConfig = field(default_factory=lambda: UpsampleConfig(seed_ratio=6.0))

    def replace(self, **changes) -> ScanConfig:
        return dataclasses.replace(self, **changes)
