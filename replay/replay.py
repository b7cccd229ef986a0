"""Publish a dataset's frames over ZeroMQ (like `ros2 bag play`).

Pacing:
  recorded - sleep so frames leave at the spacing of their timestamps (bag log time for bags);
  fixed    - one frame every 1 / rate seconds;
  pull     - one frame per credit a consumer PUSHes to the credit endpoint, i.e. as fast as the
             subscriber takes them, without loss (docs/wire_format.md, "Flow control").
Before the first frame it can wait for N subscribers on its XPUB socket (no lost first frames).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

import zmq

from node import sockets, wire
from pipeline.errors import InputError
from replay.datasets import Dataset

log = logging.getLogger("sapcu.replay")


@dataclass
class ReplayOptions:
    endpoint: str = "tcp://127.0.0.1:5555"
    topic: str = wire.TOPIC_POINTS
    frame_id: str = "velodyne"
    pace: str = "recorded"            # recorded | fixed | pull
    rate_hz: float = 10.0             # for pace "fixed"
    credit_endpoint: str = "tcp://127.0.0.1:5559"  # for pace "pull"
    loop: bool = False
    start: int = 0
    stop: int | None = None           # exclusive frame index
    wait_subscribers: int = 0         # subscribers on topic to wait for before the first frame
    wait_timeout_s: float = 0.0       # 0 = wait as long as it takes
    socket: sockets.SocketOptions = field(default_factory=sockets.SocketOptions)


@dataclass
class ReplayStats:
    sent: int = 0
    loops: int = 0
    send_times_ns: dict = field(default_factory=dict)  # seq -> time.time_ns() at send (benchmarks)


def replay(ds: Dataset, opts: ReplayOptions, stop: threading.Event, on_sent=None) -> ReplayStats:
    """Publish ds[start:stop] (looping if asked) until done or stop is set; returns counts.

    on_sent(seq, frames) is called after each send (the benchmark uses it for timestamps).
    """
    if opts.pace not in ("recorded", "fixed", "pull"):
        raise InputError(f"unknown pace {opts.pace!r}; use recorded, fixed or pull")
    if opts.pace == "fixed" and not opts.rate_hz > 0:
        raise InputError(f"--rate must be > 0 Hz, got {opts.rate_hz}")
    pub = sockets.make_pub(opts.endpoint, opts=opts.socket)
    credits = sockets.make_credit_sink(opts.credit_endpoint, opts=opts.socket) if opts.pace == "pull" else None
    stats = ReplayStats()
    try:
        if opts.wait_subscribers > 0:
            log.info("waiting for %d subscriber(s) of %s on %s", opts.wait_subscribers, opts.topic, opts.endpoint)
            ok = pub.wait_for_subscribers(opts.topic, opts.wait_subscribers, opts.wait_timeout_s or None, stop.is_set)
            if not ok:
                if not stop.is_set():
                    raise InputError(f"no subscriber on {opts.topic} at {opts.endpoint} within {opts.wait_timeout_s} s")
                return stats
        seq = 0
        have_credit = 0
        clock = _Clock(opts.pace, opts.rate_hz)
        while not stop.is_set():
            clock.restart()
            for frame in ds.iter(opts.start, opts.stop):
                if stop.is_set():
                    break
                if credits is not None:
                    have_credit = _take_credit(credits, have_credit, stop)
                    if have_credit < 0:
                        break
                else:
                    clock.wait(frame.pace_ns, stop)
                frame_seq = seq if frame.seq is None else frame.seq
                msg = wire.encode(frame.topic or opts.topic, frame.points, seq=frame_seq, stamp_ns=frame.stamp_ns,
                                  frame_id=frame.frame_id if frame.topic else opts.frame_id,
                                  fields=frame.fields, height=frame.height)
                pub.send(msg)
                pub.poll_subscriptions(0)
                stats.send_times_ns[frame_seq] = time.time_ns()
                stats.sent += 1
                seq += 1
                if on_sent is not None:
                    on_sent(frame_seq, msg)
            stats.loops += 1
            if not opts.loop:
                break
        log.info("replay done: %d frames sent, %d loop(s)", stats.sent, stats.loops)
        return stats
    finally:
        pub.close()
        if credits is not None:
            credits.close(0)


def _take_credit(credits, have: int, stop: threading.Event) -> int:
    """Block until a credit is available (returns the count left after taking one) or stop (-1)."""
    while have <= 0:
        if stop.is_set():
            return -1
        if credits.poll(100):
            while True:  # drain: credits may come in bursts from several consumers
                try:
                    credits.recv(zmq.NOBLOCK)
                    have += 1
                except zmq.Again:
                    break
    return have - 1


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
