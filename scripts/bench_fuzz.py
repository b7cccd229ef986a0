#!/usr/bin/env python
"""Fuzz benchmark: N generated malformed messages (tests/support/malformed.py: cases derived with hypothesis
from every rule of docs/wire_format.md, every rejection reason, malformed ends of stream, hand
cases, random bytes, other topics that share the prefix) thrown over loopback at a real node, a real scale-out distributor (with
a worker and a merger behind it) and a real recorder, all at once. Exact counts per receiver:
published must be 0 and rejected must equal sent, per reason where the reason is fixed.

    .venv/bin/python scripts/bench_fuzz.py                  # 10,000 messages
    .venv/bin/python scripts/bench_fuzz.py -n 600 --seed 3  # the CI run (tests/test_fuzz.py)
    .venv/bin/python scripts/bench_fuzz.py --node-process --seed 25   # a real `sapcu node` process

Messages valid on the wire but not for a node (empty cloud, more than --max-points, fields other
than x, y, z[, intensity]) go to the node and the distributor only, on a second publisher: a
recorder rightly stores them. The run ends with a valid end of stream, on which the node and the
recorder finish by themselves. Prints one JSON object; exit 0 when every count is exact.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))  # support.malformed: test support, not the product

from support import malformed  # noqa: E402

from msgs import sockets, wire  # noqa: E402
from node.node import NodeParams, UpsamplerNode  # noqa: E402
from node.scaleout import DistributorParams, MergerParams, WorkerParams, run_distributor, run_merger, run_worker  # noqa: E402
from pipeline.method.common.config import ScanConfig  # noqa: E402
from replay.bag import record  # noqa: E402

HWM = 1_000_000  # every queue holds the whole run: nothing is lost to a high-water mark


def _port() -> str:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"


class _Thread(threading.Thread):
    def __init__(self, fn, *args, **kw):
        super().__init__(daemon=True)
        self.fn, self.args, self.kw, self.result, self.error = fn, args, kw, None, None
        self.start()

    def run(self):
        try:
            self.result = self.fn(*self.args, **self.kw)
        except BaseException as exc:  # reported in the result
            self.error = exc


class _Watch:
    """Reads the node's and the merger's outputs: published clouds, latest stats, ends."""

    def __init__(self, endpoints: list[str]):
        self.sub = sockets.make_sub(
            endpoints, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS], opts=sockets.SocketOptions(rcvhwm=HWM)
        )
        self.published = collections.Counter()
        self.stats: dict[str, dict] = {}
        self.ends: list[wire.End] = []

    def until(self, cond, timeout_s: float, what: str, threads=None) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            failed = {k: t.error for k, t in (threads or {}).items() if t.error is not None}
            if failed:
                raise TimeoutError(f"{what}: {', '.join(f'{k} failed ({e!r})' for k, e in failed.items())}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"{what}: not within {timeout_s:g} s")
            frames = sockets.recv_frames(self.sub, 50)
            if frames is None:
                continue
            topic = wire.topic_of(frames)
            if topic == wire.TOPIC_STATS:
                s = wire.decode_stats(frames)[1]
                self.stats[s.get("node", "?")] = s
            elif wire.is_end(frames):
                self.ends.append(wire.decode_end(frames))
            else:
                self.published[topic] += 1

    def get(self, node: str, key: str, default=0):
        s = self.stats.get(node, {})
        return (s.get("distributor", {}) if node == "merger" else s).get(key, default)


def nres_reasons(watch: _Watch) -> dict:
    """The node's rejections by reason, from its last stats message (sent as it stopped)."""
    return watch.get("upsampler", "rejected_by_reason", {})


def run(n: int, seed: int = 0, timeout_s: float = 300.0) -> dict:
    """Throw n malformed messages (seed) at a node, a distributor and a recorder; the report."""
    msgs = malformed.generate(n, seed)
    node_only = [m for m in msgs if m[1] in malformed.NODE_ONLY]  # by reason: hand cases have them too
    wire_rules = [m for m in msgs if m[1] not in malformed.NODE_ONLY]
    pub_all, pub_node = (sockets.make_pub(_port(), opts=sockets.SocketOptions(sndhwm=HWM)) for _ in range(2))
    eps = {k: _port() for k in ("node_out", "work", "results", "merged")}
    opts = sockets.SocketOptions(rcvhwm=HWM, sndhwm=HWM)
    stop, node_stop, rec_stop = threading.Event(), threading.Event(), threading.Event()  # node.run sets its own
    node = UpsamplerNode(
        NodeParams(
            input=[pub_all.endpoint, pub_node.endpoint],
            output=eps["node_out"],
            stats_period=0.1,
            scan=ScanConfig(rate=4.0),
            method="midpoint",
            max_points=malformed.MAX_POINTS,
            socket=opts,
            end_timeout=10.0,
        )
    )
    watch = _Watch([eps["node_out"], eps["merged"]])
    threads = {
        "node": _Thread(node.run, node_stop),
        "merger": _Thread(
            run_merger, MergerParams(results=eps["results"], output=eps["merged"], stats_period=0.1, socket=opts), stop
        ),
        "distributor": _Thread(
            run_distributor,
            DistributorParams(
                input=[pub_all.endpoint, pub_node.endpoint],
                work=eps["work"],
                results=eps["results"],
                max_points=malformed.MAX_POINTS,
                stats_period=0.1,
                socket=opts,
            ),
            stop,
        ),
        "worker": _Thread(
            run_worker,
            WorkerParams(
                work=eps["work"], results=eps["results"], node=NodeParams(scan=ScanConfig(rate=4.0), method="midpoint")
            ),
            stop,
        ),
    }
    bag = Path(tempfile.mkdtemp(prefix="sapcu_fuzz_")) / "bag"
    threads["recorder"] = _Thread(
        record,
        str(bag),
        [pub_all.endpoint],
        [wire.TOPIC_POINTS],
        stop=rec_stop,
        opts=opts,
        stop_at_end=True,
        end_timeout_s=10.0,
    )
    t0 = time.monotonic()
    try:
        for pub, k in ((pub_all, 3), (pub_node, 2)):  # node + distributor (+ recorder)
            if not pub.wait_for_subscribers(wire.TOPIC_POINTS, k, timeout_s=60):
                raise TimeoutError(f"{k} subscribers on {pub.endpoint}: not within 60 s")
        watch.until(
            lambda: watch.get("merger", "workers") >= 1 and "upsampler" in watch.stats,
            60,
            "the worker's ready and the node's first stats",
            threads,
        )
        t_send = time.monotonic()
        for _, _, frames in node_only:
            pub_node.send(frames)
        nb = len(node_only)
        watch.until(
            lambda: watch.get("upsampler", "rejected") >= nb and watch.get("merger", "rejected") >= nb,
            timeout_s,
            "the node-only messages counted",
            threads,
        )
        for _, _, frames in wire_rules:
            pub_all.send(frames)
        pub_all.send(wire.encode_end(wire.TOPIC_POINTS, None, 0))  # valid: node and recorder finish on it
        watch.until(
            lambda: {e.counts.get("node") for e in watch.ends} >= {"upsampler", "merger"},
            timeout_s,
            "every message counted and the node's end",
            threads,
        )
        t_done = time.monotonic()
        threads["node"].join(30)
        threads["recorder"].join(30)
    finally:
        stop.set()
        node_stop.set()
        rec_stop.set()
        for t in threads.values():
            t.join(15)
        pub_all.close()
        pub_node.close()
        watch.sub.close(0)
    expected = collections.Counter(r for _, r, _ in msgs if r is not None)
    free = sum(1 for _, r, _ in msgs if r is None)  # random bytes: any reason
    errors = {k: repr(t.error) for k, t in threads.items() if t.error is not None}
    nres, rec = threads["node"].result or {}, threads["recorder"].result or {}
    dist = watch.stats.get("merger", {}).get("distributor", {})

    def row(sent, rejected, published, by_reason, fixed_reasons: bool):
        """One receiver's counts; exact: rejected == sent, nothing published, and (fixed_reasons)
        every message of a fixed-reason category under that reason, random ones under any."""
        got = collections.Counter(by_reason or {})
        ok = sum(got.values()) == sent
        if fixed_reasons:
            ok = ok and all(got[k] >= v for k, v in expected.items()) and sum(got[k] - expected[k] for k in got) == free
        return {
            "sent": sent,
            "rejected": rejected,
            "published": published,
            "rejected_by_reason": dict(sorted(got.items())),
            "exact": rejected == sent and published == 0 and ok,
        }

    merged = watch.stats.get("merger", {})
    rows = {
        "node": row(n, nres.get("rejected"), nres.get("frames_out"), nres_reasons(watch), True),
        "distributor": row(
            n,
            dist.get("rejected"),
            dist.get("dispatched", 0) + merged.get("frames_out", 0),
            dist.get("rejected_by_reason"),
            True,
        ),
        "recorder": row(
            len(wire_rules), rec.get("rejected"), rec.get("recorded"), rec.get("rejected_by_reason"), False
        ),
    }
    out = {
        "messages": n,
        "seed": seed,
        "by_category": dict(sorted(collections.Counter(c for c, _, _ in msgs).items())),
        "expected_by_reason": dict(sorted(expected.items())),
        "any_reason": free,
        "clouds_published_downstream": sum(watch.published.values()),
        "receivers": rows,
        "node_finished_on_end": bool(nres) and not threads["node"].is_alive(),
        "recorder_finished_on_end": bool(rec.get("ended")),
        "merger_forwarded_end": any(e.counts.get("node") == "merger" for e in watch.ends),
        "send_and_count_s": round(t_done - t_send, 2),
        "wall_s": round(time.monotonic() - t0, 2),
        "errors": errors,
    }
    out["exact"] = (
        all(r["exact"] for r in rows.values())
        and not errors
        and out["clouds_published_downstream"] == 0
        and out["node_finished_on_end"]
        and out["recorder_finished_on_end"]
        and out["merger_forwarded_end"]
    )
    return out


def run_node_process(n: int, seed: int = 0, timeout_s: float = 300.0) -> dict:
    """An independent fuzz of a real `sapcu node` process (the CLI, its own sockets): n cases
    drawn with another seed, sent on one PUB, then a valid end of stream; the node's counts come
    from its last stats message and its end (which it forwards after them). Exact: nothing taken
    as a scan (frames_in 0), nothing published, every case counted under its reason."""
    import subprocess

    msgs = malformed.generate(n, seed)
    pub = sockets.make_pub(_port(), opts=sockets.SocketOptions(sndhwm=HWM))
    out = _port()
    watch = _Watch([out])
    cmd = [sys.executable, "-m", "pipeline.app.cli", "node", "--input", pub.endpoint, "--output", out]
    cmd += ["--method", "midpoint", "--rate", "4", "--max-points", str(malformed.MAX_POINTS)]
    cmd += ["--stats-period", "0.2", "--rcvhwm", str(HWM), "--sndhwm", str(HWM), "--wait-subscribers", "1"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    t0 = time.monotonic()
    try:
        if not pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=120):
            raise TimeoutError("sapcu node never subscribed within 120 s")
        watch.until(lambda: "upsampler" in watch.stats, 120, "the node's first stats")
        t_send = time.monotonic()
        for _, _, frames in msgs:
            pub.send(frames)
        pub.send(wire.encode_end(wire.TOPIC_POINTS, None, 0))
        watch.until(lambda: watch.ends, timeout_s, "the node's end of stream")  # the only sender here
        t_done = time.monotonic()
        log, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        pub.close()
        watch.sub.close(0)
    s = watch.stats["upsampler"]
    expected = collections.Counter(r for _, r, _ in msgs if r is not None)
    got = collections.Counter(s.get("rejected_by_reason", {}))
    free = sum(1 for _, r, _ in msgs if r is None)
    under_reason = all(got[k] >= v for k, v in expected.items()) and sum((got - expected).values()) == free
    res = {
        "messages": n,
        "seed": seed,
        "by_category": dict(sorted(collections.Counter(c for c, _, _ in msgs).items())),
        "expected_by_reason": dict(sorted(expected.items())),
        "any_reason": free,
        "node": {k: s.get(k) for k in ("frames_in", "frames_out", "rejected", "failed", "dropped")},
        "rejected_by_reason": dict(sorted(got.items())),
        "published": sum(watch.published.values()),
        "node_exit": proc.returncode,
        "traceback_in_log": "Traceback" in log,
        "send_and_count_s": round(t_done - t_send, 2),
        "wall_s": round(time.monotonic() - t0, 2),
    }
    res["exact"] = (
        s.get("frames_in") == 0
        and s.get("frames_out") == 0
        and res["published"] == 0
        and s.get("rejected") == n
        and sum(got.values()) == n
        and under_reason
        and proc.returncode == 0
        and not res["traceback_in_log"]
    )
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=10_000, help="malformed messages")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds for the whole count")
    ap.add_argument(
        "--node-process", action="store_true", help="an independent fuzz of a `sapcu node` process (the CLI) alone"
    )
    args = ap.parse_args()
    try:
        res = (run_node_process if args.node_process else run)(args.n, args.seed, args.timeout)
    except TimeoutError as exc:
        print(f"bench_fuzz: error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(res, indent=1))
    return 0 if res["exact"] else 1


if __name__ == "__main__":
    sys.exit(main())
