"""The one wire format of the streaming system (spec: docs/wire_format.md).

A point cloud is a ZeroMQ multipart message of exactly three frames:

    [topic (utf-8), header (compact JSON, utf-8), data (raw little-endian point buffer)]

The header mirrors sensor_msgs/PointCloud2 (fields, point_step, row_step, ...), plus seq and an
integer nanosecond stamp. Encoding is deterministic (fixed key order, compact separators), so
decode -> encode reproduces the bytes exactly; the bag round trip relies on that.

A stats message is two frames: [topic, JSON object with "schema": "sapcu.stats"].
An end-of-stream message is two frames on the stream's own topic: [topic, JSON object with
"schema": "sapcu.end"]; it follows the stream's last cloud (docs/wire_format.md, "End of stream").
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from msgs.errors import InputError

SCHEMA = "sapcu.pointcloud2"
STATS_SCHEMA = "sapcu.stats"
END_SCHEMA = "sapcu.end"
VERSION = 1  # stats and end-of-stream messages; point clouds: 1, or 2 with OPTIONAL_FIELDS
CLOUD_VERSIONS = (1, 2)

# PointCloud2 datatype codes (sensor_msgs/msg/PointField). Version 1 carries FLOAT32 only; the
# others are listed so an error can name what it got.
DATATYPES = {1: "INT8", 2: "UINT8", 3: "INT16", 4: "UINT16", 5: "INT32", 6: "UINT32", 7: "FLOAT32", 8: "FLOAT64"}
FLOAT32 = 7
UINT16 = 4
SIZES = {UINT16: 2, FLOAT32: 4}  # bytes of the datatypes carried
# Version 2: the fields a spinning LiDAR's driver adds (ROS 2 Velodyne / Ouster PointCloud2),
# with the datatype they must have; every other field is FLOAT32. Fields are packed in order,
# each at the previous one's offset + size (the Velodyne driver's x, y, z, intensity, ring, time
# at 0, 4, 8, 12, 16, 18, point_step 22). docs/wire_format.md, "Version 2".
OPTIONAL_FIELDS = {"ring": UINT16, "time": FLOAT32}
DEFAULT_FIELDS = ("x", "y", "z", "intensity")

# Default topics (ROS-style names); a subscriber must compare the topic frame exactly, because
# ZeroMQ subscriptions match by prefix ("/sapcu/points" also matches "/sapcu/points_upsampled").
TOPIC_POINTS = "/sapcu/points"
TOPIC_UPSAMPLED = "/sapcu/points_upsampled"
TOPIC_STATS = "/sapcu/stats"

# Default endpoints, loopback only: the one place every process takes its defaults from.
EP_POINTS = "tcp://127.0.0.1:5555"  # replay publishes TOPIC_POINTS; node / distributor / viewer subscribe
EP_UPSAMPLED = "tcp://127.0.0.1:5556"  # node (or merger) publishes TOPIC_UPSAMPLED and TOPIC_STATS
EP_CREDIT = "tcp://127.0.0.1:5559"  # replay binds it in pull mode; the node sends credits
EP_WORK = "tcp://127.0.0.1:5560"  # scale-out: distributor -> workers
EP_RESULTS = "tcp://127.0.0.1:5561"  # scale-out: workers -> merger

# --- the rules of docs/wire_format.md "Validation", as tables -------------------------------------
# decode() and check() read them; tests/support/malformed.py derives its fuzz cases from them. A later
# version adds to them (e.g. a datatype of its own, optional scan fields).

UINT = "uint"  # a JSON integer >= 0: not a float (1.0), not a boolean (true == 1 in Python)
# Header keys, in wire order -> the JSON type each must have (rule 3; schema and version: rule 2).
HEADER_TYPES = {
    "schema": str,
    "version": UINT,
    "seq": UINT,
    "stamp_ns": UINT,
    "frame_id": str,
    "height": UINT,
    "width": UINT,
    "fields": list,
    "point_step": UINT,
    "row_step": UINT,
    "is_bigendian": bool,
    "is_dense": bool,
}
HEADER_KEYS = tuple(HEADER_TYPES)
# Keys of each element of "fields" -> JSON type (rule 4).
FIELD_TYPES = {"name": str, "offset": UINT, "datatype": UINT, "count": UINT}
# Datatypes and their sizes: SIZES; the datatype of each field: field_datatype (by version and
# OPTIONAL_FIELDS); count is always 1, fields packed in order.
# What a scan receiver (node, distributor) takes: these fields first, in this order, then any of
# its version's SCAN_OPTIONAL_FIELDS, each at most once and in that order.
SCAN_FIELDS = ("x", "y", "z")
SCAN_OPTIONAL_FIELDS = {1: ("intensity",), 2: ("intensity", *OPTIONAL_FIELDS)}
MAX_HEADER_BYTES = 65536


# Rejection reasons: the keys of the node's per-reason counters (stats "rejected_by_reason").
REASONS = (
    "frames",
    "topic",
    "header",
    "schema",
    "version",
    "layout",
    "size",
    "non_finite",
    "empty",
    "too_many_points",
    "fields",
    "upsampler",
)
# Drop reasons: the keys of the node's per-reason drop counters (stats "dropped_by_reason"):
# stale = a waiting scan replaced by a newer one (--drop-policy newest), queue_full = a scan that
# found the input queue full (--drop-policy fifo), stopped = waiting when the node stopped.
DROP_REASONS = ("stale", "queue_full", "stopped")


class WireError(InputError):
    """A message that does not follow docs/wire_format.md; the text is a one-line reason and
    `reason` one of REASONS (what a receiver counts it under). `seq`: the message's seq number
    where its header passed every header rule (the stream's frame, broken in its points or layout),
    so that a receiver counting seq gaps does not count it again as lost; else None."""

    def __init__(self, message: str, reason: str = "header", seq: int | None = None):
        super().__init__(message)
        self.reason = reason
        self.seq = seq


@dataclass(frozen=True)
class Cloud:
    """A decoded point-cloud message.

    points: (N, C) float32, a read-only view on the received buffer (no copy; version 2 with a
    UINT16 field: a float32 copy, the ring ids exact); x, y, z in metres. version: the header's.
    """

    topic: str
    seq: int
    stamp_ns: int
    frame_id: str
    fields: tuple[str, ...]
    points: np.ndarray
    height: int = 1
    version: int = 1

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])


def encode(
    topic: str,
    points: np.ndarray,
    *,
    seq: int,
    stamp_ns: int,
    frame_id: str = "velodyne",
    fields: tuple[str, ...] | list[str] = DEFAULT_FIELDS,
    height: int = 1,
    version: int | None = None,
) -> list[bytes | memoryview]:
    """Encode an (N, C) float32 array (C == len(fields)) as the 3-frame message: version 2 when
    a field of OPTIONAL_FIELDS has a datatype other than FLOAT32 (`ring`: UINT16, whole numbers
    0..65535), else version 1 (`version` forces one; 1 writes every field as FLOAT32).

    Version 1's data frame is a memoryview on the (contiguous, little-endian) array: no copy
    when the input already is float32 C-contiguous.
    """
    pts = np.ascontiguousarray(points, dtype="<f4")
    fields = tuple(fields)
    if pts.ndim != 2 or pts.shape[1] != len(fields):
        raise WireError(f"points must be (N, {len(fields)}) for fields {fields}, got shape {pts.shape}")
    if len(set(fields)) != len(fields) or not all(isinstance(f, str) and f for f in fields):
        raise WireError(f"field names must be distinct non-empty strings, got {fields}")
    n, c = pts.shape
    if height < 1 or n % height:
        raise WireError(f"{n} points do not fill {height} rows")
    if not np.isfinite(pts).all():  # receivers reject them; fail at the source instead
        raise WireError("points hold NaN or infinite values")
    types = datatypes(fields, version)
    version = 2 if any(t != FLOAT32 for t in types) else 1
    header = _header(seq, stamp_ns, frame_id, fields, types, n // height, height, True, version)
    return [topic.encode("utf-8"), header, pack(pts, types) if version == 2 else memoryview(pts).cast("B")]


def datatypes(fields, version: int | None = None) -> tuple[int, ...]:
    """The datatype of each field in a cloud of this version (None: 2 where OPTIONAL_FIELDS asks)."""
    if version == 1:
        return (FLOAT32,) * len(fields)
    return tuple(OPTIONAL_FIELDS.get(f, FLOAT32) for f in fields)


def offsets(types) -> tuple[list[int], int]:
    """(each field's byte offset, point_step) of fields of these datatypes, packed in order."""
    sizes = [SIZES[t] for t in types]
    return [int(o) for o in np.cumsum([0, *sizes[:-1]])], int(sum(sizes))


def _record_dtype(types) -> np.dtype:
    offs, step = offsets(types)
    codes = {FLOAT32: "<f4", UINT16: "<u2"}
    return np.dtype({"names": [f"f{i}" for i in range(len(types))], "formats": [codes[t] for t in types],
                     "offsets": offs, "itemsize": step})  # fmt: skip


def pack(points: np.ndarray, types) -> bytes:
    """The data frame of (N, C) float32 points whose fields have these datatypes (packed records)."""
    rec = np.zeros(len(points), _record_dtype(types))
    for i, t in enumerate(types):
        col = points[:, i]
        if t == UINT16 and (col.min(initial=0) < 0 or col.max(initial=0) > 65535 or not np.all(col == np.round(col))):
            raise WireError(f"field {i} is UINT16: its values must be whole numbers 0..65535")
        rec[f"f{i}"] = col
    return rec.tobytes()


def _header(seq, stamp_ns, frame_id, fields, types, width, height, dense, version=1) -> bytes:
    offs, step = offsets(types)
    head = {
        "schema": SCHEMA,
        "version": version,
        "seq": int(seq),
        "stamp_ns": int(stamp_ns),
        "frame_id": str(frame_id),
        "height": int(height),
        "width": int(width),
        "fields": [
            {"name": f, "offset": o, "datatype": t, "count": 1} for f, o, t in zip(fields, offs, types, strict=True)
        ],
        "point_step": step,
        "row_step": step * int(width),
        "is_bigendian": False,
        "is_dense": dense,
    }
    return json.dumps(head, separators=(",", ":"), ensure_ascii=False).encode("utf-8")


def _reject_constant(name):
    """json.loads hook: NaN, Infinity and -Infinity are not JSON (RFC 8259); refuse them."""
    raise ValueError(f"{name} is not a JSON value")


def _unique(pairs) -> dict:
    """json.loads hook: an object naming a key twice is ambiguous (RFC 8259: names SHOULD be
    unique; parsers keep the first or the last); refuse it."""
    out = dict(pairs)
    if len(out) != len(pairs):
        raise ValueError("duplicate key")
    return out


def _json(buf, what: str, reason: str = "header"):
    """Strict UTF-8 JSON of a frame: WireError(reason) for anything else."""
    try:
        return json.loads(bytes(buf).decode("utf-8"), parse_constant=_reject_constant, object_pairs_hook=_unique)
    except (
        UnicodeDecodeError,
        ValueError,
        RecursionError,
    ) as exc:  # RecursionError: "[[[[..."; JSONDecodeError is a ValueError
        raise WireError(f"{what} is not utf-8 JSON ({exc.__class__.__name__})", reason) from None


def _frame_bytes(frame) -> memoryview:
    """A memoryview on a zmq.Frame (copy=False receive), bytes or memoryview, without copying."""
    buf = getattr(frame, "buffer", frame)
    return memoryview(buf).cast("B") if not isinstance(buf, memoryview) or buf.format != "B" else buf


def check(frames, topics=None, *, scan: bool = False, max_points: int = 0) -> Cloud:
    """The one check of a received point-cloud message (docs/wire_format.md "Validation"), the
    same for node, distributor, worker and recorder: the topic is exactly one of `topics` (a str
    or a collection; None: any), then every rule of the page (decode); scan=True adds a scan
    receiver's rules: not empty, at most max_points points (0 = no limit), fields SCAN_FIELDS then
    SCAN_OPTIONAL_FIELDS. Raises WireError(one-line reason, REASONS entry)."""
    if topics is not None:
        got = topic_of(frames)
        if got != topics if isinstance(topics, str) else got not in topics:  # e.g. a longer one sharing the prefix
            raise WireError(f"unexpected topic {got[:80]!r}", "topic")
    cloud = decode(frames)
    if scan:
        if cloud.n_points == 0:
            raise WireError("empty cloud", "empty", cloud.seq)
        if max_points and cloud.n_points > max_points:
            raise WireError(
                f"{cloud.n_points} points, more than --max-points {max_points}", "too_many_points", cloud.seq
            )
        if not is_scan_layout(cloud.fields, cloud.version):
            want = ", ".join(SCAN_FIELDS) + "".join(f"[, {f}]" for f in SCAN_OPTIONAL_FIELDS[cloud.version])
            raise WireError(f"fields {list(cloud.fields)} are not {want}", "fields", cloud.seq)
    return cloud


def is_scan_layout(names, version: int = 1) -> bool:
    """True for SCAN_FIELDS followed by the version's optional fields, each at most once, in their order."""
    names, optional = tuple(names), SCAN_OPTIONAL_FIELDS[version]
    rest = names[len(SCAN_FIELDS) :]
    if names[: len(SCAN_FIELDS)] != SCAN_FIELDS or not set(rest) <= set(optional):
        return False
    order = [optional.index(n) for n in rest]
    return order == sorted(set(order))


def decode(frames, *, require_finite: bool = True) -> Cloud:
    """Validate and decode a received 3-frame message into a Cloud (zero-copy view): rules 1-6 of
    the page, in their order (a message breaking one rule is rejected under that rule's reason).

    frames: list of zmq.Frame (from recv_multipart(copy=False)), bytes or memoryviews.
    Raises WireError with a one-line reason for anything that does not follow the spec.
    """
    if len(frames) != 3:
        raise WireError(f"expected 3 frames (topic, header, data), got {len(frames)}", "frames")
    topic_b, head_b, data = (_frame_bytes(f) for f in frames)
    try:
        topic = bytes(topic_b).decode("utf-8")
    except UnicodeDecodeError:
        raise WireError("topic frame is not utf-8", "topic") from None
    if len(head_b) > MAX_HEADER_BYTES:
        raise WireError(f"header frame is {len(head_b)} bytes, limit {MAX_HEADER_BYTES}")
    head = _json(head_b, "header frame")
    if not isinstance(head, dict):
        raise WireError("header is not a JSON object")
    if head.get("schema") != SCHEMA:
        raise WireError(f"header schema is {head.get('schema')!r}, expected {SCHEMA!r}", "schema")
    if not _is_uint(head.get("version")) or head["version"] not in CLOUD_VERSIONS:
        versions = ", ".join(map(str, CLOUD_VERSIONS))
        raise WireError(f"unsupported schema version {head.get('version')!r} (this build reads {versions})", "version")
    missing = [k for k in HEADER_KEYS if k not in head]
    if missing:
        raise WireError(f"header lacks {', '.join(missing)}")
    for key, kind in HEADER_TYPES.items():
        if not _has_type(head[key], kind):
            raise WireError(f"header {key} must be {_TYPE_NAMES[kind]}, got {head[key]!r:.80}")
    if head["height"] < 1:
        raise WireError(f"header height must be >= 1, got {head['height']}")
    try:
        return _points(topic, head, data, require_finite)
    except WireError as exc:  # a numbered frame of the stream: receivers count it as rejected, not lost
        exc.seq = head["seq"]
        raise


def _points(topic: str, head: dict, data, require_finite: bool) -> Cloud:
    """Rules 4-6 on a header that passed rules 1-3."""
    if head["is_bigendian"]:
        raise WireError("big-endian point data is not supported", "layout")
    names, types = _check_fields(head["fields"], head["point_step"], head["version"])
    width, height, step = head["width"], head["height"], head["point_step"]
    if head["row_step"] != width * step:
        raise WireError(f"row_step {head['row_step']} != width {width} * point_step {step}", "layout")
    expected = width * height * step
    if len(data) != expected:
        raise WireError(f"data frame is {len(data)} bytes, header says {width}x{height}x{step} = {expected}", "size")
    if all(t == FLOAT32 for t in types):
        points = np.frombuffer(data, dtype="<f4").reshape(width * height, len(names))
    else:  # version 2 with a UINT16 field: float32 columns (ring ids up to 65535 are exact)
        rec = np.frombuffer(data, dtype=_record_dtype(types))
        points = np.column_stack([rec[f"f{i}"] for i in range(len(types))]).astype(np.float32).reshape(-1, len(names))
    points.flags.writeable = False  # the receive buffer may be shared: never mutate it in place
    if require_finite and not np.isfinite(points).all():
        raise WireError("point data holds NaN or infinite values", "non_finite")
    return Cloud(topic, head["seq"], head["stamp_ns"], head["frame_id"], names, points, height, head["version"])


_TYPE_NAMES = {UINT: "a non-negative integer", str: "a string", bool: "a boolean", list: "a list"}


def _has_type(v, kind) -> bool:
    return _is_uint(v) if kind == UINT else isinstance(v, kind)


def _is_uint(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _check_fields(fields, point_step, version: int = 1) -> tuple[tuple[str, ...], tuple[int, ...]]:
    """(names, datatypes) of exactly the layout encode() writes: objects with FIELD_TYPES, count 1,
    each field of the datatype its version gives it (field_datatype), packed in order (each at
    the previous one's offset + size), distinct non-empty names, point_step their total size."""
    if not fields:
        raise WireError("header fields must be a non-empty list", "layout")
    names, types, offset = [], [], 0
    for i, f in enumerate(fields):
        if not isinstance(f, dict) or any(k not in f for k in FIELD_TYPES):
            raise WireError(f"field {i} must be an object with {', '.join(FIELD_TYPES)}", "layout")
        bad = [k for k, kind in FIELD_TYPES.items() if not _has_type(f[k], kind)]
        if bad:
            raise WireError(
                f"field {i} {bad[0]} must be {_TYPE_NAMES[FIELD_TYPES[bad[0]]]}, got {f[bad[0]]!r:.80}", "layout"
            )
        if not f["name"]:
            raise WireError(f"field {i} name must be a non-empty string", "layout")
        want = field_datatype(f["name"], version)
        if f["datatype"] != want:
            got = DATATYPES.get(f["datatype"], repr(f["datatype"]))
            raise WireError(
                f"field {f['name']!r:.40} has datatype {got}; version {version} needs {DATATYPES[want]} ({want})",
                "layout",
            )
        if f["count"] != 1:
            raise WireError(f"field {f['name']!r:.40} has count {f['count']}; only 1 is supported", "layout")
        if f["offset"] != offset:
            raise WireError(
                f"field {f['name']!r:.40} at offset {f['offset']}; fields must be packed in order (expected {offset})",
                "layout",
            )
        names.append(f["name"])
        types.append(want)
        offset += SIZES[want]
    if len(set(names)) != len(names):
        raise WireError(f"duplicate field names {names}"[:200], "layout")
    if point_step != offset:
        raise WireError(f"point_step {point_step} != {offset}, the {len(names)} fields' bytes", "layout")
    return tuple(names), tuple(types)


def field_datatype(name: str, version: int) -> int:
    """The datatype a field must have: FLOAT32 in version 1; in version 2 that of
    OPTIONAL_FIELDS for its fields (ring: UINT16), FLOAT32 for the rest."""
    return OPTIONAL_FIELDS.get(name, FLOAT32) if version >= 2 else FLOAT32


def scan_columns(points: np.ndarray, fields) -> np.ndarray:
    """(N, 4) float32 x, y, z, intensity of points (N, C) named by fields (intensity 0 where
    absent): what the scan path reads of a cloud of any fields. ValueError without x, y, z."""
    fields = list(fields)
    if fields == list(DEFAULT_FIELDS):
        return points
    cols = [points[:, fields.index(k)] for k in ("x", "y", "z")]
    inten = points[:, fields.index("intensity")] if "intensity" in fields else np.zeros(len(points), np.float32)
    return np.column_stack([*cols, inten]).astype(np.float32)


def ring_column(points: np.ndarray, fields) -> np.ndarray | None:
    """(N,) int64 of the `ring` column of points (N, C) named by fields; None without one."""
    fields = list(fields)
    return points[:, fields.index("ring")].astype(np.int64) if "ring" in fields else None


# --- stats -------------------------------------------------------------------------------------


def encode_stats(topic: str, stats: dict) -> list[bytes]:
    """A 2-frame stats message; non-finite floats become null so the JSON stays standard."""
    body = {"schema": STATS_SCHEMA, "version": VERSION, **_finite(stats)}
    return [topic.encode("utf-8"), json.dumps(body, separators=(",", ":"), allow_nan=False).encode("utf-8")]


def decode_stats(frames) -> tuple[str, dict]:
    """(topic, stats dict) from a 2-frame stats message; WireError when it is not one."""
    return _json_message(frames, STATS_SCHEMA, "stats")


# --- end of stream -----------------------------------------------------------------------------


@dataclass(frozen=True)
class End:
    """A decoded end-of-stream message: the stream on `topic` has ended.

    last_seq: seq of the stream's last cloud (None: the stream had none); frames: clouds the
    sender published on the topic; counts: the sender's own counters (the node's frames_in,
    frames_out, dropped, rejected, ...), {} when it has none to report.
    """

    topic: str
    last_seq: int | None
    frames: int
    counts: dict


def encode_end(topic: str, last_seq: int | None, frames: int, counts: dict | None = None) -> list[bytes]:
    """The 2-frame end-of-stream message for the stream on topic."""
    body = {
        "schema": END_SCHEMA,
        "version": VERSION,
        "last_seq": last_seq,
        "frames": int(frames),
        "counts": _finite(counts or {}),
    }
    return [topic.encode("utf-8"), json.dumps(body, separators=(",", ":"), allow_nan=False).encode("utf-8")]


def is_end(frames) -> bool:
    """True for a message that claims to be an end of stream (2 frames, schema sapcu.end):
    decode_end then says whether it is a valid one."""
    if len(frames) != 2:
        return False
    try:
        body = json.loads(bytes(_frame_bytes(frames[1])).decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError, RecursionError):
        return False
    return isinstance(body, dict) and body.get("schema") == END_SCHEMA


def decode_end(frames) -> End:
    """Validate an end-of-stream message; WireError(reason) when it breaks docs/wire_format.md."""
    topic, body = _json_message(frames, END_SCHEMA, "end-of-stream", short="end")
    last, n, counts = body.get("last_seq", ...), body.get("frames"), body.get("counts", ...)
    if not (last is None or _is_uint(last)) or not _is_uint(n) or not isinstance(counts, dict):
        raise WireError(
            "end-of-stream message needs last_seq (integer >= 0 or null), frames (integer >= 0) and counts (object)"
        )
    return End(topic, last, n, counts)


def _json_message(frames, schema: str, what: str, short: str | None = None) -> tuple[str, dict]:
    """(topic, body) of a 2-frame JSON message (topic, JSON object) of this schema and version;
    WireError(reason "frames" / "schema" / "version", or the JSON's) when it is not one."""
    if len(frames) != 2:
        raise WireError(f"expected 2 frames (topic, {short or what} JSON), got {len(frames)}", "frames")
    topic = _topic(frames[0])
    body = _json(_frame_bytes(frames[1]), f"{what} message")
    if not isinstance(body, dict) or body.get("schema") != schema:
        raise WireError(f"not a {schema} message", "schema")
    if not _is_uint(body.get("version")) or body["version"] != VERSION:
        raise WireError(f"unsupported {what} version {body.get('version')!r} (this build reads {VERSION})", "version")
    return topic, body


def _topic(frame) -> str:
    try:
        return bytes(_frame_bytes(frame)).decode("utf-8")
    except UnicodeDecodeError:
        raise WireError("topic frame is not utf-8", "topic") from None


def _finite(obj):
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def topic_of(frames) -> str:
    """The topic of any received message (first frame), '' when it is not utf-8."""
    try:
        return bytes(_frame_bytes(frames[0])).decode("utf-8")
    except (UnicodeDecodeError, IndexError):
        return ""
