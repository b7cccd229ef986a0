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
    input_rows,
    network_input,
    place_points,
    scan_image,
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
