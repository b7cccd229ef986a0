"""The wire format: round trip, zero copy, validation, and a subscriber written from the doc page."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
import zmq
from stream_helpers import Background, small_sensor

from msgs import wire


def _cloud(n=100, c=4, seed=0):
    return np.random.default_rng(seed).normal(size=(n, c)).astype(np.float32)


def test_round_trip_is_exact_and_zero_copy():
    pts = _cloud(257)
    frames = wire.encode("/t", pts, seq=5, stamp_ns=1_317_376_800_123_456_789, frame_id="velo")
    frames = [bytes(f) for f in frames]
    cloud = wire.decode(frames)
    assert (cloud.topic, cloud.seq, cloud.stamp_ns, cloud.frame_id) == ("/t", 5, 1_317_376_800_123_456_789, "velo")
    assert cloud.fields == wire.DEFAULT_FIELDS
    np.testing.assert_array_equal(cloud.points, pts)
    assert np.shares_memory(cloud.points, np.frombuffer(frames[2], np.uint8))  # a view, not a copy
    again = wire.encode(
        cloud.topic, cloud.points, seq=cloud.seq, stamp_ns=cloud.stamp_ns, frame_id=cloud.frame_id, fields=cloud.fields
    )
    assert [bytes(f) for f in again] == frames  # deterministic: decode -> encode is byte-identical


def test_zero_copy_over_a_real_socket():
    ctx = zmq.Context.instance()
    a, b = ctx.socket(zmq.PAIR), ctx.socket(zmq.PAIR)
    port = a.bind_to_random_port("tcp://127.0.0.1")
    b.connect(f"tcp://127.0.0.1:{port}")
    try:
        pts = _cloud(5000, 3)
        a.send_multipart(wire.encode("/p", pts, seq=1, stamp_ns=2, fields=("x", "y", "z")), copy=False)
        assert b.poll(5000)
        frames = b.recv_multipart(copy=False)
        cloud = wire.decode(frames)
        np.testing.assert_array_equal(cloud.points, pts)
        assert not cloud.points.flags.owndata and not cloud.points.flags.writeable
    finally:
        a.close(0)
        b.close(0)


def _header(**changes):
    frames = wire.encode("/t", _cloud(10), seq=1, stamp_ns=2)
    head = json.loads(bytes(frames[1]))
    head.update(changes)
    return [bytes(frames[0]), json.dumps(head).encode(), bytes(frames[2])]


@pytest.mark.parametrize(
    "frames, reason",
    [
        ([b"/t", b"{}"], "expected 3 frames"),
        ([b"/t", b"not json", b""], "not utf-8 JSON"),
        ([b"/t", b"[1]", b""], "not a JSON object"),
        (_header(version=3), "unsupported schema version"),
        (_header(schema="other"), "schema"),
        (_header(seq=-1), "seq must be a non-negative integer"),
        (_header(stamp_ns=1.5), "stamp_ns must be a non-negative integer"),
        (_header(width=11, row_step=176), "data frame is 160 bytes"),
        (_header(row_step=3), "row_step"),
        (_header(is_bigendian=True), "big-endian"),
        (_header(point_step=20), "point_step"),
        (_header(fields=[{"name": "x", "offset": 0, "datatype": 8, "count": 1}] * 4), "FLOAT64"),
        (_header(fields=[{"name": n, "offset": 0, "datatype": 7, "count": 1} for n in "xyzi"]), "offset"),
        (_header(fields=[{"name": "x", "offset": 4 * i, "datatype": 7, "count": 1} for i in range(4)]), "duplicate"),
    ],
)
def test_decode_rejects_with_one_line_reason(frames, reason):
    with pytest.raises(wire.WireError, match=reason) as err:
        wire.decode(frames)
    assert "\n" not in str(err.value)
    # counted under the reason docs/wire_format.md gives the rule it breaks (rules 1-5)
    assert err.value.reason == COUNTED_AS[reason]


COUNTED_AS = {  # message -> the REASONS key of the rule, read from docs/wire_format.md
    "expected 3 frames": "frames",  # rule 1
    "not utf-8 JSON": "header",  # rule 2
    "not a JSON object": "header",  # rule 2
    "unsupported schema version": "version",  # rule 2
    "schema": "schema",  # rule 2
    "seq must be a non-negative integer": "header",  # rule 3
    "stamp_ns must be a non-negative integer": "header",  # rule 3
    "data frame is 160 bytes": "size",  # rule 5
    "row_step": "layout",  # rule 4
    "big-endian": "layout",  # rule 4
    "point_step": "layout",  # rule 4
    "FLOAT64": "layout",  # rule 4
    "offset": "layout",  # rule 4
    "duplicate": "layout",  # rule 4
}


@pytest.mark.parametrize(
    "fields, scan",
    [
        (("x", "y", "z"), True),
        (("x", "y", "z", "intensity"), True),
        (("x", "y", "z", "rgb"), False),  # issue 25: taken as a scan before (only x, y, z were checked)
        (("y", "x", "z", "intensity"), False),
        (("x", "y", "z", "intensity", "rgb"), False),
        (("x", "y"), False),
        (("intensity", "x", "y", "z"), False),
        (("x", "y", "z", "intensity", "ring", "time"), True),  # version 2: the Velodyne driver's layout
        (("x", "y", "z", "ring"), True),
        (("x", "y", "z", "ring", "intensity"), False),  # out of order
        (("x", "y", "z", "intensity", "time", "ring"), False),
    ],
)
def test_one_check_takes_a_scan_layout_only_where_the_page_allows_it(fields, scan):
    """wire.check: a scan receiver (node, distributor) takes x, y, z[, intensity] (version 2:
    then ring, time) only; a recorder (scan=False) stores any layout valid on the wire."""
    pts = _cloud(10, len(fields))
    if "ring" in fields:  # UINT16: whole numbers
        pts[:, fields.index("ring")] = np.arange(10) % 4
    frames = [bytes(f) for f in wire.encode("/p", pts, seq=0, stamp_ns=0, fields=fields)]
    cloud = wire.check(frames, "/p")
    assert cloud.fields == fields and cloud.version == (2 if "ring" in fields else 1)
    assert wire.is_scan_layout(fields, cloud.version) == scan
    if scan:
        assert wire.check(frames, "/p", scan=True).fields == fields
    else:
        with pytest.raises(wire.WireError, match="are not x, y, z") as err:
            wire.check(frames, "/p", scan=True)
        assert err.value.reason == "fields"
    with pytest.raises(wire.WireError, match="unexpected topic") as err:
        wire.check(frames, "/p2")  # a longer topic sharing the prefix
    assert err.value.reason == "topic" and wire.check(frames, {"/a", "/p"}).topic == "/p"


def test_a_header_naming_a_key_twice_or_fields_of_another_type_is_rejected():
    frames = [bytes(f) for f in wire.encode("/p", _cloud(3), seq=0, stamp_ns=0)]
    twice = frames[1][:-1] + b',"width":4}'  # parsers disagree on which one counts
    with pytest.raises(wire.WireError, match="not utf-8 JSON") as err:
        wire.decode([frames[0], twice, frames[2]])
    assert err.value.reason == "header"
    head = json.loads(frames[1])
    for bad in ("xyz", None, {}, 4):
        with pytest.raises(wire.WireError, match="header fields must be a list") as err:
            wire.decode([frames[0], json.dumps({**head, "fields": bad}).encode(), frames[2]])
        assert err.value.reason == "header"


def test_non_finite_values_are_rejected_both_ways():
    pts = _cloud(10)
    frames = [bytes(f) for f in wire.encode("/t", pts, seq=0, stamp_ns=0)]
    bad = np.frombuffer(frames[2], np.float32).copy()
    bad[7] = np.nan
    with pytest.raises(wire.WireError, match="NaN"):
        wire.decode([frames[0], frames[1], bad.tobytes()])
    pts[3, 1] = np.inf
    with pytest.raises(wire.WireError, match="NaN"):
        wire.encode("/t", pts, seq=0, stamp_ns=0)


def test_stats_round_trip_and_nan_becomes_null():
    frames = wire.encode_stats("/s", {"frames_in": 3, "latency_ms": {"upsample": float("nan"), "decode": 1.5}})
    topic, body = wire.decode_stats(frames)
    assert topic == "/s" and body["frames_in"] == 3
    assert body["latency_ms"] == {"upsample": None, "decode": 1.5}
    with pytest.raises(wire.WireError):
        wire.decode_stats([b"/s", b'{"schema": "x"}'])


# --- a subscriber written only from docs/wire_format.md (no msgs.wire) ------------------------


def page_subscriber(endpoint: str, topic: str, n: int, timeout_ms: int = 20000) -> list[dict]:
    """Receive n point clouds on topic with raw zmq + json + numpy, following the doc page."""
    ctx = zmq.Context.instance()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, topic.encode("utf-8"))
    sub.connect(endpoint)
    out = []
    try:
        while len(out) < n:
            if not sub.poll(timeout_ms):
                raise TimeoutError(f"no message within {timeout_ms} ms")
            frames = sub.recv_multipart()
            if frames[0].decode("utf-8") != topic:  # prefix match: compare exactly
                continue
            assert len(frames) == 3
            head = json.loads(frames[1].decode("utf-8"))
            assert head["schema"] == "sapcu.pointcloud2" and head["version"] == 1
            fields = head["fields"]
            assert all(f["datatype"] == 7 and f["count"] == 1 and f["offset"] == 4 * i for i, f in enumerate(fields))
            assert head["point_step"] == 4 * len(fields) and head["row_step"] == head["width"] * head["point_step"]
            assert not head["is_bigendian"]
            n_pts = head["width"] * head["height"]
            assert len(frames[2]) == n_pts * head["point_step"]
            pts = np.frombuffer(frames[2], dtype="<f4").reshape(n_pts, len(fields))
            out.append(
                {
                    "seq": head["seq"],
                    "stamp_ns": head["stamp_ns"],
                    "frame_id": head["frame_id"],
                    "names": [f["name"] for f in fields],
                    "points": pts.copy(),
                }
            )
    finally:
        sub.close(0)
    return out


@pytest.mark.slow
def test_page_subscriber_decodes_replayed_simulated_drive():
    from stream_helpers import endpoint, free_port

    from replay.datasets import SimDrive
    from replay.replay import ReplayOptions, replay
    from replay.simulate import Drive

    ds = SimDrive(Drive(n_frames=3, seed=1, sensor=small_sensor()))
    ep = endpoint(free_port())
    stop = threading.Event()
    sub = Background(page_subscriber, ep, wire.TOPIC_POINTS, 3)
    rep = Background(
        replay,
        ds,
        ReplayOptions(
            endpoint=ep, pace="fixed", rate_hz=20.0, wait_subscribers=1, wait_timeout_s=20, credit_endpoint=""
        ),
        stop,
    )
    sub.join(30)
    stop.set()
    rep.join(10)
    assert rep.error is None and sub.error is None, (rep.error, sub.error)
    got = sub.result
    assert [m["seq"] for m in got] == [0, 1, 2]
    for i, m in enumerate(got):
        assert m["names"] == ["x", "y", "z", "intensity"] and m["frame_id"] == "velodyne"
        assert m["stamp_ns"] == ds.drive.stamp_ns(i)
        np.testing.assert_array_equal(m["points"], ds.frame(i).points)
        assert 500 < len(m["points"]) < 6000


def test_a_rejection_names_the_seq_only_of_a_frame_whose_header_passed():
    """WireError.seq: set where the header followed every header rule (the stream's numbered frame,
    broken in its points, layout or, for a scan receiver, its fields), None otherwise."""
    frames = [bytes(f) for f in wire.encode("/p", _cloud(4), seq=41, stamp_ns=0)]
    nan = np.frombuffer(frames[2], "<f4").copy()
    nan[1] = np.nan
    with pytest.raises(wire.WireError) as err:
        wire.decode([frames[0], frames[1], nan.tobytes()])
    assert (err.value.reason, err.value.seq) == ("non_finite", 41)
    with pytest.raises(wire.WireError) as err:
        wire.decode([frames[0], frames[1], frames[2][:-4]])
    assert (err.value.reason, err.value.seq) == ("size", 41)
    rgb = [bytes(f) for f in wire.encode("/p", _cloud(4), seq=42, stamp_ns=0, fields=("x", "y", "z", "rgb"))]
    with pytest.raises(wire.WireError) as err:
        wire.check(rgb, "/p", scan=True)
    assert (err.value.reason, err.value.seq) == ("fields", 42)
    head = json.loads(frames[1])
    for broken in ({**head, "schema": "x"}, {**head, "width": -1}, {k: v for k, v in head.items() if k != "seq"}):
        with pytest.raises(wire.WireError) as err:
            wire.decode([frames[0], json.dumps(broken).encode(), frames[2]])
        assert err.value.seq is None
    with pytest.raises(wire.WireError) as err:
        wire.check(frames, "/p2")
    assert err.value.seq is None  # another topic: not this stream's frame
