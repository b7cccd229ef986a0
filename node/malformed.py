"""Malformed messages for every rule of docs/wire_format.md, for the fuzz benchmark
(scripts/bench_fuzz.py) and its CI run (tests/test_fuzz.py).

`generate(n, seed)` yields (category, expected_reason, frames) with frames a list of bytes. A
category names the rule broken; expected_reason is the `msgs.wire.REASONS` entry a node (or the
scale-out distributor) must count it under, or None where several are right (random bytes).
Every message reaches a subscriber of `/sapcu/points` (its first frame starts with that prefix)
and none is valid for a node. NODE_ONLY categories are valid on the wire (a recorder stores them)
but not for a node: an empty cloud, more points than --max-points, fields other than
x, y, z[, intensity].
"""

from __future__ import annotations

import json
import math
import random

import numpy as np

from msgs import wire

TOPIC = wire.TOPIC_POINTS.encode()
MAX_POINTS = 400  # the --max-points the receivers run with
N_POINTS = 64  # points of the template cloud

NODE_ONLY = ("empty", "too_many_points", "fields")


def _template(n: int = N_POINTS, fields=wire.DEFAULT_FIELDS, seed: int = 0):
    pts = np.random.default_rng(seed).normal(size=(n, len(fields))).astype(np.float32)
    _, h, d = wire.encode(wire.TOPIC_POINTS, pts, seq=1, stamp_ns=2, fields=fields, version=1)  # FLOAT32 all
    return json.loads(bytes(h)), bytes(d)


def _msg(head, data: bytes, topic: bytes = TOPIC) -> list[bytes]:
    body = head if isinstance(head, bytes) else json.dumps(head, separators=(",", ":")).encode()
    return [topic, body, data]


_NOT_UINT = [-1, -(2**40), 1.0, 2.5, "1", None, True, False, [], {}]
_HEADER_INT_KEYS = ("seq", "stamp_ns", "height", "width", "point_step", "row_step")
_HEADER_KEYS = wire.HEADER_KEYS  # the page's header keys, in wire order


def _frames(r: random.Random):
    """Rule 1: exactly 3 frames (a 2-frame message on the topic is not a cloud, nor an end)."""
    head, data = _template()
    good = _msg(head, data)
    k = r.choice([1, 2, 4, 5, 6])
    if k == 1:
        return [TOPIC]
    if k == 2:
        return [TOPIC, r.choice([good[1], good[2], b"", r.randbytes(r.randint(1, 40))])]
    return good + [r.randbytes(r.randint(0, 16)) for _ in range(k - 3)]


def _topic(r: random.Random):
    """Exact topic: a longer topic sharing the subscribed prefix, or one that is not UTF-8."""
    head, data = _template()
    tail = r.choice([b"_upsampled", b"2", b"/extra", b"\xff\xfe", r.randbytes(r.randint(1, 12))])
    return _msg(head, data, TOPIC + tail)


def _header(r: random.Random):
    """Rules 2-3: UTF-8 JSON object <= 65536 bytes, every key present with its type."""
    head, data = _template()
    what = r.randrange(9)
    if what == 0:
        return _msg(r.randbytes(r.randint(0, 200)) + b"\xff", data)  # not UTF-8 (0xff never is)
    if what == 1:
        return _msg(r.choice([b"{not json", b"", b"{", b'{"a":}', b"nul", b"[1,2", b'"x']), data)
    if what == 2:
        return _msg(json.dumps(r.choice([[1, 2], "s", 3, None, 1.5, [head]])).encode(), data)  # not an object
    if what == 3:  # over the limit: valid JSON padded with a long unknown key
        return _msg(json.dumps({**head, "pad": "x" * (wire.MAX_HEADER_BYTES + r.randint(0, 100))}).encode(), data)
    if what == 4:  # NaN / Infinity are not JSON
        text = json.dumps({**head, "extra": 0}, separators=(",", ":"))
        text = text.replace('"extra":0', '"extra":' + r.choice(["NaN", "Infinity", "-Infinity"]))
        assert 'extra":0' not in text
        return _msg(text.encode(), data)
    if what == 5:  # a required key missing (not schema/version: those have their own reasons)
        del head[r.choice(_HEADER_KEYS[2:])]
        return _msg(head, data)
    if what == 6:  # an integer key with another type, a negative value, or height 0
        key = r.choice(_HEADER_INT_KEYS)
        head[key] = 0 if key == "height" and r.random() < 0.3 else r.choice(_NOT_UINT)
        return _msg(head, data)
    if what == 7:
        head["frame_id"] = r.choice([1, None, [], {}, True])
        return _msg(head, data)
    head[r.choice(["is_bigendian", "is_dense"])] = r.choice([0, 1, "false", None, [], "true"])
    return _msg(head, data)


def _schema(r: random.Random):
    head, data = _template()
    if r.random() < 0.2:
        del head["schema"]
    else:
        head["schema"] = r.choice(
            ["sapcu.pointcloud", "ros.pointcloud2", "", 1, None, "SAPCU.POINTCLOUD2", [], wire.STATS_SCHEMA]
        )
    return _msg(head, data)


def _version(r: random.Random):
    head, data = _template()
    if r.random() < 0.2:
        del head["version"]
    else:
        head["version"] = r.choice([0, 3, 99, 2**40, True, 1.0, "1", None, -1])  # 1 and 2 are the cloud versions
    return _msg(head, data)


def _layout(r: random.Random):
    """Rule 4: little-endian, FLOAT32 count-1 fields at 4*i with distinct non-empty names, steps."""
    head, data = _template()
    i = r.randrange(4)
    what = r.randrange(10)
    f = head["fields"]
    if what == 0:
        head["is_bigendian"] = True
    elif what == 1:
        f[i]["datatype"] = r.choice([1, 2, 3, 4, 5, 6, 8, 9, 0, -1, "7", 7.0, None])
    elif what == 2:
        f[i]["count"] = r.choice([0, 2, 3, 16, "1", 1.0, None, -1])
    elif what == 3:
        f[i]["offset"] = r.choice([o for o in (-4, 1, 2, 3, 5, 8, 12, 16, 64, 4 * i + 1) if o != 4 * i] + ["0", None])
    elif what == 4:
        f[i]["name"] = r.choice(["", 5, None, [], f[(i + 1) % 4]["name"]])
    elif what == 5:
        head["fields"] = r.choice([[], {}, "xyz", None, 4, [1, 2, 3, 4]])
    elif what == 6:
        del f[i][r.choice(["name", "offset", "datatype", "count"])]
    elif what == 7:
        head["point_step"] = r.choice([s for s in (0, 4, 12, 20, 32) if s != 16])
        head["row_step"] = head["point_step"] * head["width"]
    else:
        head["row_step"] = head["row_step"] + r.choice([-16, -1, 1, 16, 1000])
    return _msg(head, data)


def _size(r: random.Random):
    """Rule 5: len(data) == width * height * point_step."""
    head, data = _template()
    cut = r.choice([-len(data), -17, -16, -4, -1, 1, 3, 4, 16, 1000])
    return _msg(head, data[:cut] if cut < 0 else data + r.randbytes(cut))


def _non_finite(r: random.Random):
    """Rule 6: every value finite."""
    head, data = _template()
    pts = np.frombuffer(data, "<f4").copy()
    idx = [r.randrange(len(pts)) for _ in range(r.randint(1, 5))]
    pts[idx] = r.choice([math.nan, math.inf, -math.inf])
    return _msg(head, pts.tobytes())


def _empty(r: random.Random):
    head, _ = _template(1)
    head.update(width=0, row_step=0, height=r.choice([1, 1, 3]))
    return _msg(head, b"")


def _too_many(r: random.Random):
    head, data = _template(r.randint(MAX_POINTS + 1, MAX_POINTS + 50), seed=r.randrange(1000))
    return _msg(head, data)


def _fields(r: random.Random):
    if r.random() < 0.5:
        names = r.choice(
            [
                ("a", "b", "c", "d"),
                ("y", "x", "z", "i"),
                ("x", "y", "i", "z"),
                ("x", "y"),
                ("x",),
                ("x", "y", "z", "intensity", "ring"),
                ("intensity", "x", "y", "z"),
            ]
        )
    else:
        names = tuple(f"f{j}" for j in range(r.randint(1, 6)))
    head, data = _template(fields=names)
    return _msg(head, data)


def _end(r: random.Random):
    """A message that claims to be an end of stream (2 frames, schema sapcu.end) but breaks its rules."""
    body = {"schema": wire.END_SCHEMA, "version": 1, "last_seq": 3, "frames": 4, "counts": {}}
    what = r.randrange(5)
    if what == 0:
        body["version"] = r.choice([0, 2, True, "1", None])
        reason = "version"
    elif what == 1:
        del body[r.choice(["last_seq", "frames", "counts"])]
        reason = "header"
    elif what == 2:
        body["last_seq"] = r.choice([-1, 1.5, "3", True, []])
        reason = "header"
    elif what == 3:
        body["frames"] = r.choice([-1, None, 2.0, "4"])
        reason = "header"
    else:
        body["counts"] = r.choice([None, [], 3, "x"])
        reason = "header"
    return reason, [TOPIC, json.dumps(body).encode()]


def _random(r: random.Random):
    """Random bytes behind the topic prefix (the only part that must match to be delivered)."""
    topic = TOPIC if r.random() < 0.7 else TOPIC + r.randbytes(r.randint(1, 8))
    return [topic] + [r.randbytes(r.randint(0, 300)) for _ in range(r.randint(0, 4))]


# category -> (expected reason (None: any), generator)
CATEGORIES = {
    "frames": ("frames", _frames),
    "topic": ("topic", _topic),
    "header": ("header", _header),
    "schema": ("schema", _schema),
    "version": ("version", _version),
    "layout": ("layout", _layout),
    "size": ("size", _size),
    "non_finite": ("non_finite", _non_finite),
    "empty": ("empty", _empty),
    "too_many_points": ("too_many_points", _too_many),
    "fields": ("fields", _fields),
    "end": (None, _end),  # reason given per message
    "random": (None, _random),
}


def generate(n: int, seed: int = 0, categories=None):
    """n malformed messages, cycling through the categories (each gets n / len of them), in a
    seeded random order: yields (category, expected reason or None, frames)."""
    r = random.Random(seed)
    cats = list(categories or CATEGORIES)
    order = [cats[i % len(cats)] for i in range(n)]
    r.shuffle(order)
    for cat in order:
        reason, gen = CATEGORIES[cat]
        out = gen(r)
        if cat == "end":
            reason, out = out
        yield cat, reason, out
