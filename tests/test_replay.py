"""Dataloaders (simulated drive in KITTI raw layout, odometry, .bin folders) and replay pacing."""

from __future__ import annotations

import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from stream_helpers import Background, endpoint, free_port, sapcu, small_sensor

from msgs import sockets, wire
from replay.datasets import BinFolder, KittiOdometry, KittiRaw, SimDrive
from replay.replay import ReplayOptions, replay
from replay.simulate import Drive, surface_distance, write_drive

KITTI_FULL = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti" / "full"


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti_raw")
    drive = Drive(n_frames=3, seed=3, sensor=small_sensor())
    return root, drive, write_drive(drive, root)


def test_pykitti_reads_the_simulated_drive(sim_root):
    import pykitti

    root, drive, ddir = sim_root
    raw = pykitti.raw(str(root), "2011_09_30", "0001")
    assert len(raw) == 3
    for i in range(3):
        np.testing.assert_array_equal(raw.get_velo(i), drive.scan(i))
    step = raw.timestamps[1] - raw.timestamps[0]
    assert abs(step.total_seconds() - 0.1) < 1e-6
    # pykitti's oxts poses follow the simulated motion (8 m/s at 10 Hz: 0.8 m per frame along x).
    np.testing.assert_allclose(raw.oxts[2].T_w_imu[:3, 3], [1.6, 0, 0], atol=1e-3)
    assert raw.calib.T_cam0_velo.shape == (4, 4)


def test_kitti_raw_loader_keeps_nanosecond_stamps(sim_root):
    root, drive, _ = sim_root
    ds = KittiRaw(str(root), "2011_09_30", "0001")
    frames = list(ds)
    assert [f.stamp_ns for f in frames] == [drive.stamp_ns(i) for i in range(3)]
    assert all(f.points.dtype == np.float32 and f.points.shape[1] == 4 for f in frames)


def test_simulated_points_lie_on_the_scene_surface(sim_root):
    _, drive, ddir = sim_root
    pts = drive.scan(1)
    d = surface_distance(ddir, 1, pts)
    # Range noise is 2 cm (1 sigma) along the ray: the distance to the surface cannot exceed it by much.
    assert np.median(d) < 0.03 and np.quantile(d, 0.99) < 0.1
    # Elevation limits of the HDL-64E model: +2 to -24.9 degrees.
    el = np.degrees(np.arctan2(pts[:, 2], np.linalg.norm(pts[:, :2], axis=1)))
    assert el.max() < 2.5 and el.min() > -25.5
    assert 0 <= pts[:, 3].min() and pts[:, 3].max() <= 1


def test_full_sensor_scan_is_hdl64_sized():
    pts = Drive(n_frames=1, seed=0).scan(0)
    assert 80_000 < len(pts) < 140_000  # 64 x 2083 rays, minus sky and dropouts; KITTI scans hold ~120k


def test_odometry_sequence_loader(sim_root, tmp_path):
    _, _, ddir = sim_root
    seq = tmp_path / "sequences" / "04"
    (seq / "velodyne").mkdir(parents=True)
    for i, f in enumerate(sorted((ddir / "velodyne_points" / "data").glob("*.bin"))):
        shutil.copy(f, seq / "velodyne" / f"{i:06d}.bin")
    (seq / "times.txt").write_text("0.000000e+00\n1.036e-01\n2.073e-01\n")
    p = " ".join(["7.1e+02 0 6.0e+02 0 0 7.1e+02 1.8e+02 0 0 0 1 0"])
    (seq / "calib.txt").write_text("".join(f"P{i}: {p}\n" for i in range(4)) + "Tr: 0 -1 0 0 0 0 -1 0 1 0 0 0\n")
    ds = KittiOdometry(str(tmp_path), "04")
    assert len(ds) == 3
    assert [f.stamp_ns for f in ds] == [0, 103_600_000, 207_300_000]


@pytest.mark.skipif(not KITTI_FULL.is_dir(), reason="dev KITTI scans not present")
def test_bin_folder_loader_on_dev_kitti_scans():
    ds = BinFolder(str(KITTI_FULL), rate_hz=5.0)
    frames = list(ds)
    assert len(frames) >= 2 and [f.stamp_ns for f in frames[:2]] == [0, 200_000_000]
    assert frames[0].points.shape[1] == 4 and len(frames[0].points) > 100_000


def _collect(ep, n, timeout_ms=20000):
    sub = sockets.make_sub(ep, [wire.TOPIC_POINTS])
    out = []
    try:
        while len(out) < n and sub.poll(timeout_ms):
            out.append((time.monotonic(), wire.decode(sub.recv_multipart())))
    finally:
        sub.close(0)
    return out


@pytest.mark.slow
def test_start_stop_loop_and_fixed_rate():
    ds = SimDrive(Drive(n_frames=4, seed=4, sensor=small_sensor()))
    ep, stop = endpoint(free_port()), threading.Event()
    sub = Background(_collect, ep, 4)
    rep = Background(
        replay,
        ds,
        ReplayOptions(
            endpoint=ep, pace="fixed", rate_hz=20.0, start=1, stop=3, loop=True, wait_subscribers=1, wait_timeout_s=20
        ),
        stop,
    )
    sub.join(30)
    stop.set()
    rep.join(10)
    assert sub.error is None and rep.error is None
    got = sub.result
    assert [c.seq for _, c in got] == [0, 1, 2, 3]  # seq keeps counting across loops
    assert [c.stamp_ns for _, c in got] == [ds.drive.stamp_ns(i) for i in (1, 2, 1, 2)]
    assert got[-1][0] - got[0][0] >= 3 / 20.0 * 0.9  # 20 Hz: never faster than the rate


@pytest.mark.slow
def test_pull_mode_sends_one_frame_per_credit():
    ds = SimDrive(Drive(n_frames=5, seed=5, sensor=small_sensor()))
    ep, credit_ep, stop = endpoint(free_port()), endpoint(free_port()), threading.Event()
    sub = sockets.make_sub(ep, [wire.TOPIC_POINTS])
    rep = Background(
        replay,
        ds,
        ReplayOptions(endpoint=ep, pace="pull", credit_endpoint=credit_ep, wait_subscribers=1, wait_timeout_s=20),
        stop,
    )
    push = sockets.make_credit_source(credit_ep)
    try:
        assert not sub.poll(1000)  # no credit, no frame
        sockets.send_credit(push)
        sockets.send_credit(push)
        got = [wire.decode(sub.recv_multipart()).seq for _ in range(2) if sub.poll(20000)]
        assert got == [0, 1]
        assert not sub.poll(700)  # the third frame waits for a third credit
        for _ in range(3):
            sockets.send_credit(push)
        got = [wire.decode(sub.recv_multipart()).seq for _ in range(3) if sub.poll(20000)]
        assert got == [2, 3, 4]
        assert sub.poll(20000)
        end = wire.decode_end(sub.recv_multipart())  # the source ran out: the end of stream follows
        assert (end.topic, end.last_seq, end.frames) == (wire.TOPIC_POINTS, 4, 5)
        assert rep.is_alive()  # waiting for the consumer to acknowledge it
        sockets.send_credit(push, sockets.END_ACK)
        rep.join(10)
        assert not rep.is_alive() and rep.error is None and rep.result.sent == 5
        assert rep.result.ended and rep.result.end_acked
    finally:
        stop.set()
        sub.close(0)
        push.close(0)


def _recv_seq(sub, timeout_ms=20000):
    assert sub.poll(timeout_ms), "no frame came"
    frames = sub.recv_multipart()
    return ("end", wire.decode_end(frames).last_seq) if wire.is_end(frames) else wire.decode(frames).seq


@pytest.mark.slow
def test_a_retry_resends_the_lost_frame_never_an_extra_one():
    """The consumer's retry names the last seq it received: a frame sent after it is sent again
    (it was lost), a retry repeating a credit the replay still holds brings nothing, and a retry
    after a lost credit brings the next frame; after the end, a retry brings the end again."""
    ds = SimDrive(Drive(n_frames=4, seed=6, sensor=small_sensor()))
    ep, credit_ep, stop = endpoint(free_port()), endpoint(free_port()), threading.Event()
    rep = Background(
        replay,
        ds,
        ReplayOptions(endpoint=ep, pace="pull", credit_endpoint=credit_ep, wait_subscribers=1, wait_timeout_s=20),
        stop,
    )
    push = sockets.make_credit_source(credit_ep)
    sub = None

    def send(msg):  # a PUSH with IMMEDIATE drops what it cannot deliver yet: retry until it leaves
        deadline = time.monotonic() + 20
        while not sockets.send_credit(push, msg):
            assert time.monotonic() < deadline, "credit socket never connected"
            time.sleep(0.01)

    try:
        # Both reach the replay before it can publish (it waits for the subscriber made after
        # them): the retry repeats a credit it holds, so it brings no second frame.
        send(sockets.CREDIT)
        send(sockets.RETRY)
        sub = sockets.make_sub(ep, [wire.TOPIC_POINTS])
        assert _recv_seq(sub) == 0
        send(sockets.CREDIT)
        assert _recv_seq(sub) == 1  # ... and is "lost" here: the consumer acts as if it never came
        send(sockets.RETRY + b" 0")
        assert _recv_seq(sub) == 1  # sent again: not frame 2
        send(sockets.RETRY + b" 1")  # nothing missing, no credit unspent: the credit was lost
        assert _recv_seq(sub) == 2
        send(sockets.CREDIT)
        assert _recv_seq(sub) == 3
        assert _recv_seq(sub) == ("end", 3)
        send(sockets.RETRY + b" 3")  # the end did not arrive: announced again
        assert _recv_seq(sub) == ("end", 3)
        send(sockets.END_ACK)
        rep.join(10)
    finally:
        stop.set()
        if sub is not None:
            sub.close(0)
        push.close(0)
    assert not rep.is_alive() and rep.error is None
    r = rep.result
    assert (r.sent, r.resent, r.retry_granted, r.retry_ignored) == (4, 1, 1, 1)
    assert r.ended and r.end_acked


@pytest.mark.slow
@pytest.mark.parametrize(
    "args, message",
    [
        (["--source", "folder"], "needs --path"),
        (["--source", "folder", "--path", "/nonexistent"], "is not a folder"),
        (["--source", "raw", "--path", "/tmp"], "needs --date"),
        (["--source", "sim", "--frames", "0"], "--frames >= 1"),
        (["--source", "bag", "--path", "/nonexistent_bag"], "does not exist"),
    ],
)
def test_replay_cli_errors_are_one_line(args, message):
    proc = sapcu("replay", *args)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2, out
    lines = [l for l in out.splitlines() if l.strip()]
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in out
