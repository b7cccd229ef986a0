"""A foreign bag (a Velodyne driver's, recorded on /velodyne_points) replays on ONE topic: its
recorded one, or --topic remapping it; frames and the end of stream alike. A node left on
another topic makes the replay's subscriber wait fail with one line naming both topics, not
hang. Real bag files, real loopback sockets."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest
from format_writers import simulated_sweep, velodyne_pc2_data, velodyne_ring, write_pc2_bag
from stream_helpers import Background, endpoint, free_port, midpoint_node, sapcu, small_sensor

from msgs import sockets, wire
from node.node import NodeParams, UpsamplerNode
from pipeline.errors import InputError
from replay import bag
from replay.datasets import Bag
from replay.replay import ReplayOptions, publish_topic, replay

VELODYNE_TOPIC = "/velodyne_points"  # the ROS 2 Velodyne driver's topic


@pytest.fixture(scope="module")
def velodyne_bag(tmp_path_factory):
    """A 3-message bag of a Velodyne driver's PointCloud2 (x, y, z, intensity, ring UINT16,
    time; point_step 22) on /velodyne_points, a small simulated sensor's scans."""
    pts, laser = simulated_sweep(small_sensor())
    data = velodyne_pc2_data(
        pts[:, :3], np.round(pts[:, 3] * 255), velodyne_ring(laser, 8), np.linspace(0, 0.1, len(pts))
    )
    path = tmp_path_factory.mktemp("foreign") / "velodyne_bag"
    write_pc2_bag(path, [(1_000_000_000 + i * 100_000_000, data) for i in range(3)], topic=VELODYNE_TOPIC)
    return path, len(pts)


def _drain(sub, until, timeout_s: float) -> list:
    """(topic, "cloud" | "end" | "stats", decoded) of every message on sub until until(msgs)."""
    msgs, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline and not until(msgs):
        frames = sockets.recv_frames(sub, 50)
        if frames is None:
            continue
        topic = wire.topic_of(frames)
        if wire.is_end(frames):
            msgs.append((topic, "end", wire.decode_end(frames)))
        elif topic == wire.TOPIC_STATS:
            msgs.append((topic, "stats", wire.decode_stats(frames)[1]))
        else:
            msgs.append((topic, "cloud", wire.decode(frames)))
    return msgs


def _ended(msgs) -> bool:
    return any(kind == "end" for _, kind, _ in msgs)


@pytest.mark.slow
@pytest.mark.parametrize(
    "topic, node_topic",
    [
        (None, VELODYNE_TOPIC),  # the bag's recorded topic, the node told so
        (wire.TOPIC_POINTS, NodeParams().input_topic),  # --topic remaps it to the node's default
    ],
)
def test_a_foreign_bag_replays_frames_and_end_on_one_topic(velodyne_bag, caplog, topic, node_topic):
    path, n_points = velodyne_bag
    p = midpoint_node(credit=endpoint(free_port()), input_topic=node_topic, wait_subscribers=1)
    out = sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    tap = sockets.make_sub(p.input, [""])  # everything the replay sends, on whatever topic
    stop = threading.Event()  # never set: replay and node finish on the end of stream
    node = Background(UpsamplerNode(p).run, stop)
    opts = ReplayOptions(
        endpoint=p.input, topic=topic, pace="pull", credit_endpoint=p.credit, wait_subscribers=2, wait_timeout_s=60
    )
    caplog.set_level(logging.INFO, logger="sapcu.replay")
    rep = Background(replay, Bag(str(path)), opts, stop)
    try:
        sent = _drain(tap, _ended, 60)
        got = _drain(out, _ended, 60)
        rep.join(30)
        node.join(30)
    finally:
        stop.set()
        rep.join(10)
        node.join(10)
        out.close(0)
        tap.close(0)
    assert rep.error is None and node.error is None, (rep.error, node.error)
    assert {t for t, _, _ in sent} == {node_topic}  # every frame and the end: one topic
    assert [k for _, k, _ in sent] == ["cloud"] * 3 + ["end"]
    assert all(c.fields == ("x", "y", "z", "intensity", "ring", "time") for _, k, c in sent if k == "cloud")
    end = sent[-1][2]
    assert (end.topic, end.frames) == (node_topic, 3)
    assert rep.result.sent == 3 and rep.result.resent == 0 and rep.result.ended and rep.result.end_acked
    clouds = [c for _, k, c in got if k == "cloud"]
    assert [c.n_points for c in clouds] == [4 * n_points] * 3  # the node read all of them, rings from data
    assert got[-1][1] == "end" and node.result["frames_in"] == 3 and node.result["dropped"] == 0
    hint = f"publishing on {node_topic} at {p.input}; a node needs --input-topic {node_topic}"
    assert any(r.getMessage().startswith(hint) for r in caplog.records), [r.getMessage() for r in caplog.records]
    if node_topic == wire.TOPIC_POINTS:  # the hint's "default" is the node's default
        assert any("(its default)" in r.getMessage() for r in caplog.records)


@pytest.mark.slow
def test_a_node_on_another_topic_fails_the_wait_with_one_line_naming_both(velodyne_bag):
    """The node's default input topic against a /velodyne_points bag, no --topic: the replay
    sends nothing and exits 1 after --wait-timeout, naming the topic it publishes and what the
    node needs (before: it waited on /sapcu/points, published on /velodyne_points, and answered
    the node's retries for minutes)."""
    path, _ = velodyne_bag
    ep, credit = endpoint(free_port()), endpoint(free_port())
    node_sub = sockets.make_sub(ep, [NodeParams().input_topic])  # what `sapcu node` subscribes to by default
    t0 = time.monotonic()
    try:
        proc = sapcu("replay", "--source", "bag", "--path", str(path), "--pull", "--bind", ep, "--credit", credit,
                     "--wait-timeout", "3")  # fmt: skip
        log, _ = proc.communicate(timeout=90)
        assert node_sub.poll(0) == 0  # nothing was published
    finally:
        node_sub.close(0)
    errors = [line for line in log.splitlines() if line.startswith("sapcu replay:")]
    assert proc.returncode == 1 and "Traceback" not in log, log
    assert errors == [
        f"sapcu replay: error: no subscriber on {VELODYNE_TOPIC} at {ep} within 3 s (--wait-timeout); "
        f"a node needs --input-topic {VELODYNE_TOPIC}; subscribed there instead: {wire.TOPIC_POINTS} "
        f"(or give this replay --topic {wire.TOPIC_POINTS})"
    ], log
    assert time.monotonic() - t0 < 90


def test_a_bag_of_several_cloud_topics_is_replayed_one_at_a_time(tmp_path):
    path = tmp_path / "two"
    pts = np.random.default_rng(0).normal(size=(20, 4)).astype(np.float32)
    with bag.BagRecorder(path) as rec:
        for i, t in enumerate(("/a", "/b", "/a")):
            rec.write_frames(wire.encode(t, pts, seq=i, stamp_ns=i), log_time_ns=1000 + i)
        rec.write_frames(wire.encode_stats("/stats", {"frames_in": 1}), log_time_ns=2000)  # not a cloud
    with pytest.raises(InputError, match=r"on 2 topics \(/a, /b\); a replay publishes one: pick it with --bag-topics"):
        publish_topic(Bag(str(path)), None)
    with pytest.raises(InputError, match="2 topics"):
        publish_topic(Bag(str(path)), "/merged")  # their seqs would interleave on one topic
    assert publish_topic(Bag(str(path), ["/b"]), None) == "/b"
    assert publish_topic(Bag(str(path), ["/a"]), "/points") == "/points"
