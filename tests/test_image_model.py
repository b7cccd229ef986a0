"""The sensor-image model (pipeline.method.scan.image_model) and its training (issue 23):
the grid's pixels and rays, the start between input rows, the exact count on the pixels it
expects returns in, the grid path through upsample_scan, a model file trained and loaded."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.errors import InputError
from pipeline.method.common.config import ScanConfig
from pipeline.method.scan.image_model import (
    ImageNet,
    ImagePrediction,
    ImageProjector,
    ImageSpec,
    SensorGrid,
    fit_lasers,
    input_rows,
    laser_channels,
    network_input,
    place_points,
    scan_image,
    with_lasers,
)
from pipeline.method.scan.upsample import load_scan_projector, upsample_scan
from pipeline.synthetic.surfaces import Box, Plane, Union
from replay.simulate import Raycaster, Sensor

GRID = SensorGrid(-24.8, 2.0, 64, 512)
GROUND = -1.73
SCENE = Union((Plane(GROUND, (-40, 40), (-40, 40)), Box((0.5, 10.0, 3.0), (-15.0, 0.0, 1.27))))


def scan_of(rows: np.ndarray, step_deg: float = 0.35) -> np.ndarray:
    """(N, 4) float32 scan of SCENE by a sensor whose beams lie on GRID's rows `rows`, top first
    (firing order), reflectance 0.5."""
    el = GRID.down + np.sort(rows)[::-1] * np.degrees(GRID.step)
    dirs = Sensor(elevations_deg=list(el), azimuth_step_deg=step_deg).directions()
    t, _ = Raycaster(SCENE.mesh()).cast(np.zeros(3, np.float32), dirs)
    ok = np.isfinite(t) & (t < 30)
    pts = dirs[ok] * t[ok, None]
    return np.hstack([pts, np.full((len(pts), 1), 0.5)]).astype(np.float32)


@pytest.fixture(scope="module")
def sparse():
    """A 16-beam scan on rows 0, 4, ..., 60 of GRID: the range-image protocol's input."""
    return scan_of(np.arange(0, 64, 4))


@pytest.fixture(scope="module")
def untrained():
    """An untrained model (it answers the start with p = 0.5 everywhere) on GRID."""
    torch.manual_seed(0)
    spec = ImageSpec(channels=8, dilations=[[1, 1], [1, 2]], grid=[GRID.down, GRID.up, GRID.rows, GRID.cols])
    return ImageProjector(ImageNet(spec), device="cpu")


def test_rays_land_in_their_own_pixel_across_the_circle():
    rows, cols = np.meshgrid(np.arange(GRID.rows), np.arange(GRID.cols), indexing="ij")
    for frac in (0.01, 0.5, 0.99):
        row, col, rng = GRID.pixels(7.0 * GRID.rays(rows.ravel(), cols.ravel() + frac))
        assert (row == rows.ravel()).all() and (col == cols.ravel()).all()
        assert np.allclose(rng, 7.0)


def test_scan_image_keeps_the_nearest_return_and_finds_the_input_rows(sparse):
    img, offset = scan_image(sparse[:, :3], GRID)
    assert img.shape == (64, 512)
    assert (np.flatnonzero(input_rows(img)) == np.arange(0, 64, 4)).all()
    row, col, rng = GRID.pixels(sparse[:, :3])
    nearest = np.full(img.shape, np.inf)
    np.minimum.at(nearest, (row, col), rng)
    assert np.allclose(img[np.isfinite(nearest)], nearest[np.isfinite(nearest)], rtol=1e-6)
    # The beams lie on the rows' own elevations: their offsets within the rows are ~0.
    assert np.abs(offset[img > 0]).max() < 0.01 and (offset[img == 0] == 0).all()
    # A row with a handful of stray returns is not an input row.
    stray = np.vstack([sparse[:, :3], 10.0 * GRID.rays(np.full(3, 33), np.arange(3) + 0.5)])
    assert not input_rows(scan_image(stray, GRID)[0])[33]


def test_the_start_between_input_rows_lies_on_a_flat_ground(sparse):
    """Between two rows on the ground the inverse-range lerp is the ground (to 0.5 %), where a
    linear lerp of the range is not; beside a hole in one row, the other row's range."""
    img, offset = scan_image(sparse[:, :3], GRID)
    kept = input_rows(img)
    _, log_start, has = network_input(img, offset, kept)
    start = np.exp(log_start + np.log(10.0))
    full = scan_image(scan_of(np.arange(64))[:, :3], GRID)[0]
    on_ground = np.zeros_like(has)
    on_ground[5:8] = True  # rows well below the horizon: ground only, 5-20 m
    sel = on_ground & has & (full > 0)
    assert sel.sum() > 1000
    rel = np.abs(start[sel] - full[sel]) / full[sel]
    assert np.median(rel) < 0.005
    lin = 0.5 * (img[4] + img[8])  # row 6: the middle of its gap
    ok = (img[4] > 0) & (img[8] > 0) & (full[6] > 0)
    assert np.median(np.abs(lin[ok] - full[6][ok]) / full[6][ok]) > 2 * np.median(rel)
    holed = img.copy()
    holed[8, :100] = 0
    _, log_start2, has2 = network_input(holed, offset, kept)
    cols = np.flatnonzero(img[4, :100] > 0)
    assert has2[6, cols].all() and np.allclose(np.exp(log_start2[6, cols] + np.log(10.0)), img[4, cols], rtol=1e-5)


def test_with_a_laser_table_the_start_is_the_ground_at_the_pixel_s_own_laser(untrained):
    """Lasers up to 0.4 rows off their rows' centres, each its own way, and 0.15 m above the
    origin (as KITTI's HDL-64E's sit): the start lerped at each pixel's own laser's elevation,
    between the elevations the input returns lie at, is the ground there; at the rows' centres
    it is not."""
    rows = np.arange(64)[::-1]  # top first
    el = GRID.down + (rows + (rows * 0.37) % 0.8 - 0.4) * np.degrees(GRID.step)
    dirs = Sensor(elevations_deg=list(el), azimuth_step_deg=0.35).directions()
    origin = np.array([0, 0, 0.15], np.float32)
    t, _ = Raycaster(Plane(GROUND, (-40, 40), (-40, 40)).mesh()).cast(origin, dirs)
    ok = np.isfinite(t) & (t < 25)
    pts = origin + dirs[ok] * t[ok, None]
    lasers = np.c_[el, np.full(64, 0.15)]  # the sensor's table (on a flat ground alone fit_lasers cannot tell e from h)
    full = scan_image(pts, GRID)[0]
    keep = np.isin(GRID.pixels(pts)[0], np.arange(0, 64, 4))
    img, offset = scan_image(pts[keep], GRID)
    kept = input_rows(img)
    sel = ~kept[:, None] & (full > 0) & (full > 8)  # the far ground, where a row's height is metres of range
    sel[np.flatnonzero(kept).max() :] = False  # between input rows
    starts = []
    for table in (None, lasers):
        _, log_start, has = network_input(img, offset, kept, GRID, table)
        assert has[sel].all()
        starts.append(np.exp(log_start + np.log(10.0)))
    centre, laser_at = (np.median(np.abs(s[sel] - full[sel])) for s in starts)
    assert sel.sum() > 500 and laser_at < 0.02 and laser_at < centre / 5, (laser_at, centre)
    # The new points (an untrained model answers the start) lie on the ground, each at its laser.
    heights = []
    for proj in (untrained, ImageProjector(with_lasers(untrained.net, lasers), device="cpu")):
        pred = proj.predict(pts[keep])
        new, row = place_points(pred, GRID, int(pred.fill.sum()))
        far = (np.linalg.norm(new, axis=1) > 8) & (row < np.flatnonzero(kept).max())  # between input rows
        heights.append(np.median(np.abs(new[far, 2] - GROUND)))
    assert heights[1] < 0.01 and heights[1] < heights[0] / 5, heights


def _prediction(p_sure: np.ndarray) -> ImagePrediction:
    """A prediction on GRID: rows 0, 4, ... kept, every other pixel to fill at 10 m, p from p_sure (R, C) bool."""
    kept = np.arange(GRID.rows) % 4 == 0
    fill = ~kept[:, None] & np.ones((1, GRID.cols), bool)
    return ImagePrediction(
        np.full(fill.shape, 10.0, np.float32), np.where(p_sure, 0.9, 0.1).astype(np.float32), fill, kept
    )


@pytest.mark.parametrize("count", [1000, 48 * 512, 60000, 100001])
def test_the_exact_count_goes_to_the_pixels_expecting_a_return(count):
    rng = np.random.default_rng(0)
    sure = rng.random((GRID.rows, GRID.cols)) < 0.6
    pred = _prediction(sure)
    xyz, row = place_points(pred, GRID, count)
    assert len(xyz) == len(row) == count
    r, c, d = GRID.pixels(xyz)
    assert (r == row).all() and np.allclose(d, 10.0) and pred.fill[r, c].all()
    n_sure = int((sure & pred.fill).sum())
    if count <= n_sure:
        assert sure[r, c].all()  # every point in a pixel expecting a return
        assert len(np.unique(r * GRID.cols + c)) == count  # one each
    else:
        assert sure[r, c].all()  # several per pixel, never in one expecting none
        per = np.bincount(r * GRID.cols + c)[np.unique(r * GRID.cols + c)]
        assert per.max() - per.min() <= 1 and len(per) == n_sure


def test_fit_lasers_finds_each_laser_s_elevation_and_vertical_offset():
    """Lasers h metres above the sensor's origin, seen from the origin, climb with h / range:
    the fit gives back each laser's elevation and offset from the points alone."""
    rng = np.random.default_rng(0)
    truth = np.array([[1.5, 0.20], [-3.0, 0.12], [-12.0, 0.16]])
    pts, ring = [], []
    for k, (e, h) in enumerate(truth):
        d = rng.uniform(3, 60, 400)  # horizontal range of each return from the laser, metres
        az = rng.uniform(0, 2 * np.pi, 400)
        pts.append(np.c_[d * np.cos(az), d * np.sin(az), h + d * np.tan(np.radians(e))])
        ring.append(np.full(400, k))
    stray = np.array([[1.0, 0.0, 5.0]] * 3)  # a ring of 3 points: too few to fit, left out
    fit = fit_lasers(np.vstack([*pts, stray]), np.concatenate([*ring, [3, 3, 3]]))
    np.testing.assert_allclose(fit, truth, atol=1e-6)


def test_laser_channels_count_the_lasers_a_row_holds_at_that_range():
    grid = SensorGrid(-10.0, 10.0, 21, 16)  # rows 1 deg apart, row i at -10 + i deg
    lasers = np.array([[0.0, 0.0], [0.3, 0.0], [-5.2, 0.5]])  # two in row 10, one climbing with 1 / range
    start = np.full((grid.rows, grid.cols), 10.0)
    start[:, 8:] = 0  # no start: no channels
    ch = laser_channels(lasers, grid, start)
    assert ch.shape == (3, grid.rows, grid.cols)
    assert ch[0, 10, 0] == 1.0 and ch[1, 10, 0] == pytest.approx(0.0, abs=1e-3)  # 2 lasers / 2, the lowest at 0
    assert ch[0, 9, 0] == 0 and ch[2, 9, 0] == pytest.approx(1.0, abs=1e-3)  # none: the nearest 1 row up
    # 0.5 m above the origin at 10 m horizontal: -5.2 deg climbs to atan(tan(-5.2 deg) + 0.05), row 7.9
    row = np.degrees(np.arctan(np.tan(np.radians(-5.2)) + 0.5 / (10 * np.cos(np.radians(-2))))) + 10
    assert ch[0, 8, 0] == 0.5 and ch[1, 8, 0] == pytest.approx(row - 8, abs=0.02)
    assert not ch[:, :, 8:].any()


def test_a_model_grown_to_read_the_laser_channels_answers_as_before_whatever_they_say(untrained):
    """Fine-tuning a model without a laser table grows its input: the new weights are 0."""
    grown = with_lasers(untrained.net, np.array([[0.0, 0.1], [-10.0, 0.2]]))
    assert grown.spec.in_channels == untrained.net.spec.in_channels + 3
    torch.manual_seed(1)
    old, extra = torch.randn(1, untrained.net.spec.in_channels, 16, 64), torch.randn(1, 3, 16, 64)
    torch.nn.init.normal_(untrained.net.out.weight)  # an answer that depends on the input
    grown.out.weight.data.copy_(untrained.net.out.weight)
    with torch.no_grad():
        a, b = untrained.net(old), grown(torch.cat([old, extra], 1))
    torch.nn.init.zeros_(untrained.net.out.weight)  # the fixture stays untrained
    torch.testing.assert_close(a, b)


def test_the_shipped_model_carries_the_hdl64e_s_laser_table():
    """pipeline/models/sapcu_image.pt: KITTI's HDL-64E's 64 lasers, top first, +2 .. -25 deg,
    each 0.1-0.25 m off the sensor's axis (fitted on its training's full scan)."""
    from pipeline.method.scan.image_model import load_image_projector

    lasers = np.asarray(load_image_projector(device="cpu").net.spec.lasers)
    assert lasers.shape == (64, 2) and (np.diff(lasers[:, 0]) < 0).all()
    assert 1.5 < lasers[0, 0] < 2.5 and -25.5 < lasers[-1, 0] < -24.5
    assert ((lasers[:, 1] > 0.1) & (lasers[:, 1] < 0.25)).all()


def test_the_network_sees_tens_of_pixels_around_each_seed():
    """The shipped network's receptive field (issue 23: >= ~30 x 30 pixels): one output pixel
    depends on every row of the 64-row image and on 265 columns."""
    torch.manual_seed(0)
    net = ImageNet(ImageSpec())
    torch.nn.init.normal_(net.out.weight)
    x = torch.zeros(1, net.spec.in_channels, 64, 512, requires_grad=True)
    net(x)[0, 1, 32, 256].backward()
    g = x.grad.abs().sum((0, 1))
    rows, cols = torch.nonzero(g.sum(1)).flatten(), torch.nonzero(g.sum(0)).flatten()
    assert (rows.min(), rows.max()) == (0, 63) and int(cols.max() - cols.min()) + 1 == 265


def test_a_small_count_fills_the_middle_of_each_gap_first():
    pred = _prediction(np.ones((GRID.rows, GRID.cols), bool))
    _, row = place_points(pred, GRID, 512 * 15)
    assert set(np.unique(row)) == set(range(2, 62, 4))  # the middles of the 15 gaps between rows 0 .. 60


def test_a_scan_that_already_has_the_grid_s_rows_is_one_clear_error(untrained):
    pred = _prediction(np.ones((GRID.rows, GRID.cols), bool))
    pred.fill[:] = False
    with pytest.raises(InputError, match="sensor-image model adds rows"):
        place_points(pred, GRID, 10)
    assert len(place_points(pred, GRID, 0)[0]) == 0
    dense = scan_of(np.arange(64))  # every row of the grid: nothing between them to fill
    with pytest.raises(InputError, match="sensor-image model adds rows"):
        upsample_scan(dense, ScanConfig(rate=4.0, seeding="grid"), untrained)


@pytest.mark.parametrize("rate", [2.0, 4.0, 5.5])
def test_grid_path_with_an_image_model_exact_count_rows_and_rings(sparse, untrained, rate):
    res = upsample_scan(sparse, ScanConfig(rate=rate, seeding="grid"), untrained)  # any real rate
    n = len(sparse)
    assert len(res.points) == int(rate * n) and np.array_equal(res.points[:n], sparse)
    new = res.points[n:]
    row, _, _ = GRID.pixels(new[:, :3])
    assert (row % 4 != 0).all()  # in the rows the input lacks
    assert res.ring is not None and (res.ring[n:] == GRID.rows - 1 - row).all()
    assert np.allclose(new[:, 3], 0.5)  # reflectance from the input's
    ground = (row >= 5) & (row <= 7)
    assert np.median(np.abs(new[ground, 2] - GROUND)) < 0.02  # the start lies on the ground


@pytest.mark.parametrize("seeding", ["rangeimage", "voxel"])
def test_an_image_model_on_another_seeding_is_one_clear_error(sparse, untrained, seeding):
    with pytest.raises(InputError, match="use --seeding grid"):
        upsample_scan(sparse, ScanConfig(rate=4.0, seeding=seeding), untrained)


def test_model_file_loads_by_its_format_and_a_wrong_file_is_one_error(tmp_path, untrained):
    path = tmp_path / "img.pt"
    untrained.save(path)
    proj = load_scan_projector(ScanConfig(seeding="grid"), str(path))
    assert isinstance(proj, ImageProjector) and proj.grid == GRID
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a model")
    from pipeline.method.scan.image_model import load_image_projector

    with pytest.raises(InputError, match="bad.pt"):
        load_image_projector(bad)


def test_train_image_on_a_scan_file_writes_a_model_the_grid_path_loads(tmp_path):
    from pipeline.training.config import ImageTrainConfig
    from pipeline.training.image_train import train_image

    dense = scan_of(np.arange(64))
    path = tmp_path / "dense.bin"
    dense.astype("<f4").tofile(path)
    cfg = ImageTrainConfig(
        out=str(tmp_path / "run"),
        scans=(str(path),),
        scenes=0,
        steps=4,
        crop=64,
        grid=(GRID.down, GRID.up, GRID.rows, GRID.cols),
        spec=ImageSpec(channels=8, dilations=[[1, 1]]).to_dict(),
    )
    model = train_image(cfg, log=lambda *_: None)
    rows = (tmp_path / "run" / "loss.csv").read_text().splitlines()
    assert rows[0].startswith("step,loss") and rows[-1].startswith("4,")
    proj = load_scan_projector(ScanConfig(seeding="grid"), str(model))
    assert proj.grid == GRID and proj.meta["train"]["steps"] == 4
    assert len(proj.net.spec.lasers) == 64 and proj.net.spec.in_channels == 14  # the scan's 64 beams
    sparse = dense[np.isin(GRID.pixels(dense[:, :3])[0], np.arange(0, 64, 4))]
    assert len(upsample_scan(sparse, ScanConfig(rate=4.0, seeding="grid"), proj).points) == 4 * len(sparse)
    other = dict(out=str(tmp_path / "run2"), init=str(model), grid=(-30.0, 10.0, 32, 512))
    with pytest.raises(InputError, match="is not --grid"):  # a fine-tune keeps its model's grid
        train_image(ImageTrainConfig(**{**cfg.__dict__, **other}), log=lambda *_: None)


def test_train_image_refuses_scans_that_miss_the_grid(tmp_path):
    from pipeline.training.config import ImageTrainConfig
    from pipeline.training.image_train import train_image

    path = tmp_path / "high.bin"
    scan_of(np.arange(0, 64, 16)).astype("<f4").tofile(path)  # 4 rows: too few to drop any
    cfg = ImageTrainConfig(out=str(tmp_path / "run"), scans=(str(path),), scenes=0, steps=1)
    with pytest.raises(InputError, match="high.bin"):
        train_image(cfg, log=lambda *_: None)


@pytest.mark.slow
def test_a_grid_node_with_an_image_model_publishes_4x_with_each_point_s_row_as_ring(untrained, sparse, tmp_path):
    """The node, real loopback ZeroMQ, `--seeding grid` and a sensor-image model file: version 2
    with the ring field, 4x the points, the same cloud and rings upsample_scan gives."""
    from stream_helpers import endpoint, free_port, node_in_process

    from msgs import sockets, wire
    from node.node import NodeParams

    path = tmp_path / "img.pt"
    untrained.save(path)
    cfg = ScanConfig(rate=4.0, seeding="grid")
    p = NodeParams(
        input=endpoint(free_port()), output=endpoint(free_port()), stats_period=0.3, scan=cfg, model=str(path)
    )
    with node_in_process(p) as (pub, sub, _):
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=90), "node never subscribed"
        assert sub.poll(90_000), "node never published stats"
        pub.send(wire.encode(wire.TOPIC_POINTS, sparse, seq=1, stamp_ns=5))
        frames = None
        while frames is None:
            got = sockets.recv_frames(sub, 60_000)
            assert got is not None, "no output for the scan"
            frames = got if wire.topic_of(got) == wire.TOPIC_UPSAMPLED else None
    c = wire.decode(frames)
    assert c.version == 2 and tuple(c.fields) == (*wire.DEFAULT_FIELDS, "ring") and c.n_points == 4 * len(sparse)
    want = upsample_scan(sparse, cfg, untrained)
    np.testing.assert_allclose(np.asarray(c.points)[:, :4], want.points, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(c.points)[:, 4], want.ring)


@pytest.mark.slow
@pytest.mark.parametrize(
    "args, what",
    [
        (["--scans", "MISSING/no.bin"], "no.bin"),
        (["--grid", "2", "-24.8", "64", "1024"], "sensor grid"),
        (["--spec", "{channels: 8}"], "not JSON"),
        (["--spec", '{"width": 8}'], "want a JSON object of some of"),
    ],
)
def test_train_image_cli_refuses_bad_input_in_one_line(tmp_path, args, what):
    import subprocess
    import sys

    args = [a.replace("MISSING", str(tmp_path)) for a in args]
    cmd = [
        sys.executable,
        "-m",
        "pipeline.app.cli",
        "train-image",
        "--scenes",
        "0",
        "--out",
        str(tmp_path / "r"),
        *args,
    ]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1 and what in lines[0] and "Traceback" not in p.stderr
