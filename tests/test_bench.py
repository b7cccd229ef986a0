"""Benchmarks inside the product: metrics, protocols and the `sapcu bench` commands.

Synthetic data only (a meshed sphere as a fake PU-GAN folder, a flat-ground multi-ring scan as
a fake KITTI folder); one test compares with the reference scorer when ../shared exists.
"""

from __future__ import annotations

import importlib.util
import json
import os
import resource
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.app import cli
from pipeline.bench import lidar, objects
from pipeline.bench.metrics import MeshDistance, lidar_scores, object_scores

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
H = 1.73  # m, sensor height above the synthetic ground


# ------------------------------------------------------------------------------ fixtures
def square_mesh(z=0.0, n=11, size=1.0):
    """Grid triangulation of [0,size]^2 at height z: vertices (n*n,3), triangles."""
    g = np.linspace(0, size, n)
    X, Y = np.meshgrid(g, g, indexing="ij")
    V = np.c_[X.ravel(), Y.ravel(), np.full(n * n, z)]
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    T = np.r_[np.c_[a, a + n, a + 1], np.c_[a + 1, a + n, a + n + 1]]
    return V, T


def ground_scan(n_rings=64, az_step=1.0, el_top=-3.0, el_step=0.3, jitter=True):
    """KITTI-ordered (N,4) float32 scan of flat ground H below the sensor: ring by ring, top ring
    first, azimuth running 0 -> 360 deg. With jitter each ring starts 0.1, 359.9, 0.3, ... deg
    (the first-point jitter the ring estimation must ignore)."""
    az = np.arange(0.0, 360.0, az_step) + 0.1
    if jitter:
        az = np.r_[az[0], 359.9, az[1:]]
    rows = []
    for k in range(n_rings):
        el = np.radians(el_top - k * el_step)
        d = H / np.tan(-el)
        phi = np.radians(az)
        refl = np.full(len(az), k / n_rings)
        rows.append(np.c_[d * np.cos(phi), d * np.sin(phi), np.full(len(az), -H), refl])
    return np.concatenate(rows).astype(np.float32), len(az)


@pytest.fixture(scope="module")
def fake_kitti(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    (root / "kitti" / "full").mkdir(parents=True)
    scan, _ = ground_scan()
    scan.tofile(root / "kitti" / "full" / "000000.bin")
    return root


# ------------------------------------------------------------------------------ object metrics
def test_cd_hd_zero_for_identical_sets_and_invariant_to_scale_and_shift():
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(500, 3))
    mesh = MeshDistance(*square_mesh())
    r, _ = object_scores(gt, gt, mesh)
    assert r["CD"] == 0 and r["HD"] == 0
    r, _ = object_scores(3.0 * gt + [5, -2, 1], gt, mesh)  # each set goes to its own unit sphere
    assert r["CD"] < 1e-20 and r["HD"] < 1e-20


def test_cd_hd_hand_computed_case():
    # Both sets have centroid 0 and furthest point 1, so the unit-sphere step leaves them alone.
    gt = np.array([[-1.0, 0, 0], [1.0, 0, 0]])
    pred = np.array([[-1.0, 0, 0], [1.0, 0, 0], [0.0, 0, 0]])
    r, _ = object_scores(pred, gt, MeshDistance(*square_mesh()))
    # d_pg (squared) = 0, 0, 1 -> mean 1/3, max 1; d_gp = 0, 0. Sums, no 1/2.
    assert r["CD"] == pytest.approx(1 / 3) and r["HD"] == pytest.approx(1.0)
    assert r["n_pred"] == 3 and r["n_gt"] == 2


def test_p2f_is_euclidean_distance_to_the_mesh_in_the_mesh_frame():
    mesh = MeshDistance(*square_mesh())
    above = np.c_[np.random.default_rng(1).uniform(0.1, 0.9, (50, 2)), np.full(50, 0.1)]
    r, d = object_scores(above, above, mesh)
    assert np.allclose(d, 0.1, atol=1e-6) and r["P2F"] == pytest.approx(0.1, abs=1e-6)
    _, d = object_scores(np.array([[2.0, 0.5, 0.0], [0.5, 0.5, -0.3]]), above, mesh)
    assert np.allclose(d, [1.0, 0.3], atol=1e-6)  # off the edge: to the edge; below: straight up


# ------------------------------------------------------------------------------ LiDAR metrics
def test_lidar_scores_offset_plane_and_copies():
    V, T = square_mesh(n=51)
    mesh = MeshDistance(V, T)
    sparse = V[::8]
    exact = lidar_scores(V.copy(), V, sparse, mesh)
    assert exact["acc_mean"] == 0 and exact["comp_mean"] == 0 and exact["sf@0.05"] == 1.0
    assert exact["new_frac"] == pytest.approx(1 - len(sparse) / len(V))
    lifted = lidar_scores(V + [0, 0, 0.07], V, sparse, mesh)
    assert lifted["acc_mean"] == pytest.approx(0.07, abs=1e-6)
    assert lifted["comp_mean"] == pytest.approx(0.07, abs=1e-9)
    assert lifted["acc_prec@0.05"] == 0 and lifted["acc_prec@0.1"] == 1
    assert lifted["sf@0.05"] == 0 and lifted["sf@0.1"] == 1 and lifted["new_frac"] == 1
    copy = lidar_scores(sparse.copy(), V, sparse, mesh)
    assert copy["new_n"] == 0 and np.isnan(copy["new_acc_mean"]) and copy["acc_mean"] == 0


# ------------------------------------------------------------------------------ LiDAR protocol
def test_ring_estimation_full_scan_and_fov_crop():
    scan, per_ring = ground_scan(n_rings=64)
    ring = lidar.estimate_rings(scan[:, :3].astype(np.float64))
    assert ring.max() + 1 == 64
    assert np.array_equal(np.bincount(ring), np.full(64, per_ring))
    # A camera-FOV crop (|azimuth| <= 41 deg) of the first 46 rings, order preserved.
    phi = np.degrees(np.arctan2(scan[:, 1], scan[:, 0])) % 360
    crop = scan[((phi <= 41) | (phi >= 319)) & (np.arange(len(scan)) < 46 * per_ring)]
    assert lidar.estimate_rings(crop[:, :3].astype(np.float64)).max() + 1 == 46


def test_ring_estimation_is_not_fooled_by_first_point_jitter():
    scan, _ = ground_scan(n_rings=5, jitter=True)
    ring = lidar.estimate_rings(scan[:, :3].astype(np.float64))
    assert ring.max() + 1 == 5  # naive "every backwards jump" would give 10


def test_beams_keeps_every_eighth_ring_and_random_an_eighth_in_range():
    scan, per_ring = ground_scan(n_rings=64)
    scan[:5, :3] *= 100.0  # out of range (> 50 m): never sparse, never GT
    xyz = scan[:, :3].astype(np.float64)
    ring = lidar.estimate_rings(xyz)
    rows = lidar.sparse_rows(xyz, "beams", ring)
    assert set(np.unique(ring[rows])) == set(range(0, 64, 8))
    assert len(rows) == 8 * per_ring - 5 and not np.isin(np.arange(5), rows).any()
    rnd = lidar.sparse_rows(xyz, "random")
    n_in = int(lidar.in_range(xyz).sum())
    assert len(rnd) == round(n_in / 8) and np.all(np.diff(rnd) > 0) and lidar.in_range(xyz[rnd]).all()


def test_gt_mesh_keeps_flat_ground_and_drops_a_depth_jump():
    scan, per_ring = ground_scan(n_rings=8, jitter=False)
    xyz = scan[:, :3].astype(np.float64)
    ring = lidar.estimate_rings(xyz)
    T = lidar.candidate_triangles(xyz, ring)
    keep, parts = lidar.triangle_tests(xyz, T, ring)
    assert keep.all()  # flat ground: every triangle kept
    # Push a run of ring-3 points 1.6x further along their rays (an occlusion edge).
    moved = np.nonzero(ring == 3)[0][90:100]
    xyz2 = xyz.copy()
    xyz2[moved] *= 1.6
    keep2, parts2 = lidar.triangle_tests(xyz2, T, ring)
    touches = np.isin(T, moved).any(1) & ~np.isin(T, moved).all(1)
    assert touches.any() and not keep2[touches].any() and not parts2["jump_ok"][touches].any()
    assert keep2[~np.isin(T, moved).any(1)].all()  # the rest of the ground stays
    V, Tk = lidar.build_gt_mesh(xyz2, ring)
    assert len(V) == len(xyz2) and len(Tk) == (~touches).sum() and not np.isin(Tk, moved).any()


# ------------------------------------------------------------------------------ commands
def test_cli_missing_data_dir_is_one_line_and_exit_2(tmp_path, capsys):
    for sub in ("objects", "lidar"):
        code = cli.main(["bench", sub, "--data", str(tmp_path / "nope"), "--methods", "midpoint"])
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1 and "does not exist" in err
    code = cli.main(["bench", "objects", "--data", str(tmp_path), "--methods", "midpoint"])
    assert code == 2 and "no PU-GAN split" in capsys.readouterr().err


def test_bench_objects_midpoint_on_a_fake_split(fake_pugan, tmp_path, capsys):
    out, js = tmp_path / "out", tmp_path / "res.json"
    code = cli.main(
        [
            "bench",
            "objects",
            "--data",
            str(fake_pugan),
            "--rates",
            "4",
            "--methods",
            "midpoint",
            "--out",
            str(out),
            "--json",
            str(js),
        ]
    )
    assert code == 0
    table = capsys.readouterr().out
    # the reference file has no shape 'ball': no Grad-PU row rather than the 14 shapes' figures
    assert "| 4x | midpoint |" in table and "| ball |" in table and "Grad-PU" not in table
    pred = np.loadtxt(out / "midpoint_4x" / "ball.xyz")
    assert pred.shape == (8192, 3)
    res = json.loads(js.read_text())["runs"]["midpoint_4x"]
    shape = res["per_shape"]["ball"]
    assert shape["count_ok"] and shape["seconds"] > 0
    # midpoints of sphere samples sit just inside the (faceted) sphere: small P2F; densifying
    # lowers CD against the GT below that of the sparse input itself
    assert 0 < shape["P2F"] < 0.02
    p = fake_pugan / "pugan"
    sparse, _ = object_scores(
        np.loadtxt(p / "input_2048" / "ball.xyz"),
        np.loadtxt(p / "gt_4x" / "ball.xyz"),
        MeshDistance.from_file(p / "meshes" / "ball.off"),
    )
    assert 0 < shape["CD"] < 0.9 * sparse["CD"]


def test_reference_rows_are_the_means_over_the_shapes_asked(tmp_path):
    ref = tmp_path / "reference.json"
    per = {"a": dict(CD=1e-4, HD=1e-3, P2F=2e-3), "b": dict(CD=3e-4, HD=3e-3, P2F=4e-3)}
    ref.write_text(json.dumps({"runs": {"gradpu_4x": {"per_shape": per}}}))
    rows = objects.reference_rows(["a", "b"], ref)
    assert set(rows) == {"gradpu_4x"}  # no 16x figures in this file, and not the 14 shapes
    assert np.allclose([rows["gradpu_4x"][k] for k in ("CD", "HD", "P2F")], [0.2, 2.0, 3.0])
    assert rows["gradpu_4x"]["per_shape"] == per
    assert objects.reference_rows(["a", "c"], ref) == {}  # 'c' not covered: no row at all
    fourteen = [f"s{i}" for i in range(14)]  # no per-shape figures: docs/benchmarks.md's own rows
    assert objects.reference_rows(fourteen, ref)["gradpu_16x"]["CD"] == objects.GRADPU_ROWS[16]["CD"]


REFERENCE_DEV = SHARED / "bench" / "objects" / "reference_dev.json"


@pytest.mark.skipif(not ((SHARED / "data" / "pugan").is_dir() and REFERENCE_DEV.is_file()), reason="needs ../shared")
def test_splits_partition_the_dev_shapes_and_the_reference_file_covers_them():
    root = objects.pugan_dir(SHARED / "data")
    tune, report = objects.split_shapes(root, "tune"), objects.split_shapes(root, "report")
    assert not set(tune) & set(report) and sorted(tune + report) == objects.dev_shapes(root)
    # over all 14 the per-shape file gives docs/benchmarks.md's table rows back
    rows = objects.reference_rows(objects.split_shapes(root, "all"), REFERENCE_DEV)
    for rate, g in objects.GRADPU_ROWS.items():
        assert all(abs(rows[f"gradpu_{rate}x"][k] - g[k]) < 1.5e-3 for k in ("CD", "HD", "P2F"))
    assert len(objects.reference_rows(report, REFERENCE_DEV)["gradpu_4x"]["per_shape"]) == 7


def test_split_or_set_the_data_cannot_serve_is_one_line_and_exit_2(fake_pugan, capsys):
    base = ["bench", "objects", "--data", str(fake_pugan), "--rates", "4", "--methods", "midpoint"]
    for extra, needle in (
        (["--split", "report"], "split report needs shape(s) camel"),
        (["--set", "no_such=1"], "scalar UpsampleConfig field"),
        (["--set", "band=1"], "scalar UpsampleConfig field"),  # a tuple field
        (["--set", "graph_oversample=lots"], "not a float"),
        (["--set", "with_input=maybe"], "not a bool"),
    ):
        assert cli.main(base + extra) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and needle in err, err


def test_config_overrides_cast_to_each_fields_type():
    from pipeline.bench.commands import config_overrides

    got = config_overrides(["plane_tau=0.3", "outlier_k=12", "with_input=false", "thinning=fps"])
    assert got == dict(plane_tau=0.3, outlier_k=12, with_input=False, thinning="fps")
    assert type(got["outlier_k"]) is int


def test_wrong_point_count_is_flagged(fake_pugan, tmp_path):
    def short(x, r):
        return x[:100], {}

    res = objects.run_objects(fake_pugan, [4], {"short": short}, tmp_path, log=lambda s: None)
    assert not res["runs"]["short_4x"]["mean"]["all_counts_ok"]
    assert "WRONG POINT COUNT" in objects.format_table(res)


def test_bench_lidar_baselines_pred_dir_and_emit_inputs(fake_kitti, tmp_path, capsys):
    out, js = tmp_path / "out", tmp_path / "res.json"
    code = cli.main(
        [
            "bench",
            "lidar",
            "--data",
            str(fake_kitti),
            "--methods",
            "sparse",
            "midpoint",
            "--protocols",
            "beams",
            "--out",
            str(out),
            "--json",
            str(js),
        ]
    )
    assert code == 0
    summ = {s["method"]: s for s in json.loads(js.read_text())["summary"]}
    assert summ["sparse"]["acc_mean"] == 0 and summ["sparse"]["new_frac"] == 0
    assert summ["midpoint"]["ratio"] == 8.0
    assert summ["midpoint"]["new_acc_mean"] < 0.01  # midpoints of ground points lie on the ground
    assert summ["midpoint"]["comp_rec@0.1"] > summ["sparse"]["comp_rec@0.1"]
    # The written outputs, scored as external predictions, give the same figures.
    code = cli.main(
        [
            "bench",
            "lidar",
            "--data",
            str(fake_kitti),
            "--methods",
            "--protocols",
            "beams",
            "--pred-dir",
            f"mid={out / 'midpoint'}",
            "--json",
            str(js),
        ]
    )
    assert code == 0
    again = json.loads(js.read_text())["summary"][0]
    assert again["method"] == "mid" and again["sf@0.1"] == summ["midpoint"]["sf@0.1"]
    code = cli.main(["bench", "lidar", "--data", str(fake_kitti), "--emit-inputs", str(tmp_path / "in")])
    man = json.loads((tmp_path / "in" / "manifest.json").read_text())["inputs"]
    sp = np.fromfile(tmp_path / "in" / "full_000000_beams.bin", np.float32).reshape(-1, 4)
    assert code == 0 and len(man) == 2 and man[0]["n_points"] == len(sp) and sp[:, 3].max() > 0
    capsys.readouterr()
    code = cli.main(["bench", "lidar", "--data", str(fake_kitti), "--methods", "--pred-dir", f"x={tmp_path}"])
    assert code == 2 and "no prediction" in capsys.readouterr().err


@pytest.mark.skipif(not (SHARED / "bench" / "objects" / "score.py").exists(), reason="no ../shared")
def test_object_metrics_match_the_reference_scorer():
    spec = importlib.util.spec_from_file_location("ref_score", SHARED / "bench" / "objects" / "score.py")
    ref = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ref)
    root = SHARED / "data" / "pugan"
    pred = ref.load_points(str(root / "gt_16x" / "m32.xyz"))[::3]  # any cloud near the surface
    gt = ref.load_points(str(root / "gt_4x" / "m32.xyz"))
    mesh_path = str(root / "meshes" / "m32.off")
    want, want_p2f = ref.evaluate(pred, gt, mesh_path)
    got, got_p2f = object_scores(pred, gt, MeshDistance.from_file(mesh_path))
    assert np.array_equal(got_p2f, want_p2f)
    for k in ("CD", "HD", "P2F", "P2F_std", "n_pred", "n_gt"):
        assert got[k] == want[k], k


def test_run_lidar_reports_stage_timings_and_peak_memory(fake_kitti):
    from pipeline.method.scan.baselines import lidar_midpoint

    took = []

    def staged(rows):  # a method that reports its own stages, as ScanResult.timings does
        t0 = time.perf_counter()
        pred = lidar_midpoint(rows[:, :3].astype(np.float64))
        took.append(time.perf_counter() - t0)
        # raise the process's RSS high-water mark by >= 64 MiB: a buffer touched page by page,
        # as large as the gap between the mark and the RSS now, plus 64 MiB
        rss_now = os.sysconf("SC_PAGE_SIZE") * int(Path("/proc/self/statm").read_text().split()[1]) / 2**20
        gap = max(0.0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - rss_now)
        np.ones(int((gap + 64) * 2**20) // 8).sum()
        return pred, {"midpoints+fps": took[-1]}

    res = lidar.run_lidar(fake_kitti, ["random"], {"staged": staged}, log=lambda s: None)
    s = res["summary"][0]
    # the stage times the method measured itself, averaged over the scans; the RSS growth it caused
    assert len(took) == len(res["per_scan"]) >= 1
    assert s["stage_seconds"]["midpoints+fps"] == pytest.approx(np.mean(took), rel=1e-9)
    assert s["peak_rss_growth_mib"] >= 48 and s["peak_rss_mib"] >= s["peak_rss_growth_mib"]
    assert res["per_scan"][0]["n_rings"] == 64
    assert "random / staged: midpoints+fps" in lidar.format_table(res)


@pytest.mark.slow
def test_bench_speed_times_stages_against_midpoint(fake_kitti, tmp_path, capsys):
    """`sapcu bench speed` at a scan's full resolution: every stage timed, the midpoint baseline
    in the same run, and the new points' distance to the scan's own surface (flat ground: ~0)."""
    js = tmp_path / "speed.json"
    code = cli.main(["bench", "speed", "--data", str(fake_kitti), "--repeat", "1", "--json", str(js)])
    assert code == 0
    row = json.loads(js.read_text())["rows"][0]
    n = row["n_in"]
    assert row["scan"] == "full/000000" and row["n_out"] == 8 * n
    for stage in ("rings", "triangles", "seeds", "encode", "f_n+f_d", "outliers", "thin"):
        assert row["stages"][stage] > 0, stage
    # the stages are parts of the timed run: together no longer than its total
    assert sum(row["stages"][k] for k in row["stages"] if k != "total") <= row["seconds"] * (1 + 1e-6)
    assert row["midpoint_seconds"] > 0 and row["ratio"] == pytest.approx(row["seconds"] / row["midpoint_seconds"])
    assert row["surface_mean"] < 0.02 and row["peak_rss_mib"] > 0
    assert "sapcu / midpoint" in capsys.readouterr().out


def test_bench_lidar_interp_is_the_range_image_baseline(fake_kitti, tmp_path):
    """`interp`: the product's seeds left on the input's triangles. On flat ground the chords are
    the surface, so its new points are exact and, unlike midpoint's, fill between the rings."""
    js = tmp_path / "res.json"
    code = cli.main(
        [
            "bench",
            "lidar",
            "--data",
            str(fake_kitti),
            "--methods",
            "interp",
            "midpoint",
            "--protocols",
            "beams",
            "--json",
            str(js),
        ]
    )
    assert code == 0
    summ = {s["method"]: s for s in json.loads(js.read_text())["summary"]}
    assert summ["interp"]["ratio"] == 8.0 and summ["interp"]["new_acc_mean"] < 1e-3
    assert summ["interp"]["comp_rec@0.1"] > summ["midpoint"]["comp_rec@0.1"]


def test_direction_oracle_interpolates_the_input_range_at_each_missing_points_own_direction():
    """A scan whose range grows linearly with the ring (10 m + 0.5 m per ring, the same all
    round): the oracle is exact wherever linear interpolation is (along a ring under random,
    between kept rings under beams) and copies the nearest kept ring beyond the outermost one."""
    az = np.radians(np.arange(0.0, 360.0, 1.0) + 0.1)
    rows = []
    for k in range(64):
        el, r = np.radians(2.0 - 0.4 * k), 10.0 + 0.5 * k
        rows.append(np.c_[r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), np.full(len(az), r * np.sin(el))])
    xyz = np.concatenate(rows)
    ring = lidar.estimate_rings(xyz)
    assert ring.max() == 63
    rng = np.linalg.norm(xyz, axis=1)
    for proto in ("beams", "random"):
        idx = lidar.sparse_rows(xyz, proto, ring)
        pred = lidar.direction_oracle(xyz, ring, idx)
        assert len(pred) == len(xyz) and np.array_equal(pred[: len(idx)], xyz[idx])
        missing = np.setdiff1d(np.arange(len(xyz)), idx)  # in index order, as the oracle adds them
        new = pred[len(idx) :]
        got = np.linalg.norm(new, axis=1)
        assert np.allclose(new / got[:, None], xyz[missing] / rng[missing, None])  # each point's own direction
        want = rng[missing] if proto == "random" else 10.0 + 0.5 * np.minimum(ring[missing], 56)
        assert np.allclose(got, want), proto


def test_bench_lidar_scores_the_direction_oracle_as_a_reference(fake_kitti, tmp_path):
    from pipeline.bench.commands import LIDAR_REFERENCES

    assert LIDAR_REFERENCES == tuple(lidar.REFERENCES)  # the CLI's choices are the registry's
    js = tmp_path / "res.json"
    args = ["bench", "lidar", "--data", str(fake_kitti), "--protocols", "beams", "--json", str(js)]
    assert cli.main(args + ["--methods", "sparse", "--references", "oracle_direction"]) == 0
    summ = {s["method"]: s for s in json.loads(js.read_text())["summary"]}
    assert summ["oracle_direction"]["comp_rec@0.1"] > summ["sparse"]["comp_rec@0.1"]
    assert summ["oracle_direction"]["new_acc_mean"] < 0.05  # flat ground between rings 2.4 deg apart


def test_bench_lidar_seed_redraws_the_scan_paths_seeds(fake_kitti, tmp_path):
    """--seed: the same seed gives the same points, another seed another draw of as many."""

    def run(seed: int, out: str) -> np.ndarray:
        args = ["bench", "lidar", "--data", str(fake_kitti), "--methods", "interp", "--protocols", "random"]
        assert cli.main(args + ["--seed", str(seed), "--out", str(tmp_path / out)]) == 0
        return np.load(tmp_path / out / "interp" / "full_000000_random.npy")

    a, again, b = run(0, "a"), run(0, "again"), run(1, "b")
    assert np.array_equal(a, again)
    assert len(a) == len(b) and not np.array_equal(np.sort(a, axis=0), np.sort(b, axis=0))


# ------------------------------------------------------------------------------ other rates, simulated sensors
def test_bench_lidar_default_is_the_kitti_8x_protocol_and_rate_changes_it(fake_kitti, tmp_path):
    """Without --rate the protocol is KITTI's 8x (UP): random keeps round(M / 8) of the M in-range
    points and every method writes 8x; --rate 4 keeps a quarter and writes 4x."""
    js = tmp_path / "res.json"
    args = ["bench", "lidar", "--data", str(fake_kitti), "--methods", "midpoint", "--json", str(js)]
    got = {}
    for extra, want in (([], lidar.UP), (["--rate", "4"], 4)):
        assert cli.main(args + extra) == 0
        res = json.loads(js.read_text())
        assert res["meta"]["up"] == want and res["meta"]["source"] == "kitti"
        rows = {r["protocol"]: r for r in res["per_scan"]}
        assert rows["random"]["n_sparse"] == round(rows["random"]["n_gt"] / want)
        assert (
            rows["beams"]["n_rings"] == 64 and rows["beams"]["n_sparse"] == rows["beams"]["n_gt"] * (64 // want) // 64
        )
        assert all(r["ratio"] == want for r in res["per_scan"])
        got[want] = rows
    assert lidar.UP == 8 and got[8]["beams"]["n_sparse"] < got[4]["beams"]["n_sparse"]


def test_simulated_scans_are_column_major_sweeps_with_their_lasers_as_rings():
    """SimulatedScans: each frame column by column (the ring changes from row to row), holding
    the laser-by-laser sweep's points and lasers, fixed by the seeds (two loads are equal)."""
    from replay.sensors import sensor_profile

    sensor = sensor_profile("vlp16", fov_deg=(-30.0, 30.0))
    src = lidar.SimulatedScans(sensor, "vlp16", 1)
    assert src.names == ["vlp16/000000"]
    rows, ring = src.load("vlp16/000000")
    again, _ = src.load("vlp16/000000")
    sweep, laser = src.drive.sweep(0)
    assert np.array_equal(rows, again) and len(rows) == len(sweep) and set(ring) == set(range(16))
    assert np.mean(np.diff(ring) != 0) > 0.9 and np.mean(np.diff(laser) != 0) < 0.01
    order = np.lexsort((*sweep.T[:3], laser))
    assert np.array_equal(sweep[order], rows[np.lexsort((*rows.T[:3], ring))])
    assert np.array_equal(laser[order], np.sort(ring))


def test_bench_lidar_sensor_vlp16_at_4x_end_to_end(tmp_path, capsys):
    """`bench lidar --sensor vlp16 --rate 4`: simulated column-major VLP-16 sweeps (a 60 deg
    window, one frame, so it takes seconds), no --data: beams keeps rings 0, 4, 8, 12 of 16,
    random a quarter; every method, the product's scan path given the ring column included,
    writes exactly 4x its input."""
    js = tmp_path / "res.json"
    args = ["bench", "lidar", "--sensor", "vlp16", "--rate", "4", "--frames", "1", "--sim-fov", "-30", "30"]
    code = cli.main(args + ["--methods", "sapcu", "interp", "sparse", "midpoint", "mls", "--json", str(js)])
    assert code == 0
    res = json.loads(js.read_text())
    assert (
        res["meta"]["up"] == 4 and res["meta"]["sensor"] == "vlp16" and res["meta"]["order"].startswith("column-major")
    )
    rows = {(r["protocol"], r["method"]): r for r in res["per_scan"]}
    assert len(rows) == 10 and {r["scan"] for r in rows.values()} == {"vlp16/000000"}
    for (proto, meth), r in rows.items():
        assert r["n_rings"] == 16 and r["ratio"] == (1.0 if meth == "sparse" else 4.0), (proto, meth)
    assert rows["random", "sparse"]["n_sparse"] == round(rows["random", "sparse"]["n_gt"] / 4)
    assert 0.2 < rows["beams", "sparse"]["n_sparse"] / rows["beams", "sparse"]["n_gt"] < 0.3  # 4 rings of 16
    assert rows["random", "sapcu"]["comp_rec@0.1"] > rows["random", "sparse"]["comp_rec@0.1"]
    assert "LiDAR 4x" in capsys.readouterr().out


@pytest.mark.parametrize(
    "extra, says",
    [
        (["--sensor", "hdl65e"], "unknown --sensor 'hdl65e'"),
        (["--sensor", "vlp16", "--rate", "1"], "--rate must be a whole number >= 2"),
        (["--sensor", "vlp16", "--rate", "0"], "--rate must be a whole number >= 2"),
        (["--sensor", "vlp16", "--data", "."], "not both"),
        (["--sensor", "vlp16", "--azimuth-step", "-1"], "--azimuth-step must be > 0"),
    ],
)
def test_bench_lidar_bad_sensor_or_rate_is_one_line_and_exit_2(extra, says, capsys):
    code = cli.main(["bench", "lidar", "--methods", "sparse"] + extra)
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and says in err, err
