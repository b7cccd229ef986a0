"""The sensor-grid seeding (pipeline.method.scan.grid) on a simulated sensor: the output is the
scan a sensor with 4x the beams makes (its virtual beams, at the input's azimuths), on the
surfaces, with the exact count; holes in a ring are filled from the ring above; the ray maths
(grid_fill, onto_rays) on cases with known answers."""

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.method.common.config import ScanConfig
from pipeline.method.scan.grid import choose, onto_rays
from pipeline.method.scan.kernels import grid_fill
from pipeline.method.scan.net import OracleScanProjector
from pipeline.method.scan.upsample import upsample_scan
from pipeline.synthetic.surfaces import Box, Plane, Union
from replay.simulate import Raycaster, Sensor

SCENE = Union(
    (
        Plane(-1.73, (-40, 40), (-40, 40)),  # ground
        Box((0.5, 10.0, 3.0), (-15.0, 0.0, 1.27)),  # a wall
        Box((1.0, 2.0, 0.8), (8.0, 3.0, -0.93)),  # a car-sized box
    )
)
TOP, BOTTOM, RINGS = 2.0, -24.0, 14


def scan_of(elevations_deg, step_deg: float = 0.4, lasers: bool = False):
    """(N, 4) float32 scan of SCENE by a sensor with these beams, reflectance by height (and,
    with lasers, each point's laser (N,), 0 = the top one)."""
    dirs = Sensor(elevations_deg=list(elevations_deg), azimuth_step_deg=step_deg).directions()
    t, _ = Raycaster(SCENE.mesh()).cast(np.zeros(3, np.float32), dirs)
    ok = np.isfinite(t) & (t < 30)
    pts = SCENE.closest_point(dirs[ok] * t[ok, None])
    scan = np.hstack([pts, np.clip(0.1 + 0.2 * (pts[:, 2] + 1.73), 0, 1)[:, None]]).astype(np.float32)
    return (scan, np.flatnonzero(ok) // (len(dirs) // len(elevations_deg))) if lasers else scan


def elevation_deg(xyz):
    return np.degrees(np.arctan2(xyz[:, 2], np.linalg.norm(xyz[:, :2], axis=1)))


SPARSE = np.linspace(TOP, BOTTOM, RINGS)  # the input sensor's beams, top first
STEP = SPARSE[0] - SPARSE[1]


@pytest.fixture(scope="module")
def scan():
    return scan_of(SPARSE)


@pytest.fixture(scope="module")
def result(scan):
    return upsample_scan(scan, ScanConfig(rate=4, seeding="grid"), OracleScanProjector(SCENE))


def test_exact_count_input_kept_and_on_the_surfaces(scan, result):
    assert result.points.shape == (4 * len(scan), 4)
    np.testing.assert_array_equal(result.points[: len(scan)], scan)
    dist = SCENE.distance(result.points[len(scan) :, :3])
    assert np.median(dist) < 1e-3 and np.mean(dist < 0.02) > 0.97


def test_new_points_lie_on_the_virtual_beams(scan, result):
    """Every new point is on one of the 3 virtual beams between two rings (or above the top ring),
    at the azimuth of an input point: the grid of a 4x denser sensor."""
    new = result.points[len(scan) :, :3]
    virtual = np.concatenate([SPARSE[:, None] + STEP * np.array([0.25, 0.5, 0.75])[None]]).ravel()
    off = np.abs(elevation_deg(new)[:, None] - virtual[None]).min(1)
    assert np.mean(off < 0.05 * STEP) > 0.99
    az_in = np.sort(np.degrees(np.arctan2(scan[:, 1], scan[:, 0])))
    az_new = np.degrees(np.arctan2(new[:, 1], new[:, 0]))
    j = np.clip(np.searchsorted(az_in, az_new), 1, len(az_in) - 1)
    assert np.mean(np.minimum(np.abs(az_new - az_in[j]), np.abs(az_new - az_in[j - 1])) < 1e-3) > 0.99


def _pixels(xyz, elevations):
    """Set of (row, azimuth column) pixels (0.4 deg columns) of points xyz on the nearest of these beams."""
    row = np.abs(elevation_deg(xyz)[:, None] - np.asarray(elevations)[None]).argmin(1)
    col = np.floor(np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0])) / 0.4).astype(int)
    return set(zip(row.tolist(), col.tolist()))


def test_fills_the_denser_sensors_pixels_better_than_the_triangle_seeding(scan, result):
    """The 4x sensor's own scan (its beams between and above the input's) is the truth: nearly
    every one of its pixels gets a grid point; the triangle seeding leaves many empty."""
    dense = np.concatenate([SPARSE[:, None] + STEP * np.array([0.0, 0.25, 0.5, 0.75])[None]]).ravel()
    truth = _pixels(scan_of(dense)[:, :3], dense)
    grid = _pixels(result.points[:, :3], dense)
    tri = upsample_scan(scan, ScanConfig(rate=4), OracleScanProjector(SCENE)).points
    fill_grid = len(truth & grid) / len(truth)
    fill_tri = len(truth & _pixels(tri[:, :3], dense)) / len(truth)
    assert fill_grid > 0.95 and fill_grid > fill_tri + 0.1


def test_a_hole_in_a_ring_is_filled_from_the_ring_above():
    """Ring 6's points in a 40 deg sector are gone (a dark patch on the ground): the gap between
    it and ring 5 there still gets points, spawned downwards by ring 5."""
    full = scan_of(SPARSE)
    el, az = elevation_deg(full[:, :3]), np.degrees(np.arctan2(full[:, 1], full[:, 0]))
    hole = (np.abs(el - SPARSE[6]) < 0.01) & (az > 100) & (az < 140)
    scan = full[~hole]
    out = upsample_scan(scan, ScanConfig(rate=4, seeding="grid"), OracleScanProjector(SCENE)).points[len(scan) :]
    e, a = elevation_deg(out[:, :3]), np.degrees(np.arctan2(out[:, 1], out[:, 0]))
    in_gap = (e < SPARSE[5] - 0.1 * STEP) & (e > SPARSE[6]) & (a > 105) & (a < 135)
    per_beam = in_gap.sum() / 3
    assert per_beam > 0.8 * (30 / 0.4)  # each of the 3 virtual beams across the 30 deg middle
    assert np.median(SCENE.distance(out[in_gap, :3])) < 1e-3


def test_non_uniform_beams_get_three_virtual_beams_in_each_gap_of_its_own_size():
    """VLP-32C's beams below -1 deg (0.33 deg apart near the horizon, 4.3 and 9.4 deg apart at
    the bottom), its rings given as data: each gap gets 3 virtual beams at a quarter of its own
    size apart (the top ring's gap above it, too), not at one step for the whole sensor."""
    from replay.sensors import SENSORS

    el = np.array([e for e in SENSORS["vlp32c"]["elevations_deg"] if e <= -1.0])
    assert np.ptp(np.diff(el)) > 5.0  # non-uniform: gaps from 0.33 to 9.4 deg
    scan, laser = scan_of(el, lasers=True)
    res = upsample_scan(scan, ScanConfig(rate=4, seeding="grid"), OracleScanProjector(SCENE), rings=laser)
    assert res.points.shape == (4 * len(scan), 4) and res.ring_source == "data"
    quarter = np.array([0.25, 0.5, 0.75])[None]
    virtual = np.concatenate([(el[1:, None] + (el[:-1] - el[1:])[:, None] * quarter).ravel(),
                              el[0] + (el[0] - el[1]) * quarter.ravel()])  # fmt: skip
    new = res.points[len(scan) :, :3]
    off = np.abs(elevation_deg(new)[:, None] - virtual[None]).min(1)
    assert np.mean(off < 0.01) > 0.99  # the smallest gap's virtual beams are 0.083 deg apart
    wide = (elevation_deg(new) < el[-2]) & (elevation_deg(new) > el[-1])  # the 9.4 deg bottom gap
    assert wide.sum() > 0.9 * 3 * np.sum(laser == len(el) - 1)  # filled: 3 points per bottom-ring point


def test_each_point_carries_its_beam_of_the_denser_sensor(scan, result):
    """ScanResult.ring: the 4x sensor's 56 beams top first, 3 above the top ring (0, 1, 2), input
    ring i on beam 4 i + 3, each new point on the beam at its elevation: beam b at TOP + (3 - b)
    STEP / 4. The range-image seeding's points lie on no beam: no ring."""
    assert result.ring.dtype == np.uint16 and result.ring.shape == (len(result.points),)
    beam = np.round(3 - 4 * (elevation_deg(result.points[:, :3]) - TOP) / STEP)
    np.testing.assert_array_equal(result.ring, beam)
    np.testing.assert_array_equal(result.ring[: len(scan)] % 4, 3)
    assert set(np.unique(result.ring)) == set(range(4 * RINGS))
    assert upsample_scan(scan, ScanConfig(rate=2), OracleScanProjector(SCENE)).ring is None


def test_the_beams_go_into_a_pcd_file_and_not_into_a_kitti_bin(tmp_path, scan, result):
    """write_points with the ring: a .pcd file's `ring` field (UINT16), read back by the scan
    reader as the points' rings, and a .ply's uint16 property; a KITTI .bin stays 4 float32 columns."""
    from pipeline.method.common.io import write_points
    from replay.scanfiles import read_scan

    write_points(tmp_path / "up.pcd", result.points, result.ring)
    back = read_scan(str(tmp_path / "up.pcd"))
    assert back.fields == ("x", "y", "z", "intensity", "ring") and back.rings_from == "ring field"
    np.testing.assert_array_equal(back.points[:, :4], result.points)
    np.testing.assert_array_equal(back.points[:, 4], result.ring)
    assert b"FIELDS x y z ring intensity\nSIZE 4 4 4 2 4\nTYPE F F F U F" in (tmp_path / "up.pcd").read_bytes()
    write_points(tmp_path / "up.ply", result.points, result.ring)
    assert b"property float intensity\nproperty uint16 ring\nend_header" in (tmp_path / "up.ply").read_bytes()[:400]
    write_points(tmp_path / "up.bin", result.points, result.ring)
    np.testing.assert_array_equal(np.fromfile(tmp_path / "up.bin", "<f4").reshape(-1, 4), result.points)


def _beams_in_elevation_order(ring, xyz):
    """True when every point of beam b is above every point of beam b + 1 (ring (M,), xyz (M, 3))."""
    el = elevation_deg(xyz)
    beams = np.unique(ring)
    lo = np.full(beams.max() + 1, np.inf)
    hi = np.full(beams.max() + 1, -np.inf)
    np.minimum.at(lo, ring, el)
    np.maximum.at(hi, ring, el)
    return bool(np.all(lo[beams[:-1]] > hi[beams[1:]])) and np.array_equal(beams, np.arange(len(beams)))


def test_beams_are_numbered_in_elevation_order_on_uneven_beams_with_a_hole():
    """VLP-32C's uneven beams below -1 deg at 3x, ring 13 with a 40 deg hole (its gap with ring
    12 filled downwards from ring 12): 3 R beams, each one's points all above the next one's, the
    downward seeds in the hole on ring 12's beams below it (3 * 13 - 1 + 1, + 2)."""
    from replay.sensors import SENSORS

    el = np.array([e for e in SENSORS["vlp32c"]["elevations_deg"] if e <= -1.0])
    full, laser = scan_of(el, lasers=True)
    az = np.degrees(np.arctan2(full[:, 1], full[:, 0]))
    keep = ~((laser == 13) & (az > 100) & (az < 140))
    scan = full[keep]
    res = upsample_scan(scan, ScanConfig(rate=3, seeding="grid"), OracleScanProjector(SCENE), rings=laser[keep])
    assert _beams_in_elevation_order(res.ring, res.points[:, :3]) and res.ring.max() == 3 * len(el) - 1
    new, ring = res.points[len(scan) :, :3], res.ring[len(scan) :]
    a = np.degrees(np.arctan2(new[:, 1], new[:, 0]))
    in_hole = (a > 105) & (a < 135) & (elevation_deg(new) < el[12]) & (elevation_deg(new) > el[13])
    assert in_hole.sum() > 2 * 0.8 * (30 / 0.4) and set(np.unique(ring[in_hole])) == {39, 40}


@pytest.mark.parametrize("rate", [1.0, 2.5])
def test_a_rate_that_is_not_a_whole_number_of_beams_is_rejected(scan, rate):
    with pytest.raises(InputError, match="whole number"):
        upsample_scan(scan, ScanConfig(rate=rate, seeding="grid"), OracleScanProjector(SCENE))


def test_grid_fill_puts_a_seed_where_its_beam_crosses_the_chord():
    """A point p and two points of the ring above it, on the plane x = 10; p's virtual beams at
    azimuth 0 cross it at z = 0 (inside the triangle) and at z = 10 (above it: clamped to the edge
    between the two upper corners)."""
    xyz = np.array([[10.0, 0.0, -1.0], [10.0, -1.0, 1.0], [10.0, 1.0, 1.0]])
    rng, az = np.linalg.norm(xyz, axis=1), np.arctan2(xyz[:, 1], xyz[:, 0]) % (2 * np.pi)
    one = np.zeros(1, np.int64)
    for el, expect in ((0.0, [0.5, 0.25, 0.25]), (np.pi / 4, [0.0, 0.5, 0.5])):  # (10, 0, 0) = A/2 + B/4 + C/4
        el0, gap = np.array([el - 0.1]), np.array([0.2])  # one beam, halfway up the gap: at el
        tri, bary, ray, start, hole, copied = grid_fill(
            xyz, rng, az, el0, gap, one, np.array([[1, 2]]), np.ones(1, bool), np.array([[0, 0]]),
            np.zeros(1, bool), np.zeros(1, bool), 1, 2.0,
        )  # fmt: skip
        np.testing.assert_allclose(bary[0], expect, atol=1e-6)
        np.testing.assert_allclose(bary.sum(1), 1.0, atol=1e-6)
        np.testing.assert_allclose(start[0], bary[0].astype(np.float64) @ xyz, atol=1e-5)
        assert not hole[0] and not copied[0] and list(tri[0]) == [0, 1, 2]


def test_onto_rays_meets_the_tangent_plane():
    """Seeds above flat ground, projected straight down onto it: each goes back onto its ray,
    exactly where the ray meets the ground."""
    rng = np.random.default_rng(0)
    el = np.radians(rng.uniform(-25, -12, 50))  # beams at least 12 deg off the ground (10 = grazing)
    az = rng.uniform(0, 2 * np.pi, 50)
    ray = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    seed = ray * (1.73 / -np.sin(el) * rng.uniform(0.7, 1.3, 50))[:, None]  # within 30 % of the ground
    projected = seed.copy()
    projected[:, 2] = -1.73
    out = onto_rays(seed, projected, ray)
    np.testing.assert_allclose(out[:, 2], -1.73, atol=1e-9)
    np.testing.assert_allclose(np.cross(out, ray), 0.0, atol=1e-9)  # on its ray


@pytest.mark.slow
def test_cli_grid_seeding_and_a_bad_rate(tmp_path, scan):
    """`sapcu upsample-scan --seeding grid` with the shipped networks writes 4n points (a .bin:
    4 columns; a .pcd: with the ring field); a rate that is not a whole number of beams is one
    line on stderr, exit 2."""
    import subprocess
    import sys

    src, out = tmp_path / "scan.bin", tmp_path / "out.bin"
    scan.tofile(src)
    run = lambda *a: subprocess.run(  # noqa: E731
        [sys.executable, "-m", "pipeline.app.cli", "upsample-scan", src, "-o", out, "--seeding", "grid", *a],
        capture_output=True,
        text=True,
        timeout=300,
    )
    r = run("-r", "4")
    assert r.returncode == 0, r.stderr
    got = np.fromfile(out, np.float32).reshape(-1, 4)
    assert len(got) == 4 * len(scan) and np.isfinite(got).all()
    assert np.median(SCENE.distance(got[len(scan) :, :3])) < 0.02  # the learned networks, not the oracle
    r = run("-r", "2.5")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "whole number" in r.stderr
    out = tmp_path / "out.pcd"  # run reads out when called; a format with fields: the beams as ring
    r = run("-r", "4")
    assert r.returncode == 0, r.stderr
    from replay.scanfiles import read_scan

    back = read_scan(str(out))
    assert back.fields[-1] == "ring" and len(back.points) == len(got)
    np.testing.assert_array_equal(back.points[:, :4], got)  # the same points as the .bin
    np.testing.assert_array_equal(back.points[: len(scan), 4] % 4, 3)


@pytest.mark.parametrize("n", [0, 150, 600, 1000])
def test_the_exact_count_takes_seeds_on_rays_without_a_return_last(n):
    """choose: n seeds (all of them when n exceeds them), the smallest keys first, and a seed the
    model expects no return on only once every other seed is taken."""
    rng = np.random.default_rng(n)
    key = rng.random(1000) * 2
    err = np.where(rng.random(1000) < 0.3, np.inf, rng.random(1000))
    got = choose(key, n, err)
    assert len(got) == min(n, 1000) and np.all(np.diff(got) > 0)
    finite = np.flatnonzero(np.isfinite(err))
    if n <= len(finite):
        assert set(got) == set(finite[np.argsort(key[finite])[:n]])
    else:
        empty = np.flatnonzero(~np.isfinite(err))
        assert set(got) == set(finite) | set(empty[np.argsort(key[empty])[: n - len(finite)]])
    assert set(choose(key, n)) == set(np.argsort(key)[:n])  # no errors: the keys alone


def _constant_context(residual: float):
    """A ContextProjector whose every ray holds a return at exp(residual) x the chord's range."""
    import torch

    from pipeline.method.scan.context import ContextNet, ContextProjector

    net = ContextNet()
    out = net.head[-1]
    with torch.no_grad():
        out.weight.zero_()
        bias = out.bias.view(2, net.spec.sub_rows, 3)
        bias[..., 0] = residual / net.spec.residual_scale
        bias[..., 1] = 5.0  # return log-odds
        bias[..., 2] = 0.0  # expected error 1 m
    return ContextProjector(net, device="cpu")


def test_with_a_context_model_a_hole_seed_keeps_its_start_and_the_others_take_its_range(scan):
    """The context model gives the range of the seeds between two rings; above the top ring (a
    hole: no ring on the far side) the seed keeps its start, the near surface's range, which
    measured better than the model's there (docs/scan_context.md)."""
    cfg = ScanConfig(rate=4, seeding="grid")
    plain = upsample_scan(scan, cfg, _constant_context(0.0)).points[len(scan) :, :3]
    far = upsample_scan(scan, cfg, _constant_context(np.log(1.1))).points[len(scan) :, :3]
    assert len(plain) == len(far) == 3 * len(scan)
    ratio = np.linalg.norm(far, axis=1) / np.linalg.norm(plain, axis=1)
    above = elevation_deg(plain) > TOP + 0.1 * STEP
    between = elevation_deg(plain) < TOP - 0.1 * STEP
    assert above.sum() > 100 and between.sum() > 1000
    assert np.allclose(ratio[above], 1.0, atol=1e-6)
    assert np.median(np.abs(ratio[between] - 1.1)) < 1e-3
