"""Reliability of the streaming system on real loopback sockets and processes: every kind of bad
input rejected and counted by reason; publisher / node / subscriber restarts reconnect by
themselves; a subscriber that never reads does not slow the node; a recorder killed with SIGKILL
leaves a readable bag; under 2x and 5x overload the counts balance and the lag stays bounded."""

from __future__ import annotations

import json
import logging
import signal
import threading
import time

import numpy as np
import pytest
from stream_helpers import Background, MemoryDrive, endpoint, free_port, midpoint_node, node_cmd, recv_until, sapcu

from msgs import sockets, wire
from node.node import NodeParams, UpsamplerNode
from pipeline.method.common.config import ScanConfig
from replay.replay import ReplayOptions, replay

pytestmark = pytest.mark.slow  # every test here starts processes or sockets, or takes seconds


def _good(seq=0, n=100, fields=wire.DEFAULT_FIELDS, topic=wire.TOPIC_POINTS):
    pts = np.random.default_rng(seq).normal(size=(n, len(fields))).astype(np.float32)
    return [bytes(f) for f in wire.encode(topic, pts, seq=seq, stamp_ns=seq, fields=fields)]


def test_every_kind_of_bad_input_is_logged_once_and_counted_by_reason(caplog):
    p = midpoint_node(max_points=500)
    pub = sockets.make_pub(p.input, opts=sockets.SocketOptions(sndhwm=100))
    sub = sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    stop = threading.Event()
    good = _good()
    head = json.loads(good[1])

    def with_head(**changes):
        return [good[0], json.dumps({**head, **changes}).encode(), good[2]]

    nan = np.frombuffer(good[2], "<f4").copy()
    nan[5] = np.nan
    bad = {
        "frames": [good[0], good[1]],
        "header": [good[0], b"{not json", good[2]],
        "schema": with_head(schema="ros.pointcloud"),
        "version": with_head(version=3),  # 1 and 2 are the cloud versions
        "size": [good[0], good[1], good[2][:-16]],
        "layout": with_head(fields=[{**f, "datatype": 8} for f in head["fields"]]),
        "non_finite": [good[0], good[1], nan.tobytes()],
        "empty": with_head(width=0, row_step=0)[:2] + [b""],
        "too_many_points": _good(n=501),
        "topic": _good(topic=wire.TOPIC_POINTS + "_other"),
        "fields": _good(fields=("a", "b", "c", "d")),
    }
    caplog.set_level(logging.WARNING, logger="sapcu.node")
    node = Background(UpsamplerNode(p).run, stop)
    try:
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=20)
        for msg in bad.values():
            pub.send(msg)
        _, stats = recv_until(sub, lambda c, s: s and s[-1]["rejected"] >= len(bad), 10)
        pub.send(_good(seq=42))
        clouds, _ = recv_until(sub, lambda c, s: c, 15)
    finally:
        stop.set()
        node.join(10)
        pub.close()
        sub.close(0)
    assert node.error is None
    assert stats[-1]["rejected_by_reason"] == {reason: 1 for reason in bad}
    assert clouds == [(42, 400)]  # nothing published for the bad ones; the node still works
    lines = [r.getMessage() for r in caplog.records if "rejected message" in r.getMessage()]
    assert len(lines) == len(bad) and all("\n" not in m for m in lines)
    for reason in bad:
        assert sum(f"({reason})" in m for m in lines) == 1, reason


def _replay_thread(ds, inp, credit, stop):
    return Background(
        replay,
        ds,
        ReplayOptions(
            endpoint=inp, pace="pull", credit_endpoint=credit, loop=True, wait_subscribers=1, wait_timeout_s=60
        ),
        stop,
    )


def _pull_node_and_replay(p: NodeParams, ds, loop: bool):
    """An in-process node on params p and a replay of ds paced by its credits; (node, replay,
    stop_all), stop_all stopping and joining both."""
    stop, stop_rep = threading.Event(), threading.Event()
    node = Background(UpsamplerNode(p).run, stop)
    rep = Background(
        replay,
        ds,
        ReplayOptions(
            endpoint=p.input, pace="pull", credit_endpoint=p.credit, loop=loop, wait_subscribers=1, wait_timeout_s=30
        ),
        stop_rep,
    )

    def stop_all():
        stop.set()
        stop_rep.set()
        node.join(10)
        rep.join(10)

    return node, rep, stop_all


def test_replay_node_and_subscriber_restarts_reconnect_by_themselves():
    """Kill and restart each process of replay -> node -> subscriber; frames flow again each time
    without restarting anything else (ZeroMQ reconnects; the node re-sends a lost credit)."""
    inp, out, credit = (endpoint(free_port()) for _ in range(3))
    ds = MemoryDrive(3, seed=1)
    cmd = node_cmd(inp, out, "--credit", credit, "--credit-timeout", "0.5", "--reconnect-ivl-max-ms", "200")
    node = sapcu(*cmd)
    sub = sockets.make_sub(out, [wire.TOPIC_UPSAMPLED])
    stop = threading.Event()
    rep = _replay_thread(ds, inp, credit, stop)
    survived = []
    try:

        def flowing(what, s=None):
            clouds, _ = recv_until(s or sub, lambda c, _: len(c) >= 3, 60)  # a node start can take long on a busy CPU
            assert len(clouds) >= 3, f"no frames after {what}"
            survived.append(what)

        flowing("start")
        stop.set()  # the replay (publisher and credit sink) goes away ...
        rep.join(10)
        assert not rep.is_alive() and rep.error is None
        stop = threading.Event()  # ... and comes back on the same endpoints
        rep = _replay_thread(ds, inp, credit, stop)
        flowing("replay restart")
        node.kill()  # SIGKILL: no goodbye to anyone
        node.wait(10)
        node = sapcu(*cmd)
        flowing("node SIGKILL + restart")
        sub.close(0)
        sub = sockets.make_sub(out, [wire.TOPIC_UPSAMPLED])
        flowing("subscriber restart")
    finally:
        stop.set()
        rep.join(10)
        node.send_signal(signal.SIGINT)
        try:
            log, _ = node.communicate(timeout=20)
        except Exception:
            node.kill()
            log = ""
        sub.close(0)
    assert survived == ["start", "replay restart", "node SIGKILL + restart", "subscriber restart"]
    assert "Traceback" not in log


def _forty_frames(with_stuck: bool):
    """40 frames of a looped replay through a pull-mode midpoint node, read by one subscriber,
    beside one that never reads when with_stuck: (seqs read, frames the stuck one holds,
    seconds from the first frame read to the 40th, the node's result)."""
    p = midpoint_node(credit=endpoint(free_port()), max_frames=40)
    ds = MemoryDrive(3, seed=2)
    stuck = (
        sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED], opts=sockets.SocketOptions(rcvhwm=1)) if with_stuck else None
    )
    sub = sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    p.wait_subscribers = 2 if with_stuck else 1  # one subscription each covers the output topic
    node, rep, stop_all = _pull_node_and_replay(p, ds, loop=True)
    try:
        clouds, _ = recv_until(sub, lambda c, s: len(c) >= 1, 45)
        t0 = time.monotonic()
        rest, _ = recv_until(sub, lambda c, s: len(c) >= 40 - len(clouds), 45)
        seconds = time.monotonic() - t0
        clouds += rest
        node.join(20)
    finally:
        stop_all()
        n_stuck = 0
        while stuck is not None and sockets.recv_frames(stuck, 0) is not None:
            n_stuck += 1
        if stuck is not None:
            stuck.close(0)
        sub.close(0)
    assert node.error is None and not node.is_alive()
    return [c[0] for c in clouds], n_stuck, seconds, node.result


def test_a_subscriber_that_never_reads_does_not_slow_the_node():
    """The same 40 frames with and without a subscriber that never reads: every frame reaches
    the reader, in order, and no slower than without the stuck one (within 1.5x + 1 s: a
    blocked send would stall the node for good, a slowed one would show here)."""
    seqs0, _, alone_s, _ = _forty_frames(with_stuck=False)
    seqs, n_stuck, stuck_s, result = _forty_frames(with_stuck=True)
    assert seqs0 == seqs == list(range(40))  # the reading subscriber got every frame, in order
    assert result["frames_out"] == 40 and result["send_dropped"] == 0
    assert n_stuck < 40  # the stuck one only holds what its queues took: the rest were dropped for it
    assert stuck_s < 1.5 * alone_s + 1.0, (stuck_s, alone_s)


def test_pull_mode_drops_nothing_when_the_source_is_slower_than_the_credit_timeout():
    """The demo's hang (issue 10): the replay takes longer to make its first scan than the node's
    --credit-timeout (the simulator builds its street first), so the node re-sends its credit
    and the replay answers both. In pull mode the node queues what it asked for: every scan is
    upsampled, none is dropped."""
    from replay.datasets import Dataset

    mem = MemoryDrive(4, seed=4)
    first = threading.Event()

    class SlowStart(Dataset):
        n = mem.n

        def frame(self, i):
            if i == 0:
                first.wait(2.0)  # the source is busy: several credit time-outs pass
            return mem.frame(i)

    p = midpoint_node(credit=endpoint(free_port()), credit_timeout=0.2, max_frames=4)
    sub = sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    p.wait_subscribers = 1
    node, rep, stop_all = _pull_node_and_replay(p, SlowStart(), loop=False)
    try:
        clouds, _ = recv_until(sub, lambda c, s: len(c) >= 4, 60)
        node.join(30)
    finally:
        stop_all()
        sub.close(0)
    assert node.error is None and rep.error is None
    assert [c[0] for c in clouds] == [0, 1, 2, 3]
    r = node.result
    assert r["frames_out"] == 4 and r["dropped"] == 0
    # The node's retries (one per 0.2 s of the 1.5 s wait) repeat the credit the replay still
    # holds: they are answered by nothing, never by a new frame, so no scan more than asked for
    # is ever queued. A retry that crossed the frame it asked for is answered by that frame
    # again, which the node recognises and discards (duplicates), never processing it twice.
    # (A retry is granted only where the node's first credit left before its connection was up.)
    rr = rep.result
    assert r["retries"] >= 1 and rr.retry_ignored + rr.retry_granted >= 1 and rr.retry_granted <= 1
    assert rr.sent == 4 and r["queue_peak"] <= 1 and rr.resent == r["duplicates"]


def test_recorder_killed_with_sigkill_leaves_a_readable_bag(tmp_path):
    from replay import bag
    from replay.datasets import Bag

    ep, path = endpoint(free_port()), tmp_path / "crash_bag"
    pub = sockets.make_pub(ep, opts=sockets.SocketOptions(sndhwm=1000))
    rec = sapcu("record", str(path), "--connect", ep, "--topics", wire.TOPIC_POINTS)
    sent = []
    journal = path / bag.JOURNAL
    try:
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=30), "recorder never subscribed"
        seq = 0
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            msg = _good(seq=seq, n=300)
            pub.send(msg)
            sent.append(msg)
            seq += 1
            time.sleep(0.02)
            if journal.exists() and journal.read_text().count("\n") >= 15:
                break
        rec.send_signal(signal.SIGKILL)  # mid-stream, while messages keep arriving
        rec.wait(10)
        on_disk = journal.read_text().count("\n")  # messages the recorder had fully written
    finally:
        if rec.poll() is None:
            rec.kill()
        pub.close()
    assert rec.returncode == -signal.SIGKILL
    assert not (path / "metadata.yaml").exists()  # it really died without closing the bag
    frames = list(Bag(str(path)))  # the first read repairs it
    assert (path / "metadata.yaml").exists()
    n = len(frames)
    assert n >= on_disk >= 15
    assert [f.seq for f in frames] == list(range(n))  # nothing before the last message lost
    for f in frames:
        again = wire.encode(f.topic, f.points, seq=f.seq, stamp_ns=f.stamp_ns, frame_id=f.frame_id, fields=f.fields)
        assert [bytes(x) for x in again] == sent[f.seq]
    assert list(Bag(str(path)))[-1].seq == n - 1  # and it stays readable


def _capacity_s(ds) -> float:
    """Mean seconds the node's processing takes per scan (the midpoint method, measured here)."""
    from node.methods import make_upsampler

    up = make_upsampler("midpoint", ScanConfig(rate=4.0))
    up(ds.frame(0).points)  # warm-up (imports)
    t = time.perf_counter()
    for i in range(len(ds)):
        up(ds.frame(i).points)
    return (time.perf_counter() - t) / len(ds)


MIN_OUTPUTS = 6  # the overload test's outputs at least: the first (start-up) and a steady state


@pytest.mark.parametrize("load", [2, 5])
def test_overload_counts_balance_and_lag_stays_bounded(load):
    """Replay at load x what the node can process: published = processed + dropped + rejected
    exactly, and the output never falls further behind (newest wins: no queue builds up)."""
    ds = MemoryDrive(3, seed=3)
    per_scan = _capacity_s(ds)
    n = 60
    p = midpoint_node(socket=sockets.SocketOptions(rcvhwm=64))  # room for bursts while the receiver waits for the GIL
    sub = sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    stop, stop_rep = threading.Event(), threading.Event()
    p.wait_subscribers = 1
    node = Background(UpsamplerNode(p).run, stop)
    sent_at: dict[int, float] = {}
    opts = ReplayOptions(
        endpoint=p.input,
        pace="fixed",
        rate_hz=load / per_scan,
        loop=True,
        stop=None,
        wait_subscribers=1,
        wait_timeout_s=30,
        socket=sockets.SocketOptions(sndhwm=100, linger_ms=3000),
    )  # every message leaves on close

    lag = []

    def on_sent(seq, msg):
        sent_at[seq] = time.monotonic()
        # n scans, and enough outputs for a steady state: a node slowed by a busy CPU beyond its
        # measured capacity sees a higher load than asked, and outputs fewer of them
        if len(sent_at) >= n and len(lag) >= MIN_OUTPUTS:
            stop_rep.set()

    rep = Background(replay, ds, opts, stop_rep, on_sent=on_sent)
    try:
        deadline = time.monotonic() + 120
        done = False
        while time.monotonic() < deadline and not done:
            frames = sockets.recv_frames(sub, 50)
            if frames is None:
                continue
            if wire.topic_of(frames) == wire.TOPIC_UPSAMPLED:
                c = wire.decode(frames)
                lag.append((max(sent_at) - c.seq, time.monotonic() - sent_at[c.seq]))
            elif wire.topic_of(frames) == wire.TOPIC_STATS:
                s = wire.decode_stats(frames)[1]
                sent = len(sent_at)
                done = (
                    not rep.is_alive()
                    and s["frames_in"] + s["seq_gaps"] == sent
                    and s["frames_out"] + s["dropped"] + s["rejected"] + s["failed"] + s["seq_gaps"] == sent
                )
    finally:
        stop.set()
        stop_rep.set()
        node.join(10)
        rep.join(10)
        sub.close(0)
    n = len(sent_at)
    assert node.error is None and rep.error is None and rep.result.sent == n and len(lag) >= MIN_OUTPUTS, len(lag)
    r = node.result
    # Every scan published is accounted for, exactly: processed, dropped (newest wins), rejected,
    # failed, or lost in transport before the node (seq gaps: 0 unless the CPU starves the receiver).
    assert r["frames_out"] + r["dropped"] + r["rejected"] + r["failed"] + r["seq_gaps"] == n, r
    assert r["frames_in"] + r["seq_gaps"] == n and r["seq_gaps"] <= n // 10, r
    assert r["dropped"] > 0 and r["frames_out"] > 0 and r["rejected"] == r["failed"] == 0
    # The first output also carries the node's one-time start-up work (first calls, caches): under
    # a CPU-bound neighbour it lagged 19 frames once, then 1-2. The bound is on the steady state.
    seq_lag = [a for a, _ in lag][1:]
    # Newest wins: the output is at most the frames sent during ~two processing times behind,
    # at the start as at the end (a FIFO would fall further behind with every frame).
    assert max(seq_lag) <= 3 * load + 4, seq_lag
    half = len(seq_lag) // 2
    assert max(seq_lag[half:]) <= max(seq_lag[:half]) + load + 2, seq_lag
