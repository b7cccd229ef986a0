"""The scan's own structure (rings, range-image neighbours, surface triangles, seeds, exact
selection) and the encode-once scan networks: on simulated HDL-64E-like scans with known lasers."""

from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.errors import InputError
from pipeline.method.common.config import TriangleTests
from pipeline.method.common.networks import normal_frame
from pipeline.method.scan.net import ScanNet, ScanNetSpec, ScanProjector, load_scan_net
from pipeline.method.scan.rangeimage import (
    RangeImage,
    candidate_triangles,
    elevation_rings,
    estimate_rings,
    range_neighbours,
    ring_impurity,
    rings_look_valid,
    scan_rings,
)
from pipeline.method.scan.seeds import select, sensor_area, surface_triangles, triangle_seeds
from pipeline.synthetic.surfaces import Box, Plane, Union
from replay.simulate import Raycaster, Sensor

WALL = Box((0.5, 30.0, 6.0), (15.0, 0.0, 1.27))  # a wall 15 m ahead
CRATE = Box((1.0, 1.0, 1.0), (7.0, 0.0, -1.23))  # a box in front of it
SCENE = Union((Plane(-1.73, (-40, 40), (-40, 40)), WALL, CRATE))


def scan_with_lasers(rings=16, step=0.4):
    sensor = Sensor(elevations_deg=list(np.linspace(2.0, -24.9, rings)), azimuth_step_deg=step, fov_deg=(-60.0, 60.0))
    dirs = sensor.directions()
    t, _ = Raycaster(SCENE.mesh()).cast(np.zeros(3, np.float32), dirs)
    laser = np.repeat(np.arange(rings), len(dirs) // rings)
    ok = np.isfinite(t) & (t < 40)
    return (dirs[ok] * t[ok, None]).astype(np.float64), laser[ok]


@pytest.fixture(scope="module")
def scan():
    return scan_with_lasers()


def test_rings_are_the_lasers(scan):
    xyz, laser = scan
    ring = estimate_rings(xyz)
    # ring ids count the lasers that returned points, in firing order
    np.testing.assert_array_equal(ring, np.unique(laser, return_inverse=True)[1])
    assert rings_look_valid(ring, len(xyz))
    assert not rings_look_valid(estimate_rings(xyz[np.random.default_rng(0).permutation(len(xyz))]), len(xyz))


# --- rings when the firing order does not give them: elevation beams ----------------------------
ROOM = Union(
    (
        SCENE,
        Box((0.5, 30.0, 6.0), (-20.0, 0.0, 1.27)),
        Box((40.0, 0.5, 6.0), (0.0, 18.0, 1.27)),
        Box((40.0, 0.5, 6.0), (0.0, -12.0, 1.27)),
    )
)


@pytest.fixture(scope="module")
def hdl64():
    """A 360 deg scan of replay.simulate's HDL-64E (64 lasers, +2 .. -24.9 deg) in a walled yard,
    in firing order (N, 3) metres, each point's laser (N,), and the same points in a frame pitched
    by 1.5 deg (a scan levelled into the vehicle frame): there each laser's elevation swings
    +-1.5 deg with azimuth, more than the 0.33-0.52 deg between lasers, as the KITTI lasers scatter."""
    sensor = Sensor(azimuth_step_deg=0.5)
    dirs = sensor.directions()
    t, _ = Raycaster(ROOM.mesh()).cast(np.zeros(3, np.float32), dirs)
    laser = np.repeat(np.arange(len(sensor.elevations_deg)), len(dirs) // len(sensor.elevations_deg))
    ok = np.isfinite(t) & (t < 60)
    xyz = (dirs[ok] * t[ok, None]).astype(np.float64)
    p = np.radians(1.5)
    pitch = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    return xyz, laser[ok], xyz @ pitch.T


def test_scans_in_firing_order_keep_their_order_rings(scan, hdl64):
    """scan_rings is estimate_rings itself wherever the order gives the rings (bit-identical
    scan path), whether the elevations form beams (simulated lasers) or not (pitched scan)."""
    xyz, laser, pitched = hdl64
    for X in (scan[0], xyz, pitched):
        np.testing.assert_array_equal(scan_rings(X), estimate_rings(X))
    np.testing.assert_array_equal(elevation_rings(xyz), np.unique(laser, return_inverse=True)[1])
    assert elevation_rings(pitched) is None  # per-laser scatter > laser spacing: no beams


def test_an_elevation_cut_scan_gets_its_rows_as_rings(hdl64):
    """The range-image benchmark's 16-beam input (rows 0, 4, ..., 60 of the 64 x 1024 image) of
    a scan whose lasers cross rows: each row holds pieces of several lasers, which the firing
    order joins across rows. scan_rings gives one ring per row, top first, and the zipper
    between them passes the surface tests ~7x as often as between the order's fragments."""
    from pipeline.bench.rings16 import pixels, sparse_rows

    X = hdl64[2][sparse_rows(hdl64[2])]
    row = pixels(X)[0]
    rows = np.unique(-row, return_inverse=True)[1]  # 0 = top row present
    assert rows.max() + 1 == 16
    order = estimate_rings(X)
    assert ring_impurity(order, rows) > 0.2  # fragments straddle rows
    np.testing.assert_array_equal(scan_rings(X), rows)
    assert rings_look_valid(scan_rings(X), len(X))
    kept = [len(surface_triangles(RangeImage.from_points(X, r), TriangleTests())) for r in (order, None)]
    assert kept[1] > 5 * kept[0]
    # RangeImage.from_points uses scan_rings by default
    np.testing.assert_array_equal(RangeImage.from_points(X).ring, rows)


def test_a_shuffled_scan_is_read_by_its_beams(hdl64):
    """An unordered cloud of a spinning sensor whose elevations cluster into beams gets the
    lasers as rings (the same triangles as the ordered scan); one without beams (the pitched
    scan, random points) still has no ring structure and the scan path refuses it."""
    from pipeline.method.common.config import ScanConfig
    from pipeline.method.scan.baselines import RangeInterpolation
    from pipeline.method.scan.upsample import upsample_scan

    xyz, laser, pitched = hdl64
    perm = np.random.default_rng(0).permutation(len(xyz))
    ring = scan_rings(xyz[perm])
    assert not rings_look_valid(estimate_rings(xyz[perm]), len(xyz))
    assert rings_look_valid(ring, len(xyz))
    np.testing.assert_array_equal(ring, np.unique(laser, return_inverse=True)[1][perm])
    shuffled_tris = np.unique(np.sort(perm[candidate_triangles(xyz[perm], ring)], 1), axis=0)
    ordered_tris = np.unique(np.sort(candidate_triangles(xyz, estimate_rings(xyz)), 1), axis=0)
    np.testing.assert_array_equal(shuffled_tris, ordered_tris)
    cloud = np.hstack([xyz[perm], np.zeros((len(xyz), 1))]).astype(np.float32)
    out = upsample_scan(cloud, ScanConfig(rate=2.0), RangeInterpolation())
    assert len(out.points) == 2 * len(xyz)
    noise = np.random.default_rng(1).uniform(-20, 20, (5000, 3))
    for bad in (pitched[perm], noise):
        assert not rings_look_valid(scan_rings(bad), len(bad))
        with pytest.raises(InputError, match="rings found"):
            upsample_scan(
                np.hstack([bad, np.zeros((len(bad), 1))]).astype(np.float32), ScanConfig(rate=2.0), RangeInterpolation()
            )


KITTI = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti"


@pytest.mark.skipif(not (KITTI / "full" / "000000.bin").exists(), reason="no ../shared KITTI dev scans")
def test_kitti_dev_scans_keep_their_order_rings():
    """The 4 dev scans and their beams / random inputs (`sapcu bench lidar`) keep the order-based
    rings exactly, so their scan-path outputs do not change; the 16-row range-image input (its
    fragmented order gives 43-58 rings) gets one ring per non-empty row."""
    from pipeline.bench import rings16
    from pipeline.bench.lidar import load_scan, sparse_rows

    for f in sorted(KITTI.glob("*/*.bin")):
        scan = load_scan(f)[:, :3].astype(np.float64)
        inputs = [scan] + [scan[sparse_rows(scan, p)] for p in ("beams", "random")]
        for X in inputs:
            np.testing.assert_array_equal(scan_rings(X), estimate_rings(X))
        if f.parent.name == "full":
            X = scan[rings16.sparse_rows(scan)]
            rows = np.unique(-rings16.pixels(X)[0], return_inverse=True)[1]
            np.testing.assert_array_equal(scan_rings(X), rows)


def test_elevation_beams_ignore_stray_points(scan):
    """A few returns between beams (elevation outliers) neither split nor merge the beams: each
    joins the beam whose band holds it."""
    xyz, laser = scan
    el = np.radians(np.linspace(2.0, -24.9, 16))
    between = 0.5 * (el[3] + el[4]) + np.radians([-0.1, 0.0, 0.1])  # three strays between lasers 3 and 4
    stray = 10.0 * np.stack([np.cos(between), np.zeros(3), np.sin(between)], 1)
    beam = elevation_rings(np.vstack([xyz, stray]))
    np.testing.assert_array_equal(beam[: len(xyz)], np.unique(laser, return_inverse=True)[1])
    assert set(beam[len(xyz) :]) <= {3, 4}


def test_range_neighbours_follow_the_rings(scan):
    xyz, _ = scan
    img = RangeImage.from_points(xyz)
    nb = range_neighbours(img)
    assert nb.shape == (len(xyz), 8)
    dr = img.ring[nb] - img.ring[:, None]
    assert (dr[:, :4] == 0).all()  # along its own ring
    inner = (img.ring > 0) & (img.ring < img.ring.max())
    assert (dr[inner, 4:6] == -1).all() and (dr[inner, 6:] == 1).all()
    # along-ring neighbours are the azimuth-adjacent points (0.4 deg here), not far ones
    daz = np.abs((img.azimuth[nb[:, 1]] - img.azimuth + np.pi) % (2 * np.pi) - np.pi)
    assert np.median(np.degrees(daz)) == pytest.approx(0.4, abs=0.05)


def test_no_triangle_spans_the_occlusion_edge(scan):
    """The crate hides part of the wall: a triangle joining crate and wall would put seeds in
    the free space between them."""
    xyz, _ = scan
    img = RangeImage.from_points(xyz)
    T = surface_triangles(img, TriangleTests())
    on_crate = CRATE.distance(xyz) < 1e-3
    on_wall = WALL.distance(xyz) < 1e-3
    assert on_crate.sum() > 20 and on_wall.sum() > 100
    mixed = on_crate[T].any(1) & on_wall[T].any(1)
    assert not mixed.any()
    # ... while the surfaces themselves are covered: most candidate wall triangles stay
    C = candidate_triangles(img.xyz, img.ring)
    assert on_wall[T].all(1).sum() > 0.8 * on_wall[C].all(1).sum()


def test_seeds_follow_sensor_area_and_select_is_exact(scan):
    xyz, _ = scan
    img = RangeImage.from_points(xyz)
    T = surface_triangles(img, TriangleTests())
    seeds = triangle_seeds(img, T, 40 * len(xyz), seed=1)
    assert abs(len(seeds.xyz) - 40 * len(xyz)) < 0.02 * 40 * len(xyz)
    assert (seeds.bary >= -1e-6).all() and np.allclose(seeds.bary.sum(1), 1, atol=1e-5)
    # per triangle, counts follow the sensor area (within stochastic rounding)
    per = np.bincount(seeds.tri, minlength=len(T))
    expect = sensor_area(img, T) * len(seeds.xyz) / sensor_area(img, T).sum()
    assert np.abs(per - expect).max() < 1.0 + 1e-6
    for n in (0, 1, 777, len(seeds.xyz) // 2, len(seeds.xyz)):
        pick = select(seeds.key, n)
        assert len(pick) == n and len(np.unique(pick)) == n
    # half the keys -> about half of every well-populated triangle
    half = np.bincount(seeds.tri[select(seeds.key, len(seeds.xyz) // 2)], minlength=len(T))
    big = per >= 20
    assert big.sum() > 100
    assert np.abs(half[big] / per[big] - 0.5).max() < 0.2


def test_seeds_follow_the_sensor_not_the_angle():
    """A sensor with two blocks of rings, 0.4 and 1.2 deg apart (HDL-64E's blocks differ by 1.5x),
    on one wall: every ring gap gets the same seeds per azimuth, as the sensor fires the same
    samples into each; an angular area would give the wide block's gaps three times as many."""
    wall = Box((0.5, 40.0, 20.0), (15.0, 0.0, 0.0))
    el = np.r_[np.arange(10.0, 6.9, -0.4), np.arange(5.8, -6.0, -1.2)]
    sensor = Sensor(elevations_deg=list(el), azimuth_step_deg=0.2, fov_deg=(-40.0, 40.0))
    dirs = sensor.directions()
    t, _ = Raycaster(wall.mesh()).cast(np.zeros(3, np.float32), dirs)
    ok = np.isfinite(t)
    img = RangeImage.from_points((dirs[ok] * t[ok, None]).astype(np.float64))
    assert int(img.ring.max()) + 1 == len(el)
    T = surface_triangles(img, TriangleTests())
    seeds = triangle_seeds(img, T, 20 * ok.sum(), seed=0)
    gap = img.ring[T].min(1)[seeds.tri]  # the ring gap (upper ring) of each seed
    narrow, wide = np.bincount(gap[gap < 7], minlength=7), np.bincount(gap[gap >= 9] - 9)
    assert narrow.min() > 0.9 * narrow.mean() and wide.min() > 0.9 * wide.mean()
    assert abs(wide.mean() / narrow.mean() - 1.0) < 0.1


def test_normal_frame_is_a_rotation_to_x():
    n = torch.nn.functional.normalize(torch.randn(1000, 3), dim=1)
    n[0] = torch.tensor([0.0, 0.0, -1.0])
    n[1] = torch.tensor([0.0, 0.0, 1.0])
    R = torch.stack(normal_frame(n), 1)  # rows
    eye = torch.eye(3).expand(len(n), 3, 3)
    torch.testing.assert_close(R @ R.transpose(1, 2), eye, atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(len(n)), atol=1e-5, rtol=0)
    torch.testing.assert_close(
        (R @ n[:, :, None])[:, :, 0], torch.tensor([1.0, 0, 0]).expand(len(n), 3), atol=1e-5, rtol=0
    )


@pytest.mark.parametrize("width", [32, 64])
def test_scan_projector_round_trips_and_projects(scan, tmp_path, width):
    xyz, _ = scan
    img = RangeImage.from_points(xyz)
    T = surface_triangles(img, TriangleTests())
    seeds = triangle_seeds(img, T, 3 * len(xyz))
    torch.manual_seed(0)
    proj = ScanProjector(ScanNet(ScanNetSpec(point_widths=[width] * 2, head=[width] * 2)), device="cpu")
    out, err = proj.project(img, proj.encode(img), seeds.corners, seeds.xyz, seeds.bary, batch_size=1000)
    assert out.shape == seeds.xyz.shape and err.shape == (len(seeds.xyz),) and np.isfinite(out).all()
    proj.save(tmp_path / "m.pt")
    again = load_scan_net(tmp_path / "m.pt", device="cpu", backend="torch")
    out2, err2 = again.project(img, again.encode(img), seeds.corners, seeds.xyz, seeds.bary)
    # the file round-trips, and torch (batched) and the fused numba kernels agree
    assert proj.backend == "numba" and again.backend == "torch"
    np.testing.assert_allclose(out2, out, atol=1e-4)
    np.testing.assert_allclose(err2, err, atol=1e-4)


def test_a_continued_draw_equals_one_larger_draw(scan):
    """The retry loop's continuation: seeds of count a, then `after` up to b, are the seeds of
    one draw of count b (same positions, same keys), so only the extra ones are projected."""
    xyz, _ = scan
    img = RangeImage.from_points(xyz)
    T = surface_triangles(img, TriangleTests())
    one = triangle_seeds(img, T, 5 * len(xyz), unit=len(xyz), seed=3)
    part = triangle_seeds(img, T, 2 * len(xyz), unit=len(xyz), seed=3)
    both = part.concat(triangle_seeds(img, T, 5 * len(xyz), unit=len(xyz), seed=3, after=part.per))
    o1, o2 = np.lexsort((one.key, one.tri)), np.lexsort((both.key, both.tri))
    np.testing.assert_array_equal(one.tri[o1], both.tri[o2])
    np.testing.assert_allclose(one.xyz[o1], both.xyz[o2])
    np.testing.assert_allclose(one.key[o1], both.key[o2])


def test_bad_scan_model_files(tmp_path):
    with pytest.raises(InputError, match="no scan model"):
        load_scan_net(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    with pytest.raises(InputError, match="not a sapcu scan model"):
        load_scan_net(tmp_path / "junk.pt")


def test_shipped_scan_model_loads_and_projects_onto_the_scene(scan, mesh_distance):
    """The shipped model, on seeds of a scan it never saw: its points lie on the scene's mesh
    (mean 6 mm, 99th percentile 0.12 m measured; a random net of the same shape: 28 mm, 0.25 m),
    with the seeds' worst percent pulled in (0.20 m before)."""
    proj = load_scan_net(device="cpu")
    assert proj.meta.get("trained_by") == "sapcu train-scan"
    xyz, _ = scan
    img = RangeImage.from_points(xyz)
    seeds = triangle_seeds(img, surface_triangles(img, TriangleTests()), 3 * len(xyz))
    out, err = proj.project(img, proj.encode(img), seeds.corners, seeds.xyz, seeds.bary)
    before, _ = mesh_distance(SCENE.mesh(), seeds.xyz)
    after, _ = mesh_distance(SCENE.mesh(), out)
    assert after.mean() < 0.01 and np.percentile(after, 99) < 0.75 * np.percentile(before, 99)
    assert np.isfinite(err).all()


def test_one_blas_thread_holds_numbas_blas_to_one_thread():
    """Inside the kernels' context the BLAS numba's np.dot calls (scipy's own OpenBLAS, via
    scipy.linalg.cython_blas) runs on one thread, even when torch and other libraries were loaded
    after the context's controller was made; after it, the count is back; it can be re-entered."""
    import torch  # noqa: F401  (its BLAS loaded too, whatever the order of the tests)
    from threadpoolctl import threadpool_info

    from pipeline.method.scan.kernels import one_blas_thread

    def scipy_blas():
        return {i["filepath"]: i["num_threads"] for i in threadpool_info() if "scipy.libs" in i["filepath"]}

    with one_blas_thread():
        inside = scipy_blas()
    assert inside and set(inside.values()) == {1}, inside
    before = scipy_blas()
    with one_blas_thread():
        assert set(scipy_blas().values()) == {1}
    assert scipy_blas() == before


def test_threads_for_runs_small_stages_on_one_thread():
    """Below PARALLEL_MIN_ITEMS a stage's kernels run on one numba thread, from it on all of
    them; the count is back after either, also when the stage raises."""
    import numba

    from pipeline.method.scan.kernels import PARALLEL_MIN_ITEMS, threads_for

    before = numba.get_num_threads()
    with threads_for(PARALLEL_MIN_ITEMS - 1):
        assert numba.get_num_threads() == 1
    assert numba.get_num_threads() == before
    with threads_for(PARALLEL_MIN_ITEMS):
        assert numba.get_num_threads() == before
    with pytest.raises(InputError), threads_for(10):
        raise InputError("a stage's bad input")
    assert numba.get_num_threads() == before
