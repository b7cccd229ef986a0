"""Shared helpers of the streaming tests: ephemeral loopback ports, threads, subprocesses."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """An ephemeral TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp://127.0.0.1:{port}"


def midpoint_node(**kw):
    """NodeParams of an in-process node on fresh loopback ports: the midpoint method at 4x (no
    model, fast on any CPU), stats every 0.1 s; kw override."""
    from node.node import NodeParams
    from pipeline.method.common.config import ScanConfig

    return NodeParams(
        input=endpoint(free_port()),
        output=endpoint(free_port()),
        stats_period=0.1,
        scan=ScanConfig(rate=4.0),
        method="midpoint",
        **kw,
    )


def small_sensor():
    """A small simulated sensor: 8 beams over the HDL-64E's elevations, 2 deg steps (~1.4k points
    per scan), so a CPU upsamples a scan in seconds."""
    import numpy as np

    from replay.simulate import Sensor, _hdl64_elevations

    el = _hdl64_elevations()
    return Sensor(elevations_deg=list(np.linspace(el[0], el[-1], 8)), azimuth_step_deg=2.0)


SMALL_SENSOR_ARGS = ["beams:=8", "azimuth_step:=2.0"]

# The projector the node tests use: the shipped model, unless SAPCU_TEST_MODEL names another file
# (a machine where the shipped model is not built yet). Tests skip when neither exists.
TEST_MODEL = os.environ.get("SAPCU_TEST_MODEL", "")


def require_model():
    import pytest

    from pipeline.method.common.projector import DEFAULT_MODEL

    path = Path(TEST_MODEL) if TEST_MODEL else DEFAULT_MODEL
    if not path.is_file():
        pytest.skip(f"no projector model at {path} (shipped model not built; set SAPCU_TEST_MODEL)")
    return TEST_MODEL


def sapcu(*args: str, **kw) -> subprocess.Popen:
    """Start `python -m pipeline.app.cli ARGS` from the repo root, output captured."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline.app.cli", *args],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        **kw,
    )


class Background(threading.Thread):
    """Run fn(*args) in a daemon thread, keeping its result or exception."""

    def __init__(self, fn, *args, **kwargs):
        super().__init__(daemon=True)
        self.fn, self.args, self.kwargs = fn, args, kwargs
        self.result, self.error = None, None
        self.start()

    def run(self):
        try:
            self.result = self.fn(*self.args, **self.kwargs)
        except BaseException as exc:  # surfaced by the test via .error
            self.error = exc


@contextmanager
def node_in_process(p, sndhwm: int | None = None):
    """An in-process UpsamplerNode on params p between a publisher on its input (send high-water
    mark sndhwm, else the sockets' default) and a subscriber to its clouds and stats: yields (pub, sub, node), a Background
    whose .result is the node's final counters; on leaving, the node is stopped and joined, the
    sockets closed, and its error raised."""
    from msgs import sockets, wire
    from node.node import UpsamplerNode

    pub = sockets.make_pub(p.input, opts=None if sndhwm is None else sockets.SocketOptions(sndhwm=sndhwm))
    sub = sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    stop = threading.Event()
    node = Background(UpsamplerNode(p).run, stop)
    try:
        yield pub, sub, node
    finally:
        stop.set()
        node.join(30)
        pub.close()
        sub.close(0)
    assert node.error is None, node.error


class MemoryDrive:
    """A few simulated scans generated once and replayed from memory (replay.datasets.Dataset
    protocol), so a fast replay measures the node, not the simulator."""

    def __new__(cls, n: int = 4, seed: int = 0, sensor=None):
        from replay.datasets import Dataset, Frame
        from replay.simulate import Drive

        drive = Drive(n_frames=n, seed=seed, sensor=sensor or small_sensor())
        frames = [Frame(drive.scan(i), drive.stamp_ns(i), i) for i in range(n)]

        class _Mem(Dataset):
            def frame(self, i):
                return frames[i]

        ds = _Mem()
        ds.n = n
        return ds


def node_cmd(inp: str, out: str, *extra: str) -> list[str]:
    """`sapcu node` arguments for a fast real node (midpoint method, 4x, fast stats)."""
    return [
        "node",
        "--input",
        inp,
        "--output",
        out,
        "--method",
        "midpoint",
        "--rate",
        "4",
        "--stats-period",
        "0.2",
        "--threads",
        "1",
        *extra,
    ]


def recv_until(sub, until, timeout_s: float):
    """Receive (clouds [(seq, n_points)], stats [dict]) on sub until until(clouds, stats) or timeout."""
    from msgs import sockets, wire

    clouds, stats = [], []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not until(clouds, stats):
        frames = sockets.recv_frames(sub, 50)
        if frames is None:
            continue
        topic = wire.topic_of(frames)
        if topic == wire.TOPIC_STATS:
            stats.append(wire.decode_stats(frames)[1])
        elif topic == wire.TOPIC_UPSAMPLED:
            c = wire.decode(frames)
            clouds.append((c.seq, c.n_points))
    return clouds, stats
