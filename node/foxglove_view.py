"""`sapcu view --foxglove`: the live clouds and stats in the Foxglove app, over its WebSocket protocol.

Subscribes like the PNG viewer (node/viewer.py): a ZeroMQ SUB on the node's output (and the
replay's input with --input-connect), every message decoded through msgs/wire.py. Each cloud is
re-published on a Foxglove WebSocket server (foxglove-sdk) as a `foxglove.PointCloud` (protobuf)
on a channel named after its topic, the node's stats as JSON on the stats topic:

    /sapcu/points_upsampled   foxglove.PointCloud   the node's output (x, y, z metres, intensity)
    /sapcu/points             foxglove.PointCloud   the input scans (with --input-connect)
    /sapcu/stats              JSON                  the node's stats messages, as sent

Open the Foxglove app -> Open connection -> Foxglove WebSocket -> ws://127.0.0.1:8765, add a 3D
panel, pick the clouds' frame (velodyne) as display frame. The point bytes are sent as received
(no per-point work): PackedElementFields describe the float32 layout of the wire message.

A slow Foxglove client cannot make the viewer fall behind: the server keeps at most `backlog`
messages per client and drops the oldest (a full 8x KITTI scan is ~15 MB).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from msgs import sockets, wire
from pipeline.errors import InputError

log = logging.getLogger("sapcu.foxglove")

# JSON schema of the stats channel (Foxglove shows the fields in its Raw Messages / Plot panels).
STATS_SCHEMA = {
    "type": "object",
    "title": "sapcu.stats",
    "properties": {
        "node": {"type": "string"},
        "frames_in": {"type": "integer"},
        "frames_out": {"type": "integer"},
        "dropped": {"type": "integer"},
        "rejected": {"type": "integer"},
        "points_per_s_out": {"type": "number"},
        "latency_ms": {"type": "object"},
    },
}


@dataclass
class FoxgloveParams:
    connect: str = wire.EP_UPSAMPLED
    input_connect: str = ""
    topic: str = wire.TOPIC_UPSAMPLED
    input_topic: str = wire.TOPIC_POINTS
    stats_topic: str = wire.TOPIC_STATS
    host: str = "127.0.0.1"  # address the Foxglove WebSocket server binds
    port: int = 8765  # its port (0 = any free one, logged)
    backlog: int = 8  # messages queued per Foxglove client before the oldest is dropped
    max_frames: int = 0  # output clouds to forward before exiting (0 = until stopped)
    timeout_s: float = 0.0  # s without an output cloud before exit 1 (0 = wait)
    socket: sockets.SocketOptions = field(default_factory=sockets.SocketOptions)


def point_cloud_message(cloud: wire.Cloud):
    """A decoded wire cloud (points (N, C) float32, fields named) -> foxglove.messages.PointCloud.

    The data bytes are the points' own little-endian float32 rows (point_stride = 4 C bytes); the
    stamp (int ns) becomes the message timestamp, frame_id is kept.
    """
    from foxglove.messages import PackedElementField, PackedElementFieldNumericType, PointCloud, Timestamp

    pts = np.ascontiguousarray(cloud.points, dtype="<f4")
    f32 = PackedElementFieldNumericType.Float32
    return PointCloud(
        timestamp=Timestamp(sec=cloud.stamp_ns // 1_000_000_000, nsec=cloud.stamp_ns % 1_000_000_000),
        frame_id=cloud.frame_id,
        point_stride=4 * pts.shape[1],
        fields=[PackedElementField(name=name, offset=4 * i, type=f32) for i, name in enumerate(cloud.fields)],
        data=pts.tobytes(),
    )


class FoxgloveBridge:
    """ZeroMQ stream in (msgs/wire.py), Foxglove WebSocket out; run(stop) until the node's stream
    ends, max_frames, timeout or stop. Counts: frames (output clouds), inputs, stats, rejected."""

    def __init__(self, params: FoxgloveParams):
        self.p = params
        self.frames = self.inputs = self.stats = self.rejected = 0
        self.ended = False
        self.port: int | None = None

    def run(self, stop) -> int:
        import foxglove
        from foxglove.channels import PointCloudChannel

        p = self.p
        ctx = foxglove.Context()  # our own channels, not the process-global ones
        try:
            server = foxglove.start_server(
                name="sapcu", host=p.host, port=p.port, context=ctx, message_backlog_size=p.backlog
            )
        except RuntimeError as exc:
            raise InputError(f"cannot serve Foxglove on {p.host}:{p.port}: {str(exc).split(': ', 1)[-1]}") from None
        self.port = server.port
        out_ch = PointCloudChannel(p.topic, context=ctx)
        in_ch = PointCloudChannel(p.input_topic, context=ctx) if p.input_connect else None
        stats_ch = foxglove.Channel(p.stats_topic, schema=STATS_SCHEMA, context=ctx)
        log.info(
            "Foxglove WebSocket on ws://%s:%d (Foxglove app: Open connection -> Foxglove WebSocket); channels %s",
            p.host,
            self.port,
            ", ".join(t for t in (p.topic, p.input_topic if in_ch else None, p.stats_topic) if t),
        )
        topics = [p.topic, p.stats_topic] + ([p.input_topic] if p.input_connect else [])
        sub = sockets.make_sub([p.connect] + ([p.input_connect] if p.input_connect else []), topics, opts=p.socket)
        is_end = getattr(wire, "is_end", None)  # the node's end-of-stream message (docs/wire_format.md)
        last = time.monotonic()
        code = 0
        try:
            while not stop.is_set():
                frames = sockets.recv_frames(sub, 100)
                if frames is None:
                    if p.timeout_s and time.monotonic() - last > p.timeout_s:
                        log.error("no frame on %s from %s for %g s (--timeout)", p.topic, p.connect, p.timeout_s)
                        code = 1
                        break
                    continue
                topic = wire.topic_of(frames)
                try:
                    if is_end is not None and len(frames) == 2 and is_end(frames):
                        if topic == p.topic:
                            self.ended = True
                            log.info("end of stream on %s after %d frame(s)", topic, self.frames)
                            break
                        continue
                    if topic == p.stats_topic:
                        stats_ch.log(wire.decode_stats(frames)[1])
                        self.stats += 1
                    elif topic == p.topic:
                        out_ch.log(point_cloud_message(wire.decode(frames)))
                        self.frames += 1
                        last = time.monotonic()
                        if p.max_frames and self.frames >= p.max_frames:
                            break
                    elif topic == p.input_topic and in_ch is not None:
                        in_ch.log(point_cloud_message(wire.decode(frames)))
                        self.inputs += 1
                    else:  # a longer topic sharing a subscribed prefix
                        raise wire.WireError(f"unexpected topic {topic[:80]!r}", "topic")
                except wire.WireError as exc:
                    self.rejected += 1
                    log.warning("rejected message on %s: %s", topic[:80], exc)
        finally:
            sub.close(0)
            server.stop()
            log.info(
                "foxglove view: %d output cloud(s), %d input cloud(s), %d stats message(s), %d rejected",
                self.frames,
                self.inputs,
                self.stats,
                self.rejected,
            )
        return code


def add_foxglove_options(v) -> None:
    """`sapcu view` options of the Foxglove live view."""
    g = v.add_argument_group("Foxglove live view (instead of PNGs)")
    g.add_argument(
        "--foxglove",
        action="store_true",
        help="serve the clouds and stats over the Foxglove WebSocket protocol (the Foxglove app connects live)",
    )
    d = FoxgloveParams()
    g.add_argument("--foxglove-host", default=d.host, help="address to serve on (0.0.0.0: every interface)")
    g.add_argument("--foxglove-port", type=int, default=d.port, help="port (0 = any free one)")
    g.add_argument(
        "--foxglove-backlog",
        type=int,
        default=d.backlog,
        help="messages queued per Foxglove client; the oldest is dropped",
    )


def run_foxglove_view(args, stop) -> int:
    """`sapcu view --foxglove` with the view command's parsed (and checked) options."""
    if not 0 <= args.foxglove_port <= 65535 or args.foxglove_backlog < 1:
        raise InputError("--foxglove-port must be 0..65535 and --foxglove-backlog >= 1")
    params = FoxgloveParams(
        connect=args.connect,
        input_connect=args.input_connect,
        topic=args.topic,
        input_topic=args.input_topic,
        stats_topic=args.stats_topic,
        host=args.foxglove_host,
        port=args.foxglove_port,
        backlog=args.foxglove_backlog,
        max_frames=args.max_frames,
        timeout_s=args.timeout,
        socket=sockets.socket_options(args),
    )
    return FoxgloveBridge(params).run(stop)
