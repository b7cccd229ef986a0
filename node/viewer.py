"""Viewer: subscribes to the upsampled (and optionally the input) topic and the stats topic.

Headless (the default, and the only mode without a DISPLAY): every Nth output frame becomes a PNG
(bird's-eye and perspective views, input beside output, coloured by height or reflectance) in the
output folder, a stats line is logged per stats message, and summary.json is written on exit.
For a live view, `sapcu view --foxglove` (node/foxglove_view.py) feeds the Foxglove app; the
open3d window this viewer once had was never testable without a display and is gone (issue 12).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from msgs import sockets, wire
from msgs.lifecycle import StreamTimeout
from node.viz import COLORS, save_scan_views

log = logging.getLogger("sapcu.view")


@dataclass
class ViewerParams:
    connect: str = wire.EP_UPSAMPLED
    input_connect: str = ""
    topic: str = wire.TOPIC_UPSAMPLED
    input_topic: str = wire.TOPIC_POINTS
    stats_topic: str = wire.TOPIC_STATS
    out: str = "out/view"
    every: int = 1
    color: str = COLORS[0]  # one of node.viz.COLORS
    max_frames: int = 0
    timeout_s: float = 0.0  # s without a frame before giving up (0 = wait)
    draw_timeout_s: float = 60.0  # s the last pending PNG may take to draw at exit
    socket: sockets.SocketOptions = field(default_factory=sockets.SocketOptions)


def stats_line(s: dict) -> str:
    lat = s.get("latency_ms") or s.get("latency_ms_last") or {}
    e2e = lat.get("end_to_end")
    up = lat.get("upsample")
    fmt = lambda v: "-" if v is None else f"{v:.0f} ms"
    return (
        f"{s.get('node', '?')}: in {s.get('frames_in', 0)} out {s.get('frames_out', 0)} "
        f"dropped {s.get('dropped', 0)} rejected {s.get('rejected', 0)} | upsample {fmt(up)} "
        f"end-to-end {fmt(e2e)} | {s.get('points_per_s_out', 0) / 1e6:.2f} Mpts/s out"
    )


def render_png(path: str, output: wire.Cloud, input_cloud: wire.Cloud | None, color: str = "height") -> None:
    """Write a PNG: bird's-eye (top) and perspective (bottom), input left of output when given."""
    clouds = [("input", input_cloud), ("output", output)] if input_cloud is not None else [("output", output)]
    save_scan_views(
        path, [(f"{name}: {c.n_points} points, seq {c.seq}", np.asarray(c.points)) for name, c in clouds], color
    )


class Renderer(threading.Thread):
    """Draws the PNGs beside the receive loop, so a slow drawing (matplotlib takes ~5 s for a
    full 8x scan on a 2-core CPU, the node ~1 s to make one) never stalls receiving: the viewer
    still counts every frame and sees the end of stream at once. One frame waits at most; a
    newer one replaces it (newest wins, counted in `skipped`)."""

    def __init__(self, color: str):
        super().__init__(name="renderer", daemon=True)
        self.color = color
        self.cond = threading.Condition()
        self.pending = None
        self.closed = False
        self.done: list[str] = []
        self.skipped = 0
        self.failed = 0
        self.start()

    def submit(self, path: Path, cloud: wire.Cloud, input_cloud: wire.Cloud | None) -> None:
        with self.cond:
            if self.pending is not None:
                self.skipped += 1
            self.pending = (path, cloud, input_cloud)
            self.cond.notify_all()

    def run(self) -> None:
        while True:
            with self.cond:
                while self.pending is None and not self.closed:
                    self.cond.wait()
                if self.pending is None:
                    return
                (path, cloud, inp), self.pending = self.pending, None
            try:
                render_png(str(path), cloud, inp, self.color)
                self.done.append(path.name)
                log.info("frame seq %d: %d points -> %s", cloud.seq, cloud.n_points, path)
            except Exception as exc:  # a drawing failure must not stop the viewer: one line, counted
                self.failed += 1
                log.error("drawing seq %d failed: %s: %s", cloud.seq, type(exc).__name__, exc)

    def finish(self, timeout_s: float) -> bool:
        """Draw what is pending, then stop; False when that took longer than timeout_s."""
        with self.cond:
            self.closed = True
            self.cond.notify_all()
        self.join(timeout_s)
        return not self.is_alive()


class Viewer:
    def __init__(self, params: ViewerParams):
        self.p = params
        self.inputs: OrderedDict[int, wire.Cloud] = OrderedDict()
        self.frames = 0
        self.renderer: Renderer | None = None
        self.last_stats: dict | None = None
        self.points: list[int] = []
        self.rejected = 0
        self.missed = 0  # frames the node published that never reached us (seq gaps, end count)
        self.end: wire.End | None = None
        self.connections_dropped = 0
        self.connections_left = 0
        self._last_seq: int | None = None
        self._logged: tuple = (None, 0.0)

    def run(self, stop) -> int:
        """Show frames until the end of the node's stream (its end-of-stream message), max_frames,
        or stop; raises StreamTimeout when nothing arrives for timeout_s. Returns the exit code."""
        p = self.p
        out = Path(p.out)
        out.mkdir(parents=True, exist_ok=True)
        topics = [p.topic, p.stats_topic] + ([p.input_topic] if p.input_connect else [])
        eps = [p.connect] + ([p.input_connect] if p.input_connect else [])
        # Guarded: a message over --maxmsgsize makes ZeroMQ cut the connection for good; the
        # guard connects again (counted in connections_dropped), like the node's.
        sub, guard = sockets.make_guarded_sub(eps, topics, opts=p.socket)
        self.renderer = Renderer(p.color)
        t_start = last_msg = time.monotonic()
        try:
            while not stop.is_set():
                frames = sockets.recv_frames(sub, 100)
                broke, left = guard.check()
                self.connections_dropped += broke
                self.connections_left += left
                if frames is None:
                    if p.timeout_s and time.monotonic() - last_msg > p.timeout_s:
                        raise StreamTimeout(f"no frame on {p.topic} from {p.connect} for {p.timeout_s:g} s (--timeout)")
                    continue
                if wire.topic_of(frames) == p.topic:  # stats alone do not count: a node can idle for ever
                    last_msg = time.monotonic()
                if self._handle(frames, out, sub, stop):
                    break
        finally:
            guard.close()
            sub.close(0)
            if not self.renderer.finish(p.draw_timeout_s):
                log.error("the last PNG took longer than %g s to draw; not waiting for it", p.draw_timeout_s)
            self._write_summary(out, time.monotonic() - t_start)
        return 0

    def _handle(self, frames, out: Path, sub, stop) -> bool:
        """Take one message; True when the viewer is done (end of stream, max_frames)."""
        p = self.p
        topic = wire.topic_of(frames)
        try:
            if topic == p.stats_topic:
                self._on_stats(wire.decode_stats(frames)[1])
            elif topic == p.input_topic and p.input_connect:
                if len(frames) == 2 and wire.is_end(frames):
                    wire.decode_end(frames)  # the replay's end: ours is the node's, after its last output
                    return False
                cloud = wire.decode(frames)
                self.inputs[cloud.seq] = cloud
                while len(self.inputs) > 32:  # bounded: outputs may never come for dropped scans
                    self.inputs.popitem(last=False)
            elif topic == p.topic:
                if len(frames) == 2 and wire.is_end(frames):
                    self.end = wire.decode_end(frames)
                    self.missed = max(self.missed, self.end.frames - self.frames)
                    log.info(
                        "end of stream after seq %s: %d frame(s) received, %d published by %s",
                        self.end.last_seq,
                        self.frames,
                        self.end.frames,
                        self.end.counts.get("node", "the node"),
                    )
                    return True
                cloud = wire.decode(frames)
                if self._last_seq is not None and cloud.seq > self._last_seq + 1:
                    self.missed += cloud.seq - self._last_seq - 1
                self._last_seq = cloud.seq
                self._on_output(cloud, out)
                if p.max_frames and self.frames >= p.max_frames:
                    self._final_stats(sub, stop)
                    return True
            else:  # a longer topic sharing a subscribed prefix
                raise wire.WireError(f"unexpected topic {topic[:80]!r}", "topic")
        except wire.WireError as exc:
            self.rejected += 1
            log.warning("rejected message on %s: %s", topic[:80], exc)
        return False

    def _final_stats(self, sub, stop, wait_s: float = 2.5) -> None:
        """Wait briefly for a stats message that counts our last frame, so summary.json is current."""
        deadline = time.monotonic() + wait_s
        while not stop.is_set() and time.monotonic() < deadline:
            if (self.last_stats or {}).get("frames_out", 0) >= self.frames:
                return
            frames = sockets.recv_frames(sub, 100)
            if frames is not None and wire.topic_of(frames) == self.p.stats_topic:
                try:
                    self._on_stats(wire.decode_stats(frames)[1])
                except wire.WireError:
                    self.rejected += 1

    def _on_stats(self, stats: dict) -> None:
        """Keep the latest; log a line when the counts move, else every 10 s (a live line, not a flood)."""
        self.last_stats = stats
        key = tuple(stats.get(k) for k in ("node", "frames_in", "frames_out", "dropped", "rejected"))
        now = time.monotonic()
        if key != self._logged[0] or now - self._logged[1] >= 10.0:
            log.info("%s", stats_line(stats))
            self._logged = (key, now)

    def _on_output(self, cloud: wire.Cloud, out: Path) -> None:
        self.frames += 1
        self.points.append(cloud.n_points)
        if (self.frames - 1) % self.p.every == 0:
            self.renderer.submit(out / f"frame_{cloud.seq:06d}.png", cloud, self.inputs.pop(cloud.seq, None))

    @property
    def pngs(self) -> list[str]:
        """PNG files written so far, in the order they were drawn."""
        return [] if self.renderer is None else list(self.renderer.done)

    def _write_summary(self, out: Path, wall_s: float) -> None:
        summary = {
            "frames": self.frames,
            "pngs": self.pngs,
            "not_drawn": self.renderer.skipped if self.renderer else 0,
            "rejected": self.rejected,
            "missed": self.missed,
            "connections_dropped": self.connections_dropped,
            "connections_left": self.connections_left,
            "ended": self.end is not None,
            "mean_points_per_frame": float(np.mean(self.points)) if self.points else 0.0,
            "wall_s": round(wall_s, 3),
            "last_node_stats": self.last_stats,
        }
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
        log.info("viewer: %d frame(s), %d PNG(s), summary in %s", self.frames, len(self.pngs), out / "summary.json")
