"""The scene-context range model (pipeline.method.scan.context) and its training
(pipeline.training.context_train): the image it reads, where a ray falls in it, the sub-row
grid it answers from, and the scan path with it (exact counts, points on their seeds' rays)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.errors import InputError
from pipeline.method.common.config import ScanConfig
from pipeline.method.scan.context import (
    LOG_R0,
    ContextImage,
    ContextNet,
    ContextProjector,
    ContextSpec,
    _occupied_arc,
    context_image,
    image_width,
)
from pipeline.method.scan.rangeimage import RangeImage
from pipeline.method.scan.upsample import load_scan_projector, upsample_scan
from pipeline.synthetic.surfaces import Box, Plane, Union
from replay.simulate import Raycaster, Sensor

SCENE = Union(
    (
        Plane(-1.73, (-40, 40), (-40, 40)),  # ground
        Box((0.5, 10.0, 3.0), (-15.0, 0.0, 1.27)),  # a wall
        Box((1.0, 2.0, 0.8), (8.0, 3.0, -0.93)),  # a car-sized box
    )
)
BEAMS = np.linspace(2.0, -24.0, 14)  # deg, top first


def scan_of(elevations_deg, step_deg: float = 0.4, fov: tuple[float, float] | None = None) -> np.ndarray:
    """(N, 4) float32 scan of SCENE by a sensor with these beams (in firing order), reflectance 0.5;
    fov (deg): keep only that azimuth window, as a camera-FOV crop."""
    dirs = Sensor(elevations_deg=list(elevations_deg), azimuth_step_deg=step_deg).directions()
    t, _ = Raycaster(SCENE.mesh()).cast(np.zeros(3, np.float32), dirs)
    ok = np.isfinite(t) & (t < 30)
    pts = dirs[ok] * t[ok, None]
    if fov is not None:
        az = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))
        pts = pts[(az >= fov[0]) & (az <= fov[1])]
    return np.hstack([pts, np.full((len(pts), 1), 0.5)]).astype(np.float32)


def elevation_deg(xyz):
    return np.degrees(np.arctan2(xyz[:, 2], np.linalg.norm(xyz[:, :2], axis=1)))


@pytest.fixture(scope="module")
def scan():
    return scan_of(BEAMS)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """A small untrained context model on disk (the mechanics do not need a trained one)."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ctx") / "ctx.pt"
    ContextProjector(ContextNet(ContextSpec(channels=8, dilations=[[1, 1], [1, 2]], head=8)), device="cpu").save(path)
    return path


def test_image_rows_are_rings_by_elevation_and_pixels_hold_the_nearest_return(scan):
    img = RangeImage.from_points(scan[:, :3])
    cim = context_image(img)
    assert cim.logr.shape[0] == len(BEAMS)
    assert np.all(np.diff(cim.row_el) < 0)  # top row first
    np.testing.assert_allclose(np.degrees(cim.row_el), BEAMS, atol=1e-3)
    assert cim.wrap  # a 360-degree scan
    # the input's step 0.4 deg gives ~900 columns (a multiple of 8): one return per pixel of a ring
    assert abs(cim.logr.shape[1] - 900) <= 8 and cim.logr.shape[1] % 8 == 0
    row, col, base, has = cim.places(img.xyz)
    np.testing.assert_allclose(row, cim.row_of_ring[img.ring], atol=1e-3)
    # the chord at a return's own ray is its own range (lerped with the next column's, a step of
    # the ring away: off only at the edges of objects)
    assert has.all()
    rel = np.abs(np.exp(base + LOG_R0) / img.range - 1)
    assert np.quantile(rel, 0.99) < 2e-3 and rel.max() > 0.05
    r, c = cim.row_of_ring[img.ring], np.floor(col + 0.5).astype(int) % cim.logr.shape[1]
    assert cim.valid[r, c].all()
    # every pixel holds the nearest of the returns that fall in it
    nearest = np.full(cim.logr.shape, np.inf)
    np.minimum.at(nearest, (r, c), img.range)
    got = np.exp(cim.logr[r, c] + LOG_R0)
    np.testing.assert_allclose(got, nearest[r, c], rtol=1e-5)


def test_a_crop_across_azimuth_zero_is_one_arc_holding_every_point():
    crop = scan_of(BEAMS, fov=(-40.0, 40.0))  # the camera's window: across azimuth 0 / 360
    img = RangeImage.from_points(crop[:, :3])
    cim = context_image(img, margin=8)
    assert not cim.wrap
    assert 8 * 2 + 190 <= cim.logr.shape[1] <= 8 * 2 + 205  # 80 deg at 0.4 deg, and the margins
    _, col, _, _ = cim.places(img.xyz)
    assert col.min() >= 8 - 1 and col.max() <= cim.logr.shape[1] - 8
    assert int(cim.valid.sum()) == len(np.unique(np.c_[cim.row_of_ring[img.ring], np.floor(col + 0.5)], axis=0))


def test_occupied_arc_whole_circle_and_a_wrapping_gap():
    occ = np.ones(64, bool)
    occ[10:12] = False  # a gap under 1/8 of the circle: the whole circle
    assert _occupied_arc(occ, 2) == (0, 64, True)
    occ = np.zeros(64, bool)
    occ[:5] = occ[60:] = True  # occupied across 0: the arc starts at 60 (less the margin)
    assert _occupied_arc(occ, 1) == (59, 11, False)


def test_lookup_interpolates_the_sub_row_grid_and_wraps_in_azimuth():
    G, C, K = 8, 4, 2
    grid = torch.arange(G * C * 3, dtype=torch.float32).reshape(G, C, 3)
    # sub-row g is at row -1 + (g + 0.5) / K; column j at j
    row = torch.tensor([-1 + 2.5 / K, -1 + 3.0 / K, -1 + 2.5 / K])
    col = torch.tensor([1.0, 1.0, -0.5])
    v = ContextNet.lookup(grid, row, col, True, K)
    np.testing.assert_allclose(v[0], grid[2, 1])
    np.testing.assert_allclose(v[1], (grid[2, 1] + grid[3, 1]) / 2)
    np.testing.assert_allclose(v[2], (grid[2, 3] + grid[2, 0]) / 2)  # between the last column and the first


def test_rows_follow_each_ring_s_own_elevation_where_the_rings_wander(scan):
    """A scan tilted by 1.5 deg: each ring wanders +-1.5 deg in elevation along azimuth (KITTI's
    by up to 0.7 deg, more than its ring gap); a return still falls on its own ring's row."""
    t = np.radians(1.5)
    tilted = scan.copy()
    tilted[:, 1] = np.cos(t) * scan[:, 1] - np.sin(t) * scan[:, 2]
    tilted[:, 2] = np.sin(t) * scan[:, 1] + np.cos(t) * scan[:, 2]
    img = RangeImage.from_points(tilted[:, :3])
    cim = context_image(img)
    row, _, _, _ = cim.places(img.xyz)
    own = cim.row_of_ring[img.ring]
    # all but the few returns the firing order gives the next ring where a ring starts
    assert np.mean(np.abs(row - own) < 1e-2) > 0.97
    median_rows = np.interp(-np.arcsin(img.xyz[:, 2] / img.range), -cim.row_el, np.arange(len(cim.row_el)))
    assert np.mean(np.abs(median_rows - own) < 0.1) < 0.5  # what one elevation per ring gives


def test_the_chord_between_two_rings_lies_on_a_flat_ground_and_one_ring_stands_in_for_a_hole():
    h, el = 1.73, np.array([-0.10, -0.20])  # two rings on the ground plane z = -h
    r = h / np.sin(-el)
    logr = np.log(np.repeat(r[:, None], 2, 1)) - LOG_R0
    valid = np.array([[True, True], [True, False]])  # ring 1 has no return in column 1
    cim = ContextImage(
        *(logr.astype(np.float32), valid, np.repeat(el[:, None], 2, 1).astype(np.float32)),
        *(logr.astype(np.float32), valid),  # the chord's: no hole filled
        *(el, 2, 0, False, np.arange(2)),
    )
    e = -0.15
    ray = lambda az: np.array([[np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)]])  # noqa: E731
    row, col, base, has = cim.places(ray(0.5 * np.pi))  # column 0's centre (2 columns over 360 deg)
    assert has[0] and 0 < row[0] < 1 and abs(col[0]) < 1e-5
    np.testing.assert_allclose(np.exp(base[0] + LOG_R0), h / np.sin(-e), rtol=1e-4)  # on the ground
    linear = r[0] + (r[1] - r[0]) * row[0]
    assert abs(linear - h / np.sin(-e)) > 0.2  # what interpolating the range would give
    _, _, base, _ = cim.places(ray(1.5 * np.pi))  # column 1: ring 1 empty, ring 0's range
    np.testing.assert_allclose(np.exp(base[0] + LOG_R0), r[0], rtol=1e-4)


@pytest.mark.parametrize("seeding, rate", [("rangeimage", 8.0), ("rangeimage", 2.5), ("grid", 4.0)])
def test_scan_path_with_a_context_model_exact_count_points_on_seed_rays(scan, tiny_model, seeding, rate):
    cfg = ScanConfig(rate=rate, seeding=seeding)
    cfg.max_error = np.inf  # an untrained model: keep every seed it places
    proj = load_scan_projector(cfg, str(tiny_model))
    assert isinstance(proj, ContextProjector)
    res = upsample_scan(scan, cfg, proj)
    n = len(scan)
    assert len(res.points) == int(np.floor(rate * n))
    np.testing.assert_array_equal(res.points[:n], scan)  # the input is kept
    new = res.points[n:, :3]
    assert np.isfinite(new).all()
    if seeding == "grid":  # on the virtual beams: between the input's rings, r - 1 per gap
        el = elevation_deg(new)
        assert el.max() <= BEAMS[0] + (BEAMS[0] - BEAMS[1]) + 1e-3


def test_projected_points_stay_on_their_seeds_rays(scan, tiny_model):
    proj = load_scan_projector(ScanConfig(), str(tiny_model))
    img = RangeImage.from_points(scan[:, :3])
    feats = proj.encode(img)
    seeds = (img.xyz[:200] + img.xyz[200:400]) / 2
    out, err = proj.project(img, feats, np.zeros((200, 3), np.int64), seeds, np.zeros((200, 3)))
    cos = (out * seeds).sum(1) / np.linalg.norm(out, axis=1) / np.linalg.norm(seeds, axis=1)
    assert np.all(cos > 1 - 1e-6)
    assert err.dtype == np.float32 and np.all((err > 0) | np.isinf(err))


def test_model_files_of_either_kind_load_by_their_format(tmp_path, tiny_model):
    from pipeline.method.scan.net import ScanNet, ScanProjector

    ScanProjector(ScanNet(), device="cpu").save(tmp_path / "points.pt")
    assert isinstance(load_scan_projector(ScanConfig(), str(tmp_path / "points.pt")), ScanProjector)
    assert isinstance(load_scan_projector(ScanConfig(), str(tiny_model)), ContextProjector)
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    with pytest.raises(InputError, match="junk.pt"):
        load_scan_projector(ScanConfig(), str(tmp_path / "junk.pt"))
    # no file named: the per-seed networks stay the default (the context model does not beat them yet)
    assert isinstance(load_scan_projector(ScanConfig()), ScanProjector)


def test_train_context_on_a_scan_file_writes_a_model_the_scan_path_loads(tmp_path):
    from pipeline.training.config import ContextTrainConfig
    from pipeline.training.context_train import train_context

    dense = scan_of(np.linspace(2.0, -24.0, 40), step_deg=0.5)
    path = tmp_path / "dense.bin"
    dense.astype("<f4").tofile(path)
    cfg = ContextTrainConfig(
        out=str(tmp_path / "run"),
        scans=(str(path),),
        scenes=0,
        steps=6,
        queries=500,
        spec=ContextSpec(channels=8).to_dict(),
    )
    model = train_context(cfg, log=lambda *_: None)
    rows = (tmp_path / "run" / "loss.csv").read_text().splitlines()
    assert rows[0].startswith("step,loss") and rows[-1].startswith("6,")
    proj = load_scan_projector(ScanConfig(), str(model))
    assert isinstance(proj, ContextProjector) and proj.meta["train"]["steps"] == 6
    sparse = dense[np.isin(RangeImage.from_points(dense[:, :3]).ring, np.arange(0, 40, 4))]
    cfg2 = ScanConfig(rate=4.0)
    cfg2.max_error = np.inf
    assert len(upsample_scan(sparse, cfg2, proj).points) == 4 * len(sparse)


@pytest.mark.slow
def test_train_context_cli_refuses_a_missing_scan_in_one_line(tmp_path):
    import subprocess
    import sys

    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline.app.cli",
            "train-context",
            "--scenes",
            "0",
            "--scans",
            str(tmp_path / "no.bin"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode != 0
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "no.bin" in lines[0] and "Traceback" not in p.stderr


def test_numba_query_kernel_matches_the_torch_reference(tiny_model):
    crop = scan_of(BEAMS, fov=(-40.0, 40.0))
    proj = load_scan_projector(ScanConfig(), str(tiny_model))
    for cloud in (crop, scan_of(BEAMS)):
        img = RangeImage.from_points(cloud[:, :3])
        cim, grid = feats = proj.encode(img)
        rng = np.random.default_rng(0)
        # seeds between, above and below the rings, and beyond the crop's columns
        seeds = img.xyz[rng.integers(len(img.xyz), size=3000)] * rng.uniform(0.8, 1.2, (3000, 1))
        seeds[:1000, 2] += rng.uniform(-3, 3, 1000)
        fast, fast_err = proj.project(img, feats, None, seeds, None)
        ref, ref_err = proj.project_torch(cim, grid, seeds.astype(np.float32))
        np.testing.assert_allclose(fast, ref, rtol=2e-4, atol=2e-4)
        finite = np.isfinite(ref_err)
        np.testing.assert_array_equal(np.isfinite(fast_err), finite)
        np.testing.assert_allclose(fast_err[finite], ref_err[finite], rtol=2e-4)


def test_a_random_subset_keeps_the_sensor_s_columns_and_its_chord_bridges_the_short_holes(scan):
    """A random 1/4 of a scan: the image keeps the sensor's along-ring resolution (not 4x
    coarser), its holes stay holes for the network, and the chord lerps along the ring over the
    holes the zipper triangles would bridge, so it matches the full scan's ranges as closely."""
    full = RangeImage.from_points(scan[:, :3])
    keep = np.random.default_rng(0).random(len(scan)) < 0.25
    img = RangeImage.from_points(scan[keep, :3])
    assert abs(image_width(img) - image_width(full)) <= 16
    cim = context_image(img)
    assert cim.valid.mean() < 0.4 < cim.chord_valid.mean()
    assert not (cim.chord_valid & ~cim.valid).all()  # the long holes (the sky) stay open
    dropped = scan[~keep, :3]
    _, _, base, has = cim.places(dropped)
    err = np.abs(np.exp(base + LOG_R0) - np.linalg.norm(dropped, axis=1))
    assert has.mean() > 0.95 and np.median(err) < 0.02  # metres: the ground and walls between returns


def test_the_elevation_bin_pretext_keeps_every_other_row_of_a_uniform_image_not_whole_rings(scan):
    """--bins-p: the range-image protocol's input (every k-th row of a uniform-elevation image)
    as a pretext. On a scan tilted 1.5 deg the kept rows hold pieces of several rings."""
    from pipeline.training.config import ContextTrainConfig
    from pipeline.training.context_train import FullScan, decimation

    t = np.radians(1.5)
    xyz = scan[:, :3].astype(np.float64).copy()
    xyz[:, 1], xyz[:, 2] = (
        np.cos(t) * scan[:, 1] - np.sin(t) * scan[:, 2],
        np.sin(t) * scan[:, 1] + np.cos(t) * scan[:, 2],
    )
    image = (-26.0, 4.0, 41, 1024)  # a fixed grid of 0.75-deg rows, not anchored at the data
    cfg = ContextTrainConfig(beams=(2,), beams_p=1.0, bins_p=1.0, block_p=0.0, min_range=0.5, bins_image=image)
    full = FullScan.of("tilted", xyz, cfg)
    keep, label_rows, _ = decimation(full, np.ones(len(full.xyz), bool), np.random.default_rng(0), cfg)
    bins = np.round((np.degrees(full.img.elevation) + 26.0) / 0.75).astype(int)
    assert len(np.unique(bins[keep] % 2)) == 1 and 0.3 < keep.mean() < 0.7
    rings_cut = [r for r in np.unique(full.img.ring) if 0 < keep[full.img.ring == r].mean() < 1]
    assert len(rings_cut) >= len(BEAMS) // 2  # rings split between kept and dropped rows
    assert label_rows.all()  # every row's absences are labels (no ring is wholly dropped)


def test_bin_holes_label_the_uniform_image_pixels_where_no_laser_fell():
    """The bins pretext's "no return" labels between returns: a sensor with 1-degree beams and
    one beam missing (-8 deg) leaves that bin of a 1-degree uniform image empty wherever the
    surface goes on; the holes lie at that bin's own elevation, only when the decimation
    dropped that bin, and never in a pixel that holds a return."""
    from pipeline.training.config import ContextTrainConfig
    from pipeline.training.context_train import FullScan, bin_holes, bins_grid

    beams = np.r_[np.arange(2.0, -7.5, -1.0), np.arange(-9.0, -19.5, -1.0)]  # no beam at -8
    full = FullScan.of("gap", scan_of(beams).astype(np.float64)[:, :3], ContextTrainConfig())
    grid = bins_grid((-19.0, 2.0, 22, full.cim.width // 2))  # 1-deg rows, pixels of two along-ring steps
    el0, height, n_bins, cols = grid
    bins = np.round((full.img.elevation - el0) / height).astype(np.int64)
    gap_bin = int(round((-8.0 + 19.0) / 1.0))
    everywhere = np.ones(len(full.xyz), bool)
    odd = np.arange(n_bins) % 2 == 1
    gap_dropped = odd if gap_bin % 2 else ~odd
    holes = bin_holes(full, everywhere, bins, grid, gap_dropped)
    assert len(holes) > 200  # the ground and the walls at -8 deg, all around
    assert np.allclose(np.degrees(np.arcsin(holes[:, 2])), -8.0, atol=1e-3)
    assert len(bin_holes(full, everywhere, bins, grid, ~gap_dropped)) == 0
    pix = bins * cols + np.floor(full.img.azimuth * cols / (2 * np.pi)).astype(np.int64) % cols
    hole_az = np.arctan2(holes[:, 1], holes[:, 0]) % (2 * np.pi)
    hole_pix = gap_bin * cols + np.floor(hole_az * cols / (2 * np.pi)).astype(np.int64) % cols
    assert not np.isin(hole_pix, pix).any()  # no hole where a laser fell
