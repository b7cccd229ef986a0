"""`sapcu upsample` end to end on real files, and one clear line for every kind of bad input."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.method.common.io import read_points, write_points
from pipeline.synthetic.surfaces import Sphere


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


@pytest.mark.slow
def test_upsample_oracle_cli(cli, tmp_path, sphere_xyz, mesh_distance):
    out = tmp_path / "out.ply"
    r = cli("upsample", sphere_xyz, "-r", "2.5", "-o", out, "--oracle", "sphere")
    assert r.returncode == 0, r.stderr
    pts = read_points(out)
    assert len(pts) == int(2.5 * 512)
    # On the unit sphere, measured on a triangle mesh of it (not by the oracle's closest_point):
    # every point within the mesh's chord sag, 768 of them new (not one of the 512 inputs).
    dist, sag = mesh_distance(Sphere().mesh(), pts)
    assert dist.max() < sag + 1e-4
    new = cKDTree(np.loadtxt(sphere_xyz)).query(pts)[0] > 1e-4
    assert new.sum() >= len(pts) - 512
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
        "garbage ply": ([garbage], "not a valid .ply file"),
        "truncated bin": ([odd_bin], "KITTI"),
        "text not numbers": ([text], "cannot read"),
        "rate below 1": ([good, "-r", "0.5"], "rate"),
    }


@pytest.mark.slow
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
def test_bad_input_one_line_nonzero_exit(cli, tmp_path, case):
    args, needle = _bad_inputs(tmp_path)[case]
    extra = [] if "-r" in map(str, args) else ["-r", "4"]
    r = cli("upsample", *args, *extra, "-o", tmp_path / "out.xyz", "--oracle", "sphere")
    assert r.returncode != 0
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert needle.lower() in lines[0].lower()
    assert not (tmp_path / "out.xyz").exists()


@pytest.mark.slow
def test_missing_model_is_one_line(cli, tmp_path, sphere_xyz):
    r = cli("upsample", sphere_xyz, "-o", tmp_path / "o.xyz", "--model", tmp_path / "none.pt")
    assert r.returncode == 2 and "no model file" in r.stderr and "Traceback" not in r.stderr
