"""The scan pipeline on synthetic scans of analytic surfaces, projected by the oracle, for both
seedings (range image, the default, and the paper's voxels): patches cover every point, output
lands on the surfaces with the exact count, no duplicates, gaps between rings filled,
reflectance kept in range."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.errors import InputError
from pipeline.method.common.config import ScanConfig
from pipeline.method.common.projector import OracleProjector
from pipeline.method.scan.merge import DEDUP_EPS
from pipeline.method.scan.net import OracleScanProjector
from pipeline.method.scan.patches import split_patches
from pipeline.method.scan.upsample import upsample_scan
from pipeline.synthetic.surfaces import Box, Cylinder, Plane, Union
from replay.simulate import Raycaster, Sensor

SCENE = Union(
    (
        Plane(-1.73, (-40, 40), (-40, 40)),  # ground
        Box((1.0, 2.0, 0.8), (8.0, 3.0, -0.93)),  # a car-sized box
        Cylinder(0.3, -5.0, 4.0, (-1.73, 3.0)),  # a pole
        Box((0.5, 10.0, 3.0), (-15.0, 0.0, 1.27)),  # a wall
    )
)


def synthetic_scan(rings: int = 12, step_deg: float = 0.5) -> np.ndarray:
    """(N, 4) float32 scan of SCENE: sparse rings like a 1-in-8 beam subset, reflectance by height."""
    sensor = Sensor(elevations_deg=list(np.linspace(2.0, -24.9, rings)), azimuth_step_deg=step_deg)
    dirs = sensor.directions()
    t, _ = Raycaster(SCENE.mesh()).cast(np.zeros(3, np.float32), dirs)
    ok = np.isfinite(t) & (t < 30)
    pts = SCENE.closest_point(dirs[ok] * t[ok, None])  # exactly on the analytic surfaces
    refl = np.clip(0.1 + 0.2 * (pts[:, 2] + 1.73), 0, 1)
    return np.hstack([pts, refl[:, None]]).astype(np.float32)


@pytest.fixture(scope="module")
def scan():
    return synthetic_scan()


def oracle(seeding: str):
    return OracleScanProjector(SCENE) if seeding == "rangeimage" else OracleProjector(SCENE)


@pytest.fixture(scope="module", params=["rangeimage", pytest.param("voxel", marks=pytest.mark.slow)])  # voxel: ~40 s
def seeding(request):
    return request.param


@pytest.fixture(scope="module")
def result(scan, seeding):
    return upsample_scan(scan, ScanConfig(rate=8, seeding=seeding), oracle(seeding))


def test_patches_cover_every_point(scan):
    p = split_patches(scan[:, :3], patch_points=256)
    assert set(np.unique(p.index)) == set(range(len(scan)))
    # each point is a member of the patch that owns it
    members = set(zip(p.index.tolist(), p.patch.tolist()))
    assert all((i, o) in members for i, o in enumerate(p.owner.tolist()))
    # the frames round-trip: metres -> stack -> metres
    back = p.from_stack(p.to_stack(scan[p.index], p.patch))
    np.testing.assert_allclose(back, scan[p.index, :3], atol=1e-3)


def test_output_on_surfaces_exact_count(scan, result):
    assert result.points.shape == (8 * len(scan), 4) and result.points.dtype == np.float32
    dist = SCENE.distance(result.points[:, :3])
    assert dist.mean() < 1e-3 and np.percentile(dist, 99) < 1e-2
    np.testing.assert_array_equal(result.points[: len(scan)], scan)  # the input is kept


def test_no_duplicates(result, seeding):
    d = cKDTree(result.points[:, :3]).query(result.points[:, :3], 2)[0][:, 1]
    if seeding == "voxel":  # overlapping patches: de-duplicated at DEDUP_EPS
        assert d.min() >= DEDUP_EPS * 0.999
    else:  # triangles partition the surface: no copies, few chance near-pairs
        assert d.min() > 1e-6 and np.mean(d < DEDUP_EPS) < 1e-3


def _off_ring_share(scan, new):
    """Share of new ground points more than a quarter ring gap (in elevation) off every ring."""
    ground = new[np.abs(new[:, 2] + 1.73) < 1e-3]
    el_new = np.degrees(np.arctan2(ground[:, 2], np.linalg.norm(ground[:, :2], axis=1)))
    rings = np.unique(np.round(np.degrees(np.arctan2(scan[:, 2], np.linalg.norm(scan[:, :2], axis=1))), 3))
    off_ring = np.abs(el_new[:, None] - rings[None]).min(1)
    return len(ground) / len(new), np.mean(off_ring > 0.25 * np.median(np.diff(rings)))


def test_gaps_between_rings_are_filled(scan, result):
    """New ground points must lie between the rings, not only on them: unlike the midpoint
    baseline, which only thickens the rings (its neighbours are all on the same ring)."""
    from pipeline.method.scan.baselines import LIDAR_BASELINES

    ground_share, off_ring = _off_ring_share(scan, result.points[len(scan) :, :3])
    mid = LIDAR_BASELINES["midpoint"](scan[:, :3].astype(np.float64))
    _, mid_off_ring = _off_ring_share(scan, mid[len(scan) :])
    assert ground_share > 0.3
    assert off_ring > 0.2 and off_ring > 5 * mid_off_ring


def test_reflectance_in_range(scan, result):
    r = result.points[len(scan) :, 3]
    assert r.min() >= scan[:, 3].min() - 1e-6 and r.max() <= scan[:, 3].max() + 1e-6
    # interpolated from neighbours: new points near the wall get the wall's reflectance
    tree = cKDTree(scan[:, :3])
    _, nearest = tree.query(result.points[len(scan) :, :3])
    assert np.corrcoef(r, scan[nearest, 3])[0, 1] > 0.9


@pytest.mark.parametrize("rate", [1.0, 2.5])
def test_exact_count_for_other_rates(scan, rate, seeding):
    res = upsample_scan(scan, ScanConfig(rate=rate, seeding=seeding), oracle(seeding))
    assert len(res.points) == int(np.floor(rate * len(scan)))


def test_region_of_interest(scan, seeding):
    cfg = ScanConfig(rate=2, min_range=3.0, max_range=20.0, fov_deg=(-45.0, 45.0), seeding=seeding)
    res = upsample_scan(scan, cfg, oracle(seeding))
    # the count, by hand: the input points within 3-20 m and +-45 deg of azimuth, times 2
    rng_in = np.linalg.norm(scan[:, :3].astype(np.float64), axis=1)
    az_in = np.degrees(np.arctan2(scan[:, 1], scan[:, 0]))
    n_in = int(((rng_in >= 3.0) & (rng_in <= 20.0) & (np.abs(az_in) <= 45.0)).sum())
    assert 0 < n_in < len(scan) // 2 and len(res.points) == 2 * n_in
    # every output point, new ones included, inside the region: the range image's seeds lie
    # between kept pixels (exactly inside), the voxel seeds in a band around the kept points
    # (at most 0.2 m beyond an azimuth border, measured 0.11 m)
    rng = np.linalg.norm(res.points[:, :3].astype(np.float64), axis=1)
    az = np.degrees(np.arctan2(res.points[:, 1], res.points[:, 0]).astype(np.float64))
    beyond_m = rng * np.sin(np.radians(np.maximum(np.abs(az) - 45.0, 0.0)))
    assert rng.min() >= 3.0 and rng.max() <= 20.0
    assert beyond_m.max() <= (1e-6 if seeding == "rangeimage" else 0.2)
    kept = res.points[:n_in, :3].astype(np.float64)  # the kept input itself: exactly inside
    assert np.linalg.norm(kept, axis=1).min() >= 3.0 and np.linalg.norm(kept, axis=1).max() <= 20.0
    assert np.abs(np.degrees(np.arctan2(kept[:, 1], kept[:, 0]))).max() <= 45.0


@pytest.mark.parametrize(
    "bad", [np.zeros((0, 4), np.float32), np.full((100, 4), np.nan, np.float32), np.ones((100, 2), np.float32)]
)
def test_bad_scans_are_rejected(bad, seeding):
    with pytest.raises(InputError):
        upsample_scan(bad, ScanConfig(seeding=seeding), oracle(seeding))


def test_unordered_cloud_is_rejected_by_the_range_image_path(scan):
    """A shuffled scan whose lasers scatter in elevation (as KITTI's do: tilted 1.5 deg here) has
    neither firing order nor beams: one clear error that names the way out, not a bad output."""
    c, s = np.cos(np.radians(1.5)), np.sin(np.radians(1.5))
    tilted = scan.copy()
    tilted[:, :3] = scan[:, :3] @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], np.float32).T
    shuffled = tilted[np.random.default_rng(0).permutation(len(scan))]
    with pytest.raises(InputError, match="firing order"):
        upsample_scan(shuffled, ScanConfig(), OracleScanProjector(SCENE))


def test_shuffled_scan_with_clean_beams_gets_its_rings_from_elevation(scan):
    """Without firing order, beams that stand apart in elevation still give the rings."""
    shuffled = scan[np.random.default_rng(0).permutation(len(scan))]
    res = upsample_scan(shuffled, ScanConfig(rate=4), OracleScanProjector(SCENE))
    assert len(res.points) == 4 * len(scan)
    assert np.abs(SCENE.distance(res.points[len(scan) :, :3].astype(np.float64))).max() < 1e-3


class UnsureBeyond(OracleScanProjector):
    """The oracle's exact projections, but claiming an expected error of 1 m for every seed
    farther than `radius` metres from the sensor (and 0 elsewhere)."""

    def __init__(self, surface, radius: float):
        super().__init__(surface)
        self.radius = radius

    def project(self, img, feats, tri, seed_xyz, bary, batch_size=0):
        points, _ = super().project(img, feats, tri, seed_xyz, bary)
        far = np.linalg.norm(np.asarray(seed_xyz, np.float64), axis=1) > self.radius
        return points, np.where(far, 1.0, 0.0).astype(np.float32)


def test_outlier_test_drops_seeds_expected_further_than_max_error_metres(scan):
    n = len(scan)
    res = upsample_scan(scan, ScanConfig(rate=4, max_error=0.5), UnsureBeyond(SCENE, radius=12.0))
    new = res.points[n:, :3]
    assert len(res.points) == 4 * n  # the retry loop made up the count
    assert np.linalg.norm(new, axis=1).max() < 12.5  # seeds dropped: none beyond 12 m
    # a looser test keeps them: the 1 m claims pass a 2 m limit
    loose = upsample_scan(scan, ScanConfig(rate=4, max_error=2.0), UnsureBeyond(SCENE, radius=12.0))
    assert np.linalg.norm(loose.points[n:, :3], axis=1).max() > 15.0


def test_thinning_prefers_the_seeds_f_d_is_surer_of(scan):
    """With every seed inside max_error, confidence > 0 takes fewer of the seeds f_d is unsure of
    (here: beyond 12 m) than an even share of every triangle does; the count stays exact."""
    n = len(scan)
    far = {}
    for confidence in (0.0, 2.0):
        cfg = ScanConfig(rate=4, max_error=2.0, confidence=confidence)
        res = upsample_scan(scan, cfg, UnsureBeyond(SCENE, radius=12.0))
        assert len(res.points) == 4 * n
        far[confidence] = float(np.mean(np.linalg.norm(res.points[n:, :3], axis=1) > 12.0))
    assert far[0.0] > 0.05  # the scene has surface beyond 12 m
    assert far[2.0] < 0.5 * far[0.0]
