"""The range-image protocol (KITTI 4x, 16 -> 64 beams, TULIP's metric): pixels, baselines and
metrics on a synthetic sphere; the same figures as the reference scorer on the dev scans."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.bench import rings16 as R

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
KITTI_FULL = SHARED / "data" / "kitti" / "full"
REF = SHARED / "bench" / "lidar" / "reference_rings16_dev.json"
needs_shared = pytest.mark.skipif(not (KITTI_FULL.is_dir() and REF.is_file()), reason="../shared dev data absent")


def sphere_scan(radius=10.0, cols=2048):
    """(64 * cols, 4) float32: one point at every row-centre elevation and azimuth, all at `radius`
    metres, ring by ring (a 64-beam scan of a sphere around the sensor)."""
    el = np.radians(np.arange(R.H) * R.VSTEP + R.FOV_DOWN)
    az = np.radians((np.arange(cols) + 0.5) * 360.0 / cols - 180.0)
    E, A = np.meshgrid(el, az, indexing="ij")
    xyz = radius * np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    return np.hstack([xyz, np.zeros((len(xyz), 1))]).astype(np.float32)


def test_pixels_rows_and_the_16_beam_input():
    scan = sphere_scan()
    row, col, r, v = R.pixels(scan[:, :3].astype(np.float64))
    assert v.all() and np.array_equal(np.unique(row), np.arange(64))
    # TULIP's binning truncates towards 0: column 512 takes both sides of phi = 0, column 256
    # (phi' = -90 deg exactly) never gets a point.
    assert np.array_equal(np.unique(col), np.setdiff1d(np.arange(R.W), [256]))
    sp = R.sparse_rows(scan)
    assert np.all(np.diff(sp) > 0)  # scan order kept
    assert set(np.unique(row[sp])) == set(range(0, 61, 4))  # rows 0, 4, ..., 60: 16 beams
    assert len(sp) == 16 * 2048


@pytest.mark.slow
def test_baselines_and_the_cost_of_an_empty_pixel():
    """On a sphere every row has the same range: both baselines are exact, and a prediction that
    adds nothing pays the whole range (10 m) in each of the 48 missing rows: MAE 7.5 m, less the
    column that TULIP's binning leaves empty."""
    scan = sphere_scan()
    gt = R.gt_image(scan[:, :3].astype(np.float64))
    assert np.all(gt[:, 256] == 0) and np.all(np.delete(gt, 256, axis=1) == pytest.approx(10.0))
    empty_cost = 7.5 * 1023 / 1024
    sx = scan[R.sparse_rows(scan), :3].astype(np.float64)
    for img in (R.linear_image(sx), R.nearest_image(sx)):
        s = R.score(img, gt)
        assert (
            s["MAE"] == pytest.approx(0.0, abs=1e-5)
            and s["IoU"] == pytest.approx(1.0, abs=1e-3)
            and s["empty_frac"] == 0
        )
    s = R.score(R.pred_image(sx, sx), gt)  # the input alone
    assert (
        s["MAE"] == pytest.approx(empty_cost) and s["empty_frac"] == 1.0 and s["mae_empty"] == pytest.approx(empty_cost)
    )
    assert s["P"] == pytest.approx(1.0, abs=1e-3) and s["R"] < 0.5  # the origin voxel aside, every pred voxel is in GT
    far = sx * 9.0  # 90 m: beyond 80 m, a prediction pixel is dropped
    assert R.score(R.pred_image(far, sx), gt)["MAE"] == pytest.approx(empty_cost)
    assert R.score(R.pred_image(np.vstack([far, sx * 1.1]), sx), gt)["MAE"] < empty_cost  # 11 m: kept


@pytest.mark.slow
@needs_shared
def test_same_figures_as_the_reference_scorer():
    ref = json.loads(REF.read_text())
    files = R.resolve_scans(SHARED / "data", None)
    assert [R.frame_name(f) for f in files] == ["full_000000", "full_000001"]
    res = R.run_rings16(files, {"nearest": "nearest", "linear": "linear"}, log=lambda s: None)
    res1 = R.run_rings16(files[:1], {"midpoint": R.midpoint_points}, log=lambda s: None)
    for row in res["rows"] + res1["rows"]:
        want = next(r for r in ref["rows"] if (r["scan"], r["method"]) == (row["scan"], row["method"]))
        assert row["n_sparse"] == want["n_sparse"]
        for k in ("MAE", "CD", "IoU", "P", "R", "F1"):
            assert row[k] == pytest.approx(want[k], rel=1e-9, abs=1e-12), (row["scan"], row["method"], k)
    # the mean over the two scans, as the reference scorer's own summary gives it
    for got in res["summary"]:
        want = next(s for s in ref["summary"] if s["method"] == got["method"])
        for k in ("MAE", "CD", "IoU", "P", "R", "F1"):
            assert got[k] == pytest.approx(want[k], rel=1e-9, abs=1e-12), (got["method"], k)


@pytest.mark.slow
@needs_shared
def test_cli_scores_a_pred_dir_and_rejects_a_bad_scan(cli, tmp_path):
    """The 16-beam input written by --emit-inputs, scored back as a prediction, is the
    input-only image; a missing scan is one line, exit 2."""

    def sapcu(*a):
        return cli("bench", "rings16", "--data", SHARED / "data", *a, timeout=300)

    p = sapcu("--scans", "full/000000", "--emit-inputs", tmp_path / "in")
    assert p.returncode == 0 and (tmp_path / "in" / "full_000000_rings16.bin").is_file(), p.stderr
    p = sapcu(
        "--scans",
        "full/000000",
        "--methods",
        "linear",
        "--pred-dir",
        f"input={tmp_path / 'in'}",
        "--json",
        tmp_path / "r.json",
    )
    assert p.returncode == 0, p.stderr
    res = json.loads((tmp_path / "r.json").read_text())
    inp = next(r for r in res["rows"] if r["method"] == "input")
    assert inp["empty_frac"] == 1.0 and inp["MAE"] == pytest.approx(inp["mae_empty"], rel=1e-6)
    # linear's row: the reference scorer's figures for full_000000, in the JSON and the table
    want = next(r for r in json.loads(REF.read_text())["rows"] if (r["scan"], r["method"]) == ("full_000000", "linear"))
    lin = next(r for r in res["rows"] if r["method"] == "linear")
    assert all(lin[k] == pytest.approx(want[k], rel=1e-9) for k in ("MAE", "CD", "IoU", "P", "R", "F1")), lin
    assert f"| linear | {want['MAE']:.3f} |" in p.stdout, p.stdout
    p = sapcu("--scans", "full/999999", "--methods", "linear")
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "full/999999" in p.stderr


@pytest.mark.slow
def test_scan_methods_sapcu_and_grid_on_the_sphere(tmp_path, capsys):
    """The bench's product methods (the shipped scan model) on a 64-beam scan of a 10 m sphere:
    4x the 16 x 2048 input points each; the grid seeding puts a point in every missing pixel
    at the sphere's range (sapcu_grid, interp_grid: no empty pixel, MAE < 5 cm, where an empty
    pixel costs 10 m), the range-image seeding fills part of them (MAE below the input alone's)."""
    from pipeline.app.cli import main

    (tmp_path / "kitti" / "full").mkdir(parents=True)
    sphere_scan().tofile(tmp_path / "kitti" / "full" / "000000.bin")
    js = tmp_path / "r.json"
    methods = ["sapcu", "sapcu_grid", "interp_grid"]
    assert main(["bench", "rings16", "--data", str(tmp_path), "--methods", *methods, "--json", str(js)]) == 0
    rows = {r["method"]: r for r in json.loads(js.read_text())["rows"]}
    assert set(rows) == set(methods)
    empty_cost = 7.5 * 1023 / 1024  # the input alone (test_baselines_and_the_cost_of_an_empty_pixel)
    for m, r in rows.items():
        assert r["n_pred"] == 4 * 16 * 2048, (m, r["n_pred"])
    for m in ("sapcu_grid", "interp_grid"):
        assert rows[m]["empty_frac"] < 0.01 and rows[m]["MAE"] < 0.05, rows[m]
    assert rows["sapcu"]["MAE"] < 0.5 * empty_cost and rows["sapcu"]["CD"] < 0.01, rows["sapcu"]
    assert "| sapcu_grid |" in capsys.readouterr().out
