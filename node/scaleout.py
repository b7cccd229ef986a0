"""Scale-out: one distributor, N upsampler workers (processes or machines), one merger.

    replay --PUB/SUB--> distributor --ROUTER/DEALER--> worker x N --PUSH/PULL--> merger --PUB--> subscribers

distributor  SUB on the scans; validates them (msgs.wire.check, as the node: bad ones are rejected and
             counted, never sent on) and numbers the good ones with a job id (contiguous, so the
             merger knows what to wait for), counting seq numbers that never arrived (seq_gaps:
             lost in transport, e.g. at a high-water mark). It binds a ROUTER: each worker asks for work with a
             "ready" message and gets exactly one job (ZeroMQ's load-balancing broker pattern), so
             a slow worker is never given a queue. With no worker free, the newest scan waits in a
             1-slot queue (newest wins: the replaced one is dropped, counted, and reported to the
             merger so it does not wait for it).
worker       DEALER to the distributor, PUSH to the merger; the node's processing (node.methods).
merger       binds a PULL for results and an XPUB for output; publishes in job order (= seq order)
             within a reorder window: a job missing while `window` later results wait, or for longer
             than `timeout_s` (a worker died with it), is given up and counted. Its stats message
             (the node's stats topic) carries the distributor's counts too, so one subscriber sees

                 published by the replay = frames_out + dropped + rejected + failed + gave_up + seq_gaps.

             An end of stream the distributor receives reaches the merger behind every job before
             it; the merger forwards it on its output topic once those are out (or given up),
             after its final stats, as a node does.

Every socket comes from msgs.sockets (CURVE, reconnect, heartbeat, HWM, max message size), so
the three roles can run on different machines (docs/scale_out.md).

Messages (multipart; job = 8-byte little-endian id, epoch = 8 bytes, new per distributor run):
  worker -> distributor   [b"ready"]
  distributor -> worker   [epoch, job, topic, header, data]          (the input message verbatim)
  worker -> merger        [b"done", epoch, job, topic, header, data]  (the output message)
                          [b"skip", epoch, job, reason]               (rejected / failed)
  distributor -> merger   [b"sent", epoch, job]                      (job handed to a worker)
                          [b"skip", epoch, job, b"dropped"]           (replaced in the 1-slot queue)
                          [b"dstats", epoch, JSON counts]             (every stats period)
                          [b"end", epoch, job, end JSON]              (the input's end: jobs < job came before it)
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from dataclasses import dataclass, field

import zmq

from msgs import sockets, wire
from msgs.lifecycle import RateLimitedLog
from node.node import NodeParams, decode_scan, deliver_end, process

log = logging.getLogger("sapcu.scaleout")

READY, DONE, SKIP, SENT, DSTATS, END = b"ready", b"done", b"skip", b"sent", b"dstats", b"end"
WORK = wire.EP_WORK  # distributor's ROUTER (bound)
RESULTS = wire.EP_RESULTS  # merger's PULL (bound)


def _job(n: int) -> bytes:
    return n.to_bytes(8, "little")


def _num(b) -> int:
    return int.from_bytes(bytes(b), "little")


def _bad(msg) -> bool:
    """True for a control message of the wrong shape (a foreign or broken peer)."""
    return len(msg) < 3 or len(bytes(msg[1])) != 8 or len(bytes(msg[2])) != 8


@dataclass
class DistributorParams:
    input: str = wire.EP_POINTS
    input_topic: str = wire.TOPIC_POINTS
    work: str = WORK  # bound ROUTER the workers connect to
    results: str = RESULTS  # the merger's PULL (connected)
    max_points: int = NodeParams.max_points
    stats_period: float = 1.0
    socket: sockets.SocketOptions = field(default_factory=sockets.SocketOptions)


def run_distributor(p: DistributorParams, stop: threading.Event) -> dict:
    """Hand out scans to ready workers until stop is set; returns the final counts."""
    d = Distributor(p)
    try:
        while not stop.is_set():
            d.step()
    finally:
        d.close()
    log.info("distributor stopped: %s", " ".join(f"{k}={v}" for k, v in d.counts.items()))
    return d.counts


class Distributor:
    """run_distributor's sockets and state: __init__ opens, step() is one poll turn, close()
    reports the pending scan as dropped, sends the final counts and closes."""

    def __init__(self, p: DistributorParams):
        self.p = p
        self.epoch = os.urandom(8)
        self.counts = dict(
            frames_in=0,
            dispatched=0,
            dropped=0,
            rejected=0,
            seq_gaps=0,
            workers=0,
            connections_dropped=0,
            connections_left=0,
        )
        self.last_seq: int | None = None  # seq of the latest scan taken (seq_gaps)
        self.reasons: dict[str, int] = {}
        self.rejects, self.unreachable = RateLimitedLog(log), RateLimitedLog(log, per_s=1)
        # Guarded before it connects: reconnects after a message over --maxmsgsize.
        self.sub, self.guard = sockets.make_guarded_sub(p.input, [p.input_topic], opts=p.socket)
        self.router = sockets.make_socket(zmq.ROUTER, p.work, bind=True, opts=p.socket)
        self.router.setsockopt(zmq.ROUTER_MANDATORY, 1)  # a job for a worker that left fails loudly: try the next
        self.to_merger = sockets.make_socket(
            zmq.PUSH, p.results, bind=False, opts=sockets.SocketOptions(**{**p.socket.__dict__, "sndhwm": 10000})
        )  # small control messages: never drop a skip
        self.ready: list[bytes] = []  # workers waiting for a job, oldest first
        self.seen: set[bytes] = set()  # the same, as a set (a worker repeats "ready" when idle)
        self.known: set[bytes] = set()  # every worker identity ever seen (the "workers" count)
        self.pending = None  # (job id, frames): the 1-slot newest-wins queue
        self.next_job = 0
        self.poller = zmq.Poller()
        self.poller.register(self.sub, zmq.POLLIN)
        self.poller.register(self.router, zmq.POLLIN)
        self.next_stats = time.monotonic() + p.stats_period
        log.info("distributor: %s -> workers on %s, results to %s", p.input, p.work, p.results)

    def step(self) -> None:
        """Poll up to 100 ms: take "ready"s and scans, hand out what can be, send stats when due."""
        broke, left = self.guard.check()
        self.counts["connections_dropped"] += broke
        self.counts["connections_left"] += left
        for sock, _ in self.poller.poll(100):
            if sock is self.router:
                self._ready(self.router.recv_multipart())
            else:
                self._scan(self.sub.recv_multipart(copy=False))
        self._dispatch()
        if time.monotonic() >= self.next_stats:
            self._stats()
            self.next_stats += self.p.stats_period

    def close(self) -> None:
        if self.pending is not None:
            self.counts["dropped"] += 1
            self._control(SKIP, self.epoch, _job(self.pending[0]), b"dropped")
        self._stats()
        self.guard.close()
        for s in (self.sub, self.router, self.to_merger):
            s.close()

    def _control(self, *frames) -> None:
        try:
            self.to_merger.send_multipart([*frames], flags=zmq.NOBLOCK)
        except zmq.Again:  # 10000 queued: the merger is gone; its reorder timeout covers the gap
            self.unreachable.log("merger unreachable: control message dropped")

    def _stats(self) -> None:
        self._control(DSTATS, self.epoch, json.dumps({**self.counts, "rejected_by_reason": self.reasons}).encode())

    def _count_gaps(self, seq: int | None) -> None:
        """Seq numbers skipped before seq (an end's last_seq counts the frames lost at the end)."""
        if seq is not None and self.last_seq is not None and seq > self.last_seq + 1:
            self.counts["seq_gaps"] += seq - self.last_seq - 1
        self.last_seq = seq if seq is not None else self.last_seq

    def _ready(self, msg) -> None:
        """A worker's "ready": it waits for one job (repeats while waiting are ignored)."""
        if len(msg) == 2 and msg[1] == READY and msg[0] not in self.seen:
            if msg[0] not in self.known:
                self.known.add(msg[0])
                self.counts["workers"] = len(self.known)
            self.ready.append(msg[0])
            self.seen.add(msg[0])

    def _scan(self, frames) -> None:
        """One input message: the end of stream, a rejected message, or the newest pending scan."""
        p, counts = self.p, self.counts
        try:
            if wire.is_end(frames) and wire.topic_of(frames) == p.input_topic:
                self._end(wire.decode_end(frames))  # valid: the stream ended (not a rejection)
                return
            cloud = wire.check(frames, p.input_topic, scan=True, max_points=p.max_points)
        except wire.WireError as exc:
            counts["rejected"] += 1
            self.reasons[exc.reason] = self.reasons.get(exc.reason, 0) + 1
            self.rejects.log("rejected message on %s (%s): %s", p.input_topic, exc.reason, exc)
            self._count_gaps(exc.seq)  # a numbered frame rejected is no gap (None: not one of the stream's)
            return
        counts["frames_in"] += 1
        self._count_gaps(cloud.seq)
        if self.pending is not None:  # newest wins: tell the merger not to wait for it
            counts["dropped"] += 1
            self._control(SKIP, self.epoch, _job(self.pending[0]), b"dropped")
        self.pending = (self.next_job, frames)
        self.next_job += 1

    def _end(self, end: wire.End) -> None:
        self.counts["ends"] = self.counts.get("ends", 0) + 1
        log.info("end of stream on %s after seq %s", self.p.input_topic, end.last_seq)
        self._count_gaps(None if end.last_seq is None else end.last_seq + 1)  # named, never came
        self.last_seq = None  # a next stream starts its own numbering
        body = {"last_seq": end.last_seq, "frames": end.frames, "counts": end.counts}
        # its counts first: the merger's end carries them, seq_gaps at the end included
        self._stats()
        self._control(END, self.epoch, _job(self.next_job), json.dumps(body).encode())

    def _dispatch(self) -> None:
        while self.pending is not None and self.ready:
            ident = self.ready.pop(0)
            self.seen.discard(ident)
            job = self.pending[0]
            try:
                self.router.send_multipart(
                    [ident, self.epoch, _job(job), *self.pending[1]], copy=True
                )  # as Publisher.send
                self.counts["dispatched"] += 1
                # Every job id reaches the merger in order on this one pipe (sent or skip): it
                # knows exactly which results to wait for.
                self._control(SENT, self.epoch, _job(job))
                self.pending = None
            except zmq.ZMQError as exc:  # EHOSTUNREACH: that worker is gone
                log.info("worker %s gone (%s): job %d goes to the next", ident.hex(), exc.strerror, job)


@dataclass
class WorkerParams:
    work: str = WORK
    results: str = RESULTS
    node: NodeParams = field(default_factory=NodeParams)  # output_topic, scan, method, model, name, socket
    ready_timeout: float = 2.0  # s idle before saying "ready" again (the distributor restarted)
    max_jobs: int = 0  # stop after this many (0 = until stopped)


def run_worker(p: WorkerParams, stop: threading.Event, projector=None) -> dict:
    """Take jobs from the distributor, upsample, send results to the merger; returns counts."""
    from node.methods import make_upsampler
    from node.startup import process_age_s, warm_up

    n = p.node
    upsample = make_upsampler(n.method, n.scan, projector, n.model)
    warmup_s = warm_up(upsample)  # before the first "ready": no job pays the kernels' compile
    log.info("%s: ready in %s s after the process started (warm-up scan %.2f s)", n.name, process_age_s(), warmup_s)
    counts = dict(jobs=0, done=0, rejected=0, failed=0)
    dealer = sockets.make_socket(zmq.DEALER, p.work, bind=False, opts=n.socket)
    push = sockets.make_socket(
        zmq.PUSH, p.results, bind=False, opts=sockets.SocketOptions(**{**n.socket.__dict__, "sndhwm": 1000})
    )
    rejects = RateLimitedLog(log)
    log.info("%s: jobs from %s, results to %s, %s rate %.3g", n.name, p.work, p.results, n.method, n.scan.rate)
    try:
        dealer.send(READY)
        t_ready = time.monotonic()
        while not stop.is_set():
            if not dealer.poll(100):
                if time.monotonic() - t_ready > p.ready_timeout:  # our "ready" may have been lost
                    dealer.send(READY)
                    t_ready = time.monotonic()
                continue
            msg = dealer.recv_multipart(copy=False)
            if len(msg) != 5 or len(msg[0].bytes) != 8 or len(msg[1].bytes) != 8:
                log.warning("ignored a job message of %d frames", len(msg))
                continue
            counts["jobs"] += 1
            epoch, job = msg[0].bytes, msg[1].bytes
            result = _work(msg[2:], n, upsample, rejects)
            if isinstance(result, bytes):
                counts["rejected" if result == b"rejected" else "failed"] += 1
                push.send_multipart([SKIP, epoch, job, result])
            else:
                counts["done"] += 1
                push.send_multipart([DONE, epoch, job, *result], copy=True)  # as Publisher.send
            dealer.send(READY)
            t_ready = time.monotonic()
            if p.max_jobs and counts["jobs"] >= p.max_jobs:
                break
    finally:
        dealer.close(0)
        push.close()
    log.info("%s stopped: %s", n.name, " ".join(f"{k}={v}" for k, v in counts.items()))
    return counts


def _work(frames, n: NodeParams, upsample, rejects):
    """Output frames for one job, or b"rejected" / b"failed": the node's decode_scan and process."""
    try:
        scan = decode_scan(frames, n.input_topic, n.max_points)
    except wire.WireError as exc:
        rejects.log("rejected job (%s): %s", exc.reason, exc)
        return b"rejected"
    out = process(scan, upsample, n.output_topic, rejects)
    return out.msg if out.msg is not None else out.status.encode()


@dataclass
class MergerParams:
    results: str = RESULTS  # bound PULL
    output: str = wire.EP_UPSAMPLED
    stats_topic: str = wire.TOPIC_STATS
    window: int = 8  # later jobs waiting before a missing one is given up
    timeout_s: float = 5.0  # or the oldest waiting job waited this long
    stats_period: float = 1.0
    wait_subscribers: int = 0  # output subscribers to wait for before taking results
    output_topic: str = wire.TOPIC_UPSAMPLED
    max_frames: int = 0
    name: str = "merger"
    exit_on_end: bool = True  # finish after forwarding the end of stream (as a node)
    end_timeout: float = 30.0  # s to wait for room at every subscriber to deliver the end
    socket: sockets.SocketOptions = field(default_factory=sockets.SocketOptions)


class Reorder:
    """Release items in job order: a gap is waited for until `window` later results are held or
    the oldest held item has waited `timeout_s`; then it is given up (counted). Skips fill gaps
    without output."""

    def __init__(self, window: int, timeout_s: float):
        self.window, self.timeout = window, timeout_s
        self.next: int | None = None
        self.held: dict[int, tuple[float, object]] = {}  # job -> (arrival, frames or None for a skip)
        self.gave_up = self.late = 0

    def reset(self) -> list:
        """All held items in order (a new distributor run): nothing is waited for any more."""
        if self.held and self.next is not None:  # jobs never seen between those held are lost: count them
            self.gave_up += max(self.held) - self.next + 1 - len(self.held)
        out = [self.held[j][1] for j in sorted(self.held)]
        self.held.clear()
        self.next = None
        return [x for x in out if x is not None]

    def expect(self, job: int) -> None:
        """The distributor's ordered stream names job: numbering starts there (a merger started
        mid-stream does not wait for jobs from before its time)."""
        if self.next is None:
            self.next = job

    def add(self, job: int, item, now: float, ordered: bool = False) -> bool:
        """Hold item (None: a skip) for release; False when its slot was given up already.
        ordered: it came on the distributor's ordered stream (it may start the numbering)."""
        if ordered:
            self.expect(job)
        if self.next is not None and (job < self.next or job in self.held):
            if item is not None:
                self.late += 1  # counted in gave_up already: too late to publish in order
            return False
        self.held[job] = (now, item)
        return True

    def released(self, job: int) -> bool:
        """True when every job before `job` has been released (or given up)."""
        return (self.next is None and not self.held) or (self.next is not None and self.next >= job)

    def finish(self, job: int) -> list:
        """The stream ended before `job`: the held items before it, in order; every other job
        before it that never came is given up (counted)."""
        first = self.next if self.next is not None else min(self.held, default=job)
        before = sorted(j for j in self.held if j < job)
        self.gave_up += max(0, job - first - len(before))
        self.next = max(job, first)
        return [x for x in (self.held.pop(j)[1] for j in before) if x is not None]

    def release(self, now: float) -> list:
        out = []
        while self.held and self.next is not None:
            if self.next in self.held:
                item = self.held.pop(self.next)[1]
                self.next += 1
                if item is not None:
                    out.append(item)
                continue
            # Only results count toward the window: skips (dropped upstream) arrive at once, in
            # bursts under overload, and must not make the merger give up on a job still in work.
            oldest = min(t for t, _ in self.held.values())
            if sum(x is not None for _, x in self.held.values()) <= self.window and now - oldest < self.timeout:
                break
            first = min(self.held)  # give up the gap before the first held job
            self.gave_up += first - self.next
            self.next = first
        return out


def run_merger(p: MergerParams, stop: threading.Event) -> dict:
    """Publish results in seq order until stop (or max_frames); returns the final counts."""
    m = Merger(p)
    try:
        if p.wait_subscribers:
            m.pub.wait_for_subscribers(p.output_topic, p.wait_subscribers, stop=stop.is_set)
        while not stop.is_set() and m.step():
            pass
    finally:
        m.close()
    final = json.loads(m.stats()[1])
    log.info(
        "%s stopped: frames_out=%d gave_up=%d late=%d",
        p.name,
        m.counts["frames_out"],
        m.reorder.gave_up,
        m.reorder.late,
    )
    return final


class Merger:
    """run_merger's sockets and state: __init__ opens, step() is one poll turn, close()
    publishes what is held, the final stats, and closes."""

    def __init__(self, p: MergerParams):
        self.p = p
        self.pull = sockets.make_socket(
            zmq.PULL, p.results, bind=True, opts=sockets.SocketOptions(**{**p.socket.__dict__, "rcvhwm": 1000})
        )
        try:
            self.pub = sockets.make_pub(p.output, opts=p.socket)
        except Exception:
            self.pull.close(0)
            raise
        self.counts = dict(frames_out=0, dropped=0, rejected=0, failed=0, send_dropped=0, points_out=0)
        self.dist: dict = {}  # the distributor's latest counts
        self.reorder = Reorder(p.window, p.timeout_s)
        self.epoch = None
        self.end = None  # (job the end follows, its JSON, when it came): forwarded once jobs < job are out
        self.last_out = None  # seq of the latest cloud published (the end's last_seq)
        self.t_start = time.monotonic()
        self.next_stats = self.t_start + p.stats_period
        log.info("merger: results on %s -> %s, window %d, timeout %.3g s", p.results, p.output, p.window, p.timeout_s)

    def stats(self) -> list[bytes]:
        """The stats message: the merger's counts with the distributor's."""
        counts, dist, reorder = self.counts, self.dist, self.reorder
        body = {
            "node": self.p.name,
            "time_ns": time.time_ns(),
            "uptime_s": round(time.monotonic() - self.t_start, 3),
            **counts,
            "rejected": counts["rejected"] + dist.get("rejected", 0),
            "rejected_by_workers": counts["rejected"],
            "dropped": dist.get("dropped", 0),
            "gave_up": reorder.gave_up,
            "seq_gaps": dist.get("seq_gaps", 0),
            "late": reorder.late,
            "frames_in": dist.get("frames_in", 0),
            "workers": dist.get("workers", 0),
            "distributor": dist,
        }
        return wire.encode_stats(self.p.stats_topic, body)

    def step(self) -> bool:
        """Poll up to 50 ms for one message, publish what is released in order, forward the end
        once it is due, send stats when due. False when done (the end forwarded with
        exit_on_end, or max_frames)."""
        p, now = self.p, time.monotonic()
        out = self._receive(self.pull.recv_multipart(copy=False), now) if self.pull.poll(50) else []
        out += self.reorder.release(now)
        end = self.end
        forward = end is not None and (self.reorder.released(end[0]) or now - end[2] >= p.timeout_s)
        if forward:  # jobs before the end still missing after timeout_s: a worker died with them
            out += self.reorder.finish(end[0])
        for frames in out:
            self.last_out = json.loads(bytes(frames[1]))["seq"]
            if self.pub.send(frames):
                self.counts["frames_out"] += 1
                self.counts["points_out"] += len(frames[2]) // 16  # x, y, z, intensity float32
            else:
                self.counts["send_dropped"] += 1
        if forward:
            self._forward_end(end[1])
            if p.exit_on_end:
                return False
        self.pub.poll_subscriptions(0)
        if time.monotonic() >= self.next_stats:
            self.pub.send(self.stats())
            self.next_stats += p.stats_period
        return not (p.max_frames and self.counts["frames_out"] >= p.max_frames)

    def _receive(self, msg, now: float) -> list:
        """Take one message from the distributor or a worker; returns what a new distributor run
        flushed (held results, in order)."""
        kind, out = msg[0].bytes, []
        if kind == DSTATS and len(msg) == 3:
            try:
                self.dist = json.loads(msg[2].bytes)
            except ValueError:
                pass
            return out
        if kind not in (DONE, SKIP, SENT, END) or _bad([m.bytes for m in msg[:3]]):
            return out
        if msg[1].bytes != self.epoch:  # a new distributor run: flush, restart the numbering
            out = self.reorder.reset()
            self.epoch = msg[1].bytes
        job = _num(msg[2].bytes)
        if kind == DONE and len(msg) == 6:
            self.reorder.add(job, msg[3:], now)
        elif kind == SENT:
            self.reorder.expect(job)
        elif kind == END and len(msg) == 4:
            self.end = (job, msg[3].bytes, now)
        elif kind == SKIP:
            reason = msg[3].bytes if len(msg) > 3 else b""
            if self.reorder.add(job, None, now, ordered=reason == b"dropped") and reason in (b"rejected", b"failed"):
                self.counts[reason.decode()] += 1
        return out

    def _forward_end(self, end_json: bytes) -> None:
        """Everything before the end is out (or given up): final stats, then the end."""
        self.pub.send(self.stats())
        body = json.loads(end_json)
        totals = {k: v for k, v in json.loads(self.stats()[1]).items() if k not in ("schema", "version")}
        totals.update(input_last_seq=body.get("last_seq"), input_frames=body.get("frames"))
        deliver_end(
            self.pub,
            wire.encode_end(self.p.output_topic, self.last_out, self.counts["frames_out"], totals),
            self.p.output_topic,
            self.p.end_timeout,
        )
        log.info("%s: end of stream forwarded after seq %s", self.p.name, self.last_out)
        self.end = None

    def close(self) -> None:
        for frames in self.reorder.reset():  # stopping: what is held goes out in order, nothing waits
            self.counts["frames_out" if self.pub.send(frames) else "send_dropped"] += 1
        self.pub.send(self.stats())
        self.pull.close(0)
        self.pub.close()
