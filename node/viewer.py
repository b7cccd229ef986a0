"""Viewer: subscribes to the upsampled (and optionally the input) topic and the stats topic.

Headless (the default, and the only mode without a DISPLAY): every Nth output frame becomes a PNG
(bird's-eye and perspective views, input beside output, coloured by height or reflectance) in the
output folder, a stats line is logged per stats message, and summary.json is written on exit.
With --window and a display: an open3d window showing the latest output cloud.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from node import sockets, wire
from pipeline.viz import save_scan_views
from pipeline.errors import InputError

log = logging.getLogger("sapcu.view")



@dataclass
class ViewerParams:
    connect: str = "tcp://127.0.0.1:5556"
    input_connect: str = ""
    topic: str = wire.TOPIC_UPSAMPLED
    input_topic: str = wire.TOPIC_POINTS
    stats_topic: str = wire.TOPIC_STATS
    out: str = "out/view"
    every: int = 1
    color: str = "height"
    max_frames: int = 0
    timeout_s: float = 0.0
    window: bool = False
    socket: sockets.SocketOptions = field(default_factory=sockets.SocketOptions)


def stats_line(s: dict) -> str:
    lat = s.get("latency_ms") or s.get("latency_ms_last") or {}
    e2e = lat.get("end_to_end")
    up = lat.get("upsample")
    fmt = lambda v: "-" if v is None else f"{v:.0f} ms"
    return (f"{s.get('node', '?')}: in {s.get('frames_in', 0)} out {s.get('frames_out', 0)} "
            f"dropped {s.get('dropped', 0)} rejected {s.get('rejected', 0)} | upsample {fmt(up)} "
            f"end-to-end {fmt(e2e)} | {s.get('points_per_s_out', 0) / 1e6:.2f} Mpts/s out")


def render_png(path: str, output: wire.Cloud, input_cloud: wire.Cloud | None, color: str = "height") -> None:
    """Write a PNG: bird's-eye (top) and perspective (bottom), input left of output when given."""
    clouds = [("input", input_cloud), ("output", output)] if input_cloud is not None else [("output", output)]
    save_scan_views(path, [(f"{name}: {c.n_points} points, seq {c.seq}", np.asarray(c.points)) for name, c in clouds],
                    color)


class Viewer:
    def __init__(self, params: ViewerParams):
        self.p = params
        self.inputs: OrderedDict[int, wire.Cloud] = OrderedDict()
        self.frames = 0
        self.pngs: list[str] = []
        self.last_stats: dict | None = None
        self.points: list[int] = []
        self.rejected = 0
        self._vis = None
        self._logged: tuple = (None, 0.0)

    def run(self, stop) -> int:
        p = self.p
        if p.window and not os.environ.get("DISPLAY"):
            raise InputError("--window needs a display (DISPLAY is not set); run headless without it")
        out = Path(p.out)
        out.mkdir(parents=True, exist_ok=True)
        topics = [p.topic, p.stats_topic] + ([p.input_topic] if p.input_connect else [])
        sub = sockets.make_sub(p.connect, topics, opts=p.socket)
        if p.input_connect:
            sub.connect(p.input_connect)
        t_start = last_frame = time.monotonic()
        code = 0
        try:
            while not stop.is_set():
                frames = sockets.recv_frames(sub, 100)
                if frames is None:
                    if p.timeout_s and time.monotonic() - last_frame > p.timeout_s:
                        log.error("no output frame for %.1f s on %s; giving up", p.timeout_s, p.connect)
                        code = 1
                        break
                    continue
                topic = wire.topic_of(frames)
                try:
                    if topic == p.stats_topic:
                        self._on_stats(wire.decode_stats(frames)[1])
                    elif topic == p.input_topic and p.input_connect:
                        cloud = wire.decode(frames)
                        self.inputs[cloud.seq] = cloud
                        while len(self.inputs) > 32:  # bounded: outputs may never come for dropped scans
                            self.inputs.popitem(last=False)
                    elif topic == p.topic:
                        self._on_output(wire.decode(frames), out)
                        last_frame = time.monotonic()
                        if p.max_frames and self.frames >= p.max_frames:
                            self._final_stats(sub, stop)
                            break
                except wire.WireError as exc:
                    self.rejected += 1
                    log.warning("rejected message on %s: %s", topic, exc)
        finally:
            sub.close(0)
            self._write_summary(out, time.monotonic() - t_start)
            if self._vis is not None:
                self._vis.destroy_window()
        return code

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
        if self.p.window:
            self._show(cloud)
        if (self.frames - 1) % self.p.every == 0:
            path = out / f"frame_{cloud.seq:06d}.png"
            render_png(str(path), cloud, self.inputs.pop(cloud.seq, None), self.p.color)
            self.pngs.append(path.name)
            log.info("frame seq %d: %d points -> %s", cloud.seq, cloud.n_points, path)

    def _show(self, cloud: wire.Cloud) -> None:
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(cloud.points[:, :3], dtype=np.float64)))
        if self._vis is None:
            self._vis = o3d.visualization.Visualizer()
            self._vis.create_window("sapcu view")
            self._pcd = pcd
            self._vis.add_geometry(self._pcd)
        else:
            self._pcd.points = pcd.points
            self._vis.update_geometry(self._pcd)
        self._vis.poll_events()
        self._vis.update_renderer()

    def _write_summary(self, out: Path, wall_s: float) -> None:
        summary = {
            "frames": self.frames,
            "pngs": self.pngs,
            "rejected": self.rejected,
            "mean_points_per_frame": float(np.mean(self.points)) if self.points else 0.0,
            "wall_s": round(wall_s, 3),
            "last_node_stats": self.last_stats,
        }
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
        log.info("viewer: %d frame(s), %d PNG(s), summary in %s", self.frames, len(self.pngs), out / "summary.json")
