"""rosbag2 (MCAP storage) recording and reading of the wire format, via the `rosbags` library.

Point clouds are stored as sensor_msgs/msg/PointCloud2 (header.stamp = stamp_ns, frame_id, the
fields, steps and the raw data buffer verbatim), so ROS 2 tools and Foxglove open the bag.
ROS 2 headers have no seq, so the wire seq is kept in the bag's metadata custom_data:
key "sapcu.seq:<topic>", value a run-length list "first+count,first+count,..." (one run when no
message was lost). Reading re-attaches it, and because msgs.wire encodes deterministically a
recorded-then-replayed message is byte-identical on the wire.
Stats messages (JSON) are stored as std_msgs/msg/String.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np

from msgs import sockets, wire
from msgs.lifecycle import RateLimitedLog
from pipeline.errors import InputError
from replay.frame import Frame
from replay.scanfiles import columns_to_scan

log = logging.getLogger("sapcu.record")

PC2_TYPE = "sensor_msgs/msg/PointCloud2"
STRING_TYPE = "std_msgs/msg/String"
SEQ_KEY = "sapcu.seq:"
RECORD_END_TIMEOUT_S = 30.0  # record: after a first end of stream, seconds to wait for the others (`--end-timeout`)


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


JOURNAL = "sapcu_seq.journal"  # "topic<TAB>seq" per recorded cloud while recording; gone after close
_MAGIC = b"\x89MCAP0\r\n"


class BagRecorder:
    """Writes wire messages into a new rosbag2 bag (MCAP). Use as a context manager.

    Crash safety (crash_safe=True, the default): rosbags keeps up to 1 MiB of messages in memory
    and writes the MCAP summary and metadata.yaml only on close, so a killed recorder would leave
    an unreadable bag missing its last messages. Here every message is written as its own
    chunk and flushed to the OS at once (it survives SIGKILL; not a power cut, which would need
    fsync), and its seq goes to a journal file. A bag without metadata.yaml is repaired on its
    first read (recover()), like `ros2 bag reindex`.
    """

    def __init__(self, path: str | Path, crash_safe: bool = True):
        from rosbags.rosbag2 import Writer
        from rosbags.rosbag2.enums import StoragePlugin

        self.ts = _typestore()
        self.T = self.ts.types
        if Path(path).exists():
            raise InputError(f"{path} exists already; rosbag2 bags are never overwritten")
        self.writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.connections: dict[tuple[str, str], object] = {}
        self.kinds: dict[str, str] = {}  # topic -> "cloud" | "stats": one kind of message per topic
        self.seqs: dict[str, list[int]] = {}
        self.count = 0
        self.path = Path(path)
        self.crash_safe = crash_safe
        self.journal = None

    def __enter__(self):
        self.writer.open()
        if self.crash_safe:
            self.journal = (self.path / JOURNAL).open("a", encoding="utf-8")
        return self

    def _flush(self) -> None:
        """Put the message just written on disk as a complete chunk (see the class docstring)."""
        if self.crash_safe:
            storage = self.writer.storage  # rosbags' McapWriter: no public flush
            storage.close_chunk()
            storage.bio.flush()

    def __exit__(self, *exc):
        self.close()

    def _connection(self, topic: str, msgtype: str):
        key = (topic, msgtype)
        if key not in self.connections:
            self.connections[key] = self.writer.add_connection(topic, msgtype, typestore=self.ts)
        return self.connections[key]

    def _kind(self, topic: str, kind: str) -> None:
        """A topic carries one kind of message (its bag connection has one type)."""
        have = self.kinds.setdefault(topic, kind)
        if have != kind:
            want = "3-frame point clouds" if have == "cloud" else "2-frame stats messages"
            raise wire.WireError(f"topic {topic[:80]!r} carries {want}, not a {kind} message", "frames")

    def write_frames(self, frames, log_time_ns: int | None = None) -> None:
        """Store one received message (3-frame cloud or 2-frame stats); WireError if neither."""
        log_time_ns = time.time_ns() if log_time_ns is None else log_time_ns
        if len(frames) == 2:
            topic, body = wire.decode_stats(frames)
            self._kind(topic, "stats")
            msg = self.T[STRING_TYPE](data=bytes(wire._frame_bytes(frames[1])).decode("utf-8"))
            self.writer.write(
                self._connection(topic, STRING_TYPE), log_time_ns, self.ts.serialize_cdr(msg, STRING_TYPE)
            )
            self._flush()
            self.count += 1
            return
        cloud = wire.check(frames)  # the receivers' one check (the record loop vetted the topic)
        self._kind(cloud.topic, "cloud")
        self.writer.write(self._connection(cloud.topic, PC2_TYPE), log_time_ns, self._pc2_cdr(cloud))
        self._flush()
        if self.journal is not None:  # after the chunk: the journal never names a message the bag lacks
            self.journal.write(f"{cloud.topic}\t{cloud.seq}\n")
            self.journal.flush()
        self.seqs.setdefault(cloud.topic, []).append(cloud.seq)
        self.count += 1

    def _pc2_cdr(self, cloud: wire.Cloud) -> bytes:
        T = self.T
        sec, nsec = divmod(cloud.stamp_ns, 1_000_000_000)
        header = T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=cloud.frame_id
        )
        types = wire.datatypes(cloud.fields, cloud.version)  # the layout it came in (version 2: ring UINT16)
        offs, step = wire.offsets(types)
        fields = [
            T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=t, count=1)
            for n, o, t in zip(cloud.fields, offs, types, strict=True)
        ]
        packed = cloud.points.view(np.uint8).reshape(-1) if cloud.version == 1 else wire.pack(cloud.points, types)
        width = cloud.n_points // cloud.height
        msg = T[PC2_TYPE](
            header=header,
            height=cloud.height,
            width=width,
            fields=fields,
            is_bigendian=False,
            point_step=step,
            row_step=step * width,
            data=np.frombuffer(packed, np.uint8) if isinstance(packed, bytes) else packed,
            is_dense=True,
        )
        return self.ts.serialize_cdr(msg, PC2_TYPE)

    def close(self) -> None:
        if self.writer is None:
            return
        for topic, seqs in self.seqs.items():
            self.writer.set_custom_data(SEQ_KEY + topic, _runs(seqs))
        self.writer.close()
        self.writer = None
        if self.journal is not None:
            self.journal.close()
            (self.path / JOURNAL).unlink(missing_ok=True)


def recover(path: str | Path) -> int:
    """Make a bag whose recorder died (no metadata.yaml) readable again, in place; returns the
    number of messages kept: every message up to the last complete one.

    The MCAP file is cut after its last complete record and closed with a footer without summary
    (readers then scan it); metadata.yaml is rebuilt from that scan and the seq journal.
    """
    from rosbags.rosbag2.storage_mcap import McapReader

    p = Path(path)
    mcaps = sorted(p.glob("*.mcap"))
    if len(mcaps) != 1:
        raise InputError(f"bag {p} has no metadata.yaml and {len(mcaps)} .mcap files; cannot recover it")
    f = mcaps[0]
    _cut_after_last_record(f)
    reader = McapReader(f)
    try:
        reader.open()
    except Exception as exc:
        raise InputError(f"cannot recover bag {p}: {exc}") from None
    try:
        conns, meta = list(reader.connections), reader.metadata  # close() clears them
    finally:
        reader.close()
    journal = p / JOURNAL
    info = _bag_info(f.name, conns, meta, _journal_seqs(journal))
    _write_metadata(p, info)
    journal.unlink(missing_ok=True)
    count = info["message_count"]
    log.warning("recovered bag %s (its recorder did not close it): %d message(s)", p, count)
    return count


def _cut_after_last_record(f: Path) -> None:
    """Truncate an MCAP file after its last complete record and close it with a footer that has
    no summary (readers then scan the data section); InputError if it is not MCAP."""
    with f.open("r+b") as bio:
        size = bio.seek(0, 2)
        bio.seek(0)
        if bio.read(8) != _MAGIC:
            raise InputError(f"{f} is not an MCAP file")
        end = 8
        while end + 9 <= size:  # record: opcode (1 byte), length (u64 little-endian), body
            bio.seek(end)
            op, length = bio.read(1)[0], int.from_bytes(bio.read(8), "little")
            if op == 0x02 or end + 9 + length > size:  # a footer (already closed) or a torn record
                break
            end += 9 + length
        bio.truncate(end)
        bio.seek(end)
        # Footer: summary start 0, summary offset start 0, summary crc 0 -> "scan the data section".
        bio.write(b"\x02" + (20).to_bytes(8, "little") + bytes(20) + _MAGIC)


def _journal_seqs(journal: Path) -> dict[str, list[int]]:
    """{topic: seqs in recording order} from the recorder's seq journal (none if it is missing)."""
    seqs: dict[str, list[int]] = {}
    if journal.exists():
        for line in journal.read_text(encoding="utf-8", errors="replace").splitlines():
            topic, _, seq = line.partition("\t")
            if seq.isdigit():  # a torn last line is skipped
                seqs.setdefault(topic, []).append(int(seq))
    return seqs


def _bag_info(name: str, conns, meta, seqs: dict[str, list[int]]) -> dict:
    """metadata.yaml's rosbag2_bagfile_information (version 9) for the one MCAP file `name`, from
    its scanned connections and metadata and the journal's seqs (cut to the messages kept)."""
    from rosbags.rosbag2.metadata import dump_qos_v9

    counts = {c.topic: c.msgcount for c in conns}
    custom = {SEQ_KEY + t: _runs(v[: counts.get(t, 0)]) for t, v in seqs.items() if counts.get(t)}
    count = sum(counts.values())
    start = meta.start_time if count else 0
    duration = max(0, meta.duration - 1) if count else 0
    return {
        "version": 9,
        "storage_identifier": "mcap",
        "relative_file_paths": [name],
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": count,
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": c.topic,
                    "type": c.msgtype,
                    "serialization_format": c.ext.serialization_format,
                    "offered_qos_profiles": dump_qos_v9(c.ext.offered_qos_profiles),
                    "type_description_hash": c.digest,
                },
                "message_count": c.msgcount,
            }
            for c in conns
        ],
        "compression_format": "",
        "compression_mode": "",
        "files": [
            {
                "path": name,
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": duration},
                "message_count": count,
            }
        ],
        "custom_data": custom or None,
        "ros_distro": "rosbags",
    }


def _write_metadata(p: Path, info: dict) -> None:
    """Write p/metadata.yaml by renaming a complete temporary (never a half file)."""
    from ruamel.yaml import YAML

    yaml = YAML(typ="safe")
    yaml.default_flow_style = False
    tmp = p / "metadata.yaml.tmp"
    with tmp.open("w", encoding="utf-8") as out:
        yaml.dump({"rosbag2_bagfile_information": info}, out)
    tmp.replace(p / "metadata.yaml")


def _custom_data(reader) -> dict:
    # rosbags keeps metadata.yaml's custom_data on the storage reader (no public accessor).
    meta = getattr(getattr(reader, "storage", None), "metadata", None)
    return dict(getattr(meta, "custom", None) or {})


def bag_index(path: str | Path, topics: list[str] | None = None) -> tuple[dict[str, int], dict[str, list[int]]]:
    """({topic: PointCloud2 messages} of the topics holding any, {topic: recorded seqs}) of the
    bag's PointCloud2 topics (only those in topics when given), without reading data."""
    with _open(path) as reader:
        custom = _custom_data(reader)
        conns = _pc2_connections(reader, topics)
        counts: dict[str, int] = {}
        for c in conns:
            if c.msgcount:
                counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
        seqs = {c.topic: _unruns(custom.get(SEQ_KEY + c.topic, "")) for c in conns}
        return counts, seqs


def iter_bag(path: str | Path, topics: list[str] | None = None, start: int = 0, stop: int | None = None):
    """Stream PointCloud2 messages [start, stop) (optionally only on topics) as replay Frames,
    in log-time order, one message in memory at a time.

    Our own float32 layout is kept exactly (fields, seq from custom_data); a foreign PointCloud2
    (e.g. a Velodyne driver's x,y,z,intensity,ring,time) becomes float32 x, y, z, intensity 0..1
    and its ring / time (an organised one's rows as rings), `_pc2_points`.
    """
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
            names, pts, height, rings_from = _pc2_points(msg, path)
            seq = seqs[conn.topic][k] if k < len(seqs[conn.topic]) else None
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            yield Frame(pts, stamp, i, names, msg.header.frame_id, seq, conn.topic, log_ns, height, rings_from)


class _open:
    """Reader context turning rosbags' errors into one-line InputErrors."""

    def __init__(self, path):
        self.path = path

    def __enter__(self):
        from rosbags.rosbag2 import Reader

        if not Path(self.path).exists():
            raise InputError(f"bag {self.path} does not exist")
        if Path(self.path).is_dir() and not (Path(self.path) / "metadata.yaml").exists():
            recover(self.path)  # a recorder killed while recording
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


def _pc2_points(msg, path) -> tuple[tuple[str, ...], np.ndarray, int, str]:
    """(fields, (N, C) float32 points, height, rings_from) of a PointCloud2 message: sapcu's own
    packed float32 layout verbatim (a replay re-sends the same bytes); any other (a Velodyne
    driver's x, y, z, intensity, ring, time; an Ouster's organised cloud) through
    `replay.scanfiles.columns_to_scan`, to x, y, z, intensity 0..1[, ring][, time]."""
    n = msg.width * msg.height
    data = np.asarray(msg.data, dtype=np.uint8)
    if msg.is_bigendian:
        raise InputError(f"{path}: big-endian PointCloud2 is not supported")
    if len(data) < n * msg.point_step:
        raise InputError(f"{path}: PointCloud2 data is {len(data)} bytes, expected {n * msg.point_step}")
    packed = all(f.datatype == 7 and f.count == 1 and f.offset == 4 * i for i, f in enumerate(msg.fields))
    if packed and msg.point_step == 4 * len(msg.fields):
        pts = data[: n * msg.point_step].view("<f4").reshape(n, len(msg.fields))
        names = tuple(f.name for f in msg.fields)
        return names, pts, msg.height or 1, "ring field" if "ring" in names else ""
    rec = data[: n * msg.point_step].reshape(n, msg.point_step)
    cols = {}
    for f in msg.fields:
        if f.datatype not in _NP or f.count != 1 or f.offset + np.dtype(_NP[f.datatype]).itemsize > msg.point_step:
            continue  # not a scalar field we can read (rgb blobs, descriptors): not a point attribute of ours
        width = np.dtype(_NP[f.datatype]).itemsize
        cols[f.name] = rec[:, f.offset : f.offset + width].copy().view(_NP[f.datatype])[:, 0]
    scan = columns_to_scan(cols, msg.height or 1, f"{path}: PointCloud2")
    return scan.fields, scan.points, 1, scan.rings_from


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
    stop_at_end: bool = True,
    end_timeout_s: float = RECORD_END_TIMEOUT_S,
) -> dict:
    """Subscribe to topics on endpoints and store every message until stop / limits / the end of
    stream; counts dict (received, recorded, rejected, rejected_by_reason, ended, end_timed_out).

    Only exact topic matches are stored (ZeroMQ subscriptions are prefixes); a message on another
    topic sharing a prefix, or one that breaks docs/wire_format.md, is logged (rate-limited),
    counted by reason and skipped. End-of-stream messages are not stored (a replay of the bag
    announces its own end): with stop_at_end the recorder finishes once every recorded
    point-cloud topic has announced its end, waiting up to end_timeout_s after the first end
    for the others (then end_timed_out is set and one line logged).
    """
    if not topics:
        raise InputError("record needs at least one --topic")
    state = _Recording(set(topics), stop_at_end, end_timeout_s)
    sub, guard = sockets.make_guarded_sub(endpoints, topics, opts=opts)  # reconnects after a message over --maxmsgsize
    deadline = time.monotonic() + duration_s if duration_s > 0 else None
    try:
        with BagRecorder(bag_path) as rec:
            if ready is not None:
                ready.set()
            while not stop.is_set():
                if deadline is not None and time.monotonic() > deadline:
                    break
                if state.end_waited_out(rec):
                    break
                frames = sockets.recv_frames(sub, 100)
                state.count_connections(*guard.check())
                if frames is None:
                    continue
                if state.step(rec, frames):
                    break
                if max_messages and state.counts["recorded"] >= max_messages:
                    break
    finally:
        guard.close()
        sub.close(0)
    state.counts["ended"] = state.counts["ended"] or bool(state.ends)
    return state.counts


class _Recording:
    """record's state between messages: the counts, the ends seen, the end-of-stream deadline."""

    def __init__(self, wanted: set[str], stop_at_end: bool, end_timeout_s: float):
        self.wanted, self.stop_at_end, self.end_timeout_s = wanted, stop_at_end, end_timeout_s
        self.counts = {
            "received": 0,
            "recorded": 0,
            "rejected": 0,
            "rejected_by_reason": {},
            "ended": False,
            "end_timed_out": False,
            "connections_dropped": 0,
            "connections_left": 0,
        }
        self.ends: dict[str, wire.End] = {}
        self.end_deadline: float | None = None
        self.rejects = RateLimitedLog(log)

    def count_connections(self, broke: int, left: int) -> None:
        self.counts["connections_dropped"] += broke
        self.counts["connections_left"] += left

    def end_waited_out(self, rec: BagRecorder) -> bool:
        """True (and one line logged) once end_timeout_s have passed since the first end of stream."""
        if self.end_deadline is None or time.monotonic() <= self.end_deadline:
            return False
        missing = sorted(t for t, k in rec.kinds.items() if k == "cloud" and t not in self.ends)
        silent = sorted(self.wanted - set(rec.kinds) - set(self.ends))
        if missing:
            log.error(
                "no end of stream on %s within %g s of the first one (--end-timeout)",
                ", ".join(missing),
                self.end_timeout_s,
            )
            self.counts["end_timed_out"] = True
        else:
            log.warning(
                "nothing ever arrived on %s; stopping %g s after the end of stream",
                ", ".join(silent),
                self.end_timeout_s,
            )
        return True

    def step(self, rec: BagRecorder, frames) -> bool:
        """Store, or count as rejected, one received message; True once every stream has ended."""
        counts = self.counts
        counts["received"] += 1
        topic = wire.topic_of(frames)
        try:
            if topic not in self.wanted:
                raise wire.WireError(f"unexpected topic {topic[:80]!r}", "topic")
            if wire.is_end(frames):
                return self._end(rec, topic, frames)
            rec.write_frames(frames)
            counts["recorded"] += 1
        except wire.WireError as exc:
            self._reject(topic, exc)
        return False

    def _end(self, rec: BagRecorder, topic: str, frames) -> bool:
        if rec.kinds.get(topic) == "stats":
            raise wire.WireError(f"topic {topic[:80]!r} carries stats, not a stream", "frames")
        self.ends[topic] = wire.decode_end(frames)
        self.counts["received"] -= 1  # not a message of the stream
        if self.stop_at_end:
            self.end_deadline = self.end_deadline or time.monotonic() + self.end_timeout_s
            # every wanted topic ended, or known to carry stats (they have no end)
            if all(t in self.ends or rec.kinds.get(t) == "stats" for t in self.wanted):
                self.counts["ended"] = True
                return True
        return False

    def _reject(self, topic: str, exc: wire.WireError) -> None:
        self.counts["rejected"] += 1
        by = self.counts["rejected_by_reason"]
        by[exc.reason] = by.get(exc.reason, 0) + 1
        self.rejects.log("rejected message on %s (%s): %s", topic[:80], exc.reason, exc)
