"""Scale-out over loopback: distributor -> N workers -> merger. Outputs come in seq order, every
scan is accounted for (published = out + dropped + rejected + failed + gave_up + seq_gaps), also
when frames are lost in transport, the end of stream comes out of the merger after the last
output, all workers share the work, and a worker killed with SIGKILL costs at most the job it held."""

from __future__ import annotations

import json
import signal
import threading
import time

import numpy as np
import pytest
from stream_helpers import REPO, Background, MemoryDrive, endpoint, free_port, sapcu

from msgs import sockets, wire
from node.node import NodeParams
from node.scaleout import (
    DistributorParams,
    MergerParams,
    Reorder,
    WorkerParams,
    run_distributor,
    run_merger,
    run_worker,
)
from pipeline.method.common.config import ScanConfig
from replay.replay import ReplayOptions, replay


def test_reorder_releases_in_order_and_gives_up_on_gaps():
    r = Reorder(window=2, timeout_s=10.0)
    r.add(5, "a", 0.0)  # a worker's result before the distributor named any job: held
    assert r.release(0.0) == []
    r.expect(5)
    assert r.release(0.0) == ["a"]
    r.add(7, "c", 0.1)  # 6 is still being worked on
    assert r.release(0.1) == []
    r.add(6, None, 0.2, ordered=True)  # 6 was dropped upstream (a skip): 7 may go
    assert r.release(0.2) == ["c"]
    for j, t in ((9, 0.3), (10, 0.4)):
        r.add(j, str(j), t)
    assert r.release(0.4) == [] and r.gave_up == 0  # 8 missing; two held = the window
    r.add(11, "11", 0.5)
    assert r.release(0.5) == ["9", "10", "11"] and r.gave_up == 1  # window exceeded: 8 given up
    assert not r.add(8, "late", 0.6) and r.late == 1  # ... and not published out of order
    for j in range(14, 30):  # a burst of skips behind a job in work (12): no reason to give it up
        r.add(j, None, 1.0, ordered=True)
    assert r.release(1.0) == [] and r.gave_up == 1
    r.add(13, "13", 1.0)
    assert r.release(5.0) == [] and r.release(11.5) == ["13"] and r.gave_up == 2  # timeout gives up 12
    assert r.next == 30 and not r.held


def _pipeline(n_workers, **merger_kw):
    eps = {k: endpoint(free_port()) for k in ("input", "work", "results", "output")}
    sub = sockets.make_sub(
        eps["output"], [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS], opts=sockets.SocketOptions(rcvhwm=1000)
    )  # the test reads slower than a burst
    stop = threading.Event()
    merger = Background(
        run_merger,
        MergerParams(results=eps["results"], output=eps["output"], stats_period=0.1, wait_subscribers=1, **merger_kw),
        stop,
    )
    dist = Background(
        run_distributor,
        DistributorParams(
            input=eps["input"], work=eps["work"], results=eps["results"], stats_period=0.1, max_points=5000
        ),
        stop,
    )
    node = NodeParams(scan=ScanConfig(rate=4.0), method="midpoint")
    workers = [
        Background(run_worker, WorkerParams(work=eps["work"], results=eps["results"], node=node), stop)
        for _ in range(n_workers)
    ]
    return eps, sub, stop, [merger, dist, *workers]


def _collect(sub, until, timeout_s):
    clouds, last = [], None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        frames = sockets.recv_frames(sub, 50)
        if frames is None:
            continue
        if wire.topic_of(frames) == wire.TOPIC_UPSAMPLED:
            c = wire.decode(frames)
            clouds.append((c.seq, c.n_points))
        elif wire.topic_of(frames) == wire.TOPIC_STATS:
            last = wire.decode_stats(frames)[1]
            if until(clouds, last):
                break
    return clouds, last


def _balanced(s, sent):
    return s["frames_out"] + s["dropped"] + s["rejected"] + s["failed"] + s["gave_up"] + s["seq_gaps"] == sent


@pytest.mark.slow
def test_frames_lost_in_transport_are_counted_and_the_end_comes_out_of_the_merger():
    """A publisher that skips seq numbers (frames lost before the distributor, also the last
    ones, which only the end names): the distributor counts them as seq_gaps, the merger forwards
    the end of stream after its last output, and the identity holds exactly on the end's counts."""
    eps, sub, stop, threads = _pipeline(2)
    ds = MemoryDrive(3, seed=6)
    n, lost = 30, {3, 4, 11, 20, 28, 29}  # 28, 29: lost at the end, after the last frame that came
    pub = sockets.make_pub(eps["input"], opts=sockets.SocketOptions(sndhwm=1000))
    end, clouds = None, []
    try:
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=20)
        _, ready = _collect(sub, lambda c, s: s["workers"] == 2, 30)
        assert ready and ready["workers"] == 2, ready
        for seq in range(n):
            if seq == 15:  # a numbered frame the distributor rejects (NaN): rejected, not also a gap
                frames = list(wire.encode(wire.TOPIC_POINTS, ds.frame(0).points, seq=seq, stamp_ns=seq))
                pub.send(frames[:2] + [np.full(len(frames[2]) // 4, np.nan, "<f4").tobytes()])
            elif seq not in lost:
                pub.send(wire.encode(wire.TOPIC_POINTS, ds.frame(seq % 3).points, seq=seq, stamp_ns=seq))
            if seq == 7:
                pub.send([wire.TOPIC_POINTS.encode(), b"{bad header", b""])
        pub.send(wire.encode_end(wire.TOPIC_POINTS, n - 1, n))
        deadline = time.monotonic() + 60
        while end is None and time.monotonic() < deadline:
            frames = sockets.recv_frames(sub, 50)
            if frames is None or wire.topic_of(frames) != wire.TOPIC_UPSAMPLED:
                continue
            if wire.is_end(frames):
                end = wire.decode_end(frames)
            else:
                clouds.append(wire.decode(frames).seq)
        threads[0].join(10)  # the merger finishes on the end
    finally:
        stop.set()
        for t in threads:
            t.join(10)
        pub.close()
        sub.close(0)
    assert all(t.error is None for t in threads), [t.error for t in threads]
    assert end is not None, "no end of stream from the merger"
    c = end.counts
    assert c["seq_gaps"] == len(lost) and c["rejected"] == 2 and c["frames_in"] == n - len(lost) - 1
    assert _balanced(c, n + 1), c  # published by the source: n frames + 1 malformed message
    assert c["frames_out"] == len(clouds) == end.frames and clouds == sorted(clouds) and not (lost | {15}) & set(clouds)
    assert end.last_seq == clouds[-1] and c["input_last_seq"] == n - 1 and c["input_frames"] == n


@pytest.mark.slow
def test_two_workers_share_the_work_in_seq_order_and_every_scan_is_accounted_for():
    eps, sub, stop, threads = _pipeline(2)
    merger, dist, *workers = threads
    ds = MemoryDrive(3, seed=4)
    n = 40
    pub = sockets.make_pub(eps["input"], opts=sockets.SocketOptions(sndhwm=1000))
    try:
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=20)
        _, ready = _collect(sub, lambda c, s: s["workers"] == 2, 30)  # both workers said "ready"
        assert ready and ready["workers"] == 2, ready
        bad = 0
        for seq in range(n):  # faster than two workers: some are dropped (newest wins)
            pub.send(wire.encode(wire.TOPIC_POINTS, ds.frame(seq % 3).points, seq=seq, stamp_ns=seq))
            if seq % 10 == 5:
                pub.send([wire.TOPIC_POINTS.encode(), b"{bad header", b""])
                bad += 1
            time.sleep(0.01)
        clouds, stats = _collect(sub, lambda c, s: s["frames_in"] == n and _balanced(s, n + bad), 30)
    finally:
        stop.set()
        for t in threads:
            t.join(10)
        pub.close()
        sub.close(0)
    assert all(t.error is None for t in threads), [t.error for t in threads]
    seqs = [c[0] for c in clouds]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs) and seqs  # strictly in seq order
    assert all(m == 4 * len(ds.frame(s % 3).points) for s, m in clouds)
    assert stats["rejected"] == bad and stats["distributor"]["rejected_by_reason"] == {"header": bad}
    assert _balanced(stats, n + bad) and stats["frames_out"] == len(clouds), (json.dumps(stats), len(clouds))
    jobs = [w.result["done"] for w in workers]
    assert all(j > 0 for j in jobs) and sum(jobs) >= len(clouds)  # both workers did some of them
    assert stats["workers"] == 2


@pytest.mark.slow
def test_a_killed_worker_costs_at_most_its_job_and_the_stream_goes_on():
    eps, sub, stop, threads = _pipeline(1, window=4, timeout_s=1.0)
    killed = sapcu(
        "worker",
        "--work",
        eps["work"],
        "--results",
        eps["results"],
        "--method",
        "midpoint",
        "--rate",
        "4",
        "--threads",
        "1",
    )
    ds = MemoryDrive(2, seed=5, sensor=None)
    rep_stop = threading.Event()
    sent = []
    rep = Background(
        replay,
        ds,
        # A deep send queue: on a busy machine the distributor can fall behind a 40 Hz stream, and
        # what ZeroMQ drops at a full PUB queue reaches no one who could count it (CI failed so).
        ReplayOptions(
            endpoint=eps["input"],
            pace="fixed",
            rate_hz=40,
            loop=True,
            wait_subscribers=1,
            wait_timeout_s=30,
            socket=sockets.SocketOptions(sndhwm=1000),
        ),
        rep_stop,
        on_sent=lambda s, m: sent.append(s),
    )
    try:
        clouds, stats = _collect(sub, lambda c, s: s["workers"] == 2 and len(c) >= 10, 40)
        assert stats and stats["workers"] == 2, "the worker process never joined"
        # Frozen first (SIGSTOP): its pending "ready" gets it the next job (or it froze holding
        # one), which it never returns; the merger gives that job up after timeout_s. Only then
        # SIGKILL: the killed worker provably held a job.
        gave_up_before = stats["gave_up"]
        killed.send_signal(signal.SIGSTOP)
        held, frozen = _collect(sub, lambda c, s: s["gave_up"] > gave_up_before, 30)
        assert frozen and frozen["gave_up"] == gave_up_before + 1, frozen
        killed.send_signal(signal.SIGKILL)
        killed.wait(10)
        clouds += held
        n_before = len(clouds)
        more, _ = _collect(sub, lambda c, s: len(c) >= 20, 30)
        rep_stop.set()
        rep.join(10)
        _, stats = _collect(sub, lambda c, s: s["frames_in"] == len(sent) and _balanced(s, len(sent)), 15)
    finally:
        stop.set()
        rep_stop.set()
        for t in threads:
            t.join(10)
        if killed.poll() is None:
            killed.kill()
        sub.close(0)
    assert all(t.error is None for t in threads), [t.error for t in threads]
    assert n_before >= 10 and len(more) >= 20  # frames keep coming from the surviving worker
    seqs = [c[0] for c in clouds + more]
    assert seqs == sorted(seqs)
    assert stats is not None and _balanced(stats, len(sent)), stats
    assert stats["gave_up"] == gave_up_before + 1  # the job the killed worker held, and no other


def test_scaleout_launch_file_lists_distributor_workers_and_merger():
    from node.launch import load_launch

    specs = load_launch(str(REPO / "launch" / "scaleout.toml"), ["bind_host:=127.0.0.1"])
    names = [s.name for s in specs]
    assert names[:2] == ["replay", "distributor"] and "merger" in names
    assert sum(s.command == "worker" for s in specs) == 2
    for s in specs:
        assert all("0.0.0.0" not in a for a in s.argv)
    assert any("--method" in s.argv and "sapcu" in s.argv for s in specs if s.command == "worker")


@pytest.mark.slow
def test_scaleout_launch_runs_to_completion_as_processes(tmp_path):
    out = tmp_path / "view"
    ports = [f"{k}_port:={free_port()}" for k in ("input", "output", "work", "results")]
    proc = sapcu(
        "launch",
        "launch/scaleout.toml",
        "method:=midpoint",
        "frames:=4",
        "beams:=8",
        "scan_rate:=20",
        f"out:={out}",
        *ports,
    )
    try:
        log, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, log
    assert "viewer (required) finished" in log and "Traceback" not in log
    for name in ("distributor", "worker1", "worker2", "merger"):
        assert f"[{name}]" in log
    assert "while stopping" not in log  # every process stopped cleanly (exit 0) on the launcher's SIGINT
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 4 and summary["mean_points_per_frame"] > 8 * 1000
