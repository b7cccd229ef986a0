"""Publish a dataset's frames over ZeroMQ (like `ros2 bag play`).

Pacing:
  recorded - sleep so frames leave at the spacing of their timestamps (bag log time for bags);
  fixed    - one frame every 1 / rate seconds;
  pull     - one frame per credit a consumer PUSHes to the credit endpoint, i.e. as fast as the
             subscriber takes them, without loss (docs/wire_format.md, "Flow control").
Before the first frame it can wait for N subscribers on its XPUB socket (no lost first frames).

Every frame and the end of stream go out on one topic (`publish_topic`): --topic when given (a
bag's recorded topic remapped, like `ros2 bag play --remap`), else a bag's recorded topic, else
wire.TOPIC_POINTS, the node's default --input-topic.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field

import zmq

from msgs import sockets, wire
from msgs.lifecycle import StreamTimeout
from pipeline.errors import InputError
from replay.datasets import Dataset

log = logging.getLogger("sapcu.replay")


@dataclass
class ReplayOptions:
    endpoint: str = wire.EP_POINTS
    topic: str | None = None  # None: the source's recorded topic, else wire.TOPIC_POINTS (publish_topic)
    frame_id: str = "velodyne"
    pace: str = "recorded"  # recorded | fixed | pull
    rate_hz: float = 10.0  # for pace "fixed"
    credit_endpoint: str = wire.EP_CREDIT  # for pace "pull"
    loop: bool = False
    start: int = 0
    stop: int | None = None  # exclusive frame index
    wait_subscribers: int = 0  # subscribers on topic to wait for before the first frame
    wait_timeout_s: float = 60.0  # then StreamTimeout naming the topic a node needs; 0 = as long as it takes
    end_timeout_s: float = 30.0  # pull: s to wait for the consumer's "end" acknowledgement
    socket: sockets.SocketOptions = field(default_factory=sockets.SocketOptions)


@dataclass
class ReplayStats:
    read: int = 0  # frames read from the source
    sent: int = 0  # frames published (each once; re-sends are counted apart)
    resent: int = 0  # retries answered by publishing a frame again (pull)
    retry_granted: int = 0  # retries answered as a lost credit: a new frame
    retry_ignored: int = 0  # retries answered by nothing: a credit was still unspent
    loops: int = 0
    ended: bool = False  # the end of stream was announced (the source ran out)
    end_acked: bool = False  # pull: the consumer acknowledged it
    last_seq: int | None = None
    send_times_ns: dict = field(default_factory=dict)  # seq -> time.time_ns() at send (benchmarks)


def publish_topic(ds: Dataset, topic: str | None) -> str:
    """The one topic a replay of ds publishes its frames and its end of stream on: topic when
    given, else the topic ds recorded them on (a bag's), else wire.TOPIC_POINTS. A bag with
    clouds on several topics is a one-line InputError: their seqs and stamps would interleave
    on one topic, so one of them is picked with --bag-topics."""
    recorded = ds.recorded_topics
    if len(recorded) > 1:
        raise InputError(
            f"the source holds point clouds on {len(recorded)} topics ({', '.join(recorded)}); "
            f"a replay publishes one: pick it with --bag-topics {recorded[0]}"
        )
    return topic or (recorded[0] if recorded else wire.TOPIC_POINTS)


def _node_hint(topic: str) -> str:
    """What a node needs to read topic (wire.TOPIC_POINTS is node.node.NodeParams.input_topic)."""
    return f"a node needs --input-topic {topic}" + (" (its default)" if topic == wire.TOPIC_POINTS else "")


class _Credits:
    """The replay's side of flow control (docs/wire_format.md, "Flow control"): counts credits,
    answers a consumer's retry and records its end acknowledgement.

    A retry ("retry SEQ": nothing arrived for a while after a credit, SEQ = the last seq the
    consumer received) is answered without ever putting an extra frame in flight: a frame sent
    after SEQ that the consumer lacks is sent again; else, with a credit still unspent (the
    frame is on its way, the source was slow), nothing; else the credit was lost (this replay
    restarted, or it was sent before the connection was up) and the retry counts as one.
    """

    CACHE = 8  # frames kept for re-sending

    def __init__(self, sock, pub: sockets.Publisher, stats: ReplayStats):
        self.sock, self.pub, self.stats = sock, pub, stats
        self.have = 0
        self.cache: collections.deque = collections.deque(maxlen=self.CACHE)  # (seq, frames)
        self.end_msg = None  # the end-of-stream message, once sent
        self.acked = False

    def sent(self, seq: int, msg) -> None:
        self.cache.append((seq, [bytes(f) for f in msg]))

    def drain(self, timeout_ms: int) -> None:
        """Handle every message waiting (after up to timeout_ms for the first)."""
        if not self.sock.poll(timeout_ms):
            return
        while True:
            try:
                msg = self.sock.recv(zmq.NOBLOCK)
            except zmq.Again:
                return
            self._handle(msg)

    def _handle(self, msg: bytes) -> None:
        kind, _, arg = msg.partition(b" ")
        if kind == sockets.CREDIT:
            self.have += 1
        elif kind == sockets.END_ACK:
            self.acked = True
        elif kind == sockets.RETRY:
            try:
                last = int(arg) if arg else -1
            except ValueError:
                log.warning("ignored a malformed retry %r", msg[:40])
                return
            missing = [m for seq, m in self.cache if seq > last]
            if missing:  # sent, never received: send that one again
                self.pub.send(missing[0])
                self.stats.resent += 1
            elif self.end_msg is not None:  # everything arrived but the end: announce it again
                self.pub.send(self.end_msg)
            elif self.have <= 0:  # the credit it repeats never reached us
                self.have += 1
                self.stats.retry_granted += 1
            else:  # its frame is on the way (the source is slow)
                self.stats.retry_ignored += 1
        else:
            log.warning("ignored an unknown flow-control message %r", msg[:40])

    def take(self, stop: threading.Event) -> bool:
        """Spend one credit, waiting for it; False when stop is set first."""
        while self.have <= 0:
            if stop.is_set():
                return False
            self.drain(100)
        self.have -= 1
        return True


def replay(
    ds: Dataset, opts: ReplayOptions, stop: threading.Event, on_sent=None, stats: ReplayStats | None = None
) -> ReplayStats:
    """Publish ds[start:stop] (looping if asked) until done or stop is set; returns counts.

    Frames and, when the source runs out (not when stopped), the end of stream go out on
    publish_topic(ds, opts.topic) (docs/wire_format.md); with pace "pull" the replay then waits
    up to end_timeout_s for the consumer's acknowledgement, answering its retries, and raises
    StreamTimeout without one. A subscriber wait that runs out raises StreamTimeout naming the
    topic, what a node needs and what was subscribed instead.
    on_sent(seq, frames) is called after each send (the benchmark uses it for timestamps);
    stats, when given, is filled in place (its counts stay readable after a StreamTimeout).
    """
    if opts.pace not in ("recorded", "fixed", "pull"):
        raise InputError(f"unknown pace {opts.pace!r}; use recorded, fixed or pull")
    if opts.pace == "fixed" and not opts.rate_hz > 0:
        raise InputError(f"--rate must be > 0 Hz, got {opts.rate_hz}")
    topic = publish_topic(ds, opts.topic)
    pub = sockets.make_pub(opts.endpoint, opts=opts.socket)
    try:
        sink = sockets.make_credit_sink(opts.credit_endpoint, opts=opts.socket) if opts.pace == "pull" else None
    except InputError:
        pub.close()
        raise
    stats = ReplayStats() if stats is None else stats
    credits = _Credits(sink, pub, stats) if sink is not None else None
    try:
        log.info("publishing on %s at %s; %s", topic, pub.endpoint, _node_hint(topic))
        if opts.wait_subscribers > 0 and not _wait_for_subscribers(pub, topic, opts, stop):
            return stats
        seq = 0
        clock = _Clock(opts.pace, opts.rate_hz)
        while not stop.is_set():
            clock.restart()
            for frame in ds.iter(opts.start, opts.stop):
                stats.read += 1
                if stop.is_set():
                    break
                if credits is not None:
                    if not credits.take(stop):
                        break
                else:
                    clock.wait(frame.pace_ns, stop)
                _publish(pub, credits, topic, frame, seq, opts, stats, on_sent)
                seq += 1
            else:
                stats.loops += 1
                if opts.loop:
                    continue
                _announce_end(pub, credits, topic, opts, stats, stop)
            break
        log.info(
            "replay done: %d frames sent (%d sent again on retries), %d loop(s)%s",
            stats.sent,
            stats.resent,
            stats.loops,
            ", end of stream announced" if stats.ended else "",
        )
        return stats
    finally:
        pub.close()
        if sink is not None:
            sink.close(0)


def _wait_for_subscribers(pub: sockets.Publisher, topic: str, opts: ReplayOptions, stop: threading.Event) -> bool:
    """Wait for opts.wait_subscribers subscribers of topic: True when they came, False when
    stopped first; StreamTimeout (one line, _no_subscriber) when opts.wait_timeout_s ran out."""
    log.info("waiting for %d subscriber(s) of %s", opts.wait_subscribers, topic)
    ok = pub.wait_for_subscribers(topic, opts.wait_subscribers, opts.wait_timeout_s or None, stop.is_set)
    if not ok and not stop.is_set():
        raise StreamTimeout(_no_subscriber(topic, pub, opts))
    return ok


def _publish(pub: sockets.Publisher, credits, topic: str, frame, seq: int, opts: ReplayOptions, stats, on_sent) -> None:
    """Encode and send one frame (its own seq, else seq), record it for credit retries and in stats."""
    frame_seq = seq if frame.seq is None else frame.seq
    msg = wire.encode(
        topic,
        frame.points,
        seq=frame_seq,
        stamp_ns=frame.stamp_ns,
        frame_id=frame.frame_id if frame.topic else opts.frame_id,
        fields=frame.fields,
        height=frame.height,
    )
    pub.send(msg)
    if credits is not None:
        credits.sent(frame_seq, msg)
    pub.poll_subscriptions(0)
    stats.send_times_ns[frame_seq] = time.time_ns()
    stats.sent += 1
    stats.last_seq = frame_seq
    if on_sent is not None:
        on_sent(frame_seq, msg)


def _no_subscriber(topic: str, pub: sockets.Publisher, opts: ReplayOptions) -> str:
    """The one line of a subscriber wait that ran out: the topic published, what a node needs
    to read it, and what subscribers there asked for instead (a node left on another topic)."""
    have = pub.subscribers(topic)
    others = [t for t in pub.subscribed_topics() if not topic.startswith(t)]
    head = "no subscriber" if have == 0 else f"only {have} of {opts.wait_subscribers} subscribers"
    line = f"{head} on {topic} at {pub.endpoint} within {opts.wait_timeout_s:g} s (--wait-timeout); {_node_hint(topic)}"
    if others:
        line += f"; subscribed there instead: {', '.join(others)}"
        if len(others) == 1:
            line += f" (or give this replay --topic {others[0]})"
    return line


def _announce_end(pub, credits, topic: str, opts: ReplayOptions, stats: ReplayStats, stop: threading.Event) -> None:
    """Publish the end of stream on topic after the last frame; in pull mode wait (bounded) for
    the consumer's acknowledgement, re-sending what its retries ask for."""
    end = wire.encode_end(topic, stats.last_seq, stats.sent)
    pub.send(end)
    stats.ended = True
    if credits is None:
        return
    credits.end_msg = end
    deadline = time.monotonic() + opts.end_timeout_s
    while not credits.acked and not stop.is_set():
        if time.monotonic() > deadline:
            raise StreamTimeout(
                f"no consumer acknowledged the end of stream on {opts.credit_endpoint} "
                f"within {opts.end_timeout_s:g} s (--end-timeout)"
            )
        credits.drain(100)
    stats.end_acked = credits.acked


class _Clock:
    """Wall-clock schedule of a timed replay; a loop restarts one frame period after the last frame."""

    def __init__(self, pace: str, rate_hz: float):
        self.pace, self.period = pace, 1.0 / rate_hz
        self.base_wall = self.base_clock = self.last_target = self.last_clock = None
        self.gap = self.period

    def restart(self) -> None:
        if self.last_target is not None:
            self.base_wall, self.base_clock = self.last_target + self.gap, None

    def wait(self, clock_ns: int, stop: threading.Event) -> None:
        """Sleep until frame with pacing time clock_ns is due (or stop is set)."""
        now = time.monotonic()
        if self.pace == "fixed":
            target = now if self.last_target is None else self.last_target + self.period
        else:
            if self.base_wall is None:
                self.base_wall = now
            if self.base_clock is None:
                self.base_clock = clock_ns
            elif self.last_clock is not None and clock_ns > self.last_clock:
                self.gap = (clock_ns - self.last_clock) / 1e9
            target = self.base_wall + (clock_ns - self.base_clock) / 1e9
        self.last_target, self.last_clock = target, clock_ns
        if target > now:
            stop.wait(target - now)
