"""`sapcu upsample-scan DATASET -o FOLDER`: whole datasets, resumable, atomic; the Ray engine.

Real files, real subprocesses, a real local Ray (skipped when the `ray` extra is not installed).
The simulated drive gives scans without ../shared; the KITTI dev scans are used when present.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from stream_helpers import small_sensor

from replay.simulate import Drive, write_drive

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti"


def outputs(folder: Path) -> dict[str, bytes]:
    """The finished scans of an output folder: {name: bytes}; not the hidden .NAME.part.bin
    temporaries (pathlib's glob, unlike a shell, matches names starting with a dot)."""
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.bin")) if not p.name.startswith(".")}


def one_line_error(r) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    lines = [l for l in r.stderr.splitlines() if "error" in l]
    assert lines, r.stderr
    return "\n".join(lines)


@pytest.fixture(scope="module")
def drive():
    return Drive(n_frames=3, seed=3, sensor=small_sensor())


@pytest.fixture(scope="module")
def sim_folder(tmp_path_factory, drive):
    """A folder of 3 simulated 8-beam scans (~1.4k points each) named like KITTI."""
    folder = tmp_path_factory.mktemp("sim_bins")
    for i in range(drive.n_frames):
        drive.scan(i).tofile(folder / f"{i:06d}.bin")
    return folder


@pytest.fixture(scope="module")
def reference(cli, tmp_path_factory, sim_folder):
    """The local engine's outputs for sim_folder: {name: bytes}."""
    out = tmp_path_factory.mktemp("ref")
    r = cli("upsample-scan", sim_folder, "-o", out)
    assert r.returncode == 0, r.stderr
    return outputs(out)


@pytest.mark.slow
def test_folder_job_matches_single_file_form(cli, tmp_path, sim_folder, reference):
    # Each output is byte-for-byte what the single-file command writes for that scan.
    assert sorted(reference) == ["000000.bin", "000001.bin", "000002.bin"]
    single = tmp_path / "one.bin"
    r = cli("upsample-scan", sim_folder / "000001.bin", "-o", single)
    assert r.returncode == 0, r.stderr
    assert single.read_bytes() == reference["000001.bin"]
    n_in = os.path.getsize(sim_folder / "000001.bin") // 16
    assert len(reference["000001.bin"]) // 16 == int(8 * n_in)  # rate 8, every point in range


@pytest.mark.slow
def test_manifest_and_resume(cli, tmp_path, sim_folder, reference):
    out = tmp_path / "out"
    r = cli("upsample-scan", sim_folder, "-o", out, "-r", "8")
    assert r.returncode == 0, r.stderr
    assert "3 upsampled, 0 already done, 0 failed" in r.stdout
    m = json.loads((out / "manifest.json").read_text())
    assert (m["scans"], m["done"], m["skipped"], m["failed"]) == (3, 3, 0, [])
    assert m["output_points"] == sum(len(b) // 16 for b in reference.values())
    rows = list(csv.DictReader(open(out / "manifest.csv")))
    assert [r_["name"] for r_ in rows] == sorted(reference)
    assert all(float(r_["seconds"]) > 0 for r_ in rows)

    # A killed run's leftovers: a half-written temporary and a torn manifest line; one output gone.
    (out / "000001.bin").unlink()
    (out / ".000001.part.bin").write_bytes(reference["000001.bin"][:1000])
    with open(out / "manifest.csv", "a") as f:
        f.write("1,000001.bin,13")
    kept_mtime = (out / "000000.bin").stat().st_mtime_ns
    r = cli("upsample-scan", sim_folder, "-o", out)
    assert r.returncode == 0, r.stderr
    assert "1 upsampled, 2 already done, 0 failed" in r.stdout
    assert (out / "000000.bin").stat().st_mtime_ns == kept_mtime  # not redone
    assert not list(out.glob(".*.part.bin"))
    assert outputs(out) == reference
    rows = list(csv.DictReader(open(out / "manifest.csv")))
    assert sorted(r_["name"] for r_ in rows) == sorted(reference)  # one row each, torn line dropped

    # Resuming with other options would mix two rates in one folder: refused, nothing touched.
    (out / "000002.bin").unlink()
    err = one_line_error(cli("upsample-scan", sim_folder, "-o", out, "-r", "4"))
    assert "rate 8.0 -> 4.0" in err
    assert not (out / "000002.bin").exists()


@pytest.mark.slow
def test_killed_run_leaves_only_complete_files(cli, tmp_path, sim_folder, reference):
    """SIGKILL mid-run: every .bin left is complete (identical to the reference); the rerun
    skips exactly those and finishes the rest."""
    src = tmp_path / "many"
    src.mkdir()
    names = []
    for k in range(24):  # 24 scans: 8 copies of each simulated scan
        name = f"{k:06d}.bin"
        shutil.copy(sim_folder / f"{k % 3:06d}.bin", src / name)
        names.append(name)
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline.app.cli", "upsample-scan", str(src), "-o", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None and len(outputs(out) if out.is_dir() else {}) < 3:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    left = sorted(outputs(out))
    assert 0 < len(left) < len(names), "the kill came too late to test anything"
    for name in left:
        assert (out / name).read_bytes() == reference[f"{int(name[:6]) % 3:06d}.bin"], name
    r = cli("upsample-scan", src, "-o", out)
    assert r.returncode == 0, r.stderr
    assert f"{len(names) - len(left)} upsampled, {len(left)} already done" in r.stdout
    for name in names:
        assert (out / name).read_bytes() == reference[f"{int(name[:6]) % 3:06d}.bin"], name
    assert not list(out.glob(".*.part.bin"))  # a killed run's temporary is gone
    rows = list(csv.DictReader(open(out / "manifest.csv")))
    assert sorted(r_["name"] for r_ in rows) == names


@pytest.mark.slow
def test_bad_scans_are_one_line_each_and_the_rest_is_done(cli, tmp_path, sim_folder, reference):
    src = tmp_path / "mixed"
    src.mkdir()
    shutil.copy(sim_folder / "000000.bin", src / "a.bin")
    (src / "b.bin").write_bytes(b"")  # empty scan
    (src / "c.bin").write_bytes(b"\x00" * 18)  # not whole points
    nan = np.fromfile(sim_folder / "000002.bin", np.float32).reshape(-1, 4).copy()
    nan[5, 0] = np.nan
    nan.tofile(src / "d.bin")
    out = tmp_path / "out"
    r = cli("upsample-scan", src, "-o", out)
    err = one_line_error(r)
    assert len(err.splitlines()) == 3
    assert "b.bin" in err and "c.bin" in err and "d.bin" in err
    assert (out / "a.bin").read_bytes() == reference["000000.bin"]
    assert sorted(outputs(out)) == ["a.bin"]  # failed scans are not "done"
    m = json.loads((out / "manifest.json").read_text())
    assert m["done"] == 1 and sorted(f["name"] for f in m["failed"]) == ["b.bin", "c.bin", "d.bin"]


@pytest.mark.slow
@pytest.mark.parametrize(
    "case",
    [
        "missing",
        "missing_auto",
        "empty_folder",
        "output_is_file",
        "output_is_input",
        "raw_without_date",
        "ray_single_file",
        "ray_no_cluster",
    ],
)
def test_bad_dataset_input_is_one_line(cli, tmp_path, sim_folder, case):
    out = tmp_path / "out"
    args = {
        "missing": [tmp_path / "nope", "-o", out, "--source", "folder"],
        "missing_auto": [tmp_path / "nope", "-o", out],
        "empty_folder": [tmp_path, "-o", out],
        "output_is_file": [sim_folder, "-o", sim_folder / "000000.bin"],
        "output_is_input": [sim_folder, "-o", sim_folder],
        "raw_without_date": [tmp_path, "-o", out, "--source", "raw"],
        "ray_single_file": [sim_folder / "000000.bin", "-o", tmp_path / "x.bin", "--engine", "ray"],
        "ray_no_cluster": [sim_folder, "-o", out, "--engine", "ray", "--address", "127.0.0.1:1"],
    }[case]
    one_line_error(cli("upsample-scan", *args))


@pytest.mark.slow
def test_kitti_raw_and_bag_sources(cli, tmp_path, drive, sim_folder, reference):
    """The same scans as a KITTI raw drive (pykitti) and as a rosbag2 bag give the same files."""
    from msgs import wire
    from replay.bag import BagRecorder

    root = tmp_path / "raw"
    write_drive(drive, root)
    out = tmp_path / "out_raw"
    r = cli("upsample-scan", root, "-o", out, "--source", "raw", "--date", "2011_09_30", "--drive", "0001")
    assert r.returncode == 0, r.stderr
    assert outputs(out) == {f"{i:010d}.bin": reference[f"{i:06d}.bin"] for i in range(3)}
    out = tmp_path / "out_raw_auto"  # the drive folder alone: recognised as a KITTI raw drive
    r = cli("upsample-scan", root / "2011_09_30" / "2011_09_30_drive_0001_sync", "-o", out)
    assert r.returncode == 0, r.stderr
    assert outputs(out) == {f"{i:010d}.bin": reference[f"{i:06d}.bin"] for i in range(3)}

    bag = tmp_path / "drive_bag"
    with BagRecorder(bag) as rec:
        for i in range(3):
            pts = np.fromfile(sim_folder / f"{i:06d}.bin", np.float32).reshape(-1, 4)
            rec.write_frames(
                [bytes(f) for f in wire.encode(wire.TOPIC_POINTS, pts, seq=40 + i, stamp_ns=i)], log_time_ns=i + 1
            )
    out = tmp_path / "out_bag"
    r = cli("upsample-scan", bag, "-o", out)
    assert r.returncode == 0, r.stderr
    assert outputs(out) == reference  # bags: 000000.bin... in log order


def test_plan_workers():
    from pipeline.app.ray_engine import plan_workers

    assert plan_workers({"CPU": 2.0}, 10, 0, 1.0, -1) == (2, 0.0)
    assert plan_workers({"CPU": 16.0, "GPU": 2.0}, 10, 0, 1.0, -1) == (2, 1.0)
    assert plan_workers({"CPU": 16.0, "GPU": 1.0}, 10, 4, 1.0, -1) == (4, 0.25)
    assert plan_workers({"CPU": 8.0}, 3, 0, 1.0, -1) == (3, 0.0)  # never more actors than scans
    assert plan_workers({"CPU": 8.0, "GPU": 1.0}, 3, 2, 1.0, 0) == (2, 0)  # GPUs declined


@pytest.mark.slow
def test_ray_engine_is_bit_identical(cli, tmp_path, sim_folder, reference):
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install '.[ray]')")
    out = tmp_path / "out"
    r = cli("upsample-scan", sim_folder, "-o", out, "--engine", "ray", "--workers", "2")
    assert r.returncode == 0, r.stderr
    assert outputs(out) == reference
    m = json.loads((out / "manifest.json").read_text())
    assert (m["engine"], m["workers"], m["done"]) == ("ray", 2, 3)
    rows = list(csv.DictReader(open(out / "manifest.csv")))
    assert len({r_["worker"] for r_ in rows}) == 2  # both actors worked
    assert all(r_["worker"].split(":")[1] != str(os.getpid()) for r_ in rows)


@pytest.mark.slow
@pytest.mark.skipif(not (KITTI / "fov").is_dir(), reason="no ../shared KITTI dev scans")
def test_kitti_dev_scans_folder(cli, tmp_path):
    out = tmp_path / "out"
    r = cli("upsample-scan", KITTI / "fov", "-o", out)
    assert r.returncode == 0, r.stderr
    for src in sorted((KITTI / "fov").glob("*.bin")):
        single = tmp_path / f"single_{src.name}"
        assert cli("upsample-scan", src, "-o", single).returncode == 0
        assert (out / src.name).read_bytes() == single.read_bytes()
