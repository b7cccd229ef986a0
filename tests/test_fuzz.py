"""Property-based fuzzing of a running upsampler node over loopback: generated malformed headers,
buffers and frame lists are each rejected and counted once, nothing is published for them, and
the node still upsamples a good scan afterwards."""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from stream_helpers import Background, endpoint, free_port

from msgs import sockets, wire
from node.node import NodeParams, UpsamplerNode
from pipeline.method.config import ScanConfig

TOPIC = wire.TOPIC_POINTS.encode()
MAX_POINTS = 400
N_GOOD = 64  # points of the template cloud


def _template(n=N_GOOD, fields=wire.DEFAULT_FIELDS):
    pts = np.random.default_rng(n).normal(size=(n, len(fields))).astype(np.float32)
    t, h, d = wire.encode(wire.TOPIC_POINTS, pts, seq=1, stamp_ns=2, fields=fields, version=1)
    return json.loads(h), bytes(d)


def _msg(head: dict, data: bytes, topic: bytes = TOPIC) -> list[bytes]:
    return [topic, json.dumps(head, separators=(",", ":")).encode(), data]


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=5), c, max_size=3),
    max_leaves=6,
)


@st.composite
def wrong_frame_count(draw):
    n = draw(st.sampled_from([1, 2, 4, 5]))
    rest = draw(st.lists(st.binary(max_size=64), min_size=n - 1, max_size=n - 1))
    return [TOPIC, *rest]


@st.composite
def unparsable_header(draw):
    head = draw(
        st.binary(max_size=200)
        | st.text(max_size=100).map(str.encode)
        | json_values.map(lambda v: json.dumps(v).encode())
    )
    return [TOPIC, head, draw(st.binary(max_size=64))]


@st.composite
def mutated_header(draw):
    """A valid header with one key set to a value that breaks the spec (or removed)."""
    head, data = _template()
    key = draw(
        st.sampled_from(
            [
                "schema",
                "version",
                "height",
                "width",
                "point_step",
                "row_step",
                "is_bigendian",
                "is_dense",
                "fields",
                "seq",
                "stamp_ns",
                "frame_id",
            ]
        )
    )
    if draw(st.booleans()):
        del head[key]
    elif key == "schema":
        head[key] = draw(json_values.filter(lambda v: v != wire.SCHEMA))
    elif key == "version":  # unknown versions, and values that are not integers
        head[key] = draw(
            st.integers(3, 2**40) | st.just(0) | st.just(True) | st.floats(allow_nan=False) | st.text(max_size=3)
        )
    elif key in ("height", "width", "point_step", "row_step"):
        head[key] = draw(json_values.filter(lambda v: v != head[key] or type(v) is not int))
    elif key == "is_bigendian":
        head[key] = draw(json_values.filter(lambda v: v is not False))
    elif key == "is_dense":
        head[key] = draw(json_values.filter(lambda v: not isinstance(v, bool)))
    elif key in ("seq", "stamp_ns"):
        head[key] = draw(st.integers(max_value=-1) | st.floats(allow_nan=False) | st.text(max_size=3) | st.none())
    elif key == "frame_id":
        head[key] = draw(st.integers() | st.none() | st.lists(st.integers(), max_size=2))
    else:  # fields: an unsupported datatype, count, offset, name, or not a list at all
        i = draw(st.integers(0, 3))
        what = draw(st.sampled_from(["datatype", "count", "offset", "name", "whole", "drop"]))
        if what == "datatype":
            head["fields"][i]["datatype"] = draw(st.sampled_from([1, 2, 3, 4, 5, 6, 8, 9, -1, "7", 7.0]))
        elif what == "count":
            head["fields"][i]["count"] = draw(st.integers(2, 10) | st.just(0) | st.just("1"))
        elif what == "offset":
            head["fields"][i]["offset"] = draw(st.integers(-8, 64).filter(lambda o: o != 4 * i))
        elif what == "name":
            head["fields"][i]["name"] = draw(st.sampled_from(["", 5, None, head["fields"][(i + 1) % 4]["name"]]))
        elif what == "whole":
            head["fields"] = draw(json_values.filter(lambda v: not isinstance(v, list) or not v))
        else:
            del head["fields"][i][draw(st.sampled_from(["name", "offset", "datatype", "count"]))]
    return _msg(head, data)


@st.composite
def bad_buffer(draw):
    head, data = _template()
    cut = draw(st.integers(-len(data), 256).filter(lambda k: k != 0))
    data = data[:cut] if cut < 0 else data + draw(st.binary(min_size=cut, max_size=cut))
    return _msg(head, data)


@st.composite
def non_finite(draw):
    head, data = _template()
    pts = np.frombuffer(data, "<f4").copy()
    idx = draw(st.lists(st.integers(0, len(pts) - 1), min_size=1, max_size=5))
    pts[idx] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    return _msg(head, pts.tobytes())


@st.composite
def empty_or_too_big(draw):
    if draw(st.booleans()):
        head, data = _template(1)
        head.update(width=0, row_step=0)
        return _msg(head, b"")
    head, data = _template(draw(st.integers(MAX_POINTS + 1, MAX_POINTS + 50)))
    return _msg(head, data)


@st.composite
def unexpected_topic_or_fields(draw):
    head, data = _template()
    choice = draw(st.integers(0, 2))
    if choice == 0:  # same prefix, another topic (ZeroMQ delivers it: subscriptions are prefixes)
        return _msg(head, data, TOPIC + draw(st.binary(min_size=1, max_size=12)))
    if choice == 1:  # fields other than x, y, z[, intensity]
        names = draw(
            st.lists(st.text(min_size=1, max_size=4), min_size=4, max_size=4, unique=True).filter(
                lambda n: n[:3] != ["x", "y", "z"]
            )
        )
        head, data = _template(fields=tuple(names))
        return _msg(head, data)
    head, data = _template(fields=("x", "y", "z", "intensity", "ring"))  # a FLOAT32 ring: version 1 has no ring
    return _msg(head, data)


bad_messages = st.one_of(
    wrong_frame_count(),
    unparsable_header(),
    mutated_header(),
    bad_buffer(),
    non_finite(),
    empty_or_too_big(),
    unexpected_topic_or_fields(),
)


def _stats(sub, until, timeout_s=5.0):
    """The latest stats message once until(stats) holds (None on timeout); clouds seen meanwhile."""
    deadline, last, clouds = time.monotonic() + timeout_s, None, []
    while time.monotonic() < deadline:
        frames = sockets.recv_frames(sub, 50)
        if frames is None:
            continue
        if wire.topic_of(frames) == wire.TOPIC_STATS:
            last = wire.decode_stats(frames)[1]
            if until(last):
                return last, clouds
        elif wire.topic_of(frames) == wire.TOPIC_UPSAMPLED:
            clouds.append(wire.decode(frames))
    return None, clouds


def test_fuzzed_messages_are_each_rejected_and_the_node_keeps_working():
    p = NodeParams(
        input=endpoint(free_port()),
        output=endpoint(free_port()),
        stats_period=0.05,
        scan=ScanConfig(rate=4.0),
        method="midpoint",
        max_points=MAX_POINTS,
    )
    pub = sockets.make_pub(p.input, opts=sockets.SocketOptions(sndhwm=1000))
    sub = sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    stop = threading.Event()
    node = Background(UpsamplerNode(p).run, stop)
    sent, published = [], []
    try:
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=20), "node never subscribed"

        @settings(max_examples=200, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        @given(bad_messages)
        def throw(msg):
            pub.send(msg)
            sent.append(msg)
            stats, clouds = _stats(sub, lambda s: s["rejected"] >= len(sent))
            published.extend(clouds)
            assert stats is not None, f"message {len(sent)} was not counted: {[bytes(f)[:120] for f in msg]}"
            assert stats["rejected"] == len(sent), "one message counted more than once"
            assert node.is_alive() and node.error is None

        throw()
        # Still working: a good scan goes through, and nothing was ever published for the bad ones.
        head, data = _template(200)
        head["seq"] = 777
        pub.send(_msg(head, data))
        stats, clouds = _stats(sub, lambda s: s["frames_out"] >= 1, timeout_s=20)
    finally:
        stop.set()
        node.join(10)
        pub.close()
        sub.close(0)
    assert node.error is None
    assert stats is not None and len(sent) >= 100
    assert not published and [c.seq for c in clouds] == [777] and clouds[0].n_points == 4 * 200
    assert stats["rejected"] == len(sent) == node.result["rejected"]
    assert sum(stats["rejected_by_reason"].values()) == len(sent)
    assert stats["frames_in"] == 1 and stats["frames_out"] == 1
    print(f"fuzzed {len(sent)} messages, rejected {stats['rejected']}: {stats['rejected_by_reason']}")


def test_every_rule_of_the_wire_page_is_enforced_by_node_distributor_and_recorder():
    """The CI run of scripts/bench_fuzz.py (the benchmark sends 10,000): 600 generated malformed
    messages, every category of node/malformed.py, at a real node, distributor (+ worker and
    merger) and recorder at once: each rejects every one, under its reason, and publishes nothing."""
    import importlib.util

    from stream_helpers import REPO

    spec = importlib.util.spec_from_file_location("bench_fuzz", REPO / "scripts" / "bench_fuzz.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    res = bench.run(600, seed=3, timeout_s=120)
    assert res["errors"] == {} and res["clouds_published_downstream"] == 0
    for name, row in res["receivers"].items():
        assert row["exact"] and row["published"] == 0 and row["rejected"] == row["sent"], (name, row)
    assert res["receivers"]["node"]["sent"] == res["receivers"]["distributor"]["sent"] == 600
    assert set(res["by_category"]) == set(bench.malformed.CATEGORIES)  # every rule, every reason
    assert set(res["receivers"]["node"]["rejected_by_reason"]) == set(wire.REASONS) - {"upsampler"}
    assert res["node_finished_on_end"] and res["recorder_finished_on_end"] and res["exact"]
