#!/usr/bin/env python
"""Benchmarks of the reliability work (figures, not tests): overload latency and scale-out throughput.

load      `sapcu node` (its own process) first pulled as fast as it goes (its capacity, fps), then
          fed by a fixed-rate replay at L x that capacity for --seconds: end-to-end latency
          (subscriber receive - replay send, one clock) and the balance published = processed +
          dropped + rejected (+ lost before the node) from the node's final stats.
soak      the node pulled at full rate for --minutes: counts balance, memory stays flat.
scaleout  replay at --overdrive x the 1-worker capacity -> `sapcu distributor` -> N `sapcu worker`
          -> `sapcu merger` (all own processes): output frames per second in steady state.

    .venv/bin/python scripts/bench_reliability.py load --loads 2 5
    .venv/bin/python scripts/bench_reliability.py scaleout --workers 1 2
    .venv/bin/python scripts/bench_reliability.py soak --minutes 10      (or scripts/soak.sh; not in CI)
    (--method sapcu for the neural method; --beams/--azimuth-step set the scan size)
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from msgs import sockets, wire  # noqa: E402
from node.methods import METHODS  # noqa: E402
from replay.datasets import Dataset, Frame  # noqa: E402
from replay.replay import ReplayOptions, replay  # noqa: E402
from replay.simulate import Drive, Sensor, _hdl64_elevations  # noqa: E402


def _send_clock(sent: dict, stop, seconds: float):
    """The replay's on_sent callback: record each seq's send time in `sent` and set `stop`
    `seconds` after the first send."""
    t_stop = [None]

    def on_sent(s, m):
        sent[s] = time.monotonic()
        if t_stop[0] is None:
            t_stop[0] = time.monotonic() + seconds
        elif time.monotonic() > t_stop[0]:
            stop.set()

    return on_sent


def _port() -> str:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"


class Mem(Dataset):
    def __init__(self, args):
        el = _hdl64_elevations()
        sensor = Sensor(elevations_deg=list(np.linspace(el[0], el[-1], args.beams)), azimuth_step_deg=args.azimuth_step)
        drive = Drive(n_frames=args.frames, seed=0, sensor=sensor)
        self.frames = [Frame(drive.scan(i), drive.stamp_ns(i), i) for i in range(args.frames)]
        self.n = len(self.frames)

    def frame(self, i):
        return self.frames[i]


def _spawn(*argv) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline.app.run", *argv],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _stop(procs) -> list[str]:
    """SIGINT each process; their output (the node's last line holds its final counts)."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    logs = []
    for p in procs:
        try:
            logs.append(p.communicate(timeout=30)[0])
        except subprocess.TimeoutExpired:
            p.kill()
            logs.append("")
    return logs


def _final_counts(log: str) -> dict:
    """{name: int} from the node's 'upsampler stopped: frames_in=... ' line."""
    for line in reversed(log.splitlines()):
        if " stopped: " in line:
            return {k: int(v) for k, v in (kv.split("=") for kv in line.split(" stopped: ")[1].split())}
    return {}


def _measure(sub, sent: dict, rep, seconds_after: float = 1.5):
    """(receive times {seq: t}, last stats) until the replay ended and seconds_after passed."""
    recv, stats, t_end = {}, None, None
    while True:
        frames = sockets.recv_frames(sub, 50)
        if not rep.is_alive() and t_end is None:
            t_end = time.monotonic() + seconds_after
        if t_end is not None and time.monotonic() > t_end:
            return recv, stats
        if frames is None:
            continue
        if wire.topic_of(frames) == wire.TOPIC_STATS:
            stats = wire.decode_stats(frames)[1]
        elif wire.topic_of(frames) == wire.TOPIC_UPSAMPLED:
            recv[wire.decode(frames).seq] = time.monotonic()


def _node_argv(args, inp, out, *extra):
    return [
        "node",
        "--input",
        inp,
        "--output",
        out,
        "--method",
        args.method,
        "--rate",
        str(args.rate),
        "--threads",
        "1",
        "--stats-period",
        "0.5",
        "--wait-subscribers",
        "1",
        *extra,
    ]


def capacity(args, ds) -> float:
    """Frames per second the node sustains when pulled (credits: never more than it can take)."""
    inp, out, credit = _port(), _port(), _port()
    node = _spawn(*_node_argv(args, inp, out, "--credit", credit))
    sub = sockets.make_sub(out, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    stop, sent = threading.Event(), {}
    n = args.capacity_frames
    rep = threading.Thread(
        target=replay,
        args=(
            ds,
            ReplayOptions(
                endpoint=inp, pace="pull", credit_endpoint=credit, loop=True, wait_subscribers=1, wait_timeout_s=120
            ),
            stop,
        ),
        kwargs={"on_sent": lambda s, m: (sent.__setitem__(s, time.monotonic()), len(sent) >= n + 2 and stop.set())},
        daemon=True,
    )
    rep.start()
    try:
        recv, _ = _measure(sub, sent, rep)
    finally:
        stop.set()
        _stop([node])
        sub.close(0)
    t = sorted(recv.values())[2:]  # the first frames pay for warm-up
    return (len(t) - 1) / (t[-1] - t[0])


def bench_load(args) -> dict:
    ds = Mem(args)
    fps = capacity(args, ds)
    out_rows = {
        "method": args.method,
        "points_per_scan": int(np.mean([len(f.points) for f in ds.frames])),
        "capacity_fps": round(fps, 2),
        "loads": [],
    }
    for load in args.loads:
        inp, out = _port(), _port()
        node = _spawn(*_node_argv(args, inp, out))
        sub = sockets.make_sub(out, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
        stop, sent = threading.Event(), {}
        on_sent = _send_clock(sent, stop, args.seconds)

        rep = threading.Thread(
            target=replay,
            args=(
                ds,
                ReplayOptions(
                    endpoint=inp,
                    pace="fixed",
                    rate_hz=load * fps,
                    loop=True,
                    wait_subscribers=1,
                    wait_timeout_s=120,
                    socket=sockets.SocketOptions(sndhwm=1000, linger_ms=3000),
                ),
                stop,
            ),
            kwargs={"on_sent": on_sent},
            daemon=True,
        )
        rep.start()
        try:
            recv, stats = _measure(sub, sent, rep, seconds_after=3.0)
        finally:
            stop.set()
            log = _stop([node])[0]
            sub.close(0)
        lat = np.array([(recv[s] - sent[s]) * 1e3 for s in sorted(recv)])
        s = _final_counts(log) or stats or {}  # the node's own final totals
        out_rows["loads"].append(
            {
                "load": load,
                "replay_hz": round(load * fps, 2),
                "published": len(sent),
                "processed": s.get("frames_out"),
                "dropped": s.get("dropped"),
                "rejected": s.get("rejected"),
                "failed": s.get("failed"),
                "lost_before_node": s.get("seq_gaps"),
                "frames_in": s.get("frames_in"),
                "balanced": len(sent)
                == sum(s.get(k, 0) for k in ("frames_out", "dropped", "rejected", "failed", "seq_gaps")),
                "e2e_latency_ms": {
                    "p50": round(float(np.median(lat)), 1),
                    "p95": round(float(np.percentile(lat, 95)), 1),
                    "max": round(float(lat.max()), 1),
                },
                "latency_first_half_max_ms": round(float(lat[: len(lat) // 2].max()), 1),
                "latency_second_half_max_ms": round(float(lat[len(lat) // 2 :].max()), 1),
            }
        )
    return out_rows


def bench_scaleout(args) -> dict:
    ds = Mem(args)
    fps1 = capacity(args, ds)
    rows = {
        "method": args.method,
        "points_per_scan": int(np.mean([len(f.points) for f in ds.frames])),
        "node_capacity_fps": round(fps1, 2),
        "replay_hz": round(args.overdrive * fps1, 2),
        "runs": [],
    }
    for n in args.workers:
        inp, work, results, out = _port(), _port(), _port(), _port()
        procs = [
            _spawn("merger", "--results", results, "--output", out, "--wait-subscribers", "1", "--stats-period", "0.5"),
            _spawn("distributor", "--input", inp, "--work", work, "--results", results),
        ]
        procs += [
            _spawn(
                "worker",
                "--work",
                work,
                "--results",
                results,
                "--method",
                args.method,
                "--rate",
                str(args.rate),
                "--threads",
                "1",
                "--name",
                f"worker{i}",
            )
            for i in range(n)
        ]
        sub = sockets.make_sub(out, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
        stop, sent = threading.Event(), {}
        time.sleep(args.warmup)  # the workers' imports (their "ready" comes after)
        on_sent = _send_clock(sent, stop, args.seconds)

        rep = threading.Thread(
            target=replay,
            args=(
                ds,
                ReplayOptions(
                    endpoint=inp,
                    pace="fixed",
                    rate_hz=args.overdrive * fps1,
                    loop=True,
                    wait_subscribers=1,
                    wait_timeout_s=120,
                ),
                stop,
            ),
            kwargs={"on_sent": on_sent},
            daemon=True,
        )
        rep.start()
        try:
            recv, stats = _measure(sub, sent, rep, seconds_after=3.0)
        finally:
            stop.set()
            _stop(procs)
            sub.close(0)
        t = sorted(recv.values())[2:]
        s = stats or {}
        rows["runs"].append(
            {
                "workers": n,
                "published": len(sent),
                "frames_out": s.get("frames_out"),
                "dropped": s.get("dropped"),
                "rejected": s.get("rejected"),
                "gave_up": s.get("gave_up"),
                "balanced": len(sent)
                == sum(s.get(k, 0) for k in ("frames_out", "dropped", "rejected", "failed", "gave_up")),
                "throughput_fps": round((len(t) - 1) / (t[-1] - t[0]), 2) if len(t) > 1 else None,
                "in_seq_order": sorted(recv) == sorted(recv, key=recv.get),
            }
        )
    return rows


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def soak(args) -> dict:
    """The node at full rate (pulled: every scan it can take) for --minutes: counts must balance
    exactly, memory must stay flat. Samples the node's RSS every --sample-s seconds and each
    frame's end-to-end latency; writes a PNG of both over time (--plot); one progress line a minute."""
    ds = Mem(args)
    inp, out, credit = _port(), _port(), _port()
    node = _spawn(*_node_argv(args, inp, out, "--credit", credit))
    sub = sockets.make_sub(out, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    stop, sent = threading.Event(), {}
    rep = threading.Thread(
        target=replay,
        args=(
            ds,
            ReplayOptions(
                endpoint=inp, pace="pull", credit_endpoint=credit, loop=True, wait_subscribers=1, wait_timeout_s=300
            ),
            stop,
        ),
        kwargs={"on_sent": lambda s, m: sent.__setitem__(s, time.monotonic())},
        daemon=True,
    )
    rep.start()
    t0 = time.monotonic()
    t_end = t0 + args.minutes * 60
    lat, rss, stats, received = [], [], None, 0  # lat: (t s, ms); rss: (t s, MiB)
    next_sample, next_report = t0, t0 + 60
    log = ""
    try:
        while time.monotonic() < t_end:
            frames = sockets.recv_frames(sub, 100)
            now = time.monotonic()
            if frames is not None and wire.topic_of(frames) == wire.TOPIC_UPSAMPLED:
                seq = wire.decode(frames).seq
                received += 1
                lat.append((now - t0, (now - sent[seq]) * 1e3))
            elif frames is not None:
                stats = wire.decode_stats(frames)[1]
            if now >= next_sample:
                rss.append((now - t0, _rss_mb(node.pid)))
                next_sample += args.sample_s
            if now > next_report:
                print(f"soak: {len(sent)} sent, {received} received, node RSS {rss[-1][1]:.0f} MiB", flush=True)
                next_report += 60
        stop.set()  # the replay stops (a looping replay: no end of stream); the node finishes its work
        rep.join(30)
        published = len(sent)

        def balanced(s):
            return (
                s is not None
                and s["frames_in"] + s["seq_gaps"] == published
                and s["frames_out"] + s["dropped"] + s["rejected"] + s["failed"] + s["seq_gaps"] == published
            )

        deadline = time.monotonic() + 120
        while not balanced(stats) and time.monotonic() < deadline:  # the last scan asked for is still in work
            frames = sockets.recv_frames(sub, 100)
            if frames is None:
                continue
            if wire.topic_of(frames) == wire.TOPIC_STATS:
                stats = wire.decode_stats(frames)[1]
            else:
                received += 1
    finally:
        stop.set()
        log = _stop([node])[0]
        sub.close(0)
    final = _final_counts(log) or stats or {}
    published = len(sent)
    ms = np.array([v for _, v in lat])
    r = np.array(rss)
    half = r[len(r) // 2 :] if len(r) >= 4 else r
    slope = float(np.polyfit(half[:, 0] / 60, half[:, 1], 1)[0]) if len(half) >= 2 else None
    res = {
        "minutes": args.minutes,
        "method": args.method,
        "points_per_scan": int(np.mean([len(f.points) for f in ds.frames])),
        "published": published,
        "received": received,
        "node": {
            k: final.get(k)
            for k in (
                "frames_in",
                "frames_out",
                "dropped",
                "rejected",
                "failed",
                "seq_gaps",
                "send_dropped",
                "connections_dropped",
                "duplicates",
                "retries",
                "queue_peak",
            )
        },
        "balanced": published
        == sum(final.get(k, 0) for k in ("frames_out", "dropped", "rejected", "failed", "seq_gaps"))
        and final.get("frames_out") == received,
        "fps": round(received / (args.minutes * 60), 3),
        "e2e_latency_ms": {
            "p50": round(float(np.median(ms)), 1),
            "p99": round(float(np.percentile(ms, 99)), 1),
            "max": round(float(ms.max()), 1),
        }
        if len(ms)
        else None,
        "node_rss_mb": {
            "first": round(float(r[0, 1]), 1),
            "after_1_min": round(float(r[r[:, 0] >= 60][0, 1]), 1) if (r[:, 0] >= 60).any() else None,
            "last": round(float(r[-1, 1]), 1),
            "max": round(float(r[:, 1].max()), 1),
            "slope_second_half_mb_per_min": None if slope is None else round(slope, 3),
        }
        if len(r)
        else None,
        "samples": len(r),
    }
    if args.plot and len(r) and len(lat):
        res["plot"] = _plot(args.plot, r, np.array(lat), res)
    return res


def _plot(path: str, rss: np.ndarray, lat: np.ndarray, res: dict) -> str:
    """PNG: node RSS (MiB) and end-to-end latency (ms) over the soak's minutes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    a.plot(rss[:, 0] / 60, rss[:, 1], ".-")
    a.set_ylabel("node RSS (MiB)")
    a.set_title(
        f"soak: {res['minutes']:g} min, --method {res['method']}, {res['points_per_scan']} points a scan, "
        f"{res['published']} published, balanced={res['balanced']}"
    )
    a.grid(True, alpha=0.3)
    b.plot(lat[:, 0] / 60, lat[:, 1], ".", markersize=3)
    b.set_ylabel("end-to-end latency (ms)")
    b.set_xlabel("minutes")
    b.grid(True, alpha=0.3)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return str(path)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=["load", "scaleout", "soak"])
    ap.add_argument("--minutes", type=float, default=10.0, help="soak duration")
    ap.add_argument("--method", default="midpoint", choices=METHODS)
    ap.add_argument("--rate", type=float, default=8.0)
    ap.add_argument("--beams", type=int, default=16)
    ap.add_argument("--azimuth-step", type=float, default=1.0)
    ap.add_argument("--frames", type=int, default=4, help="distinct scans (replayed in a loop)")
    ap.add_argument("--seconds", type=float, default=20.0, help="replay time per run")
    ap.add_argument("--capacity-frames", type=int, default=20)
    ap.add_argument("--loads", type=float, nargs="+", default=[2.0, 5.0])
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--overdrive", type=float, default=4.0, help="scale-out replay rate / 1-worker capacity")
    ap.add_argument("--warmup", type=float, default=6.0, help="seconds for the processes to start")
    ap.add_argument("--sample-s", type=float, default=10.0, help="soak: seconds between RSS samples")
    ap.add_argument("--plot", default="", help="soak: PNG of RSS and latency over time")
    args = ap.parse_args()
    res = {"load": bench_load, "scaleout": bench_scaleout, "soak": soak}[args.what](args)
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
