"""The launcher: the default launch runs to completion; failures and Ctrl-C stop everything."""

from __future__ import annotations

import json
import signal
import time

import pytest
from stream_helpers import REPO, SMALL_SENSOR_ARGS, free_port, sapcu


def _ports() -> list[str]:
    return [f"input_port:={free_port()}", f"output_port:={free_port()}", f"credit_port:={free_port()}"]


@pytest.mark.slow
def test_default_launch_finishes_by_itself(model, tmp_path):
    pytest.importorskip("pipeline.method.scan.upsample")
    out = tmp_path / "view"
    proc = sapcu(
        "launch",
        "launch/default.toml",
        "frames:=2",
        *SMALL_SENSOR_ARGS,
        "threads:=1",
        f"model:={model}",
        f"out:={out}",
        *_ports(),
    )
    try:
        log, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, log
    for name in ("replay", "upsampler", "viewer"):
        assert f"[{name}]" in log
    # The stream's end travels replay -> node -> viewer; each process finishes by itself.
    assert "viewer (required) finished: the stream has ended" in log and "every process finished" in log
    assert "Traceback" not in log and "stopping" not in log and "error" not in log
    for name in ("replay", "upsampler", "viewer"):
        assert f"[launch] {name} exited with code 0" in log
    rows = {
        line.split()[1]: line.split()[2:]
        for line in log.splitlines()
        if line.startswith("[launch]   ") and line.split()[1] in ("replay", "upsampler", "viewer")
    }
    # exit, frames in, out, dropped, rejected, end seen: nothing dropped or rejected anywhere
    assert rows["replay"] == ["0", "2", "2", "0", "0", "yes"], log
    assert rows["upsampler"] == ["0", "2", "2", "0", "0", "yes"], log
    assert rows["viewer"][:2] == ["0", "2"] and rows["viewer"][3:] == ["0", "0", "yes"], log
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 2 and summary["ended"] and summary["missed"] == 0
    assert 1 <= len(summary["pngs"]) == int(rows["viewer"][2])  # the viewer draws what it has time for
    assert all((out / p).stat().st_size > 10_000 for p in summary["pngs"])
    assert summary["mean_points_per_frame"] > 8 * 500  # 8x of a ~1.4k-point scan
    assert summary["last_node_stats"]["frames_out"] == 2  # the node's final stats came before its end


@pytest.mark.slow
def test_every_wait_of_a_launch_has_a_limit_and_a_one_line_error(tmp_path):
    """A replay whose subscribers never come gives up after --wait-timeout (one line, exit 1)
    and fails the launch; a viewer still waiting after the required process finished is stopped
    after --finish-timeout, one line again."""
    f = _write(
        tmp_path,
        """
[arguments]
port = 1
[[process]]
name = "replay"
command = "replay"
[process.params]
source = "sim"
frames = 1
beams = 4
azimuth_step = 5.0
bind = "tcp://127.0.0.1:${port}"
wait_subscribers = 1
wait_timeout = 2
""",
    )
    t0 = time.monotonic()
    proc = sapcu("launch", f, f"port:={free_port()}")
    log, _ = proc.communicate(timeout=120)
    assert proc.returncode == 1, log
    assert "sapcu replay: error: no subscriber on /sapcu/points" in log and "within 2 s" in log, log
    assert "Traceback" not in log and time.monotonic() - t0 < 100

    f = _write(
        tmp_path,
        VIEW_FOREVER
        + """
[[process]]
name = "done"
command = "keys"
required = true
args = ["${launch_dir}/keys"]
""",
    )
    proc = sapcu("launch", f, f"port:={free_port()}", "--finish-timeout", "2")
    log, _ = proc.communicate(timeout=120)
    assert proc.returncode == 1, log
    assert "[launch] error: viewer still running 2 s after the stream ended (--finish-timeout)" in log, log
    assert "Traceback" not in log


def _write(tmp_path, text: str):
    f = tmp_path / "test.toml"
    f.write_text(text)
    return str(f)


VIEW_FOREVER = """
[arguments]
port = 1
[[process]]
name = "viewer"
command = "view"
[process.params]
connect = "tcp://127.0.0.1:${port}"
out = "${launch_dir}/view"
"""


@pytest.mark.slow
def test_a_failing_process_stops_the_others_and_fails_the_launch(tmp_path):
    f = _write(
        tmp_path,
        VIEW_FOREVER
        + """
[[process]]
name = "broken"
command = "replay"
[process.params]
source = "folder"
path = "/nonexistent/folder"
""",
    )
    t0 = time.monotonic()
    proc = sapcu("launch", f, f"port:={free_port()}")
    log, _ = proc.communicate(timeout=120)
    assert proc.returncode == 1, log
    assert "[broken] sapcu replay: error:" in log and "broken failed: stopping all" in log
    # The viewer stopped cleanly: SIGINT'd by the launcher and exited 0 ("stopped" in the summary),
    # not exited by itself, not with an error code while stopping, not killed after the grace.
    assert "viewer exited with code" not in log and "killing" not in log, log
    viewer = [line.split() for line in log.splitlines() if line.startswith("[launch]   viewer ")]
    assert len(viewer) == 1 and viewer[0][2] == "stopped", log
    assert time.monotonic() - t0 < 100


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.0, 3.0])  # 0: the Ctrl-C lands while the processes still import
def test_ctrl_c_stops_all_cleanly(tmp_path, delay):
    f = _write(
        tmp_path,
        """
[arguments]
port = 1
credit = 1
[[process]]
name = "viewer"
command = "view"
[process.params]
connect = "tcp://127.0.0.1:${port}"
out = "${launch_dir}/view"
[[process]]
name = "replay"
command = "replay"
[process.params]
source = "sim"
frames = 2
beams = 4
azimuth_step = 5.0
pull = true
credit = "tcp://127.0.0.1:${credit}"
bind = "tcp://127.0.0.1:${port}"
""",
    )
    proc = sapcu("launch", f, f"port:={free_port()}", f"credit:={free_port()}")
    try:
        deadline = time.monotonic() + 60
        seen = ""
        while time.monotonic() < deadline and seen.count("[launch] started") < 2:
            seen += proc.stdout.readline()
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        log, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, seen + log
    assert "killing" not in log and "Traceback" not in log, seen + log


@pytest.mark.parametrize(
    "text, message",
    [
        ("[[process]]\nname = 'a'\n", "needs name and command"),
        ("[arguments]\nx = 1\n", "no [[process]] entries"),
        ("[[process]]\nname='a'\ncommand='view'\n[process.params]\nout='${nope}'\n", "unknown launch argument"),
        ("this is not toml", "launch file"),
    ],
)
def test_bad_launch_files_are_input_errors(tmp_path, text, message):
    from node.launch import load_launch
    from pipeline.errors import InputError

    with pytest.raises(InputError, match=message.replace("[", r"\[")) as err:
        load_launch(_write(tmp_path, text))
    assert "\n" not in str(err.value)


@pytest.mark.slow
def test_bad_launch_argument_is_one_line_and_exit_2():
    proc = sapcu("launch", "launch/default.toml", "no_such_argument:=1")
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "no_such_argument" in out and len(out.strip().splitlines()) == 1, out


def test_shipped_launch_files_parse():
    from node.launch import load_launch

    for f in sorted((REPO / "launch").glob("*.toml")):
        specs = load_launch(str(f))
        if f.name == "scaleout.toml":  # the scale-out pipeline (tests/test_scaleout.py)
            assert [s.command for s in specs] == ["replay", "distributor", "worker", "worker", "merger", "view"]
        else:
            assert [s.command for s in specs] == ["replay", "node", "view"]
        assert [s.required for s in specs] == [False] * (len(specs) - 1) + [True]


@pytest.mark.slow
def test_viewer_writes_pngs_and_summary_headless(tmp_path):
    """The viewer alone, fed by a test publisher: PNGs every Nth frame, input matched by seq."""
    import threading

    import numpy as np
    from stream_helpers import Background, endpoint

    from msgs import sockets, wire
    from node.viewer import Viewer, ViewerParams

    out_ep, in_ep = endpoint(free_port()), endpoint(free_port())
    pub_out, pub_in = sockets.make_pub(out_ep), sockets.make_pub(in_ep)
    stop = threading.Event()
    viewer = Viewer(
        ViewerParams(
            connect=out_ep,
            input_connect=in_ep,
            out=str(tmp_path),
            every=2,
            max_frames=3,
            color="reflectance",
            timeout_s=60,
        )
    )
    run = Background(viewer.run, stop)
    rng = np.random.default_rng(0)
    try:
        assert pub_out.wait_for_subscribers(wire.TOPIC_UPSAMPLED, 1, timeout_s=30)
        assert pub_in.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=30)
        pub_out.send([wire.TOPIC_UPSAMPLED.encode(), b"bad"])  # rejected, counted, not fatal
        for seq in range(3):
            scan = rng.uniform(-20, 20, (500, 4)).astype(np.float32)
            pub_in.send(wire.encode(wire.TOPIC_POINTS, scan, seq=seq, stamp_ns=seq))
            deadline = time.monotonic() + 30  # the input goes on another connection: wait until it is in
            while seq not in viewer.inputs and time.monotonic() < deadline:
                time.sleep(0.01)
            pub_out.send(wire.encode(wire.TOPIC_UPSAMPLED, np.repeat(scan, 8, 0), seq=seq, stamp_ns=seq))
            pub_out.send(wire.encode_stats(wire.TOPIC_STATS, {"node": "t", "frames_out": seq + 1}))
        run.join(60)
    finally:
        stop.set()
        pub_out.close()
        pub_in.close()
    assert run.error is None and run.result == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["rejected"] == 1
    assert summary["frames"] == 3 and summary["pngs"] == ["frame_000000.png", "frame_000002.png"]
    assert summary["mean_points_per_frame"] == 4000 and summary["last_node_stats"]["node"] == "t"
    assert (tmp_path / "frame_000002.png").stat().st_size > 10_000


@pytest.mark.slow
def test_vlp16_launch_turns_16_beams_into_64(model):
    """launch/vlp16_to_64.toml, its commands parsed by the real CLI: a simulated VLP-16 (16
    lasers) into a node at 4x grid seeding; that node's config on that sensor's scan gives the
    scan of 64 beams: the 16 rings and 3 virtual beams above each (the top one's at its gap's
    spacing)."""
    import numpy as np

    from node.commands import node_params
    from node.launch import load_launch
    from pipeline.app.cli import build_parser
    from pipeline.method.scan.upsample import load_scan_projector, upsample_scan
    from replay.datasets import sim_sensor
    from replay.simulate import Drive

    specs = {s.name: s for s in load_launch(str(REPO / "launch/vlp16_to_64.toml"), ["azimuth_step:=2.0"])}
    parser = build_parser()
    sensor = sim_sensor(parser.parse_args(specs["replay"].argv))
    assert len(sensor.elevations_deg) == 16 and sensor.azimuth_step_deg == 2.0
    cfg = node_params(parser.parse_args(specs["upsampler"].argv)).scan
    assert (cfg.rate, cfg.seeding) == (4.0, "grid")
    scan = Drive(n_frames=2, seed=0, sensor=sensor).scan(0)
    out = upsample_scan(scan, cfg, load_scan_projector(cfg)).points
    assert len(out) == 4 * len(scan)
    el = np.degrees(np.arctan2(out[:, 2], np.linalg.norm(out[:, :2], axis=1)))
    el = np.sort(el)
    cut = np.flatnonzero(np.diff(el) > 0.1) + 1  # beams 0.5 deg apart, each at one elevation
    sizes = np.diff(np.concatenate([[0], cut, [len(el)]]))
    assert np.sum(sizes > 20) == 64, sizes


@pytest.mark.slow
def test_vlp16_launch_runs_to_the_end_with_4x_the_points(model, tmp_path):
    """The launch itself, on a coarse VLP-16 (2 deg columns, 2 frames): ends by itself, nothing
    dropped or rejected, every output exactly 4x its scan."""
    out = tmp_path / "view"
    proc = sapcu("launch", "launch/vlp16_to_64.toml", "frames:=2", "azimuth_step:=2.0", "threads:=1",
                 f"model:={model}", f"out:={out}", *_ports())  # fmt: skip
    try:
        log, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "every process finished" in log and "Traceback" not in log, log
    stopped = next(line for line in log.splitlines() if "upsampler stopped:" in line)
    counts = dict(kv.split("=") for kv in stopped.split("stopped: ")[1].split())
    assert counts["frames_out"] == "2" and counts["dropped"] == "0" and counts["rejected"] == "0", stopped
    assert int(counts["points_out"]) == 4 * int(counts["points_in"]) > 0, stopped
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 2 and summary["ended"] and summary["missed"] == 0


@pytest.mark.slow
def test_kitti_folder_launch_runs_a_real_folder_to_the_end(model, shared, spawn, tmp_path):
    """launch/kitti_folder.toml run, not only parsed, on the dev split's two camera-FOV KITTI
    scans: it ends by itself, nothing dropped or rejected, and the node put out 8x the points
    the two files hold (counted from the files: 16 bytes a point)."""
    folder = shared / "data" / "kitti" / "fov"
    if not folder.is_dir():
        pytest.skip(f"no {folder}")
    n_in = sum(f.stat().st_size // 16 for f in folder.glob("*.bin"))
    out = tmp_path / "view"
    # spawn: killed and reaped by the fixture if the launch hangs past the timeout below
    proc = spawn("launch", "launch/kitti_folder.toml", f"path:={folder}", "threads:=1", f"model:={model}",
                 f"out:={out}", *_ports())  # fmt: skip
    log, _ = proc.communicate(timeout=400)
    assert proc.returncode == 0 and "every process finished" in log and "Traceback" not in log, log
    stopped = next(line for line in log.splitlines() if "upsampler stopped:" in line)
    counts = dict(kv.split("=") for kv in stopped.split("stopped: ")[1].split())
    assert (counts["frames_out"], counts["dropped"], counts["rejected"]) == ("2", "0", "0"), stopped
    assert int(counts["points_in"]) == n_in and int(counts["points_out"]) == 8 * n_in, stopped
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 2 and summary["ended"] and summary["missed"] == 0
