"""The upsampler node: SUB input scans -> upsampler (node.methods: sapcu or midpoint) -> PUB upsampled clouds.

Three threads, each owning its sockets (ZeroMQ sockets are not thread-safe):
  receiver  - SUB: receives, validates and decodes each scan (decode_scan) into the input queue
              (InputQueue). --drop-policy newest (default): one slot; a scan still waiting when
              a newer one arrives is dropped ("stale"), so a slow upsampler always works on the
              freshest scan and latency stays bounded. fifo: up to --queue-size scans, taken in
              arrival order; one that finds the queue full is dropped ("queue_full");
  worker    - the calling thread: takes the next scan, upsamples and encodes it (process, the one
              copy the scale-out worker runs too), hands the message on; it also PUSHes
              flow-control credits (one per scan taken) when a credit endpoint is set;
  publisher - XPUB: sends output clouds and the 1 Hz stats message.
Receiving and decoding overlap processing: frame N+1 arrives and is decoded while frame N is
upsampled. Drops are counted by reason (stats "dropped_by_reason", msgs.wire.DROP_REASONS).
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zmq

from msgs import sockets, wire
from msgs.lifecycle import RateLimitedLog, StreamTimeout
from pipeline.errors import InputError
from pipeline.method.common.config import ScanConfig

log = logging.getLogger("sapcu.node")

DROP_POLICIES = ("newest", "fifo")  # --drop-policy: see the module docstring


@dataclass
class NodeParams:
    """Every node parameter; the CLI and the launch/config files use the same names."""

    input: str = wire.EP_POINTS  # endpoint to connect the SUB to
    output: str = wire.EP_UPSAMPLED  # endpoint to bind the XPUB on
    input_topic: str = wire.TOPIC_POINTS
    output_topic: str = wire.TOPIC_UPSAMPLED
    stats_topic: str = wire.TOPIC_STATS
    credit: str = ""  # flow-control endpoint of the replay ("" = none)
    wait_subscribers: int = 0  # output subscribers to wait for before the first credit
    stats_period: float = 1.0  # seconds
    max_frames: int = 0  # stop after this many outputs (0 = run until stopped)
    name: str = "upsampler"
    scan: ScanConfig = field(default_factory=ScanConfig)
    model: str = ""  # projector file ("" = the shipped model)
    method: str = "sapcu"  # node.methods.METHODS: sapcu | midpoint (baseline, no model)
    max_points: int = 2_000_000  # larger clouds are rejected (0 = no limit)
    credit_timeout: float = 2.0  # s without a scan after a credit: send a retry (lost credit)
    wait_timeout: float = 0.0  # s to wait for wait_subscribers (0 = as long as it takes)
    input_timeout: float = 0.0  # s without any input message before giving up (0 = never)
    exit_on_end: bool = True  # finish after forwarding the end of stream
    end_timeout: float = 30.0  # s to wait for frames an end names but that never came, and
    # for room at every subscriber to deliver the end
    drop_policy: str = "newest"  # DROP_POLICIES: newest (1-slot, newest wins) | fifo (every scan, in order)
    queue_size: int = 8  # fifo: scans waiting at most (a scan finding it full is dropped)
    socket: sockets.SocketOptions = field(default_factory=sockets.SocketOptions)


PULL_QUEUE = 4  # scans the node keeps queued in pull mode (each one was asked for by a credit)


class InputQueue:
    """The node's input queue: up to `capacity` items, taken oldest first. put() into a full
    queue drops one: policy "newest", the oldest nobody took yet (capacity 1 = newest wins);
    "fifo", the arriving item (what is queued keeps its order). In pull mode every queued scan
    was asked for (a retry never brings an extra one, docs/wire_format.md), so at most two are
    in flight; the queue holds a few more as a margin, so none is dropped."""

    def __init__(self, capacity: int = 1, policy: str = "newest"):
        if policy not in DROP_POLICIES:
            raise InputError(f"drop policy must be one of {', '.join(DROP_POLICIES)}, got {policy!r}")
        self.cond = threading.Condition()
        self.items: collections.deque = collections.deque()
        self.capacity, self.policy = capacity, policy
        self.refunds = 0  # credits to give back for messages that never reached the queue
        self.peak = 0  # the most items it ever held (pull mode: 1 = never a frame more than asked)

    def put(self, item) -> str | None:
        """Queue item; the drop reason (msgs.wire.DROP_REASONS) when that cost one, else None."""
        with self.cond:
            if len(self.items) < self.capacity:
                reason = None
            elif self.policy == "fifo":
                return "queue_full"
            else:
                self.items.popleft()
                reason = "stale"
            self.items.append(item)
            self.peak = max(self.peak, len(self.items))
            self.cond.notify()
            return reason

    def refund(self, n: int = 1) -> None:
        """Owe the producer n credits (a message that cost one never reached the slot); n = 0
        only wakes the worker."""
        with self.cond:
            self.refunds += n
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
        self.total = dict(
            frames_in=0,
            frames_out=0,
            dropped=0,
            rejected=0,
            failed=0,
            points_in=0,
            points_out=0,
            send_dropped=0,
            seq_gaps=0,
            connections_dropped=0,
            connections_left=0,
            duplicates=0,
            retries=0,
            queue_peak=0,
        )
        self.reasons: dict[str, int] = {}  # rejected, by wire.REASONS
        self.drops: dict[str, int] = {}  # dropped, by wire.DROP_REASONS
        self.rings_from: dict[str, int] = {}  # upsampled scans by where their rings came from
        self.period = dict(points_in=0, points_out=0, frames_out=0)
        self.samples: list[dict[str, float]] = []
        self.last: dict[str, float] = {}
        self.t_period = time.monotonic()
        self.t_start = self.t_period
        # start-up (s): warmup_s = the warm-up scan (kernels compiled or loaded, node.startup);
        # ready_s = process start -> ready to take a frame (None: unknown)
        self.startup: dict = dict(warmup_s=None, ready_s=None)

    def add(self, **counts) -> None:
        with self.lock:
            for k, v in counts.items():
                self.total[k] += v
                if k in self.period:
                    self.period[k] += v

    def maximum(self, **values) -> None:
        """Keep the largest value seen for each key (e.g. queue_peak)."""
        with self.lock:
            for k, v in values.items():
                self.total[k] = max(self.total[k], v)

    def reject(self, reason: str) -> None:
        with self.lock:
            self.total["rejected"] += 1
            self.reasons[reason] = self.reasons.get(reason, 0) + 1

    def drop(self, reason: str, n: int = 1) -> None:
        """Count n scans dropped for reason (wire.DROP_REASONS); n = 0 counts nothing."""
        if n:
            with self.lock:
                self.total["dropped"] += n
                self.drops[reason] = self.drops.get(reason, 0) + n

    def rings(self, source: str) -> None:
        """Count a scan whose rings came from source (pipeline.method.scan.rangeimage.RING_SOURCES)."""
        with self.lock:
            self.rings_from[source] = self.rings_from.get(source, 0) + 1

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
            drops = dict(self.drops)
            rings_from = dict(self.rings_from)
        keys = list(dict.fromkeys(k for s in samples for k in s))
        mean = {k: float(np.mean([s[k] for s in samples if k in s])) for k in keys}
        peak = {k: float(np.max([s[k] for s in samples if k in s])) for k in keys}
        return {
            "node": name,
            "time_ns": time.time_ns(),
            "uptime_s": round(now - self.t_start, 3),
            "period_s": round(dt, 3),
            **totals,
            **self.startup,
            "rejected_by_reason": reasons,
            "dropped_by_reason": drops,
            "rings_from": rings_from,  # scans by the source of their rings: data, firing order, elevations
            "fps_out": period["frames_out"] / dt,
            "points_per_s_in": period["points_in"] / dt,
            "points_per_s_out": period["points_out"] / dt,
            "latency_ms": mean,  # per stage; "end_to_end" = receive -> publish in this node
            "latency_ms_max": peak,
            "latency_ms_last": dict(self.last),  # the latest output frame, whatever the period
        }


def scan_array(cloud: wire.Cloud) -> np.ndarray:
    """(N, 4) float32 x, y, z, reflectance of a cloud that passed wire.check(scan=True) (x, y, z,
    an optional intensity, then, version 2, any of wire.OPTIONAL_FIELDS: ring, time)."""
    return wire.scan_columns(cloud.points, cloud.fields)


def output_fields(cloud: wire.Cloud, ring: bool = False) -> tuple[str, ...]:
    """The fields of the upsampled cloud of an input cloud: x, y, z and the input's reflectance
    name (intensity by default), then `ring` where the upsampler gives each point a beam (ring:
    --seeding grid; the range image's new points lie on the triangles between two rings, on no
    beam: docs/wire_format.md, "Version 2")."""
    f = cloud.fields
    base = f[:4] if len(f) > 3 and f[3] not in wire.OPTIONAL_FIELDS else wire.DEFAULT_FIELDS
    return (*base, "ring") if ring else base


@dataclass
class Scan:
    """One decoded input scan: the checked cloud (zero-copy on the received frames, which it
    keeps alive), its points as the upsampler takes them, and when it arrived."""

    cloud: wire.Cloud
    points: np.ndarray  # (N, 4) float32 x, y, z (m), reflectance: scan_array
    rings: np.ndarray | None  # (N,) ring ids from a version-2 ring field, else None
    t_recv: float  # time.perf_counter() at receipt
    decode_ms: float  # check + decode, milliseconds


def decode_scan(frames, topic: str, max_points: int, t_recv: float | None = None) -> Scan:
    """Check (msgs.wire.check, scan rules) and decode one received scan message; raises WireError
    (its `reason` one of wire.REASONS). t_recv: when it arrived (default: now)."""
    t_recv = time.perf_counter() if t_recv is None else t_recv
    cloud = wire.check(frames, topic, scan=True, max_points=max_points)
    points, rings = scan_array(cloud), wire.ring_column(cloud.points, cloud.fields)
    return Scan(cloud, points, rings, t_recv, (time.perf_counter() - t_recv) * 1e3)


@dataclass
class Outcome:
    """What process() made of a scan: status "done" with the output message, or "rejected"
    (the upsampler refused the scan: InputError) / "failed" (an internal error, or an output
    that cannot be published) with msg None."""

    status: str
    msg: list | None = None
    n_out: int = 0  # output points
    timings_ms: dict[str, float] = field(default_factory=dict)  # upsampler stages, upsample, serialize
    ring_source: str = ""  # where the scan's rings came from (sapcu), "" when unknown


def process(scan: Scan, upsample, output_topic: str, rejects: RateLimitedLog) -> Outcome:
    """Upsample one decoded scan and encode the result on output_topic: the node's and the
    scale-out worker's one copy. Never raises for a bad scan or a bug in the method: a refusal
    or a failure is one (rate-limited) log line and an Outcome without a message."""
    seq = scan.cloud.seq
    t0 = time.perf_counter()
    try:
        points, timings = upsample(scan.points, scan.rings)
    except InputError as exc:
        rejects.log("rejected scan seq %d (upsampler): %s", seq, exc)
        return Outcome("rejected")
    except Exception as exc:  # a bug must not stop the stream: log one line, count, go on
        log.error("upsampling seq %d failed: %s: %s", seq, type(exc).__name__, exc)
        return Outcome("failed")
    t1 = time.perf_counter()
    lat = {k: v * 1e3 for k, v in timings.items()}
    lat["upsample"] = (t1 - t0) * 1e3
    source = getattr(upsample, "ring_source", "")
    if source:
        log.debug("seq %d: rings from %s", seq, source)
    c = scan.cloud
    try:
        msg = wire.encode(
            output_topic,
            points,
            seq=seq,
            stamp_ns=c.stamp_ns,
            frame_id=c.frame_id,
            fields=output_fields(c, ring=points.shape[1] > 4),  # a fifth column: the beam ids
        )
    except wire.WireError as exc:  # e.g. a non-finite output point: never publish it
        log.error("output of seq %d not publishable: %s", seq, exc)
        return Outcome("failed")
    lat["serialize"] = (time.perf_counter() - t1) * 1e3  # not "encode": the scan path's stage of that name
    return Outcome("done", msg, int(points.shape[0]), lat, source)


def deliver_end(pub, msg, topic: str, timeout_s: float) -> None:
    """Send an end of stream to every subscriber: a PUB drops a message for a subscriber whose
    queue is full (one that reads slowly), so this one waits, up to timeout_s, until every queue
    has room (XPUB_NODROP), then goes out lossy with a warning."""
    pub.sock.setsockopt(zmq.XPUB_NODROP, 1)
    deadline = time.monotonic() + timeout_s
    try:
        while not pub.send(msg):
            if time.monotonic() > deadline:
                log.warning(
                    "a subscriber of %s took nothing for %g s: the end of stream may not reach it", topic, timeout_s
                )
                pub.sock.setsockopt(zmq.XPUB_NODROP, 0)
                pub.send(msg)
                break
            time.sleep(0.01)  # a poll: no event tells when a subscriber's queue has room
    finally:
        pub.sock.setsockopt(zmq.XPUB_NODROP, 0)


class UpsamplerNode:
    def __init__(self, params: NodeParams, projector=None):
        """projector: a loaded projector, or None for params.model (default: the shipped model)."""
        self.p = params
        self.projector = projector
        self.counters = Counters()
        fifo = params.drop_policy == "fifo"
        self.queue = InputQueue(PULL_QUEUE if params.credit else params.queue_size if fifo else 1, params.drop_policy)
        self.out: queue.Queue = queue.Queue()
        self.subscribed = threading.Event()
        self.error: BaseException | None = None
        self.rejects = RateLimitedLog(log)
        self.last_seq: int | None = None  # seq of the latest scan received (the receiver's)
        self.last_stamp: int | None = None
        self.t_input = time.monotonic()  # when the latest input message arrived
        self.end: wire.End | None = None  # the input stream's end, once announced
        self.ended = False  # the end was forwarded downstream
        self.last_out: int | None = None  # seq of the latest output published

    # -- threads -----------------------------------------------------------------------------

    def _receive(self, stop: threading.Event, sub, guard) -> None:
        try:
            while not stop.is_set():
                frames = sockets.recv_frames(sub, 100)
                broke, left = guard.check()
                if broke or left:
                    self.counters.add(connections_dropped=broke, connections_left=left)
                if frames is not None:
                    self.t_input = time.monotonic()
                    self._take(frames)
        finally:
            guard.close()

    def _take(self, frames) -> None:
        """Vet and decode one received message into the input queue (or reject it, or note the
        end of stream)."""
        t_recv = time.perf_counter()
        try:
            if wire.is_end(frames) and wire.topic_of(frames) == self.p.input_topic:
                end = wire.decode_end(frames)
                if self.end is None:
                    log.info(
                        "end of stream on %s after seq %s (%d frames published)",
                        self.p.input_topic,
                        end.last_seq,
                        end.frames,
                    )
                self.end = end
                self.queue.refund(0)  # wake the worker
                return
            scan = decode_scan(frames, self.p.input_topic, self.p.max_points, t_recv)
        except wire.WireError as exc:
            self.counters.reject(exc.reason)
            self.rejects.log("rejected message on %s (%s): %s", self.p.input_topic, exc.reason, exc)
            if exc.reason != "topic" and len(frames) == 3:  # our producer spent a credit on it
                self.queue.refund()
            if exc.seq is not None:  # a numbered frame, rejected: not lost, and not a gap after it
                self._count_gap(exc.seq)
                self.last_seq, self.last_stamp = exc.seq, None
            return
        cloud = scan.cloud
        if self.p.credit and (cloud.seq, cloud.stamp_ns) == (self.last_seq, self.last_stamp):
            self.counters.add(duplicates=1)  # a retry crossed the scan it asked for: have it already
            return
        end, lo = self.end, -1 if self.last_seq is None else self.last_seq
        if end is not None and not (end.last_seq is not None and lo < cloud.seq <= end.last_seq):
            self.end = None  # not a frame the end promised: a new stream (a restarted replay)
        self._count_gap(cloud.seq)
        self.last_seq, self.last_stamp = cloud.seq, cloud.stamp_ns
        self.counters.add(frames_in=1, points_in=cloud.n_points)
        reason = self.queue.put(scan)
        if reason:
            self.counters.drop(reason)
        self.counters.maximum(queue_peak=self.queue.peak)

    def _count_gap(self, seq: int) -> None:
        """Seq numbers skipped between the latest frame received (taken or rejected) and seq:
        lost before us (upstream HWM, restarts)."""
        if self.last_seq is not None and seq > self.last_seq + 1:
            self.counters.add(seq_gaps=seq - self.last_seq - 1)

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
            if isinstance(item, wire.End):  # after every output before it: final stats, then the end
                pub.send(wire.encode_stats(self.p.stats_topic, self.counters.snapshot(self.p.name)))
                self._send_end(pub, item)
                next_stats = time.monotonic() + self.p.stats_period
            elif item is not None:
                msg, t_recv, lat, seq = item
                if not pub.send(msg):
                    self.counters.add(send_dropped=1)
                self.last_out = seq
                lat["end_to_end"] = (time.perf_counter() - t_recv) * 1e3
                self.counters.sample(lat)
                self.counters.add(frames_out=1)
            if time.monotonic() >= next_stats:
                pub.send(wire.encode_stats(self.p.stats_topic, self.counters.snapshot(self.p.name)))
                next_stats += self.p.stats_period
            if done.is_set() and self.out.empty():
                if not self.ended:
                    pub.send(wire.encode_stats(self.p.stats_topic, self.counters.snapshot(self.p.name)))
                return

    def _send_end(self, pub, end: wire.End) -> None:
        """Forward the end of stream (our output topic, the seq of our last output, our counts)."""
        t = dict(self.counters.total)
        msg = wire.encode_end(
            self.p.output_topic,
            self.last_out,
            t["frames_out"],
            {"node": self.p.name, **t, "input_last_seq": end.last_seq, "input_frames": end.frames},
        )
        deliver_end(pub, msg, self.p.output_topic, self.p.end_timeout)
        self.ended = True

    # -- worker ------------------------------------------------------------------------------

    def _missing(self, end: wire.End) -> int:
        """Frames the end names (up to its last_seq) that have not arrived."""
        return 0 if end.last_seq is None else end.last_seq - (-1 if self.last_seq is None else self.last_seq)

    def _end_ready(self, credit, state: dict) -> bool:
        """True when the announced end may be forwarded: every scan before it has been taken.
        In pull mode a frame the end names but that never arrived is asked for again (the
        retries of the idle loop) for up to end_timeout, then counted as lost (seq_gaps)."""
        end = self.end
        if end is None:
            return False
        missing = self._missing(end)
        if missing > 0 and credit is not None:
            t0 = state.setdefault("since", time.monotonic())
            if time.monotonic() - t0 < self.p.end_timeout:
                return False
            log.warning("%d frame(s) before the end of stream never arrived within %g s", missing, self.p.end_timeout)
        if missing > 0:
            self.counters.add(seq_gaps=missing)
        if credit is not None and state.get("acked") is not end:
            sockets.send_credit(credit, sockets.END_ACK)
        state.clear()
        return True

    def _ack_end(self, credit, state: dict) -> None:
        """Tell the replay its end arrived with nothing missing, so it may exit now (it would
        otherwise stay, answering retries, up to its --end-timeout)."""
        end = self.end
        if credit is not None and end is not None and state.get("acked") is not end and self._missing(end) <= 0:
            sockets.send_credit(credit, sockets.END_ACK)
            state["acked"] = end

    def run(self, stop: threading.Event) -> dict:
        """Run until stop is set, max_frames outputs, or (exit_on_end) the input stream's end has
        been forwarded; returns the final counters. Raises StreamTimeout when a bounded wait
        (wait_timeout, input_timeout) runs out."""
        run = self._open(stop)
        try:
            self._await_subscribers(run)
            log.info(
                "%s: %s -> %s (%s), %s rate %.3g, drop policy %s",
                self.p.name,
                self.p.input,
                self.p.output,
                self.p.output_topic,
                self.p.method,
                self.p.scan.rate,
                self.p.drop_policy,
            )
            while not stop.is_set() and self._step(run):
                pass
        finally:
            self._close(run)
        totals = dict(self.counters.total)
        log.info("%s stopped: %s", self.p.name, " ".join(f"{k}={v}" for k, v in totals.items()))
        return totals

    def _open(self, stop: threading.Event) -> _Run:
        """Warm the upsampler up (before any socket: a publisher waiting for subscribers waits
        for us, no frame pays it), open the sockets, start the receiver and publisher."""
        from node.methods import make_upsampler
        from node.startup import process_age_s, warm_up

        p = self.p
        upsample = make_upsampler(p.method, p.scan, self.projector, p.model)
        warmup_s = warm_up(upsample)
        self.counters.startup.update(warmup_s=round(warmup_s, 3), ready_s=process_age_s())
        log.info(
            "%s: ready in %s s after the process started (warm-up scan %.2f s)",
            p.name,
            self.counters.startup["ready_s"],
            warmup_s,
        )
        sub, guard = sockets.make_guarded_sub(p.input, [p.input_topic], opts=p.socket)
        try:
            pub = sockets.make_pub(p.output, opts=p.socket)
        except InputError:
            guard.close()
            sub.close(0)
            raise
        credit = sockets.make_credit_source(p.credit, opts=p.socket) if p.credit else None
        done = threading.Event()
        rx = threading.Thread(target=self._receive, args=(stop, sub, guard), name="receiver", daemon=True)
        tx = threading.Thread(target=self._publish, args=(done, pub), name="publisher", daemon=True)
        rx.start()
        tx.start()
        return _Run(stop, upsample, sub, pub, credit, rx, tx, done)

    def _await_subscribers(self, run: _Run) -> None:
        """Wait for wait_subscribers output subscribers (StreamTimeout after wait_timeout), then
        send the first credit (pull mode)."""
        p, t_wait = self.p, time.monotonic()
        while not run.stop.is_set() and not self.subscribed.wait(0.05):
            if p.wait_timeout and time.monotonic() - t_wait > p.wait_timeout:
                raise StreamTimeout(
                    f"{p.name}: fewer than {p.wait_subscribers} subscriber(s) of {p.output_topic} on "
                    f"{p.output} within {p.wait_timeout:g} s (--wait-timeout)"
                )
        if run.credit is not None and not run.stop.is_set():
            sockets.send_credit(run.credit)
        run.t_credit = self.t_input = time.monotonic()

    def _step(self, run: _Run) -> bool:
        """One turn of the worker: take the next scan and process it, or, with none, see to the
        end of stream and the timeouts. False when the node is done (max_frames, the end)."""
        self._ack_end(run.credit, run.end_state)
        scan, refunds = self.queue.take(0.1)
        for _ in range(refunds if run.credit is not None else 0):
            sockets.send_credit(run.credit)
        if scan is None:
            return self._idle(run)
        if run.credit is not None:  # ask for the next scan now so it arrives while we work
            sockets.send_credit(run.credit)
            run.t_credit = time.monotonic()
        t0 = time.perf_counter()
        out = process(scan, run.upsample, self.p.output_topic, self.rejects)
        if out.status == "rejected":
            self.counters.reject("upsampler")
        elif out.status == "failed":
            self.counters.add(failed=1)
        if out.msg is None:
            return True
        if out.ring_source:
            self.counters.rings(out.ring_source)
        self.counters.add(points_out=out.n_out)
        lat = {"decode": scan.decode_ms, "queue": (t0 - scan.t_recv) * 1e3 - scan.decode_ms, **out.timings_ms}
        self.out.put((out.msg, scan.t_recv, lat, scan.cloud.seq))
        run.published += 1
        return not (self.p.max_frames and run.published >= self.p.max_frames)

    def _idle(self, run: _Run) -> bool:
        """No scan came within the take's wait: forward the end once it is ready (False: exit
        on it), retry a lost credit, give up after input_timeout (StreamTimeout)."""
        p = self.p
        if self._end_ready(run.credit, run.end_state):
            self.out.put(self.end)
            log.info("%s: end of stream forwarded after seq %s", p.name, self.last_seq)
            if p.exit_on_end:
                return False
            self.end = None
            return True
        # A credit can be lost (the replay restarted, it was sent before the connection was up)
        # or the frame it brought (a dropped connection): without a retry both sides would wait
        # for each other for ever. It names the last seq received, so the replay sends that
        # frame's successor again rather than a new one.
        if run.credit is not None and time.monotonic() - run.t_credit > p.credit_timeout:
            sockets.send_retry(run.credit, self.last_seq)
            self.counters.add(retries=1)
            run.t_credit = time.monotonic()
        if p.input_timeout and time.monotonic() - self.t_input > p.input_timeout:
            raise StreamTimeout(f"{p.name}: no input on {p.input} for {p.input_timeout:g} s (--input-timeout)")
        return True

    def _close(self, run: _Run) -> None:
        """Stop the threads (the queued scans counted as dropped, "stopped"), let the publisher
        send what is done and the final stats, close the sockets."""
        p = self.p
        run.stop.set()
        run.rx.join(10.0)  # it polls every 100 ms: at once, unless the CPU is starved
        self.counters.drop("stopped", self.queue.clear())
        run.done.set()
        run.tx.join(10.0 + (p.end_timeout if self.end is not None else 0.0))
        # A socket is closed only once the thread using it is gone (closing it under a thread
        # still polling it can abort the process in libzmq); else it is left to the process exit.
        if not run.rx.is_alive():
            run.sub.close(0)
        if not run.tx.is_alive():
            run.pub.close()
        if run.rx.is_alive() or run.tx.is_alive():
            log.error(
                "%s: a %s thread did not stop within 10 s; its socket is left open",
                p.name,
                "receiver" if run.rx.is_alive() else "publisher",
            )
        if run.credit is not None:
            run.credit.close(0)


@dataclass
class _Run:
    """The resources and loop state of one UpsamplerNode.run (_open makes it, _close ends it)."""

    stop: threading.Event
    upsample: object  # node.methods.make_upsampler's callable
    sub: object
    pub: object
    credit: object | None  # the credit PUSH socket (pull mode), else None
    rx: threading.Thread
    tx: threading.Thread
    done: threading.Event  # set once no more output comes: the publisher drains and exits
    t_credit: float = 0.0  # when the latest credit or retry went out
    published: int = 0  # outputs handed to the publisher
    end_state: dict = field(default_factory=dict)  # _end_ready / _ack_end's state
