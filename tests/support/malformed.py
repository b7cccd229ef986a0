"""Malformed messages derived from the rules of docs/wire_format.md (the tables of msgs.wire:
HEADER_TYPES, FIELD_TYPES, field_datatype, SCAN_FIELDS, ...), as hypothesis strategies, for the
fuzz benchmark (scripts/bench_fuzz.py) and its CI runs (tests/test_fuzz.py).

Each case breaks exactly one rule of a valid template message, so the reason a receiver must count
it under is known: each header key missing, or of each JSON type it must not have; each field's
name, datatype, count and offset, and their permutations; each size mismatch; each topic near-miss
(ZeroMQ delivers any topic that starts with the subscribed one); the JSON rules (UTF-8, an object,
the size limit, NaN, duplicate keys); malformed ends of stream; plus hand-picked cases and random
bytes. `CATEGORIES` maps a category to (reason or None, strategy of (reason, frames)); `messages()`
draws (category, reason, frames) over the categories; `generate(n, seed)` lists n of them.
Hypothesis never draws a case twice, so a category with few distinct cases gets each of them once
(10,000 at seed 25: empty 2, hand 8, too_many_points 50, end 54, header 131, the rest 660-2,280).

NODE_ONLY reasons (and categories) are valid on the wire (a recorder stores them) but not for a scan receiver:
an empty cloud, more than MAX_POINTS points, fields other than x, y, z[, intensity].
Needs hypothesis (a test dependency, not the product's).
"""

from __future__ import annotations

import json
import math

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st

from msgs import wire

TOPIC = wire.TOPIC_POINTS.encode()
MAX_POINTS = 400  # the --max-points the receivers run with
N_POINTS = 64  # points of the template cloud

NODE_ONLY = ("empty", "too_many_points", "fields")


def template(n: int = N_POINTS, fields=wire.DEFAULT_FIELDS, seed: int = 0) -> tuple[dict, bytes]:
    """A valid message's header (as a dict) and data frame: the cloud every case breaks."""
    pts = np.random.default_rng(seed).normal(size=(n, len(fields))).astype(np.float32)
    _, h, d = wire.encode(wire.TOPIC_POINTS, pts, seq=1, stamp_ns=2, fields=fields, version=1)  # FLOAT32 all
    return json.loads(bytes(h)), bytes(d)


V2_FIELDS = ("x", "y", "z", "intensity", *wire.OPTIONAL_FIELDS)  # the Velodyne driver's layout


def template_v2(n: int = N_POINTS, seed: int = 0) -> tuple[dict, bytes]:
    """A valid version-2 message (x, y, z, intensity, ring UINT16, time), header dict and data."""
    pts = np.random.default_rng(seed).normal(size=(n, len(V2_FIELDS))).astype(np.float32)
    pts[:, V2_FIELDS.index("ring")] = np.arange(n) % 16
    _, h, d = wire.encode(wire.TOPIC_POINTS, pts, seq=1, stamp_ns=2, fields=V2_FIELDS)
    head = json.loads(bytes(h))
    assert head["version"] == 2
    return head, bytes(d)


def message(head, data: bytes, topic: bytes = TOPIC) -> list[bytes]:
    body = head if isinstance(head, bytes) else json.dumps(head, separators=(",", ":")).encode()
    return [topic, body, data]


# One value of each JSON kind: a key of the wrong type gets each one its type is not.
JSON_KINDS = {
    "null": None,
    "true": True,
    "false": False,
    "zero": 0,
    "one": 1,
    "negative": -1,
    "huge negative": -(2**70),
    "float": 2.5,
    "integral float": 1.0,
    "string": "1",
    "empty string": "",
    "list": [1],
    "empty list": [],
    "object": {"a": 1},
}


def _is(value, kind) -> bool:
    """value has the rule's type (msgs.wire's UINT, str, bool, list), by the page's JSON types."""
    if kind == wire.UINT:
        return isinstance(value, int) and not isinstance(value, bool) and value >= 0
    return isinstance(value, kind)


def wrong_values(kind) -> list:
    """The JSON values that break a type rule (for UINT: also floats, booleans, negatives)."""
    return [v for v in JSON_KINDS.values() if not _is(v, kind)]


# --- point-cloud cases, one strategy per rule ----------------------------------------------------


@st.composite
def _frames(draw):
    """Rule 1: exactly 3 frames (a 2-frame message on the topic is neither a cloud nor an end)."""
    head, data = template()
    good = message(head, data)
    k = draw(st.sampled_from([1, 2, 4, 5, 6]))
    if k == 1:
        return "frames", [TOPIC]
    if k == 2:
        return "frames", [TOPIC, draw(st.sampled_from([good[1], good[2], b""]) | st.binary(max_size=40))]
    return "frames", good + draw(st.lists(st.binary(max_size=16), min_size=k - 3, max_size=k - 3))


# Near-misses of the topic that ZeroMQ still delivers to a subscriber of /sapcu/points.
TOPIC_SUFFIXES = [b"_upsampled", b"2", b"/", b"/extra", b" ", b"\x00", b"\n", b"s", b"\xff\xfe", b"\xc3"]


@st.composite
def _topic(draw):
    """Rule 1: the topic is exactly the receiver's: a longer one sharing the prefix, or not UTF-8."""
    head, data = template()
    tail = draw(st.sampled_from(TOPIC_SUFFIXES) | st.binary(min_size=1, max_size=12))
    return "topic", message(head, data, TOPIC + tail)


@st.composite
def _json_rules(draw):
    """Rule 2: UTF-8 JSON (no NaN / Infinity, no key twice), an object, at most 65536 bytes."""
    head, data = template()
    what = draw(st.sampled_from(["utf8", "syntax", "not object", "too long", "constant", "duplicate"]))
    text = json.dumps(head, separators=(",", ":"))
    if what == "utf8":  # 0xff is never UTF-8
        return "header", message(draw(st.binary(max_size=200)) + b"\xff" + text.encode(), data)
    if what == "syntax":
        cut = draw(st.integers(0, len(text) - 1))  # a valid header cut short is never valid JSON
        # never valid: the outer object is left open, closed by "]", or by a trailing comma
        return "header", message(text[:cut].encode() + draw(st.sampled_from([b"", b",}", b"]"])), data)
    if what == "not object":
        value = draw(st.sampled_from([v for v in JSON_KINDS.values() if not isinstance(v, dict)] + [[head]]))
        return "header", message(json.dumps(value).encode(), data)
    if what == "too long":  # valid JSON padded with an unknown key past the limit
        pad = "x" * (wire.MAX_HEADER_BYTES + draw(st.integers(0, 100)))
        return "header", message(json.dumps({**head, "pad": pad}).encode(), data)
    if what == "constant":
        const = draw(st.sampled_from(["NaN", "Infinity", "-Infinity"]))
        return "header", message((text[:-1] + ',"extra":' + const + "}").encode(), data)
    key = draw(st.sampled_from(wire.HEADER_KEYS))  # the same key again, same or other value
    again = json.dumps(draw(st.sampled_from([head[key], *JSON_KINDS.values()])))
    return "header", message((text[:-1] + f',"{key}":{again}' + "}").encode(), data)


@st.composite
def _schema(draw):
    """Rule 2: schema == "sapcu.pointcloud2" (missing, another string, another type)."""
    head, data = template()
    if draw(st.booleans()):
        del head["schema"]
    else:
        near = [wire.SCHEMA.upper(), wire.SCHEMA[:-1], wire.SCHEMA + " ", wire.STATS_SCHEMA, wire.END_SCHEMA]
        head["schema"] = draw(
            st.sampled_from(near + list(JSON_KINDS.values())) | st.text(max_size=20).filter(lambda t: t != wire.SCHEMA)
        )
    return "schema", message(head, data)


@st.composite
def _version(draw):
    """Rule 2: version == 1 (missing, another integer, another type: true and 1.0 are not 1)."""
    head, data = template()
    if draw(st.booleans()):
        del head["version"]
    else:
        head["version"] = draw(
            st.sampled_from(wrong_values(wire.UINT)) | st.integers(max(wire.CLOUD_VERSIONS) + 1, 2**70) | st.just(0)
        )
    return "version", message(head, data)


_RULE3_KEYS = [k for k in wire.HEADER_KEYS if k not in ("schema", "version")]  # those have their own reasons


@st.composite
def _header_key(draw):
    """Rule 3: each header key missing, or with each JSON type it must not have; height >= 1."""
    head, data = template()
    key = draw(st.sampled_from(_RULE3_KEYS))
    what = draw(st.sampled_from(["missing", "type", "height 0"] if key == "height" else ["missing", "type"]))
    if what == "missing":
        del head[key]
    elif what == "type":
        head[key] = draw(st.sampled_from(wrong_values(wire.HEADER_TYPES[key])))
    else:
        head["height"] = 0
    return "header", message(head, data)


@st.composite
def _layout(draw):
    """Rule 4: little-endian; fields of the version's datatypes, count 1, packed at their offsets,
    distinct non-empty names (each field's each key missing or of a wrong type or value, offsets
    permuted); point_step and row_step; of a version-1 or a version-2 template (there also: the
    header saying version 1, which has no UINT16 ring, and fields packed at 4*i as in version 1)."""
    head, data = template() if draw(st.booleans()) else template_v2()
    f = head["fields"]
    i = draw(st.integers(0, len(f) - 1))
    v2 = ["as version 1", "packed as version 1"] if head["version"] == 2 else []
    what = draw(
        st.sampled_from(
            ["bigendian", "key missing", "key type", "datatype", "count", "offset", "offsets permuted", "name"]
            + ["not objects", "empty", "point_step", "row_step", *v2]
        )
    )
    if what == "as version 1":
        head["version"] = 1
    elif what == "packed as version 1":
        for j, x in enumerate(f):
            x["offset"] = 4 * j
        head["point_step"] = 4 * len(f)
        head["row_step"] = head["point_step"] * head["width"]
    elif what == "bigendian":
        head["is_bigendian"] = True
    elif what == "key missing":
        del f[i][draw(st.sampled_from(list(wire.FIELD_TYPES)))]
    elif what == "key type":
        key = draw(st.sampled_from(list(wire.FIELD_TYPES)))
        f[i][key] = draw(st.sampled_from(wrong_values(wire.FIELD_TYPES[key])))
    elif what == "datatype":  # every PointField code this version does not carry, and unknown ones
        f[i]["datatype"] = draw(
            st.sampled_from(
                [d for d in [*wire.DATATYPES, 0, 9, 255] if d != wire.field_datatype(f[i]["name"], head["version"])]
            )
        )
    elif what == "count":
        f[i]["count"] = draw(st.integers(0, 2**40).filter(lambda c: c != 1))
    elif what == "offset":
        f[i]["offset"] = draw(st.integers(0, 2**40).filter(lambda o: o != f[i]["offset"]))
    elif what == "offsets permuted":
        offsets = draw(st.permutations([x["offset"] for x in f]).filter(lambda p: p != [x["offset"] for x in f]))
        for x, o in zip(f, offsets, strict=True):
            x["offset"] = o
    elif what == "name":
        f[i]["name"] = draw(st.sampled_from(["", f[(i + 1) % len(f)]["name"]]))  # empty, or a duplicate
    elif what == "not objects":
        f[i] = draw(st.sampled_from([v for v in JSON_KINDS.values() if not isinstance(v, dict)]))
    elif what == "empty":
        head["fields"] = []
    elif what == "point_step":
        head["point_step"] = draw(st.integers(0, 2**20).filter(lambda s: s != head["point_step"]))
        head["row_step"] = head["point_step"] * head["width"]  # consistent: only point_step is wrong
    else:
        head["row_step"] = draw(st.integers(0, 2**40).filter(lambda s: s != head["row_step"]))
    return "layout", message(head, data)


@st.composite
def _size(draw):
    """Rule 5: len(data) == width * height * point_step (short, long, or a header naming more)."""
    head, data = template()
    what = draw(st.sampled_from(["cut", "extra", "width", "height"]))
    if what == "cut":
        data = data[: draw(st.integers(0, len(data) - 1))]
    elif what == "extra":
        data += draw(st.binary(min_size=1, max_size=300))
    elif what == "width":
        head["width"] = draw(st.integers(0, 2**20).filter(lambda w: w != N_POINTS))
        head["row_step"] = head["width"] * head["point_step"]
    else:
        head["height"] = draw(st.integers(2, 64))  # rows of the same width: more bytes than sent
    return "size", message(head, data)


@st.composite
def _non_finite(draw):
    """Rule 6: every value finite."""
    head, data = template()
    pts = np.frombuffer(data, "<f4").copy()
    idx = draw(st.lists(st.integers(0, len(pts) - 1), min_size=1, max_size=5))
    pts[idx] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    return "non_finite", message(head, pts.tobytes())


@st.composite
def _empty(draw):
    head, _ = template(1)
    head.update(width=0, row_step=0, height=draw(st.sampled_from([1, 3])))
    return "empty", message(head, b"")


@st.composite
def _too_many(draw):
    head, data = template(draw(st.integers(MAX_POINTS + 1, MAX_POINTS + 50)))
    return "too_many_points", message(head, data)


# Field names a scan layout is made of, and near-misses of them.
FIELD_NAMES = [*wire.SCAN_FIELDS, *wire.SCAN_OPTIONAL_FIELDS[2], "rgb", "rgba", "ring", "time", "i", "X", "x ", "z2"]


@st.composite
def _fields(draw):
    """Scan receivers: fields other than x, y, z[, intensity] (every permutation of those, others
    beside or in place of them, too few, too many), each layout valid on the wire."""
    names = draw(
        st.lists(st.sampled_from(FIELD_NAMES) | st.text(min_size=1, max_size=6), min_size=1, max_size=6, unique=True)
        | st.permutations([*wire.SCAN_FIELDS, *wire.SCAN_OPTIONAL_FIELDS[1]])
    )
    names = tuple(names)
    if wire.is_scan_layout(names):  # a valid scan: break it by appending a name
        names = (*names, "rgb")
    head, data = template(fields=names)
    return "fields", message(head, data)


@st.composite
def _end(draw):
    """A message that claims to be an end of stream (2 frames, schema sapcu.end) but breaks its rules."""
    body = {"schema": wire.END_SCHEMA, "version": 1, "last_seq": 3, "frames": 4, "counts": {}}
    key = draw(st.sampled_from(list(body)[1:]))
    if draw(st.booleans()):
        del body[key]
    elif key == "version":
        body[key] = draw(st.sampled_from(wrong_values(wire.UINT) + [0, 2]))
    elif key == "last_seq":
        body[key] = draw(st.sampled_from([v for v in wrong_values(wire.UINT) if v is not None]))
    elif key == "frames":
        body[key] = draw(st.sampled_from(wrong_values(wire.UINT)))
    else:
        body[key] = draw(st.sampled_from([v for v in JSON_KINDS.values() if not isinstance(v, dict)]))
    return ("version" if key == "version" else "header"), [TOPIC, json.dumps(body).encode()]


@st.composite
def _random(draw):
    """Random bytes behind the topic prefix (the only part that must match to be delivered)."""
    topic = TOPIC + draw(st.just(b"") | st.binary(min_size=1, max_size=8))
    return None, [topic, *draw(st.lists(st.binary(max_size=300), max_size=4))]


# Cases picked by hand (a client bug seen in the wild, or a corner the strategies reach rarely).
HAND = [
    ("fields", message(*template(fields=("x", "y", "z", "rgb")))),  # issue 25: taken as scans before
    ("fields", message(*template(fields=("y", "x", "z", "intensity")))),
    ("fields", message(*template(fields=("x", "y", "z", "intensity", "ring")))),
    ("fields", message(*template(fields=("x", "y")))),
    (
        "layout",
        message({**template()[0], "fields": [{**f, "datatype": 8} for f in template()[0]["fields"]]}, template()[1]),
    ),
    ("header", message(b'{"schema":"sapcu.pointcloud2","version":1}', b"")),
    ("version", message({**template()[0], "version": True}, template()[1])),
    ("topic", message(*template(), topic=TOPIC + b"_upsampled")),
]


@st.composite
def _hand(draw):
    return draw(st.sampled_from(HAND))


# category -> (reason a receiver must count it under, None: any; strategy of (reason, frames))
CATEGORIES = {
    "frames": ("frames", _frames()),
    "topic": ("topic", _topic()),
    "json": ("header", _json_rules()),
    "header": ("header", _header_key()),
    "schema": ("schema", _schema()),
    "version": ("version", _version()),
    "layout": ("layout", _layout()),
    "size": ("size", _size()),
    "non_finite": ("non_finite", _non_finite()),
    "empty": ("empty", _empty()),
    "too_many_points": ("too_many_points", _too_many()),
    "fields": ("fields", _fields()),
    "end": (None, _end()),  # version or header: the strategy says which
    "hand": (None, _hand()),  # per case
    "random": (None, _random()),  # any reason
}


def messages(categories=None):
    """Strategy of (category, reason or None, frames), a category drawn uniformly for each."""
    cats = list(categories or CATEGORIES)
    return st.sampled_from(cats).flatmap(lambda c: CATEGORIES[c][1].map(lambda rf: (c, rf[0], rf[1])))


def generate(n: int, seed: int = 0, categories=None) -> list:
    """n drawn cases (category, reason or None, frames), reproducible by seed: hypothesis's
    generation phase run once (no shrinking, no example database)."""
    out: list = []

    @hypothesis_seed(seed)
    @settings(
        max_examples=n,
        phases=[Phase.generate],
        database=None,
        deadline=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(messages(categories))
    def draw(case):
        if len(out) < n:
            out.append(case)

    while len(out) < n:  # hypothesis may stop a little early (duplicates): draw again
        before = len(out)
        draw()
        if len(out) == before:
            break
    return out
