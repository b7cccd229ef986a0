"""Issue 11, training on the user's own scans: datasets as --scans (.bin folder, KITTI raw and
odometry layouts, a bag; real KITTI files), range-dependent dropout, --mix, --init, the progress
bar, resumable runs (a run killed mid-way and resumed ends bit for bit where an uninterrupted
run ends), and one-line errors."""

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
import torch

from pipeline.app import cli
from pipeline.errors import InputError
from pipeline.method.scan.rangeimage import estimate_rings
from pipeline.training.scan_sources import frames_of, open_sources, pick
from pipeline.training.scan_train import ScanTrainConfig, decimate, parse_decimation, range_keep_probability, train_scan

REPO = Path(__file__).resolve().parents[1]
KITTI = REPO.parent / "shared" / "data" / "kitti"
FOV = [KITTI / "fov" / "000003.bin", KITTI / "fov" / "002155.bin"]
SHIPPED = REPO / "pipeline" / "models" / "sapcu_scan.pt"
needs_kitti = pytest.mark.skipif(not all(f.is_file() for f in FOV), reason="../shared KITTI dev scans absent")


def kitti_xyz(i=0) -> np.ndarray:
    return np.fromfile(FOV[i], dtype="<f4").reshape(-1, 4)[:, :3].astype(np.float64)


def tiny(tmp_path, **kw) -> ScanTrainConfig:
    """A few-step config on one real cropped KITTI scan: 2 decimations, 1 repeat, 1 thread."""
    base = dict(
        out=str(tmp_path / "run"),
        scenes=0,
        scans=(str(FOV[0]),),
        decimations=("beams:4", "range:4"),
        scan_repeats=1,
        seeds_per_episode=4000,
        steps=20,
        batch=256,
        ckpt_every=10,
        threads=1,
    )
    base.update(kw)
    return ScanTrainConfig(**base)


# ------------------------------------------------------------------------------ range dropout
def test_range_keep_probability_falls_with_range_and_keeps_1_in_m():
    r = np.random.default_rng(0).uniform(2, 50, 20000)
    for m in (2, 4, 8):
        p = range_keep_probability(r, m)
        assert p.mean() == pytest.approx(1 / m, rel=1e-9) and 0 <= p.min() and p.max() <= 1
        order = np.argsort(r)
        assert np.all(np.diff(p[order]) < 0)  # strictly falling with range
    for bad in ("range:1", "range", "beams:x", "ring:4", "random:0"):
        with pytest.raises(InputError):
            parse_decimation(bad)


@needs_kitti
def test_range_dropout_on_a_real_scan():
    xyz = kitti_xyz()
    keep = decimate(xyz, "range:4", np.random.default_rng(0), estimate_rings(xyz))
    assert np.all(np.diff(keep) > 0)  # scan order kept
    assert len(keep) == pytest.approx(len(xyz) / 4, rel=0.05)
    r = np.linalg.norm(xyz, axis=1)
    near, far = r <= np.quantile(r, 0.25), r >= np.quantile(r, 0.75)
    kept = np.zeros(len(xyz), bool)
    kept[keep] = True
    assert kept[near].mean() > 0.38 and kept[far].mean() < 0.12  # expected 0.44 and 0.06


# ------------------------------------------------------------------------------ datasets as --scans
@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """The two real cropped KITTI scans laid out as a .bin folder, a KITTI odometry sequence, a
    KITTI raw drive (calibration from the simulator's writer) and a rosbag2 bag."""
    if not all(f.is_file() for f in FOV):
        pytest.skip("../shared KITTI dev scans absent")
    from stream_helpers import small_sensor

    from msgs import wire
    from replay.bag import BagRecorder
    from replay.simulate import Drive, write_drive

    root = tmp_path_factory.mktemp("datasets")
    folder = root / "bins"
    folder.mkdir()
    seq = root / "odometry" / "sequences" / "07"
    (seq / "velodyne").mkdir(parents=True)
    for i, f in enumerate(FOV):
        shutil.copy(f, folder / f"{i:06d}.bin")
        shutil.copy(f, seq / "velodyne" / f"{i:06d}.bin")
    (seq / "times.txt").write_text("0.0\n0.1\n")
    p = "7.1e+02 0 6.0e+02 0 0 7.1e+02 1.8e+02 0 0 0 1 0"
    (seq / "calib.txt").write_text("".join(f"P{i}: {p}\n" for i in range(4)) + "Tr: 0 -1 0 0 0 0 -1 0 1 0 0 0\n")
    ddir = write_drive(Drive(n_frames=2, seed=3, sensor=small_sensor()), root / "raw")
    for i, f in enumerate(sorted((ddir / "velodyne_points" / "data").glob("*.bin"))):
        shutil.copy(FOV[i], f)  # real scans in the raw layout
    bag = root / "bag"
    with BagRecorder(bag) as rec:
        for i, f in enumerate(FOV):
            pts = np.fromfile(f, dtype="<f4").reshape(-1, 4)
            rec.write_frames(wire.encode("/velodyne_points", pts, seq=i, stamp_ns=i * 100_000_000), log_time_ns=i + 1)
    return dict(folder=folder, odometry=root / "odometry", sequence=seq, raw=ddir, raw_date=ddir.parent, bag=bag)


@pytest.mark.parametrize(
    "key, kind",
    [
        ("folder", "BinFolder"),
        ("odometry", "KittiOdometry"),
        ("sequence", "KittiOdometry"),
        ("raw", "KittiRaw"),
        ("raw_date", "KittiRaw"),
        ("bag", "Bag"),
    ],
)
def test_each_dataset_layout_reads_its_real_scans(datasets, key, kind):
    ((name, src),) = open_sources(str(datasets[key]))
    assert type(src).__name__ == kind
    got = list(frames_of(src, 0))
    assert [i for i, _, _ in got] == [0, 1]
    for (_, xyz, rings), f in zip(got, FOV):
        ref = np.fromfile(f, dtype="<f4").reshape(-1, 4)[:, :3]
        np.testing.assert_array_equal(xyz, ref.astype(np.float64))  # firing order and values kept
        assert rings is None  # KITTI layouts carry no ring column
    assert [i for i, _, _ in frames_of(src, 1)] == [0]


def test_pick_spreads_frames_evenly():
    assert (
        pick(100, 5).tolist() == [0, 25, 50, 74, 99]
        and pick(3, 0).tolist() == [0, 1, 2]
        and pick(3, 8).tolist() == [0, 1, 2]
    )


def test_training_on_four_kinds_of_dataset(datasets, tmp_path):
    cfg = tiny(
        tmp_path,
        scans=tuple(str(datasets[k]) for k in ("folder", "odometry", "raw", "bag")),
        decimations=("beams:4",),
        scan_frames=1,
        steps=5,
    )
    lines = []
    train_scan(cfg, log=lines.append)
    meta = json.loads((tmp_path / "run" / "config.json").read_text())
    assert meta["episodes"] == {"scans": 4, "streets": 0}  # one frame x one decimation per source
    assert sum("1/1 frames, 1 episodes" in l for l in lines) == 4


# ------------------------------------------------------------------------------ --mix, --init, progress
@pytest.mark.slow
@needs_kitti
def test_mix_sets_the_share_of_steps_on_scans(tmp_path):
    cfg = tiny(tmp_path, scenes=1, frames=1, decimations=("beams:4",), mix=0.25, steps=200)
    train_scan(cfg, log=lambda s: None)
    meta = json.loads((tmp_path / "run" / "config.json").read_text())
    assert meta["episodes"]["scans"] >= 1 and meta["episodes"]["streets"] >= 1
    n = meta["steps_per_source"]
    assert n["scans"] + n["streets"] == 200 and 30 <= n["scans"] <= 70  # binomial(200, 0.25): 50 +- 6


@needs_kitti
def test_init_fine_tunes_the_shipped_model(tmp_path, capsys):
    """From the shipped model the very first loss (before any update) is far below a random
    start's on the same seeds; the shipped file is read, never written. The progress bar is one
    stderr line redrawn with carriage returns."""
    before = SHIPPED.read_bytes()
    train_scan(tiny(tmp_path / "a", steps=1), log=lambda s: None)
    train_scan(tiny(tmp_path / "b", steps=12, init=str(SHIPPED)), log=lambda s: None, progress=True)
    err = capsys.readouterr().err
    first = [float(next(csv.DictReader(open(tmp_path / d / "run" / "loss.csv")))["displacement"]) for d in "ab"]
    assert first[1] < 0.5 * first[0], first
    assert "train-scan" in err and "\r" in err and "12/12" in err and err.count("\n") <= 2
    assert SHIPPED.read_bytes() == before
    model = torch.load(tmp_path / "b" / "run" / "model.pt", weights_only=True)
    assert model["meta"]["config"]["init"] == str(SHIPPED)


# ------------------------------------------------------------------------------ resume
def _sapcu(*args, **kw):
    env = dict(os.environ, PYTHONPATH=str(REPO / "tests"))
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline.app.cli", "train-scan", *map(str, args)],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


@pytest.mark.slow
@needs_kitti
def test_a_killed_run_resumes_to_the_same_model(tmp_path):
    args = [
        "--scenes",
        "0",
        "--scans",
        FOV[0],
        "--decimations",
        "beams:4",
        "range:4",
        "--scan-repeats",
        "1",
        "--steps",
        400,
        "--batch",
        256,
        "--ckpt-every",
        25,
        "--threads",
        1,
    ]
    full = _sapcu("--out", tmp_path / "full", *args)
    assert full.wait(300) == 0, full.stderr.read()
    run = tmp_path / "cut"
    cut = _sapcu("--out", run, *args)
    deadline = time.monotonic() + 120
    while not (run / "train.pt").exists() and cut.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.3)
    cut.send_signal(signal.SIGKILL)  # a crash: no handler runs
    cut.wait(30)
    step = torch.load(run / "train.pt", weights_only=False)["step"]
    assert 0 < step < 400 and not (run / "model.pt").exists()
    res = _sapcu("--out", run, *args, "--resume")
    out, err = res.communicate(timeout=300)
    assert res.returncode == 0, err
    assert f"resumed at step {step}" in out
    a = torch.load(tmp_path / "full" / "model.pt", weights_only=True)["net"]
    b = torch.load(run / "model.pt", weights_only=True)["net"]
    assert all(torch.equal(a[k], b[k]) for k in a)  # bit for bit the uninterrupted run's networks
    rows = lambda d: [r[:4] for r in csv.reader(open(d / "loss.csv"))]  # noqa: E731  (seconds differ)
    assert rows(run) == rows(tmp_path / "full")  # loss.csv continued, no step twice
    again = _sapcu("--out", run, *args[:-6], "--steps", 500, "--batch", 256, "--ckpt-every", 25, "--resume")
    _, err = again.communicate(timeout=120)
    assert again.returncode == 2 and "steps 400 (now 500)" in err and err.count("\n") == 1


# ------------------------------------------------------------------------------ bad input: one line, exit 2
@pytest.mark.parametrize(
    "args, message",
    [
        (["--scans", "/nonexistent/scans"], "no such file or folder"),
        (["--scans", str(REPO / "pipeline")], "no scan files"),
        (["--scans", str(REPO / "README.md")], "nor a bag"),
        (["--decimations", "beams:4", "rings:2"], "decimation 'rings:2'"),
        (["--mix", "1.5"], "--mix must be within 0..1"),
        (["--mix", "0.5"], "draws from --scans, but none are given"),
        (["--init", str(REPO / "README.md")], "not a sapcu scan model"),
        (["--resume"], "no checkpoint to continue"),
        (["--scenes", "0"], "nothing to train on"),
    ],
)
def test_bad_input_is_one_line_exit_2(tmp_path, capsys, args, message):
    rc = cli.main(["train-scan", "--out", str(tmp_path / "run"), "--steps", "1", *args])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and err.count("\n") == 1, err
