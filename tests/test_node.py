"""The upsampler node on real loopback sockets: replay -> node -> subscriber, rejection, shutdown."""

from __future__ import annotations

import json
import re
import signal
import threading
import time

import numpy as np
import pytest
from scipy.spatial import cKDTree
from stream_helpers import Background, endpoint, free_port, node_in_process, sapcu, small_sensor

from msgs import sockets, wire
from node.node import NodeParams, UpsamplerNode
from pipeline.method.common.config import ScanConfig
from replay.datasets import SimDrive
from replay.replay import ReplayOptions, replay
from replay.simulate import Drive, Sensor, _hdl64_elevations

pytest.importorskip("pipeline.method.scan.upsample")


def _params(model, scan: ScanConfig | None = None, **kw) -> NodeParams:
    a, b = endpoint(free_port()), endpoint(free_port())
    return NodeParams(input=a, output=b, stats_period=0.3, scan=scan or ScanConfig(rate=8.0), model=model, **kw)


def _drain(sub, until, timeout_s=60.0):
    """(clouds, stats) received on sub until until(clouds, stats) holds or the timeout passes."""
    clouds, stats = [], []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not until(clouds, stats):
        frames = sockets.recv_frames(sub, 100)
        if frames is None:
            continue
        if wire.topic_of(frames) == wire.TOPIC_STATS:
            stats.append(wire.decode_stats(frames)[1])
        elif wire.topic_of(frames) == wire.TOPIC_UPSAMPLED:
            c = wire.decode(frames)
            clouds.append((c.seq, c.stamp_ns, c.frame_id, c.n_points, np.array(c.points)))
    return clouds, stats


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["default", "scan-context"])
def test_replay_node_subscriber_every_frame_in_order_8x(model, kind):
    if kind == "scan-context":  # the selectable scene-context model (issue 23) through the node
        from pipeline.method.scan.context import CONTEXT_MODEL

        if not CONTEXT_MODEL.is_file():
            pytest.skip(f"no {CONTEXT_MODEL}")
        model = str(CONTEXT_MODEL)
    n = 2
    ds = SimDrive(Drive(n_frames=n, seed=7, sensor=small_sensor()))
    credit = endpoint(free_port())
    p = _params(model, credit=credit, wait_subscribers=1, max_frames=n)
    sub = sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    stop, stop_rep = threading.Event(), threading.Event()
    node = Background(UpsamplerNode(p).run, stop)  # the shipped projector (upsample_scan's default)
    rep = Background(
        replay,
        ds,
        ReplayOptions(
            endpoint=p.input,
            pace="pull",
            credit_endpoint=credit,
            wait_subscribers=1,
            wait_timeout_s=60,
            frame_id="velo_top",
        ),
        stop_rep,
    )
    try:
        # until every cloud and the node's final stats (sent as it exits) have arrived
        clouds, stats = _drain(sub, lambda c, s: len(c) >= n and s and s[-1]["frames_out"] >= n, timeout_s=120)
    finally:
        stop.set()
        stop_rep.set()
        node.join(20)
        rep.join(10)
        sub.close(0)
    assert node.error is None and rep.error is None, (node.error, rep.error)
    assert [c[0] for c in clouds] == list(range(n))  # every frame, in order
    for (_, stamp, frame_id, m, pts), i in zip(clouds, range(n)):
        scan = ds.frame(i).points
        assert stamp == ds.drive.stamp_ns(i) and frame_id == "velo_top"
        assert m == 8 * len(scan)
        assert pts.shape[1] == 4 and np.isfinite(pts).all()
    assert node.result["frames_out"] == n and node.result["dropped"] == 0 and node.result["rejected"] == 0
    final = stats[-1]
    assert final["frames_out"] == n and final["points_in"] == sum(len(ds.frame(i).points) for i in range(n))
    assert set(final) >= {"latency_ms", "points_per_s_out", "dropped", "rejected"}
    # every stage under its own name: the scan path's network encoder is not the message's bytes
    stages = final["latency_ms"]
    assert {"decode", "queue", "encode", "f_n+f_d", "upsample", "serialize", "end_to_end"} <= set(stages)
    assert stages["encode"] + stages["f_n+f_d"] <= stages["upsample"] < stages["end_to_end"]


@pytest.mark.slow
def test_bad_messages_rejected_counted_node_keeps_running_newest_wins(model):
    p = _params(model)
    pub = sockets.make_pub(p.input, opts=sockets.SocketOptions(sndhwm=100))
    sub = sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    stop = threading.Event()
    node = Background(UpsamplerNode(p).run, stop)
    scan = Drive(n_frames=1, seed=8, sensor=small_sensor()).scan(0)
    try:
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=60)
        good = [bytes(f) for f in wire.encode(wire.TOPIC_POINTS, scan, seq=0, stamp_ns=5)]
        bad = [
            [good[0], b"{not json", b"\x00" * 16],  # malformed header
            [good[0], good[1], good[2][:-4]],  # short buffer
            [good[0], good[1]],  # missing frame
            wire.encode(wire.TOPIC_POINTS, scan, seq=9, stamp_ns=6, fields=("a", "b", "c", "d")),  # not x,y,z
        ]
        for msg in bad:
            pub.send(msg)
        _, stats = _drain(sub, lambda c, s: s and s[-1]["rejected"] == 4, timeout_s=30)
        assert stats and stats[-1]["rejected"] == 4 and stats[-1]["frames_out"] == 0
        # Then a burst of good scans far faster than the upsampler: stale ones are dropped.
        for s in range(5):
            pub.send(wire.encode(wire.TOPIC_POINTS, scan, seq=10 + s, stamp_ns=s))
        clouds, stats = _drain(
            sub, lambda c, s: c and c[-1][0] == 14 and s and s[-1]["frames_out"] == len(c), timeout_s=120
        )
    finally:
        stop.set()
        node.join(30)
        pub.close()
        sub.close(0)
    assert node.error is None
    r = node.result
    assert r["rejected"] == 4  # three malformed messages and the scan without x, y, z
    seqs = [c[0] for c in clouds]
    assert seqs[-1] == 14 and seqs == sorted(seqs) and len(seqs) < 5  # newest always processed
    assert all(c[3] == 8 * len(scan) for c in clouds)
    # The a,b,c,d scan is rejected on receipt (it never displaces a good scan in the queue).
    assert r["frames_in"] == 5 and r["frames_out"] + r["dropped"] == 5 and r["dropped"] >= 1
    assert stats[-1]["rejected_by_reason"] == {"header": 1, "size": 1, "frames": 1, "fields": 1}
    assert stats[-1]["rejected"] == 4 and stats[-1]["dropped"] == r["dropped"]


@pytest.mark.slow
def test_sigterm_finishes_the_frame_in_flight_and_exits_0(model, tmp_path):
    """SIGTERM while the node upsamples a scan: a 32-beam scan (~28k points) at 8x takes ~0.17 s
    on one core, several of the 20 ms stats periods; the signal goes out at the first stats that
    count it received (frames_in 1) and not out (frames_out 0, no cloud yet), so it lands
    mid-frame. The frame still comes out, and the node exits 0."""
    inp, out = endpoint(free_port()), endpoint(free_port())
    params = tmp_path / "node.toml"
    params.write_text(
        f'input = "{inp}"\noutput = "{out}"\nstats-period = 0.02\nthreads = 1\nrate = 8.0\nmodel = "{model}"\n'
    )
    pub = sockets.make_pub(inp)
    sub = sockets.make_sub(out, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    proc = sapcu("node", "--params", str(params))
    el = _hdl64_elevations()
    scan = Drive(
        n_frames=1, seed=10, sensor=Sensor(elevations_deg=list(np.linspace(el[0], el[-1], 32)), azimuth_step_deg=0.4)
    ).scan(0)
    try:
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=90), "node never subscribed"
        assert sub.poll(60_000), "node never published stats"
        pub.send(wire.encode(wire.TOPIC_POINTS, scan, seq=3, stamp_ns=4))
        before, stats = _drain(sub, lambda c, s: c or (s and s[-1]["frames_in"] == 1), timeout_s=60)
        in_flight = not before and stats and stats[-1]["frames_in"] == 1 and stats[-1]["frames_out"] == 0
        proc.send_signal(signal.SIGTERM)
        clouds, _ = _drain(sub, lambda c, s: c, timeout_s=120)
        log, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        pub.close()
        sub.close(0)
    assert in_flight, (before, stats[-1:])
    assert proc.returncode == 0, log
    assert [c[0] for c in clouds] == [3] and clouds[0][3] == 8 * len(scan)
    assert "upsampler stopped" in log and "frames_out=1" in log and "Traceback" not in log


def test_params_file_and_command_line_use_the_same_names(tmp_path):
    """ROS 2's rule, decided by whether an option was given, not by its value: a flag given on
    the command line wins over the file even when it equals the default; the file wins over a
    default; neither gives the default."""
    from msgs.params import parse_with_params
    from node.commands import node_params
    from pipeline.app.cli import build_parser
    from pipeline.method.common.config import ScanConfig

    f = tmp_path / "p.toml"
    f.write_text('rate = 2.0\nmax-range = 30.0\nbatch_size = 1024\nmethod = "midpoint"\n')
    parser = build_parser()

    def params(*argv):
        args = parser.parse_args(["node", *argv])
        return node_params(parse_with_params(args._parser, args, "node"))

    assert ScanConfig.rate != 2.0 and ScanConfig.max_range != 30.0
    p = params("--params", str(f), "--rate", str(ScanConfig.rate))  # given, equal to the default
    assert p.scan.rate == ScanConfig.rate  # ... and still wins
    assert p.scan.max_range == 30.0 and p.scan.upsample.batch_size == 1024 and p.method == "midpoint"  # file
    p = params("--params", str(f), "--rate", "4", "--method", "sapcu")
    assert (p.scan.rate, p.method) == (4.0, "sapcu")
    p = params("--params", str(f))  # not given: the file wins
    assert (p.scan.rate, p.method) == (2.0, "midpoint")
    p = params()  # neither: the defaults
    assert (p.scan.rate, p.scan.max_range, p.method) == (ScanConfig.rate, ScanConfig.max_range, "sapcu")
    f.write_text("[node]\nrate = 3\n[view]\nevery = 3\n")  # a table per command; TOML 3 -> float 3.0
    assert params("--params", str(f)).scan.rate == 3.0
    f.write_text("no_such_param = 1\n")
    args = parser.parse_args(["node", "--params", str(f)])
    with pytest.raises(wire.InputError, match="unknown parameter"):
        parse_with_params(args._parser, args, "node")


@pytest.mark.parametrize(
    "line, needle",
    [
        ('rate = "fast"', "rate = 'fast': invalid float value"),
        ("rate = true", "rate = True: expected a float"),
        ("max_points = 4.5", "max_points = 4.5: invalid int value"),
        ('method = "fast"', "method = 'fast': not one of sapcu, midpoint"),
        ('seeding = "voxels"', "seeding = 'voxels': not one of"),
        ("fov = [10.0]", "fov = [10.0]: expected 2 values, got 1"),
        ("keep_running = 1", "keep_running = 1: expected true or false"),
        ("input = 5", "input = 5: expected a string"),
    ],
)
def test_a_params_file_value_goes_through_its_options_type_and_choices(tmp_path, line, needle):
    from msgs.params import parse_with_params
    from pipeline.app.cli import build_parser

    f = tmp_path / "bad.toml"
    f.write_text(line + "\n")
    args = build_parser().parse_args(["node", "--params", str(f)])
    with pytest.raises(wire.InputError, match=re.escape(needle)):
        parse_with_params(args._parser, args, "node")


@pytest.mark.slow
def test_a_bad_params_file_value_is_one_line_and_exit_2_on_the_command_line(tmp_path):
    """The real CLI: a bad type and a bad choice in the file, and a value the node's own checks
    refuse (the file's value reaches them), each one line on stderr and exit status 2."""
    f = tmp_path / "bad.toml"
    for line, needle in (
        ('rate = "fast"', "rate = 'fast': invalid float value"),
        ('method = "fast"', "method = 'fast': not one of sapcu, midpoint"),
        ("rate = -1", "--rate must be > 0, got -1.0"),
    ):
        f.write_text(line + "\n")
        proc = sapcu("node", "--params", str(f))
        log, _ = proc.communicate(timeout=60)
        assert proc.returncode == 2, log
        assert log.count("\n") == 1 and log.startswith("sapcu node: error: ") and needle in log, log


def test_selection_parameters_reach_the_scan_config_and_bad_ones_are_refused(tmp_path):
    """--max-error / --confidence (the accuracy-for-coverage trade of the scan path) reach the
    node's ScanConfig from the command line or a params file; a bad value is one InputError
    line when the parameters are read, before any model or socket."""
    from msgs.params import parse_with_params
    from node.commands import node_params
    from pipeline.app.cli import build_parser
    from pipeline.method.common.config import ScanConfig

    parser = build_parser()
    default = node_params(parser.parse_args(["node"])).scan
    assert (default.max_error, default.confidence) == (ScanConfig.max_error, ScanConfig.confidence)
    f = tmp_path / "p.toml"
    f.write_text("max_error = 0.05\nconfidence = 2.5\n")
    args = parser.parse_args(["node", "--params", str(f)])
    scan = node_params(parse_with_params(args._parser, args, "node")).scan
    assert (scan.max_error, scan.confidence) == (0.05, 2.5)
    for bad, needle in ((["--max-error", "0"], "--max-error"), (["--confidence", "-1"], "--confidence")):
        with pytest.raises(wire.InputError, match=needle):
            node_params(parser.parse_args(["node", *bad]))


def test_grid_seeding_parameter_and_its_rate_check():
    """--seeding grid reaches the node's ScanConfig; a rate that is not a whole number of beams
    is refused when the node's parameters are read, before any model or socket."""
    from node.commands import node_params
    from pipeline.app.cli import build_parser

    parser = build_parser()
    assert node_params(parser.parse_args(["node", "--seeding", "grid", "--rate", "4"])).scan.seeding == "grid"
    with pytest.raises(wire.InputError, match="whole number"):
        node_params(parser.parse_args(["node", "--seeding", "grid", "--rate", "2.5"]))
    assert (
        node_params(parser.parse_args(["node", "--rate", "2.5"])).scan.rate == 2.5
    )  # the default seeding takes any rate


def test_midpoint_method_needs_no_model_and_keeps_sapcu_the_default():
    from node.commands import node_params
    from pipeline.app.cli import build_parser

    parser = build_parser()
    assert node_params(parser.parse_args(["node"])).method == "sapcu"
    p = node_params(parser.parse_args(["node", "--method", "midpoint", "--rate", "4"]))
    assert p.method == "midpoint"
    with pytest.raises(wire.InputError, match="integer"):
        node_params(parser.parse_args(["node", "--method", "midpoint", "--rate", "2.5"]))
    from node.methods import make_upsampler

    scan = Drive(n_frames=1, seed=11, sensor=small_sensor()).scan(0)
    pts, timings = make_upsampler("midpoint", p.scan)(scan)
    assert pts.shape == (4 * len(scan), 4) and pts.dtype == np.float32 and np.isfinite(pts).all()
    # New points lie between input points: each output point is an input point or the midpoint
    # of two, i.e. 2p - a is an input point for one of p's 16 nearest inputs a (a midpoint's
    # two ends are at equal distance from it, the nearest inputs to it on this scan).
    tree = cKDTree(scan[:, :3].astype(np.float64))
    p3 = pts[:, :3].astype(np.float64)
    kept = tree.query(p3)[0] < 1e-4
    _, near = tree.query(p3[~kept], 16)
    mirrored = 2 * p3[~kept, None] - scan[near, :3]
    assert (tree.query(mirrored.reshape(-1, 3))[0].reshape(-1, 16).min(1) < 1e-3).all()
    assert (~kept).sum() >= len(pts) - len(scan)  # at least the 3x new points are midpoints
    # reflectance interpolated from neighbours: within the input's range
    assert pts[:, 3].min() >= scan[:, 3].min() - 1e-6 and pts[:, 3].max() <= scan[:, 3].max() + 1e-6
    with pytest.raises(wire.InputError, match="midpoint needs"):
        make_upsampler("midpoint", p.scan)(scan[:5])


@pytest.mark.slow
def test_a_rejected_numbered_frame_is_counted_once_not_also_as_a_gap():
    """published = frames_in + rejected + seq_gaps: a frame of the stream that is rejected (NaN
    in its points) advances the seq the node expects, so only frames that never came are gaps."""
    from node.startup import warm_scan

    p = NodeParams(
        input=endpoint(free_port()),
        output=endpoint(free_port()),
        stats_period=0.05,
        scan=ScanConfig(rate=4.0),
        method="midpoint",
    )
    pub = sockets.make_pub(p.input, opts=sockets.SocketOptions(sndhwm=100))
    sub = sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    stop = threading.Event()
    node = Background(UpsamplerNode(p).run, stop)
    scan, bad = np.array(warm_scan()), np.array(warm_scan())
    bad[3, 0] = np.nan
    sent = {0: scan, 1: scan, 2: bad, 3: scan, 6: scan}  # 4, 5: lost; 2: rejected
    try:
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=20)
        for i, (seq, pts) in enumerate(sent.items()):
            frames = list(wire.encode(wire.TOPIC_POINTS, scan, seq=seq, stamp_ns=seq))
            pub.send(frames[:2] + [pts.astype("<f4").tobytes()])  # encode() refuses NaN: the data frame swapped
            # one at a time: a scan replaced in the 1-slot queue would count as dropped
            _drain(sub, lambda c, s, n=i + 1: s and s[-1]["frames_in"] + s[-1]["rejected"] >= n)
        _, stats = _drain(sub, lambda c, s: s and s[-1]["frames_out"] + s[-1]["dropped"] >= 4, timeout_s=30)
    finally:
        stop.set()
        node.join(10)
        pub.close()
        sub.close(0)
    s = stats[-1]
    assert node.error is None and s["rejected_by_reason"] == {"non_finite": 1}
    assert (s["frames_in"], s["rejected"], s["seq_gaps"]) == (4, 1, 2), s


def _node_outputs(
    p: NodeParams, messages: list, timeout_s: float = 120.0, raw: list | None = None
) -> tuple[list, list]:
    """Run an in-process node on params p, send messages (lists of frames) one at a time, each
    once the previous one's output is out, and return the clouds (seq, stamp, frame_id, n,
    points) and the fields of each output (raw: a list to append each output's frames to)."""
    clouds, fields = [], []
    with node_in_process(p) as (pub, sub, _):
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=90), "node never subscribed"
        assert sub.poll(90_000), "node never published stats"  # our subscription is in place
        for msg in messages:
            pub.send(msg)
            deadline, frames = time.monotonic() + timeout_s, None
            while frames is None and time.monotonic() < deadline:
                got = sockets.recv_frames(sub, 100)
                frames = got if got is not None and wire.topic_of(got) == wire.TOPIC_UPSAMPLED else None
            assert frames is not None, "no output for a scan"
            c = wire.decode(frames)
            clouds.append((c.seq, c.stamp_ns, c.frame_id, c.n_points, np.array(c.points)))
            fields.append(tuple(c.fields))
            if raw is not None:
                raw.append([bytes(f) for f in frames])
    return clouds, fields


@pytest.mark.slow
def test_an_x_y_z_cloud_is_upsampled_as_the_scan_with_intensity_0(model):
    """A cloud of the three fields x, y, z (docs/wire_format.md: intensity 0 where absent)
    through the node: the output has x, y, z, intensity, 8x the points, the same points as the
    same scan sent with a 0 intensity column, and reflectance 0 throughout."""
    scan = Drive(n_frames=1, seed=12, sensor=small_sensor()).scan(0)
    xyz, zeroed = np.ascontiguousarray(scan[:, :3]), scan.copy()
    zeroed[:, 3] = 0.0
    p = _params(model)
    clouds, fields = _node_outputs(
        p,
        [
            wire.encode(wire.TOPIC_POINTS, xyz, seq=0, stamp_ns=5, fields=("x", "y", "z")),
            wire.encode(wire.TOPIC_POINTS, zeroed, seq=1, stamp_ns=6),
        ],
    )
    (seq3, stamp3, _, n3, pts3), (_, _, _, n4, pts4) = clouds
    assert fields == [wire.DEFAULT_FIELDS, wire.DEFAULT_FIELDS]
    assert (seq3, stamp3) == (0, 5) and n3 == n4 == 8 * len(scan)
    np.testing.assert_array_equal(pts3, pts4)
    assert (pts3[:, 3] == 0).all()
    np.testing.assert_array_equal(pts3[: len(scan), :3], xyz)  # the input's points kept, first


@pytest.mark.slow
def test_the_node_publishes_what_upsample_scan_writes_for_the_same_scan(model, cli, tmp_path):
    """One scan two ways, the same parameters (8x, one thread): the node's output cloud and
    `sapcu upsample-scan`'s output file hold the same points, bit for bit."""
    scan = Drive(n_frames=1, seed=13, sensor=small_sensor()).scan(0)
    src, out = tmp_path / "000000.bin", tmp_path / "up.bin"
    scan.astype("<f4").tofile(src)
    r = cli("upsample-scan", src, "-r", "8", "-o", out, "--threads", "1", *(["--model", model] if model else []))
    assert r.returncode == 0, r.stderr
    written = np.fromfile(out, "<f4").reshape(-1, 4)
    clouds, _ = _node_outputs(_params(model), [wire.encode(wire.TOPIC_POINTS, scan, seq=0, stamp_ns=1)])
    published = clouds[0][4]
    assert len(written) == len(published) == 8 * len(scan)
    np.testing.assert_array_equal(published, written)


@pytest.mark.slow
def test_a_grid_seeding_node_publishes_each_points_beam_as_a_version_2_ring(model, tmp_path):
    """--seeding grid through the node: the upsampled cloud is version 2, x, y, z, intensity,
    ring (UINT16 at offset 16, point_step 18), 4x the points, the input's on beams 4 i + 3 and
    every beam the one upsample_scan gives the same scan; a bag recorded from it keeps the field.
    The default seeding's output of the same scan stays version 1, x, y, z, intensity."""
    from pipeline.method.scan.upsample import load_scan_projector, upsample_scan
    from replay import bag
    from replay.datasets import Bag

    scan = Drive(n_frames=1, seed=14, sensor=small_sensor()).scan(0)
    msg = wire.encode(wire.TOPIC_POINTS, scan, seq=3, stamp_ns=9)
    grid, raw = ScanConfig(rate=4.0, seeding="grid"), []
    clouds, fields = _node_outputs(_params(model, scan=grid), [msg], raw=raw)
    pts, head = clouds[0][4], json.loads(raw[0][1])
    assert head["version"] == wire.decode(raw[0]).version == 2 and fields == [(*wire.DEFAULT_FIELDS, "ring")]
    assert head["fields"][4] == {"name": "ring", "offset": 16, "datatype": wire.UINT16, "count": 1}
    assert head["point_step"] == 18 and len(pts) == 4 * len(scan)
    np.testing.assert_array_equal(pts[: len(scan), 4] % 4, 3)
    want = upsample_scan(scan, grid, load_scan_projector(grid, model or None)).ring
    np.testing.assert_array_equal(pts[:, 4], want)

    path = tmp_path / "grid_bag"
    with bag.BagRecorder(path) as rec:
        rec.write_frames(raw[0], log_time_ns=1)
    (f,) = list(Bag(str(path)))
    assert f.fields == (*wire.DEFAULT_FIELDS, "ring")
    again = wire.encode(f.topic, f.points, seq=f.seq, stamp_ns=f.stamp_ns, frame_id=f.frame_id, fields=f.fields)
    assert [bytes(x) for x in again] == raw[0]

    raw = []
    _, fields = _node_outputs(_params(model, scan=ScanConfig(rate=4.0)), [msg], raw=raw)
    assert fields == [wire.DEFAULT_FIELDS] and json.loads(raw[0][1])["version"] == 1
