"""`sapcu view --foxglove`: a real Foxglove WebSocket client (the `websockets` package, protocol
foxglove.sdk.v1) connects to the viewer, subscribes to its channels and decodes the point
clouds with the protobuf schema the server advertises, exactly as the Foxglove app does."""

from __future__ import annotations

import base64
import json
import re
import signal
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from stream_helpers import REPO, endpoint, free_port
from websockets.sync.client import connect

from msgs import sockets, wire

pytestmark = pytest.mark.slow  # every test here starts processes or sockets, or takes seconds

SUBPROTOCOL = "foxglove.sdk.v1"


def start_view(*args):
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline.app.cli", "view", "--foxglove", *map(str, args)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def ws_connect(port: int, proc, timeout_s: float = 120.0):
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=5, max_size=None)
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(
                    f"viewer not serving: {proc.communicate(timeout=10)[0] if proc.poll() is not None else 'timeout'}"
                ) from None
            time.sleep(0.2)


def decoder(channel: dict):
    """The protobuf class of an advertised channel, built from its FileDescriptorSet."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


def cloud_points(msg) -> np.ndarray:
    """foxglove.PointCloud -> (N, C) float32, checking the field layout is packed float32."""
    assert [f.type for f in msg.fields] == [7] * len(msg.fields)  # FLOAT32
    assert [f.offset for f in msg.fields] == [4 * i for i in range(len(msg.fields))]
    assert msg.point_stride == 4 * len(msg.fields)
    return np.frombuffer(msg.data, "<f4").reshape(-1, len(msg.fields))


def test_foxglove_client_receives_input_output_and_stats():
    rng = np.random.default_rng(0)
    scan = rng.normal(size=(1000, 4)).astype(np.float32)
    upsampled = rng.normal(size=(8000, 4)).astype(np.float32)
    out_pub, in_pub = sockets.make_pub(endpoint(free_port())), sockets.make_pub(endpoint(free_port()))
    port = free_port()
    proc = start_view(
        "--connect", out_pub.endpoint, "--input-connect", in_pub.endpoint, "--foxglove-port", port, "--timeout", 120
    )
    try:
        with ws_connect(port, proc) as ws:
            _exchange(ws, proc, out_pub, in_pub, scan, upsampled)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        out_pub.close()
        in_pub.close()


def _exchange(ws, proc, out_pub, in_pub, scan, upsampled):
    """Advertise -> subscribe -> one decoded message per channel -> Ctrl-C stops the viewer cleanly."""
    channels = {}
    deadline = time.monotonic() + 30
    while len(channels) < 3 and time.monotonic() < deadline:
        m = json.loads(ws.recv(timeout=30))
        if m["op"] == "advertise":
            channels.update({c["topic"]: c for c in m["channels"]})
    assert set(channels) == {wire.TOPIC_UPSAMPLED, wire.TOPIC_POINTS, wire.TOPIC_STATS}
    assert channels[wire.TOPIC_UPSAMPLED]["schemaName"] == "foxglove.PointCloud"
    assert channels[wire.TOPIC_UPSAMPLED]["encoding"] == "protobuf"
    assert channels[wire.TOPIC_STATS]["encoding"] == "json"
    subs = {i: c for i, c in enumerate(channels.values(), start=1)}
    ws.send(
        json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": c["id"]} for i, c in subs.items()]})
    )
    assert in_pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, 60) and out_pub.wait_for_subscribers(
        wire.TOPIC_UPSAMPLED, 1, 60
    )

    got: dict[str, object] = {}
    seq = 0
    deadline = time.monotonic() + 60
    while len(got) < 3 and time.monotonic() < deadline:
        # The Foxglove subscription arrives asynchronously: send input, output and stats
        # until one of each came through.
        in_pub.send(wire.encode(wire.TOPIC_POINTS, scan, seq=seq, stamp_ns=1_500_000_000 + seq, frame_id="velodyne"))
        out_pub.send(
            wire.encode(wire.TOPIC_UPSAMPLED, upsampled, seq=seq, stamp_ns=1_500_000_000 + seq, frame_id="velodyne")
        )
        out_pub.send(
            wire.encode_stats(wire.TOPIC_STATS, {"node": "upsampler", "frames_in": seq + 1, "frames_out": seq + 1})
        )
        seq += 1
        try:
            m = ws.recv(timeout=0.2)
        except TimeoutError:
            continue
        if isinstance(m, bytes):
            op, sub_id, _log_time = struct.unpack_from("<BIQ", m)
            assert op == 1  # MessageData
            topic = subs[sub_id]["topic"]
            payload = m[13:]
            got[topic] = json.loads(payload) if topic == wire.TOPIC_STATS else decoder(subs[sub_id]).FromString(payload)
    assert set(got) == {wire.TOPIC_UPSAMPLED, wire.TOPIC_POINTS, wire.TOPIC_STATS}, got.keys()
    out_msg, in_msg = got[wire.TOPIC_UPSAMPLED], got[wire.TOPIC_POINTS]
    np.testing.assert_array_equal(cloud_points(out_msg), upsampled)  # bit for bit
    np.testing.assert_array_equal(cloud_points(in_msg), scan)
    assert [f.name for f in out_msg.fields] == list(wire.DEFAULT_FIELDS)
    assert out_msg.frame_id == "velodyne" and out_msg.timestamp.seconds == 1
    assert out_msg.timestamp.nanos in (500_000_000, 500_000_001)
    assert got[wire.TOPIC_STATS]["node"] == "upsampler"

    proc.send_signal(signal.SIGINT)  # Ctrl-C: a clean stop
    out_text = proc.communicate(timeout=60)[0]
    assert proc.returncode == 0, out_text
    assert re.search(
        r"foxglove view: [1-9]\d* output cloud\(s\), [1-9]\d* input cloud\(s\), [1-9]\d* stats", out_text
    ), out_text


def test_port_in_use_is_one_line():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        proc = start_view("--foxglove-port", s.getsockname()[1], "--timeout", 5)
        out = proc.communicate(timeout=120)[0]
    assert proc.returncode == 2, out
    assert "Traceback" not in out
    assert "cannot serve Foxglove on 127.0.0.1" in out and "in use" in out
