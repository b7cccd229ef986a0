"""Record topics to a rosbag2 (MCAP) bag, replay it: the messages are byte-identical on the wire."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from stream_helpers import Background, endpoint, free_port, small_sensor

from msgs import sockets, wire
from replay import bag


def capture(ep: str, topics: list[str], n: int, timeout_ms: int = 20000) -> list[list[bytes]]:
    """The raw frames of the next n messages on topics (exact match)."""
    sub = sockets.make_sub(ep, topics)
    out = []
    try:
        while len(out) < n:
            if not sub.poll(timeout_ms):
                raise TimeoutError(f"only {len(out)} of {n} messages")
            frames = sub.recv_multipart()
            if frames[0].decode() in topics:
                out.append(frames)
    finally:
        sub.close(0)
    return out


@pytest.mark.slow
def test_record_then_replay_is_byte_identical(tmp_path):
    from replay.datasets import Bag, SimDrive
    from replay.replay import ReplayOptions, replay
    from replay.simulate import Drive

    ds = SimDrive(Drive(n_frames=3, seed=2, sensor=small_sensor()))
    ep, bag_path = endpoint(free_port()), tmp_path / "drive_bag"
    stop_rec, stop = threading.Event(), threading.Event()
    rec = Background(bag.record, str(bag_path), [ep], [wire.TOPIC_POINTS], stop=stop_rec, max_messages=3)
    cap = Background(capture, ep, [wire.TOPIC_POINTS], 3)
    rep = Background(
        replay, ds, ReplayOptions(endpoint=ep, pace="fixed", rate_hz=20.0, wait_subscribers=2, wait_timeout_s=20), stop
    )
    for t in (cap, rec, rep):
        t.join(30)
    assert not any(t.is_alive() for t in (cap, rec, rep)), "timed out"
    assert cap.error is None and rec.error is None and rep.error is None, (cap.error, rec.error, rep.error)
    assert (rec.result["recorded"], rec.result["rejected"]) == (3, 0)
    original = cap.result

    # A real rosbag2 bag: MCAP file, PointCloud2 type, the stamps in the headers.
    from rosbags.rosbag2 import Reader

    assert list(bag_path.glob("*.mcap"))
    with Reader(bag_path) as r:
        assert {c.topic: c.msgtype for c in r.connections} == {wire.TOPIC_POINTS: "sensor_msgs/msg/PointCloud2"}
        assert r.message_count == 3

    frames = list(Bag(str(bag_path)))
    assert [f.seq for f in frames] == [0, 1, 2]
    assert [f.stamp_ns for f in frames] == [ds.drive.stamp_ns(i) for i in range(3)]

    # Replay the bag (published on its recorded topic) and compare every byte of every frame.
    ep2 = endpoint(free_port())
    stop2 = threading.Event()
    cap2 = Background(capture, ep2, [wire.TOPIC_POINTS], 3)
    rep2 = Background(
        replay,
        Bag(str(bag_path)),
        ReplayOptions(endpoint=ep2, pace="recorded", wait_subscribers=1, wait_timeout_s=20),
        stop2,
    )
    cap2.join(30)
    rep2.join(10)
    assert cap2.error is None and rep2.error is None, (cap2.error, rep2.error)
    assert cap2.result == original


def test_seq_gaps_and_offsets_survive_the_bag(tmp_path):
    """seq numbers that do not start at 0 and skip (lost messages) come back exactly."""
    from replay.datasets import Bag

    path = tmp_path / "gaps"
    pts = np.random.default_rng(0).normal(size=(50, 4)).astype(np.float32)
    msgs = [[bytes(f) for f in wire.encode("/a", pts + s, seq=s, stamp_ns=10 * s)] for s in (5, 6, 9, 10, 11)]
    msgs.append(
        [bytes(f) for f in wire.encode("/b", pts[:, :3], seq=100, stamp_ns=3, fields=("x", "y", "z"), frame_id="f")]
    )
    with bag.BagRecorder(path) as rec:
        for i, m in enumerate(msgs):
            rec.write_frames(m, log_time_ns=1000 + i)
        rec.write_frames(wire.encode_stats("/stats", {"frames_in": 1}), log_time_ns=2000)
    frames = list(Bag(str(path)))  # PointCloud2 only: the String stats message is not replayed
    assert [(f.topic, f.seq) for f in frames] == [("/a", 5), ("/a", 6), ("/a", 9), ("/a", 10), ("/a", 11), ("/b", 100)]
    for f, m in zip(frames, msgs):
        again = wire.encode(f.topic, f.points, seq=f.seq, stamp_ns=f.stamp_ns, frame_id=f.frame_id, fields=f.fields)
        assert [bytes(x) for x in again] == m
    assert bag._unruns(bag._runs([5, 6, 9, 10, 11])) == [5, 6, 9, 10, 11]


@pytest.mark.slow
def test_bad_messages_are_rejected_and_counted_not_recorded(tmp_path):
    ep, path = endpoint(free_port()), tmp_path / "bad"
    pub = sockets.make_pub(ep)
    stop = threading.Event()
    rec = Background(bag.record, str(path), [ep], ["/x"], stop=stop, max_messages=1)
    try:
        assert pub.wait_for_subscribers("/x", 1, timeout_s=10)
        pub.send([b"/x", b"garbage", b""])
        pub.send([b"/x_other", b"another topic sharing the prefix: rejected, not ignored", b""])
        pub.send(wire.encode("/x", np.zeros((4, 4), np.float32), seq=0, stamp_ns=0))
        rec.join(20)
    finally:
        stop.set()
        pub.close()
    assert rec.error is None
    r = rec.result
    assert (r["received"], r["recorded"], r["rejected"]) == (3, 1, 2)
    assert r["rejected_by_reason"] == {"header": 1, "topic": 1}


def test_existing_bag_path_is_an_input_error(tmp_path):
    (tmp_path / "exists").mkdir()
    with pytest.raises(wire.InputError, match="exists"):
        bag.BagRecorder(tmp_path / "exists")
