"""End of stream on real loopback sockets: the replay announces it after its last frame, the node
forwards it after its last output, viewer and recorder finish on it; every wait has a limit with
a one-line error; pull mode loses no scan beside a CPU-bound process; the viewer reconnects after
an oversized message."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from stream_helpers import Background, MemoryDrive, endpoint, free_port, midpoint_node, node_cmd, sapcu

from msgs import sockets, wire
from msgs.lifecycle import SUMMARY
from node.node import UpsamplerNode
from replay.datasets import Dataset
from replay.replay import ReplayOptions, replay

pytestmark = pytest.mark.slow  # every test here starts processes or sockets, or takes seconds


def _messages(sub, until, timeout_s):
    """Every message on sub as ("cloud", seq) / ("stats", dict) / ("end", End) until until(msgs)."""
    msgs = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not until(msgs):
        frames = sockets.recv_frames(sub, 50)
        if frames is None:
            continue
        topic = wire.topic_of(frames)
        if topic == wire.TOPIC_STATS:
            msgs.append(("stats", wire.decode_stats(frames)[1]))
        elif wire.is_end(frames):
            msgs.append(("end", wire.decode_end(frames)))
        else:
            msgs.append(("cloud", wire.decode(frames).seq))
    return msgs


def _ended(msgs) -> bool:
    return any(kind == "end" for kind, _ in msgs)


def _summary(log: str) -> dict:
    lines = [json.loads(l[len(SUMMARY) + 1 :]) for l in log.splitlines() if l.startswith(SUMMARY + " ")]
    assert len(lines) == 1, log
    return lines[0]


class Cycle(Dataset):
    """n frames cycling through a few pre-made scans (a long finite stream, cheap to make)."""

    def __init__(self, n: int, scans: int = 3, seed: int = 0):
        self.mem, self.n = MemoryDrive(scans, seed=seed), n

    def frame(self, i):
        from replay.datasets import Frame

        f = self.mem.frame(i % len(self.mem))
        return Frame(f.points, f.stamp_ns + i, i)


def test_the_end_travels_replay_to_node_to_subscriber_and_each_finishes_by_itself():
    n = 5
    p = midpoint_node(credit=endpoint(free_port()), wait_subscribers=1)
    sub = sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    stop = threading.Event()  # never set: everything ends on the end of stream
    node = Background(UpsamplerNode(p).run, stop)
    rep = Background(
        replay,
        MemoryDrive(n, seed=1),
        ReplayOptions(endpoint=p.input, pace="pull", credit_endpoint=p.credit, wait_subscribers=1, wait_timeout_s=60),
        stop,
    )
    try:
        msgs = _messages(sub, _ended, 60)
        node.join(30)
        rep.join(30)
    finally:
        stop.set()
        node.join(10)
        rep.join(10)
        sub.close(0)
    assert node.error is None and rep.error is None and not node.is_alive() and not rep.is_alive()
    clouds = [v for k, v in msgs if k == "cloud"]
    assert clouds == list(range(n))
    kinds = [k for k, _ in msgs]
    assert kinds[-1] == "end" and kinds[-2] == "stats"  # after the last output: final stats, then the end
    end, final = msgs[-1][1], msgs[-2][1]
    assert (end.topic, end.last_seq, end.frames) == (wire.TOPIC_UPSAMPLED, n - 1, n)
    assert end.counts["frames_in"] == end.counts["frames_out"] == n and end.counts["dropped"] == 0
    assert end.counts["input_last_seq"] == n - 1 and end.counts["input_frames"] == n
    assert final["frames_out"] == n
    assert rep.result.sent == n and rep.result.ended and rep.result.end_acked
    assert node.result["frames_out"] == n and node.result["dropped"] == 0


def test_push_mode_the_node_forwards_the_end_after_its_last_output():
    p = midpoint_node()
    pub = sockets.make_pub(p.input, opts=sockets.SocketOptions(sndhwm=100))
    sub = sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    p.wait_subscribers = 1
    stop = threading.Event()
    node = Background(UpsamplerNode(p).run, stop)
    ds = MemoryDrive(3, seed=2)
    try:
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=30)
        for i in range(3):
            pub.send(wire.encode(wire.TOPIC_POINTS, ds.frame(i).points, seq=i, stamp_ns=i))
        pub.send(wire.encode_end(wire.TOPIC_POINTS + "_other", 2, 3))  # another topic's end: not ours
        pub.send(wire.encode_end(wire.TOPIC_POINTS, 2, 3))
        msgs = _messages(sub, _ended, 60)
        node.join(30)
    finally:
        stop.set()
        node.join(10)
        pub.close()
        sub.close(0)
    assert node.error is None and not node.is_alive()
    r = node.result
    clouds = [v for k, v in msgs if k == "cloud"]
    # Newest wins in push mode: what was replaced is counted; the last scan is always processed.
    assert clouds[-1] == 2 and r["frames_out"] == len(clouds) and r["frames_out"] + r["dropped"] == 3
    assert r["rejected"] == 1 and msgs[-1][0] == "end" and msgs[-1][1].last_seq == 2


def test_pull_mode_drops_no_scan_beside_a_cpu_bound_process():
    """150 scans pulled by a `sapcu node` process while a CPU-bound process competes for the 2
    cores: every scan is processed (0 dropped, 0 lost), in order, and all processes finish."""
    n = 150
    inp, out, credit = (endpoint(free_port()) for _ in range(3))
    burner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    node = sapcu(
        *node_cmd(
            inp, out, "--credit", credit, "--wait-subscribers", "1", "--input-timeout", "120", "--credit-timeout", "0.5"
        )
    )
    sub = sockets.make_sub(out, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    stop = threading.Event()
    rep = Background(
        replay,
        Cycle(n),
        ReplayOptions(endpoint=inp, pace="pull", credit_endpoint=credit, wait_subscribers=1, wait_timeout_s=120),
        stop,
    )
    try:
        msgs = _messages(sub, _ended, 240)
        log, _ = node.communicate(timeout=60)
        rep.join(30)
    finally:
        burner.kill()
        burner.wait()
        stop.set()
        rep.join(10)
        if node.poll() is None:
            node.kill()
        sub.close(0)
    assert node.returncode == 0 and "Traceback" not in log, log
    assert rep.error is None and rep.result.sent == n and rep.result.end_acked
    assert [v for k, v in msgs if k == "cloud"] == list(range(n))
    s = _summary(log)
    assert (s["frames_in"], s["frames_out"], s["dropped"], s["rejected"], s["lost_before"]) == (n, n, 0, 0, 0), s
    assert s["ended"]
    stats = [v for k, v in msgs if k == "stats"][-1]
    assert stats["queue_peak"] <= 1 and stats["duplicates"] == rep.result.resent, stats


def test_the_recorder_finishes_on_the_end_of_stream(tmp_path):
    from replay.datasets import Bag

    n, path = 6, tmp_path / "bag"
    ep = endpoint(free_port())
    rec = sapcu("record", str(path), "--connect", ep, "--topics", wire.TOPIC_POINTS, wire.TOPIC_STATS)
    stop = threading.Event()
    try:
        stats = replay(
            MemoryDrive(n, seed=3),
            ReplayOptions(endpoint=ep, pace="fixed", rate_hz=50.0, wait_subscribers=1, wait_timeout_s=90),
            stop,
        )
        log, _ = rec.communicate(timeout=60)  # /sapcu/stats never carried anything: the end is enough
    finally:
        if rec.poll() is None:
            rec.kill()
    assert stats.ended and rec.returncode == 0, log
    s = _summary(log)
    assert (s["frames_in"], s["frames_out"], s["rejected"], s["ended"]) == (n, n, 0, True), s
    assert [f.seq for f in Bag(str(path))] == list(range(n))


def test_each_wait_limit_ends_in_one_line_and_exit_1():
    inp, out = endpoint(free_port()), endpoint(free_port())
    cases = [
        (node_cmd(inp, out, "--input-timeout", "1"), f"sapcu node: error: upsampler: no input on {inp} for 1 s"),
        (
            node_cmd(inp, out, "--wait-subscribers", "1", "--wait-timeout", "1"),
            "sapcu node: error: upsampler: fewer than 1 subscriber(s)",
        ),
        (
            ["view", "--connect", out, "--timeout", "1", "--out", "/tmp/sapcu_view_timeout"],
            f"sapcu view: error: no frame on /sapcu/points_upsampled from {out} for 1 s",
        ),
        (
            [
                "replay",
                "--frames",
                "1",
                "--beams",
                "4",
                "--azimuth-step",
                "5",
                "--bind",
                inp,
                "--pull",
                "--credit",
                endpoint(free_port()),
                "--wait-timeout",
                "1",
            ],
            f"sapcu replay: error: no subscriber on /sapcu/points at {inp}",
        ),
    ]
    for argv, message in cases:
        proc = sapcu(*argv)
        log, _ = proc.communicate(timeout=120)
        errors = [l for l in log.splitlines() if "error" in l]
        assert proc.returncode == 1 and len(errors) == 1 and errors[0].startswith(message), (argv, log)
        assert "Traceback" not in log


def test_the_viewer_reconnects_after_an_oversized_message(tmp_path):
    from node.viewer import Viewer, ViewerParams

    limit = 64 << 10
    out_ep = endpoint(free_port())
    pub = sockets.make_pub(out_ep, opts=sockets.SocketOptions(sndhwm=100))
    viewer = Viewer(
        ViewerParams(
            connect=out_ep,
            out=str(tmp_path),
            every=100,
            timeout_s=60,
            socket=sockets.SocketOptions(maxmsgsize=limit, reconnect_ivl_ms=50, reconnect_ivl_max_ms=100),
        )
    )
    stop = threading.Event()
    run = Background(viewer.run, stop)
    pts = np.random.default_rng(0).normal(size=(100, 4)).astype(np.float32)
    try:
        assert pub.wait_for_subscribers(wire.TOPIC_UPSAMPLED, 1, timeout_s=30)
        big = np.random.default_rng(1).normal(size=(limit // 16 * 4, 4)).astype(np.float32)
        pub.send(wire.encode(wire.TOPIC_UPSAMPLED, big, seq=0, stamp_ns=0))  # ZeroMQ cuts the connection
        seq, deadline = 1, time.monotonic() + 30
        while viewer.frames == 0 and time.monotonic() < deadline:  # until the guard has connected again
            pub.poll_subscriptions(100)
            pub.send(wire.encode(wire.TOPIC_UPSAMPLED, pts, seq=seq, stamp_ns=seq))
            seq += 1
        got = viewer.frames
        pub.send(wire.encode_end(wire.TOPIC_UPSAMPLED, seq - 1, seq))
        run.join(60)
    finally:
        stop.set()
        run.join(10)
        pub.close()
    assert run.error is None and run.result == 0 and got >= 1
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["connections_dropped"] >= 1 and summary["ended"] and summary["rejected"] == 0
    assert summary["frames"] >= 1 and summary["mean_points_per_frame"] == 100  # the big one never arrived
