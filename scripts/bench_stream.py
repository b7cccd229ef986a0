#!/usr/bin/env python
"""Streaming benchmark: end-to-end latency and throughput of replay -> `sapcu node` -> subscriber.

The node runs as its own process (as deployed); the replay (pull-paced, so no scan is dropped)
and the subscriber run here, so one clock measures end-to-end latency = subscriber receive time
- replay send time per seq. Throughput = output frames and points per second of wall time from
the first send to the last receive. The node's own per-stage latencies come from its stats.

    .venv/bin/python scripts/bench_stream.py --source sim --frames 5
    .venv/bin/python scripts/bench_stream.py --source kitti        # the dev scans (../shared/...)
    .venv/bin/python scripts/bench_stream.py --source sim --pace 10  # 10 Hz, newest-wins drops
    .venv/bin/python scripts/bench_stream.py --source fov --frames 100 --pace 10 --rate 8  # real FOV scans at 10 Hz
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from msgs import sockets, wire  # noqa: E402
from replay.datasets import BinFolder, SimDrive  # noqa: E402
from replay.replay import ReplayOptions, replay  # noqa: E402
from replay.simulate import Drive, Sensor  # noqa: E402

KITTI = REPO.parent / "shared" / "data" / "kitti" / "full"
FOV = [REPO.parent / "shared" / "data" / "kitti" / d for d in ("fov", "extra")]  # camera-FOV crops


class Cycle(BinFolder):
    """n frames cycling through the scan files of folders (seq 0..n-1, stamps i / 10 Hz): a long
    stream from a few real scans."""

    def __init__(self, folders, n: int):
        files = [f for d in folders for f in BinFolder(str(d)).files]
        self._set([files[i % len(files)] for i in range(n)], 10.0, 0)


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(ds, name: str, args) -> dict:
    ep_in, ep_out, ep_credit = (f"tcp://127.0.0.1:{_port()}" for _ in range(3))
    pull = args.pace == 0
    node_cmd = [
        sys.executable,
        "-m",
        "pipeline.app.cli",
        "node",
        "--input",
        ep_in,
        "--output",
        ep_out,
        "--rate",
        str(args.rate),
        "--max-range",
        str(args.max_range),
        "--threads",
        str(args.threads),
        "--device",
        args.device,
        "--wait-subscribers",
        "1",
        "--stats-period",
        "0.5",
        "--model",
        args.model,
    ]
    if args.fov:
        node_cmd += ["--fov", *(str(v) for v in args.fov)]
    if args.drop_policy:
        node_cmd += ["--drop-policy", args.drop_policy]
    if pull:
        node_cmd += ["--credit", ep_credit]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    node = subprocess.Popen(node_cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    sub = sockets.make_sub(ep_out, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    stop = threading.Event()
    sent: dict[int, int] = {}
    opts = ReplayOptions(
        endpoint=ep_in,
        pace="pull" if pull else "fixed",
        rate_hz=args.pace or 10.0,
        credit_endpoint=ep_credit,
        wait_subscribers=1,
        wait_timeout_s=300,
    )
    rep = threading.Thread(
        target=replay,
        args=(ds, opts, stop),
        kwargs={"on_sent": lambda s, m: sent.__setitem__(s, time.time_ns())},
        daemon=True,
    )
    rep.start()
    recv, points, stats = {}, {}, None
    deadline = time.monotonic() + args.timeout
    try:
        while time.monotonic() < deadline:
            frames = sockets.recv_frames(sub, 200)
            if frames is None:
                if not rep.is_alive() and len(recv) + (stats or {}).get("dropped", 0) >= len(ds):
                    break
                continue
            if wire.topic_of(frames) == wire.TOPIC_STATS:
                stats = wire.decode_stats(frames)[1]
                continue
            if wire.is_end(frames):  # the replay's source ran out: the node forwarded its end
                break
            c = wire.decode(frames)
            recv[c.seq], points[c.seq] = time.time_ns(), c.n_points
            if len(recv) >= len(ds):
                break
        time.sleep(0.6)  # one more stats period for the node's final per-stage figures
        while (frames := sockets.recv_frames(sub, 50)) is not None:
            if wire.topic_of(frames) == wire.TOPIC_STATS:
                stats = wire.decode_stats(frames)[1]
    finally:
        stop.set()
        node.terminate()  # SIGTERM: the node finishes the frame in progress, which can take long
        try:
            log = node.communicate(timeout=60)[0]
        except subprocess.TimeoutExpired:
            node.kill()
            log = node.communicate()[0] + "\n(node killed: still busy 60 s after SIGTERM)"
        sub.close(0)
    if not recv:
        raise SystemExit(f"{name}: no output within --timeout {args.timeout:g} s; node log tail:\n{log[-2000:]}")
    seqs = sorted(recv)
    lat = np.array([(recv[s] - sent[s]) / 1e6 for s in seqs])
    wall = (max(recv.values()) - min(sent.values())) / 1e9
    n_in = [len(ds.frame(i).points) for i in range(len(ds))]
    return {
        "source": name,
        "frames_sent": len(sent),
        "frames_received": len(recv),
        "mean_points_in": float(np.mean(n_in)),
        "mean_points_out": float(np.mean([points[s] for s in seqs])),
        "e2e_latency_ms": {
            "mean": float(lat.mean()),
            "p50": float(np.median(lat)),
            "p99": float(np.percentile(lat, 99)),
            "max": float(lat.max()),
            "first": float(lat[0]),
        },
        "throughput_fps": len(recv) / wall if wall > 0 else None,
        "throughput_points_out_per_s": sum(points.values()) / wall if wall > 0 else None,
        "node_dropped": (stats or {}).get("dropped"),
        "node_dropped_by_reason": (stats or {}).get("dropped_by_reason"),
        "in_order": seqs == sorted(recv, key=recv.get),
        "node_latency_ms_last_period": (stats or {}).get("latency_ms"),
    }


def transport(ds, name: str, scale: int, repeats: int = 20) -> dict:
    """Wire + ZeroMQ cost alone: publish each scan (points repeated `scale` times, like an 8x
    output) to a subscriber here, decoded and validated; latency = receive - send."""
    ep = f"tcp://127.0.0.1:{_port()}"
    pub = sockets.make_pub(ep, opts=sockets.SocketOptions(sndhwm=1000, rcvhwm=1000))
    sub = sockets.make_sub(ep, [wire.TOPIC_POINTS], opts=sockets.SocketOptions(sndhwm=1000, rcvhwm=1000))
    try:
        pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=30)
        scans = [np.repeat(ds.frame(i).points, scale, 0) for i in range(len(ds))]
        lat, t0, pts = [], time.perf_counter(), 0
        for k in range(repeats):
            scan = scans[k % len(scans)]
            t_send = time.perf_counter()
            pub.send(wire.encode(wire.TOPIC_POINTS, scan, seq=k, stamp_ns=k))
            cloud = wire.decode(sub.recv_multipart(copy=False))
            lat.append((time.perf_counter() - t_send) * 1e3)
            pts += cloud.n_points
        wall = time.perf_counter() - t0
    finally:
        pub.close()
        sub.close(0)
    lat = np.array(lat)
    return {
        "source": f"{name} transport x{scale}",
        "points_per_message": int(np.mean([len(s) for s in scans])),
        "latency_ms": {"mean": float(lat.mean()), "p50": float(np.median(lat)), "max": float(lat.max())},
        "messages_per_s": repeats / wall,
        "points_per_s": pts / wall,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", choices=["sim", "kitti", "fov", "both"], default="both")
    ap.add_argument("--frames", type=int, default=3, help="simulated frames; fov: frames cycling through its 5 scans")
    ap.add_argument("--azimuth-step", type=float, default=0.1728, help="simulated sensor, degrees")
    ap.add_argument("--beams", type=int, default=64)
    ap.add_argument("--rate", type=float, default=8.0, help="upsampling rate")
    ap.add_argument("--max-range", type=float, default=0.0, help="node range limit, metres (0 = none)")
    ap.add_argument("--fov", type=float, nargs=2, metavar=("LO", "HI"), help="node azimuth window, degrees")
    ap.add_argument("--model", default="", help="projector file (default: the shipped model)")
    ap.add_argument(
        "--pace", type=float, default=0.0, help="publish at this many Hz (0 = pull: as fast as the node takes)"
    )
    ap.add_argument("--drop-policy", default="", help="the node's --drop-policy (default: the node's own)")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per source")
    ap.add_argument("--json", default="", help="also write the results here")
    ap.add_argument(
        "--transport-only",
        action="store_true",
        help="measure wire + ZeroMQ alone (scan and 8x-sized messages, no node)",
    )
    args = ap.parse_args()
    sources = []
    if args.source in ("sim", "both"):
        el = np.linspace(2.0, -24.9, args.beams) if args.beams != 64 else None
        sensor = (
            Sensor(azimuth_step_deg=args.azimuth_step)
            if el is None
            else Sensor(elevations_deg=list(el), azimuth_step_deg=args.azimuth_step)
        )
        sources.append(("sim", SimDrive(Drive(n_frames=args.frames, seed=0, sensor=sensor))))
    if args.source in ("kitti", "both"):
        if KITTI.is_dir():
            sources.append(("kitti_dev", BinFolder(str(KITTI))))
        else:
            print(f"skipping KITTI: {KITTI} not present", file=sys.stderr)
    if args.source == "fov":
        sources.append(("kitti_fov", Cycle(FOV, args.frames)))
    results = []
    for name, ds in sources:
        if args.transport_only:
            results += [transport(ds, name, 1), transport(ds, name, int(args.rate))]
        else:
            results.append(run(ds, name, args))
    text = json.dumps(results, indent=1)
    print(text)
    if args.json:
        Path(args.json).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
