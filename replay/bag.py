"""rosbag2 (MCAP storage) recording and reading of the wire format, via the `rosbags` library.

Point clouds are stored as sensor_msgs/msg/PointCloud2 (header.stamp = stamp_ns, frame_id, the
fields, steps and the raw data buffer verbatim), so ROS 2 tools and Foxglove open the bag.
ROS 2 headers have no seq, so the wire seq is kept in the bag's metadata custom_data:
key "sapcu.seq:<topic>", value a run-length list "first+count,first+count,..." (one run when no
message was lost). Reading re-attaches it, and because node.wire encodes deterministically a
recorded-then-replayed message is byte-identical on the wire.
Stats messages (JSON) are stored as std_msgs/msg/String.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np

from node import sockets, wire
from pipeline.errors import InputError

log = logging.getLogger("sapcu.record")

PC2_TYPE = "sensor_msgs/msg/PointCloud2"
STRING_TYPE = "std_msgs/msg/String"
SEQ_KEY = "sapcu.seq:"


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def _runs(seqs: list[int]) -> str:
    """Run-length text of a seq list: [3,4,5,9] -> '3+3,9+1'."""
    out, start, count = [], None, 0
    for s in seqs:
        if start is not None and s == start + count:
            count += 1
            continue
        if start is not None:
            out.append(f"{start}+{count}")
        start, count = s, 1
    if start is not None:
        out.append(f"{start}+{count}")
    return ",".join(out)


def _unruns(text: str) -> list[int]:
    seqs = []
    for part in filter(None, text.split(",")):
        first, count = (int(v) for v in part.split("+"))
        seqs.extend(range(first, first + count))
    return seqs


class BagRecorder:
    """Writes wire messages into a new rosbag2 bag (MCAP). Use as a context manager."""

    def __init__(self, path: str | Path):
        from rosbags.rosbag2 import Writer
        from rosbags.rosbag2.enums import StoragePlugin

        self.ts = _typestore()
        self.T = self.ts.types
        if Path(path).exists():
            raise InputError(f"{path} exists already; rosbag2 bags are never overwritten")
        self.writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.connections: dict[tuple[str, str], object] = {}
        self.seqs: dict[str, list[int]] = {}
        self.count = 0

    def __enter__(self):
        self.writer.open()
        return self

    def __exit__(self, *exc):
        self.close()

    def _connection(self, topic: str, msgtype: str):
        key = (topic, msgtype)
        if key not in self.connections:
            self.connections[key] = self.writer.add_connection(topic, msgtype, typestore=self.ts)
        return self.connections[key]

    def write_frames(self, frames, log_time_ns: int | None = None) -> None:
        """Store one received message (3-frame cloud or 2-frame stats); WireError if neither."""
        log_time_ns = time.time_ns() if log_time_ns is None else log_time_ns
        if len(frames) == 2:
            topic, body = wire.decode_stats(frames)
            msg = self.T[STRING_TYPE](data=bytes(wire._frame_bytes(frames[1])).decode("utf-8"))
            self.writer.write(self._connection(topic, STRING_TYPE), log_time_ns, self.ts.serialize_cdr(msg, STRING_TYPE))
            self.count += 1
            return
        cloud = wire.decode(frames)
        self.writer.write(self._connection(cloud.topic, PC2_TYPE), log_time_ns, self._pc2_cdr(cloud))
        self.seqs.setdefault(cloud.topic, []).append(cloud.seq)
        self.count += 1

    def _pc2_cdr(self, cloud: wire.Cloud) -> bytes:
        T = self.T
        sec, nsec = divmod(cloud.stamp_ns, 1_000_000_000)
        header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=cloud.frame_id)
        fields = [T["sensor_msgs/msg/PointField"](name=n, offset=4 * i, datatype=wire.FLOAT32, count=1)
                  for i, n in enumerate(cloud.fields)]
        step = 4 * len(cloud.fields)
        width = cloud.n_points // cloud.height
        msg = T[PC2_TYPE](
            header=header, height=cloud.height, width=width, fields=fields, is_bigendian=False,
            point_step=step, row_step=step * width, data=cloud.points.view(np.uint8).reshape(-1), is_dense=True,
        )
        return self.ts.serialize_cdr(msg, PC2_TYPE)

    def close(self) -> None:
        if self.writer is None:
            return
        for topic, seqs in self.seqs.items():
            self.writer.set_custom_data(SEQ_KEY + topic, _runs(seqs))
        self.writer.close()
        self.writer = None


def _custom_data(reader) -> dict:
    # rosbags keeps metadata.yaml's custom_data on the storage reader (no public accessor).
    meta = getattr(getattr(reader, "storage", None), "metadata", None)
    return dict(getattr(meta, "custom", None) or {})


def bag_index(path: str | Path, topics: list[str] | None = None) -> tuple[int, dict[str, list[int]]]:
    """(number of PointCloud2 messages on topics, {topic: recorded seqs}) without reading data."""
    with _open(path) as reader:
        custom = _custom_data(reader)
        conns = _pc2_connections(reader, topics)
        seqs = {c.topic: _unruns(custom.get(SEQ_KEY + c.topic, "")) for c in conns}
        return sum(c.msgcount for c in conns), seqs


def iter_bag(path: str | Path, topics: list[str] | None = None, start: int = 0, stop: int | None = None):
    """Stream PointCloud2 messages [start, stop) (optionally only on topics) as replay Frames,
    in log-time order, one message in memory at a time.

    Our own float32 layout is kept exactly (fields, seq from custom_data); a foreign PointCloud2
    (e.g. a Velodyne driver's x,y,z,intensity,ring,time) is reduced to float32 x,y,z,intensity.
    """
    from replay.datasets import Frame

    ts = _typestore()
    with _open(path) as reader:
        custom = _custom_data(reader)
        conns = _pc2_connections(reader, topics)
        seqs = {c.topic: _unruns(custom.get(SEQ_KEY + c.topic, "")) for c in conns}
        seen = {c.topic: 0 for c in conns}
        for i, (conn, log_ns, raw) in enumerate(reader.messages(connections=conns) if conns else []):
            k = seen[conn.topic]
            seen[conn.topic] += 1
            if i < start:
                continue
            if stop is not None and i >= stop:
                return
            msg = ts.deserialize_cdr(raw, PC2_TYPE)
            names, pts = _pc2_points(msg, path)
            seq = seqs[conn.topic][k] if k < len(seqs[conn.topic]) else None
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            yield Frame(pts, stamp, i, names, msg.header.frame_id, seq, conn.topic, log_ns, msg.height or 1)


class _open:
    """Reader context turning rosbags' errors into one-line InputErrors."""

    def __init__(self, path):
        self.path = path

    def __enter__(self):
        from rosbags.rosbag2 import Reader

        if not Path(self.path).exists():
            raise InputError(f"bag {self.path} does not exist")
        try:
            self.reader = Reader(self.path)
            self.reader.open()
        except Exception as exc:  # rosbags raises its own error types for broken bags
            raise InputError(f"cannot open bag {self.path}: {exc}") from None
        return self.reader

    def __exit__(self, *exc):
        self.reader.close()


def _pc2_connections(reader, topics):
    return [c for c in reader.connections if c.msgtype == PC2_TYPE and (not topics or c.topic in topics)]


_NP = {1: "i1", 2: "u1", 3: "<i2", 4: "<u2", 5: "<i4", 6: "<u4", 7: "<f4", 8: "<f8"}


def _pc2_points(msg, path) -> tuple[tuple[str, ...], np.ndarray]:
    n = msg.width * msg.height
    data = np.asarray(msg.data, dtype=np.uint8)
    if msg.is_bigendian:
        raise InputError(f"{path}: big-endian PointCloud2 is not supported")
    if len(data) < n * msg.point_step:
        raise InputError(f"{path}: PointCloud2 data is {len(data)} bytes, expected {n * msg.point_step}")
    packed = all(f.datatype == 7 and f.count == 1 and f.offset == 4 * i for i, f in enumerate(msg.fields))
    if packed and msg.point_step == 4 * len(msg.fields):
        return tuple(f.name for f in msg.fields), data[: n * msg.point_step].view("<f4").reshape(n, len(msg.fields))
    by_name = {f.name: f for f in msg.fields}
    if not all(k in by_name for k in "xyz"):
        raise InputError(f"{path}: PointCloud2 without x, y, z fields")
    rec = data[: n * msg.point_step].reshape(n, msg.point_step)
    out = np.zeros((n, 4), np.float32)
    for j, name in enumerate(("x", "y", "z", "intensity")):
        f = by_name.get(name)
        if f is None or f.datatype not in _NP:
            continue
        width = np.dtype(_NP[f.datatype]).itemsize
        out[:, j] = rec[:, f.offset:f.offset + width].copy().view(_NP[f.datatype])[:, 0]
    keep = np.isfinite(out).all(1)  # drivers mark missing returns with NaN
    return wire.DEFAULT_FIELDS, out[keep]


def record(
    bag_path: str,
    endpoints: list[str],
    topics: list[str],
    *,
    stop: threading.Event,
    max_messages: int = 0,
    duration_s: float = 0.0,
    opts: sockets.SocketOptions | None = None,
    ready: threading.Event | None = None,
) -> dict:
    """Subscribe to topics on endpoints and store every message until stop / limits; counts dict.

    Only exact topic matches are stored (ZeroMQ subscriptions are prefixes). Bad messages are
    logged, counted and skipped.
    """
    if not topics:
        raise InputError("record needs at least one --topic")
    wanted = set(topics)
    sub = sockets.make_sub(endpoints, topics, opts=opts)
    counts = {"recorded": 0, "rejected": 0}
    deadline = time.monotonic() + duration_s if duration_s > 0 else None
    try:
        with BagRecorder(bag_path) as rec:
            if ready is not None:
                ready.set()
            while not stop.is_set():
                if deadline is not None and time.monotonic() > deadline:
                    break
                frames = sockets.recv_frames(sub, 100)
                if frames is None or wire.topic_of(frames) not in wanted:
                    continue
                try:
                    rec.write_frames(frames)
                    counts["recorded"] += 1
                except wire.WireError as exc:
                    counts["rejected"] += 1
                    log.warning("rejected message on %s: %s", wire.topic_of(frames), exc)
                if max_messages and counts["recorded"] >= max_messages:
                    break
    finally:
        sub.close(0)
    return counts
