"""`sapcu upsample` end to end on real files, and one clear line for every kind of bad input."""

import subprocess
import sys

import numpy as np
import pytest

from pipeline.method.common.io import read_points, write_points
from pipeline.synthetic.surfaces import Sphere


def sapcu(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "pipeline.app.cli", *map(str, args)], capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture(scope="module")
def sphere_xyz(tmp_path_factory):
    path = tmp_path_factory.mktemp("in") / "sphere.xyz"
    np.savetxt(path, Sphere().sample_poisson(512, seed=0), fmt="%.6f")
    return path


@pytest.mark.parametrize("suffix", [".xyz", ".npy", ".bin", ".ply", ".pcd"])
def test_formats_round_trip(tmp_path, suffix):
    pts = np.random.default_rng(0).normal(size=(100, 4)).astype(np.float32)
    path = tmp_path / f"cloud{suffix}"
    write_points(path, pts)
    back = read_points(path)
    np.testing.assert_allclose(back[:, :3], pts[:, :3], atol=1e-5)
    if suffix in (".npy", ".bin", ".ply", ".pcd"):
        np.testing.assert_allclose(back[:, 3], pts[:, 3], atol=1e-5)


def test_upsample_oracle_cli(tmp_path, sphere_xyz):
    out = tmp_path / "out.ply"
    r = sapcu("upsample", sphere_xyz, "-r", "2.5", "-o", out, "--oracle", "sphere")
    assert r.returncode == 0, r.stderr
    pts = read_points(out)
    assert len(pts) == int(2.5 * 512)
    assert Sphere().distance(pts).max() < 1e-4
    # one timing line per stage
    assert "seeds" in r.stdout and "outliers" in r.stdout and "thin" in r.stdout


def _bad_inputs(tmp_path):
    empty = tmp_path / "empty.xyz"
    empty.write_text("")
    nan = tmp_path / "nan.xyz"
    pts = np.random.default_rng(0).normal(size=(50, 3))
    pts[7, 1] = np.nan
    np.savetxt(nan, pts)
    few = tmp_path / "few.xyz"
    np.savetxt(few, np.random.default_rng(0).normal(size=(5, 3)))
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(b"\x00\x01not a ply at all")
    odd_bin = tmp_path / "odd.bin"
    odd_bin.write_bytes(b"\x00" * 18)
    text = tmp_path / "words.xyz"
    text.write_text("hello world foo\n")
    good = tmp_path / "good.xyz"
    np.savetxt(good, Sphere().sample_poisson(128, seed=1))
    return {
        "missing file": ([tmp_path / "nope.xyz"], "no such file"),
        "unknown format": ([tmp_path / "cloud.abc"], "unknown point-cloud format"),
        "empty cloud": ([empty], "empty"),
        "NaN rows": ([nan], "NaN"),
        "fewer than M points": ([few], "at least 10"),
        "garbage ply": ([garbage], ""),
        "truncated bin": ([odd_bin], "KITTI"),
        "text not numbers": ([text], "cannot read"),
        "rate below 1": ([good, "-r", "0.5"], "rate"),
    }


@pytest.mark.parametrize(
    "case",
    [
        "missing file",
        "unknown format",
        "empty cloud",
        "NaN rows",
        "fewer than M points",
        "garbage ply",
        "truncated bin",
        "text not numbers",
        "rate below 1",
    ],
)
def test_bad_input_one_line_nonzero_exit(tmp_path, case):
    args, needle = _bad_inputs(tmp_path)[case]
    extra = [] if "-r" in map(str, args) else ["-r", "4"]
    r = sapcu("upsample", *args, *extra, "-o", tmp_path / "out.xyz", "--oracle", "sphere")
    assert r.returncode != 0
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert needle.lower() in lines[0].lower()
    assert not (tmp_path / "out.xyz").exists()


def test_missing_model_is_one_line(tmp_path, sphere_xyz):
    r = sapcu("upsample", sphere_xyz, "-o", tmp_path / "o.xyz", "--model", tmp_path / "none.pt")
    assert r.returncode == 2 and "no model file" in r.stderr and "Traceback" not in r.stderr
