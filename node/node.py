"""The upsampler node: SUB input scans -> upsampler (node.methods: sapcu or midpoint) -> PUB upsampled clouds.

Three threads, each owning its sockets (ZeroMQ sockets are not thread-safe):
  receiver  - SUB: receives, validates (node.wire.decode) and puts the scan into a 1-slot queue;
              a scan still waiting when a newer one arrives is dropped and counted (newest wins),
              so a slow upsampler always works on the freshest scan and latency stays bounded;
  worker    - the calling thread: takes the newest scan, upsamples, hands the encoded cloud on;
              it also PUSHes flow-control credits (one per scan taken) when a credit endpoint is set;
  publisher - XPUB: sends output clouds and the 1 Hz stats message.
Receiving overlaps processing: the next scan arrives while the current one is being upsampled.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from node import sockets, wire
from pipeline.config import ScanConfig
from pipeline.errors import InputError

log = logging.getLogger("sapcu.node")


@dataclass
class NodeParams:
    """Every node parameter; the CLI and the launch/config files use the same names."""

    input: str = "tcp://127.0.0.1:5555"           # endpoint to connect the SUB to
    output: str = "tcp://127.0.0.1:5556"          # endpoint to bind the XPUB on
    input_topic: str = wire.TOPIC_POINTS
    output_topic: str = wire.TOPIC_UPSAMPLED
    stats_topic: str = wire.TOPIC_STATS
    credit: str = ""                              # flow-control endpoint of the replay ("" = none)
    wait_subscribers: int = 0                     # output subscribers to wait for before the first credit
    stats_period: float = 1.0                     # seconds
    max_frames: int = 0                           # stop after this many outputs (0 = run until stopped)
    name: str = "upsampler"
    scan: ScanConfig = field(default_factory=ScanConfig)
    model: str = ""                               # projector file ("" = the shipped model)
    method: str = "sapcu"                         # node.methods.METHODS: sapcu | midpoint (baseline, no model)
    max_points: int = 2_000_000                   # larger clouds are rejected (0 = no limit)
    credit_timeout: float = 2.0                   # s without a scan after a credit: send another (lost credit)
    socket: sockets.SocketOptions = field(default_factory=sockets.SocketOptions)


PULL_QUEUE = 4      # scans the node keeps queued in pull mode (each one was asked for by a credit)


class LatestSlot:
    """The node's input queue: up to `capacity` items; put() into a full queue drops (and
    reports) the oldest one nobody took yet. Capacity 1 (push mode) = newest wins. In pull mode
    every queued scan was asked for, so the queue holds a few: a credit re-sent after
    --credit-timeout while the replay was still making its frame brings one scan more, which is
    then processed instead of replacing (dropping) the one before it."""

    def __init__(self, capacity: int = 1):
        self.cond = threading.Condition()
        self.items: collections.deque = collections.deque()
        self.capacity = capacity
        self.refunds = 0  # credits to give back for messages that never reached the slot

    def put(self, item) -> bool:
        """Store item; True when that dropped an older one."""
        with self.cond:
            dropped = len(self.items) >= self.capacity
            if dropped:
                self.items.popleft()
            self.items.append(item)
            self.cond.notify()
            return dropped

    def refund(self) -> None:
        with self.cond:
            self.refunds += 1
            self.cond.notify()

    def take(self, timeout: float):
        """(oldest item or None, refunds owed) after waiting up to timeout seconds."""
        with self.cond:
            if not self.items and not self.refunds:
                self.cond.wait(timeout)
            item = self.items.popleft() if self.items else None
            refunds, self.refunds = self.refunds, 0
            return item, refunds

    def clear(self) -> int:
        """Drop what is queued; returns how many."""
        with self.cond:
            n = len(self.items)
            self.items.clear()
            return n


class Counters:
    """Thread-safe counts and per-period latency samples for the stats message."""

    def __init__(self):
        self.lock = threading.Lock()
        self.total = dict(frames_in=0, frames_out=0, dropped=0, rejected=0, failed=0, points_in=0, points_out=0,
                          send_dropped=0, seq_gaps=0, connections_dropped=0)
        self.reasons: dict[str, int] = {}  # rejected, by wire.REASONS
        self.period = dict(points_in=0, points_out=0, frames_out=0)
        self.samples: list[dict[str, float]] = []
        self.last: dict[str, float] = {}
        self.t_period = time.monotonic()
        self.t_start = self.t_period

    def add(self, **counts) -> None:
        with self.lock:
            for k, v in counts.items():
                self.total[k] += v
                if k in self.period:
                    self.period[k] += v

    def reject(self, reason: str) -> None:
        with self.lock:
            self.total["rejected"] += 1
            self.reasons[reason] = self.reasons.get(reason, 0) + 1

    def sample(self, latencies_ms: dict[str, float]) -> None:
        with self.lock:
            self.samples.append(latencies_ms)
            self.last = latencies_ms

    def snapshot(self, name: str) -> dict:
        """Stats dict for one period (means/max over its frames) and totals; resets the period."""
        with self.lock:
            now = time.monotonic()
            dt = max(now - self.t_period, 1e-9)
            samples, self.samples = self.samples, []
            period, self.period = self.period, dict(points_in=0, points_out=0, frames_out=0)
            self.t_period = now
            totals = dict(self.total)
            reasons = dict(self.reasons)
        keys = list(dict.fromkeys(k for s in samples for k in s))
        mean = {k: float(np.mean([s[k] for s in samples if k in s])) for k in keys}
        peak = {k: float(np.max([s[k] for s in samples if k in s])) for k in keys}
        return {
            "node": name,
            "time_ns": time.time_ns(),
            "uptime_s": round(now - self.t_start, 3),
            "period_s": round(dt, 3),
            **totals,
            "rejected_by_reason": reasons,
            "fps_out": period["frames_out"] / dt,
            "points_per_s_in": period["points_in"] / dt,
            "points_per_s_out": period["points_out"] / dt,
            "latency_ms": mean,        # per stage; "end_to_end" = receive -> publish in this node
            "latency_ms_max": peak,
            "latency_ms_last": dict(self.last),  # the latest output frame, whatever the period
        }


def scan_array(cloud: wire.Cloud) -> np.ndarray:
    """(N, 4) float32 x, y, z, reflectance from a decoded cloud; InputError for other layouts."""
    if cloud.fields[:3] != ("x", "y", "z") or len(cloud.fields) not in (3, 4):
        raise wire.WireError(f"fields {list(cloud.fields)} are not x, y, z[, intensity]", "fields")
    if len(cloud.fields) == 3:  # no reflectance channel: carry zeros
        return np.concatenate([cloud.points, np.zeros((cloud.n_points, 1), np.float32)], 1)
    return cloud.points


def check_input(frames, topic: str, max_points: int = 0) -> wire.Cloud:
    """Decode and vet one input message; WireError(reason) for anything a node will not take:
    the wire format's checks, then the topic (exact), emptiness, max_points (0 = no limit) and
    the x, y, z[, intensity] layout."""
    got = wire.topic_of(frames)
    if got != topic:  # e.g. a longer topic sharing the subscription prefix
        raise wire.WireError(f"unexpected topic {got[:80]!r}", "topic")
    cloud = wire.decode(frames)
    if cloud.n_points == 0:
        raise wire.WireError("empty cloud", "empty")
    if max_points and cloud.n_points > max_points:
        raise wire.WireError(f"{cloud.n_points} points, more than --max-points {max_points}", "too_many_points")
    scan_array(cloud)  # the layout check only (cheap): x, y, z[, intensity]
    return cloud


class RateLimitedLog:
    """One warning line per rejected message, but at most `per_s` a second: a flood of garbage
    must not turn into a flood of log (the counters still count every one)."""

    def __init__(self, logger: logging.Logger, per_s: int = 20):
        self.logger, self.per_s = logger, per_s
        self.window, self.lines, self.suppressed = 0, 0, 0
        self.lock = threading.Lock()

    def log(self, fmt: str, *args) -> None:
        with self.lock:
            now = int(time.monotonic())
            if now != self.window:
                if self.suppressed:
                    self.logger.warning("... %d more rejection(s) not logged (see rejected_by_reason in stats)", self.suppressed)
                self.window, self.lines, self.suppressed = now, 0, 0
            if self.lines >= self.per_s:
                self.suppressed += 1
                return
            self.lines += 1
        self.logger.warning(fmt, *args)


class UpsamplerNode:
    def __init__(self, params: NodeParams, projector=None):
        """projector: a loaded projector, or None for params.model (default: the shipped model)."""
        self.p = params
        self.projector = projector
        self.counters = Counters()
        self.slot = LatestSlot(PULL_QUEUE if params.credit else 1)
        self.out: queue.Queue = queue.Queue()
        self.subscribed = threading.Event()
        self.error: BaseException | None = None
        self.rejects = RateLimitedLog(log)

    # -- threads -----------------------------------------------------------------------------

    def _receive(self, stop: threading.Event, sub) -> None:
        guard = sockets.ConnectionGuard(sub, self.p.input)  # reconnects after a message over --maxmsgsize
        last_seq = None
        try:
            while not stop.is_set():
                frames = sockets.recv_frames(sub, 100)
                if dropped := guard.check():
                    self.counters.add(connections_dropped=dropped)
                if frames is not None:
                    last_seq = self._take(frames, last_seq)
        finally:
            guard.close()

    def _take(self, frames, last_seq: int | None) -> int | None:
        """Vet one received message into the slot (or reject it); returns the latest input seq."""
        t_recv = time.perf_counter()
        try:
            cloud = check_input(frames, self.p.input_topic, self.p.max_points)
        except wire.WireError as exc:
            self.counters.reject(exc.reason)
            self.rejects.log("rejected message on %s (%s): %s", self.p.input_topic, exc.reason, exc)
            if exc.reason != "topic":  # our producer spent a credit on it (another topic's did not)
                self.slot.refund()
            return last_seq
        if last_seq is not None and cloud.seq > last_seq + 1:  # lost before us (upstream HWM, restarts)
            self.counters.add(seq_gaps=cloud.seq - last_seq - 1)
        self.counters.add(frames_in=1, points_in=cloud.n_points)
        decode_ms = (time.perf_counter() - t_recv) * 1e3
        if self.slot.put((cloud, frames, t_recv, decode_ms)):
            self.counters.add(dropped=1)
        return cloud.seq

    def _publish(self, done: threading.Event, pub) -> None:
        next_stats = time.monotonic() + self.p.stats_period
        while True:
            if not self.subscribed.is_set():
                pub.poll_subscriptions(0)
                if pub.subscribers(self.p.output_topic) >= self.p.wait_subscribers:
                    self.subscribed.set()
            try:
                item = self.out.get(timeout=max(0.0, min(0.05, next_stats - time.monotonic())))
            except queue.Empty:
                item = None
            if item is not None:
                msg, t_recv, lat = item
                if not pub.send(msg):
                    self.counters.add(send_dropped=1)
                lat["end_to_end"] = (time.perf_counter() - t_recv) * 1e3
                self.counters.sample(lat)
                self.counters.add(frames_out=1)
            if time.monotonic() >= next_stats:
                pub.send(wire.encode_stats(self.p.stats_topic, self.counters.snapshot(self.p.name)))
                next_stats += self.p.stats_period
            if done.is_set() and self.out.empty():
                pub.send(wire.encode_stats(self.p.stats_topic, self.counters.snapshot(self.p.name)))
                return

    # -- worker ------------------------------------------------------------------------------

    def _process(self, cloud: wire.Cloud, t_recv: float, decode_ms: float, upsample):
        t0 = time.perf_counter()
        lat = {"decode": decode_ms, "queue": (t0 - t_recv) * 1e3 - decode_ms}
        try:
            points, timings = upsample(scan_array(cloud))
        except InputError as exc:
            self.counters.reject("upsampler")
            self.rejects.log("rejected scan seq %d (upsampler): %s", cloud.seq, exc)
            return None
        except Exception as exc:  # a bug must not stop the stream: log one line, count, go on
            self.counters.add(failed=1)
            log.error("upsampling seq %d failed: %s: %s", cloud.seq, type(exc).__name__, exc)
            return None
        t1 = time.perf_counter()
        lat.update({k: v * 1e3 for k, v in timings.items()})
        lat["upsample"] = (t1 - t0) * 1e3
        fields = cloud.fields if len(cloud.fields) == 4 else wire.DEFAULT_FIELDS
        try:
            msg = wire.encode(self.p.output_topic, points, seq=cloud.seq, stamp_ns=cloud.stamp_ns,
                              frame_id=cloud.frame_id, fields=fields)
        except wire.WireError as exc:  # e.g. a non-finite output point: never publish it
            self.counters.add(failed=1)
            log.error("output of seq %d not publishable: %s", cloud.seq, exc)
            return None
        lat["encode"] = (time.perf_counter() - t1) * 1e3
        self.counters.add(points_out=int(points.shape[0]))
        return msg, lat

    def run(self, stop: threading.Event) -> dict:
        """Run until stop is set (or max_frames outputs); returns the final counters."""
        from node.methods import make_upsampler

        p = self.p
        upsample = make_upsampler(p.method, p.scan, self.projector, p.model)
        sub = sockets.make_sub(p.input, [p.input_topic], opts=p.socket)
        try:
            pub = sockets.make_pub(p.output, opts=p.socket)
        except InputError:
            sub.close(0)
            raise
        credit = sockets.make_credit_source(p.credit, opts=p.socket) if p.credit else None
        done = threading.Event()
        rx = threading.Thread(target=self._receive, args=(stop, sub), name="receiver", daemon=True)
        tx = threading.Thread(target=self._publish, args=(done, pub), name="publisher", daemon=True)
        rx.start()
        tx.start()
        published = 0
        try:
            while not stop.is_set() and not self.subscribed.wait(0.05):
                pass
            if credit is not None and not stop.is_set():
                sockets.send_credit(credit)
            t_credit = time.monotonic()
            log.info("%s: %s -> %s (%s), %s rate %.3g", p.name, p.input, p.output, p.output_topic, p.method, p.scan.rate)
            while not stop.is_set():
                item, refunds = self.slot.take(0.1)
                for _ in range(refunds if credit is not None else 0):
                    sockets.send_credit(credit)
                if item is None:
                    # A credit can be lost (the replay restarted, its connection dropped): without
                    # this both sides would wait for each other for ever.
                    if credit is not None and time.monotonic() - t_credit > p.credit_timeout:
                        sockets.send_credit(credit)
                        t_credit = time.monotonic()
                    continue
                if credit is not None:  # ask for the next scan now so it arrives while we work
                    sockets.send_credit(credit)
                    t_credit = time.monotonic()
                cloud, frames, t_recv, decode_ms = item
                out = self._process(cloud, t_recv, decode_ms, upsample)
                del frames, cloud  # release the zero-copy receive buffers
                if out is not None:
                    self.out.put((out[0], t_recv, out[1]))
                    published += 1
                    if p.max_frames and published >= p.max_frames:
                        break
        finally:
            stop.set()
            rx.join(2.0)
            leftover = self.slot.clear()
            if leftover:  # in-flight when stopped: dropped, and counted
                self.counters.add(dropped=leftover)
            done.set()
            tx.join(5.0)
            sub.close(0)
            pub.close()
            if credit is not None:
                credit.close(0)
        totals = dict(self.counters.total)
        log.info("%s stopped: %s", p.name, " ".join(f"{k}={v}" for k, v in totals.items()))
        return totals
