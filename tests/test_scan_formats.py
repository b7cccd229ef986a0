"""Any spinning LiDAR's files (issue 24): nuScenes .pcd.bin (column-major, ring column), PCD with
any fields (ascii, binary, binary_compressed), organised clouds (rows are beams), Velodyne-driver
bags (ring, time), each written byte for byte as its published layout says (tests/format_writers.py),
read through the one dataset interface, upsampled with their rings; and every file that does not
fit its format refused with one line through the real CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from format_writers import (
    OUSTER_PC2,
    OUSTER_STEP,
    column_major,
    pc2_data,
    simulated_sweep,
    velodyne_pc2_data,
    velodyne_ring,
    write_nuscenes,
    write_pc2_bag,
    write_pcd,
)

from pipeline.errors import InputError
from pipeline.method.common.config import ScanConfig
from pipeline.method.scan.rangeimage import RangeImage, data_rings, elevation, scan_rings
from replay.datasets import Bag, BinFile, open_one
from replay.scanfiles import read_scan, scale_intensity
from replay.sensors import SENSORS, sensor_profile

BEAMS = 32


@pytest.fixture(scope="module")
def sweep():
    """A simulated HDL-32E sweep (1 deg steps: ~10k points), laser by laser, and each point's laser."""
    return simulated_sweep(sensor_profile("hdl32e", azimuth_step_deg=1.0))


@pytest.fixture(scope="module")
def nuscenes(sweep, tmp_path_factory):
    """The sweep as nuScenes stores it: column-major, intensity 0-255, rings counted from the bottom."""
    pts, laser = sweep
    order = column_major(pts, laser, 1.0)
    path = tmp_path_factory.mktemp("nus") / "sweep.pcd.bin"
    write_nuscenes(path, pts[order, :3], np.round(pts[order, 3] * 255), velodyne_ring(laser[order], BEAMS))
    return path, order


def test_nuscenes_sweep_reads_with_its_ring_column(sweep, nuscenes):
    pts, laser = sweep
    path, order = nuscenes
    ds = open_one(path)
    assert isinstance(ds, BinFile) and len(ds) == 1
    frame = ds.frame(0)
    assert frame.fields == ("x", "y", "z", "intensity", "ring") and frame.rings_from == "ring field"
    np.testing.assert_array_equal(frame.points[:, :3], pts[order, :3])  # column-major order kept
    np.testing.assert_allclose(frame.scan()[:, 3], np.round(pts[order, 3] * 255) / 255, atol=1e-6)  # 0..1
    np.testing.assert_array_equal(frame.rings(), BEAMS - 1 - laser[order])


def test_data_rings_rank_any_numbering_top_first(sweep):
    pts, laser = sweep
    xyz = pts[:, :3].astype(np.float64)
    bottom_first_sparse = 3 * (BEAMS - 1 - laser) + 7  # a driver's numbering, with gaps
    np.testing.assert_array_equal(data_rings(bottom_first_sparse, elevation(xyz)), laser)
    img = RangeImage.from_points(xyz, bottom_first_sparse)
    assert img.ring_source == "data"
    np.testing.assert_array_equal(img.ring, laser)
    assert RangeImage.from_points(xyz).ring_source == "firing order"


def test_column_major_sweep_with_rings_upsamples_as_the_firing_order_scan(sweep, nuscenes):
    """The column-major file, its ring column given, gives the same points as the same sweep in
    firing order (rings from the order): exact counts, the same new points."""
    from pipeline.method.scan.upsample import load_scan_projector, upsample_scan

    pts, _ = sweep
    cfg = ScanConfig(rate=4.0)
    projector = load_scan_projector(cfg)
    frame = open_one(nuscenes[0]).frame(0)
    given = upsample_scan(frame.scan(), cfg, projector, frame.rings())
    ordered = upsample_scan(np.column_stack([pts[:, :3], frame.scan()[np.argsort(nuscenes[1]), 3]]), cfg, projector)
    n = given.kept_input
    assert len(given.points) == int(np.floor(4.0 * n)) == len(ordered.points)
    assert (given.ring_source, ordered.ring_source) == ("data", "firing order")
    a, b = (np.unique(r.points, axis=0) for r in (given, ordered))
    np.testing.assert_array_equal(a, b)  # the same points, in another order


PCD_FIELDS = ("x", "y", "z", "intensity", "ring", "time")


def _pcd_columns(pts, laser, beams: int = BEAMS):
    n = len(pts)
    return {
        "x": pts[:, 0].astype(np.float32),
        "y": pts[:, 1].astype(np.float32),
        "z": pts[:, 2].astype(np.float32),
        "intensity": np.round(pts[:, 3] * 255).astype(np.float32),  # a Velodyne driver's 0-255
        "ring": velodyne_ring(laser, beams).astype(np.uint16),
        "time": (np.arange(n) * 1e-6).astype(np.float32),
    }


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_pcd_with_ring_and_time_in_each_encoding(tmp_path, sweep, data):
    pts, laser = sweep
    cols = _pcd_columns(pts, laser)
    path = tmp_path / f"scan_{data}.pcd"
    if data == "binary_compressed":  # LZF: written by pypcd4 (PCL's own compression)
        from pypcd4 import Encoding, PointCloud

        rec = np.column_stack([cols[k].astype(np.float64) for k in PCD_FIELDS])
        types = (np.float32,) * 4 + (np.uint16, np.float32)
        PointCloud.from_points(rec, PCD_FIELDS, types).save(path, encoding=Encoding.BINARY_COMPRESSED)
    else:
        write_pcd(path, cols, data)
    scan = read_scan(path)
    assert scan.fields == PCD_FIELDS and scan.rings_from == "ring field"
    np.testing.assert_array_equal(scan.points[:, :3], pts[:, :3])
    np.testing.assert_allclose(scan.points[:, 3], cols["intensity"] / 255, atol=1e-6)
    np.testing.assert_array_equal(scan.points[:, 4], cols["ring"])
    np.testing.assert_array_equal(scan.points[:, 5], cols["time"])


def test_pcd_header_is_pcl_s(tmp_path, sweep):
    pts, laser = sweep
    path = tmp_path / "scan.pcd"
    write_pcd(path, _pcd_columns(pts[:3], laser[:3]), "binary")
    head = path.read_bytes().split(b"DATA binary\n")[0].decode()
    assert head.splitlines()[1:6] == [
        "VERSION 0.7",
        "FIELDS x y z intensity ring time",
        "SIZE 4 4 4 4 2 4",
        "TYPE F F F F U F",
        "COUNT 1 1 1 1 1 1",
    ]
    assert path.stat().st_size == len(head) + len("DATA binary\n") + 3 * 22  # packed: 22 bytes a point


def organised(pts, laser, beams: int, step_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(H*W, 4) float32 grid (row = laser, column = azimuth step; NaN where no return), and the
    grid index of each point of pts."""
    width = int(round(360.0 / step_deg))
    col = np.round((np.degrees(np.arctan2(pts[:, 1], pts[:, 0])) % 360.0) / step_deg).astype(np.int64) % width
    grid = np.full((beams * width, 4), np.nan, np.float32)
    cell = laser * width + col
    grid[cell] = pts
    return grid, cell


def test_organised_cloud_rows_are_its_rings(tmp_path, sweep):
    """An Ouster-like organised PCD (HEIGHT = beams, no ring field): row r is ring r; pixels
    without a return are dropped after their rows gave the rings."""
    pts, laser = sweep
    grid, cell = organised(pts, laser, BEAMS, 1.0)
    path = tmp_path / "os.pcd"
    inten = np.nan_to_num(grid[:, 3] * 65535).astype(np.uint16)  # Ouster's 16-bit signal
    write_pcd(path, {"x": grid[:, 0], "y": grid[:, 1], "z": grid[:, 2], "intensity": inten}, "binary", height=BEAMS)
    frame = open_one(path).frame(0)
    assert frame.rings_from == "rows" and frame.fields == ("x", "y", "z", "intensity", "ring")
    keep = np.sort(cell)
    np.testing.assert_array_equal(frame.points[:, :3], grid[keep, :3])
    np.testing.assert_array_equal(frame.rings(), keep // (len(grid) // BEAMS))
    np.testing.assert_allclose(frame.scan()[:, 3], inten[keep] / 65535, atol=1e-6)


def test_velodyne_driver_bag_keeps_ring_and_time(tmp_path, sweep):
    pts, laser = sweep
    ring = velodyne_ring(laser, BEAMS)
    t = np.linspace(0, 0.1, len(pts))
    data = velodyne_pc2_data(pts[:, :3], np.round(pts[:, 3] * 255), ring, t)
    path = tmp_path / "velodyne_bag"
    write_pc2_bag(path, [(1_000_000_000, data), (1_100_000_000, data)])
    ds = open_one(path)
    assert isinstance(ds, Bag) and len(ds) == 2
    frame = ds.frame(1)
    assert frame.fields == PCD_FIELDS and frame.rings_from == "ring field"
    np.testing.assert_array_equal(frame.points[:, :3], pts[:, :3])
    np.testing.assert_array_equal(frame.rings(), ring)
    np.testing.assert_allclose(frame.points[:, 5], t.astype(np.float32))
    assert 0 <= frame.scan()[:, 3].min() and frame.scan()[:, 3].max() <= 1


@pytest.fixture(scope="module")
def os128():
    """A simulated OS1-128 sweep at 2 deg columns (180 x 128 pixels), laser by laser, and its lasers."""
    return simulated_sweep(sensor_profile("os1-128", azimuth_step_deg=2.0))


def test_ouster_driver_bag_organised_with_padding(tmp_path, os128):
    """ouster-ros's organised PointCloud2 (point_step 48, padding after z, t UINT32 ns, ring
    UINT16, no-return pixels at the origin): rings from its ring field, t in seconds, signal
    photons (float, > 255) scaled to 0..1, the pixels without a return dropped."""
    pts, laser = os128
    grid, cell = organised(pts, laser, 128, 2.0)
    width = len(grid) // 128
    hit = np.isfinite(grid[:, 0])
    cols = {k: np.nan_to_num(grid[:, i]) for i, k in enumerate("xyz")}  # the driver's 0, 0, 0: no return
    cols["intensity"] = np.nan_to_num(grid[:, 3]) * 3000.0  # signal photons
    cols["t"] = np.tile(np.arange(width, dtype=np.uint32) * 48_828, 128)  # ns, one column every 1/2048 s
    cols["ring"] = np.repeat(np.arange(128, dtype=np.uint16), width)
    cols["range"] = (np.linalg.norm(np.nan_to_num(grid[:, :3]), axis=1) * 1000).astype(np.uint32)
    path = tmp_path / "ouster_bag"
    write_pc2_bag(path, [(1_000_000_000, pc2_data(OUSTER_PC2, OUSTER_STEP, cols))], OUSTER_PC2, OUSTER_STEP,
                  height=128, topic="/ouster/points")  # fmt: skip
    frame = open_one(path).frame(0)
    assert frame.fields == ("x", "y", "z", "intensity", "ring", "time") and frame.rings_from == "ring field"
    keep = np.flatnonzero(hit)
    np.testing.assert_array_equal(frame.points[:, :3], grid[keep, :3])
    np.testing.assert_array_equal(frame.rings(), keep // width)
    np.testing.assert_allclose(frame.points[:, 5], cols["t"][keep] * 1e-9, rtol=1e-6)
    np.testing.assert_allclose(frame.scan()[:, 3], cols["intensity"][keep] / 65535, atol=1e-6)


def test_intensity_scale_is_the_format_s():
    np.testing.assert_allclose(scale_intensity(np.array([0.0, 0.5, 1.0])), [0, 0.5, 1])  # KITTI: kept
    np.testing.assert_allclose(scale_intensity(np.array([0.0, 51.0, 255.0])), [0, 0.2, 1])  # Velodyne 0-255
    np.testing.assert_allclose(scale_intensity(np.array([0.0, 51.0]), 255.0), [0, 0.2])  # nuScenes: its scale


@pytest.mark.parametrize("name", list(SENSORS))
def test_each_sensor_profile_simulates_its_beams(name):
    sensor = sensor_profile(name, azimuth_step_deg=2.0)
    pts, laser = simulated_sweep(sensor)
    beams = len(SENSORS[name]["elevations_deg"])
    assert laser.max() + 1 == beams
    ring = scan_rings(pts[:, :3].astype(np.float64))
    assert int(ring.max()) + 1 <= beams and np.unique(ring).size >= beams - 2  # a beam may see only sky


@pytest.mark.slow
def test_train_scan_takes_a_column_major_sweep(cli, tmp_path, nuscenes):
    """Issue 24's failing command: train-scan on a 32-beam column-major sweep (with its rings)."""
    r = cli(
        "train-scan", "--scenes", "0", "--scans", nuscenes[0], "--init", "pipeline/models/sapcu_scan.pt",
        "--steps", "3", "--out", tmp_path / "nus",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "1/1 frames" in r.stdout and (tmp_path / "nus" / "model.pt").is_file()


@pytest.mark.slow
def test_upsample_scan_cli_on_a_nuscenes_sweep(cli, tmp_path, nuscenes):
    out = tmp_path / "out.bin"
    r = cli("upsample-scan", nuscenes[0], "-r", "4", "-o", out)
    assert r.returncode == 0, r.stderr
    n = len(np.fromfile(nuscenes[0], "<f4")) // 5
    assert len(np.fromfile(out, "<f4")) // 4 == 4 * n  # every point in range: floor(4 n)
    assert "rings from data (ring field)" in r.stdout


@pytest.mark.slow
@pytest.mark.parametrize("sensor", ["vlp16", "os1-128", "vlp32c"])
def test_upsample_scan_cli_on_pcd_files_of_each_sensor(cli, tmp_path, sensor, os128):
    """A VLP-16 PCD with a Velodyne ring field, an OS1-128 organised PCD (no ring field: rows),
    a VLP-32C (non-uniform beams) ring field: exact counts floor(4 n) at 4x, rings from the data."""
    if sensor == "os1-128":
        pts, laser = os128
        grid, _ = organised(pts, laser, 128, 2.0)
        cols = {k: grid[:, i] for i, k in enumerate("xyz")}  # NaN: no return, as PCL writes it
        write_pcd(tmp_path / "scan.pcd", cols, "binary", height=128)
        n, note = int(np.isfinite(grid[:, 0]).sum()), "rings from data (rows)"
    else:
        pts, laser = simulated_sweep(sensor_profile(sensor, azimuth_step_deg=1.0))
        write_pcd(tmp_path / "scan.pcd", _pcd_columns(pts, laser, len(SENSORS[sensor]["elevations_deg"])))
        n, note = len(pts), "rings from data (ring field)"
    out = tmp_path / "out.bin"
    r = cli("upsample-scan", tmp_path / "scan.pcd", "-r", "4", "-o", out)
    assert r.returncode == 0, r.stderr
    assert len(np.fromfile(out, "<f4")) // 4 == 4 * n and note in r.stdout, r.stdout


@pytest.mark.slow
def test_bench_speed_times_a_nuscenes_sweep_with_its_rings(cli, tmp_path, nuscenes):
    """`sapcu bench speed --scans` reads the file by its format (not as KITTI rows) and times it
    with its ring column; a bad --sensor is one line, exit 2."""
    from pipeline.app.cli import main

    js = tmp_path / "speed.json"
    args = ["bench", "speed", "--scans", str(nuscenes[0]), "--rate", "4", "--repeat", "1", "--no-midpoint"]
    assert main([*args, "--json", str(js)]) == 0
    row = json.loads(js.read_text())["rows"][0]
    assert row["scan"].endswith("/sweep") and row["rings_from"] == "data" and row["n_out"] == 4 * row["n_in"]
    assert row["surface_mean"] < 0.05  # the ring-major mesh of the column-major sweep: metres
    r = cli("bench", "speed", "--sensor", "no-such", "--repeat", "1")
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "unknown sensor 'no-such'" in r.stderr


def test_an_output_named_pcd_bin_is_refused_not_written_as_kitti(tmp_path):
    from pipeline.method.common.io import write_points

    with pytest.raises(InputError, match="nuScenes' 5-column sweep layout; write .bin, .pcd or .npy"):
        write_points(tmp_path / "out.pcd.bin", np.zeros((4, 4), np.float32))
    assert not (tmp_path / "out.pcd.bin").exists()


def _bad_files(tmp: Path, sweep) -> dict[str, tuple[Path, str]]:
    pts, laser = sweep
    cols = _pcd_columns(pts[:50], laser[:50])
    out = {}
    p = tmp / "short.pcd.bin"
    p.write_bytes(b"\0" * 21)
    out["nuscenes_size"] = (p, "not a whole number of nuScenes (.pcd.bin) points (20 bytes each)")
    p = tmp / "kitti_as_nus.pcd.bin"  # a KITTI scan renamed: 20 x 16 bytes, a fit in size only
    pts[:20].astype("<f4").tofile(p)
    out["nuscenes_layout"] = (p, "kitti_as_nus.pcd.bin: ")
    p = tmp / "short.bin"
    p.write_bytes(b"\0" * 17)
    out["kitti_size"] = (p, "not a whole number of KITTI points (16 bytes each)")
    p = tmp / "no_x.pcd"
    write_pcd(p, {k: v for k, v in cols.items() if k != "x"})
    out["pcd_missing_x"] = (p, "no x field")
    p = tmp / "int_x.pcd"
    write_pcd(p, {**cols, "x": cols["x"].astype(np.uint8)})
    out["pcd_type"] = (p, "field x is uint8, expected a float type")
    p = tmp / "fraction_ring.pcd"
    write_pcd(p, {**cols, "ring": cols["ring"] + np.float32(0.5)})
    out["pcd_ring"] = (p, "are not beam indices")
    p = tmp / "truncated.pcd"
    write_pcd(p, cols)
    p.write_bytes(p.read_bytes()[:-22])
    out["pcd_truncated"] = (p, "truncated.pcd: ")
    p = tmp / "garbage.pcd"
    p.write_bytes(b"not a pcd\n1 2 3\n")
    out["pcd_garbage"] = (p, "not a readable PCD file")
    return out


BAD = ["nuscenes_size", "nuscenes_layout", "kitti_size", "pcd_missing_x", "pcd_type", "pcd_ring", "pcd_truncated"]


@pytest.mark.parametrize("case", [*BAD, "pcd_garbage"])
def test_bad_files_are_refused_in_one_line_by_each_reader(tmp_path, sweep, case):
    path, message = _bad_files(tmp_path, sweep)[case]
    with pytest.raises(InputError) as err:
        read_scan(path)
    assert message in str(err.value) and "\n" not in str(err.value)


@pytest.mark.slow
@pytest.mark.parametrize("command", ["upsample-scan", "train-scan"])
def test_bad_files_through_the_cli(cli, tmp_path, sweep, command):
    """The real CLI: one line on stderr, exit 2, no traceback, for every bad file."""
    cases = _bad_files(tmp_path, sweep)
    if command == "train-scan":  # the same readers: one of each kind of fault is enough
        cases = {k: cases[k] for k in ("nuscenes_layout", "pcd_missing_x", "pcd_truncated")}
    for case, (path, message) in cases.items():
        if command == "upsample-scan":
            r = cli("upsample-scan", path, "-r", "4", "-o", tmp_path / "o.bin")
        else:
            r = cli("train-scan", "--scenes", "0", "--scans", path, "--steps", "1", "--out", tmp_path / case)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and message in lines[0], (case, r.returncode, r.stderr)


# --- wire version 2: ring and time --------------------------------------------------------------


def test_wire_version_2_is_the_velodyne_driver_s_layout(sweep):
    from msgs import wire

    pts, laser = sweep
    ring, t = velodyne_ring(laser, BEAMS), np.linspace(0, 0.1, len(pts))
    cols = np.column_stack([pts, ring, t]).astype(np.float32)
    topic, head, data = wire.encode(wire.TOPIC_POINTS, cols, seq=3, stamp_ns=5, fields=PCD_FIELDS)
    h = json.loads(bytes(head))
    assert h["version"] == 2 and h["point_step"] == 22
    assert [(f["name"], f["offset"], f["datatype"]) for f in h["fields"]] == [
        ("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("ring", 16, 4), ("time", 18, 7)
    ]  # fmt: skip
    assert bytes(data) == velodyne_pc2_data(pts[:, :3], pts[:, 3], ring, t)  # byte for byte
    cloud = wire.decode([topic, head, data])
    np.testing.assert_array_equal(cloud.points, cols)
    assert cloud.version == 2 and [bytes(f) for f in wire.encode(topic.decode(), cloud.points, seq=3, stamp_ns=5, fields=cloud.fields)] == [topic, head, bytes(data)]  # fmt: skip
    # version 1 is unchanged: no ring field, version 1, FLOAT32 at 4 i
    _, head1, _ = wire.encode(wire.TOPIC_POINTS, cols[:, :4], seq=3, stamp_ns=5)
    assert json.loads(bytes(head1))["version"] == 1


@pytest.mark.parametrize(
    "change, message",
    [
        ({"version": 1}, "version 1 needs FLOAT32"),  # a UINT16 ring in a version-1 header
        ({"ring_type": 7}, "version 2 needs UINT16"),  # ring as FLOAT32 in version 2
        ({"ring_offset": 20}, "packed in order"),
        ({"point_step": 24}, "point_step 24"),
    ],
)
def test_wire_version_2_layout_faults_are_rejected(change, message):
    from msgs import wire

    cols = np.column_stack([np.ones((4, 4)), np.arange(4)]).astype(np.float32)
    topic, head, data = wire.encode(
        wire.TOPIC_POINTS, cols, seq=0, stamp_ns=0, fields=("x", "y", "z", "intensity", "ring")
    )
    h = json.loads(bytes(head))
    h["version"] = change.get("version", 2)
    h["fields"][4]["datatype"] = change.get("ring_type", 4)
    h["fields"][4]["offset"] = change.get("ring_offset", 16)
    h["point_step"] = change.get("point_step", 18)
    h["row_step"] = h["point_step"] * h["width"]
    with pytest.raises(wire.WireError) as err:
        wire.decode([topic, json.dumps(h).encode(), bytes(data) + b"\0" * (h["row_step"] - len(bytes(data)))])
    assert message in str(err.value) and err.value.reason in ("layout", "size")


def test_wire_ring_must_be_beam_ids():
    from msgs import wire

    cols = np.column_stack([np.ones((2, 4)), [0.5, 1]]).astype(np.float32)
    with pytest.raises(wire.WireError, match="whole numbers 0..65535"):
        wire.encode(wire.TOPIC_POINTS, cols, seq=0, stamp_ns=0, fields=("x", "y", "z", "intensity", "ring"))


@pytest.mark.slow
def test_scan_folder_replay_node_uses_the_rings_of_the_data(tmp_path, nuscenes, os128):
    """files -> replay (version 2, ring UINT16) -> node -> subscriber: a nuScenes sweep and an
    organised OS1-128 PCD, the node's rings from the data (stats rings_from), exact counts; a
    version-1 sender's scan (KITTI layout) beside them still works."""
    import shutil
    import threading

    from stream_helpers import Background, endpoint, free_port, require_model

    from msgs import sockets, wire
    from node.node import NodeParams, UpsamplerNode
    from replay.datasets import BinFolder
    from replay.replay import ReplayOptions, replay

    folder = tmp_path / "sweeps"
    folder.mkdir()
    shutil.copy(nuscenes[0], folder / "000000.pcd.bin")
    open_one(nuscenes[0]).frame(0).scan().astype("<f4").tofile(folder / "000001.bin")  # KITTI layout: version 1
    grid, _ = organised(*os128, 128, 2.0)
    write_pcd(folder / "000002.pcd", {k: grid[:, i] for i, k in enumerate("xyz")}, "binary", height=128)
    ds = BinFolder(str(folder))
    a, b, credit = (endpoint(free_port()) for _ in range(3))
    p = NodeParams(input=a, output=b, credit=credit, stats_period=0.3, scan=ScanConfig(rate=4.0), model=require_model(),
                   wait_subscribers=1, max_frames=3)  # fmt: skip
    sub = sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    stop, stop_rep = threading.Event(), threading.Event()
    node = Background(UpsamplerNode(p).run, stop)
    opts = ReplayOptions(endpoint=a, pace="pull", credit_endpoint=credit, wait_subscribers=1, wait_timeout_s=60)
    rep = Background(replay, ds, opts, stop_rep)
    clouds, stats = [], []
    try:
        import time

        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and not (len(clouds) >= 3 and stats and stats[-1]["frames_out"] >= 3):
            frames = sockets.recv_frames(sub, 100)
            if frames is None:
                continue
            if wire.topic_of(frames) == wire.TOPIC_STATS:
                stats.append(wire.decode_stats(frames)[1])
            elif wire.topic_of(frames) == wire.TOPIC_UPSAMPLED:
                clouds.append(wire.decode(frames))
    finally:
        stop.set()
        stop_rep.set()
        node.join(20)
        rep.join(10)
        sub.close(0)
    assert node.error is None and rep.error is None, (node.error, rep.error)
    n = len(np.fromfile(nuscenes[0], "<f4")) // 5
    n_os = int(np.isfinite(grid[:, 0]).sum())
    assert [c.n_points for c in clouds] == [4 * n, 4 * n, 4 * n_os] and clouds[0].fields == wire.DEFAULT_FIELDS
    assert stats[-1]["rings_from"] == {"data": 2, "elevations": 1}  # the KITTI copy is column-major too
    assert stats[-1]["rejected"] == 0


@pytest.mark.slow
def test_sim_sweeps_writes_nuscenes_sweeps_the_readers_take_with_their_lasers_as_rings(tmp_path):
    """scripts/sim_sweeps.py: a VLP-16 street as .pcd.bin files that read back with 16 rings from
    the ring field, column by column (each laser's returns not contiguous); the street the bench
    scores (seed 0) is refused with one line."""
    import subprocess
    import sys

    from replay.scanfiles import read_scan

    script = Path(__file__).resolve().parents[1] / "scripts" / "sim_sweeps.py"
    run = [sys.executable, str(script), "--sensor", "vlp16", "--frames", "0"]
    done = subprocess.run([*run, "--out", str(tmp_path), "--seeds", "101"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    scan = read_scan(tmp_path / "street101_000.pcd.bin")
    assert scan.rings_from == "ring field" and "ring" in scan.fields
    ring = scan.points[:, scan.fields.index("ring")].astype(int)
    assert set(ring) == set(range(16)) and len(ring) > 1000
    assert (np.diff(ring) != 0).mean() > 0.5  # column-major: consecutive points change laser
    bad = subprocess.run([*run, "--out", str(tmp_path / "no"), "--seeds", "0"], capture_output=True, text=True)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
