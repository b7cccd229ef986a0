"""replay.datasets.open_path: the one resolver from a path (and --source/--date/--drive/--sequence)
to replay dataloaders, behind `sapcu replay`, `sapcu upsample-scan DATASET` and `sapcu train-scan
--scans`. Every layout it recognises from the path alone, the explicit sources, the one-line
errors, and .bin folders that ignore hidden temporaries (dataset_job's .NAME.part.bin)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from stream_helpers import small_sensor

from pipeline.errors import InputError
from replay.datasets import (
    Bag,
    BinFile,
    BinFolder,
    KittiOdometry,
    KittiRaw,
    open_one,
    open_path,
    scan_files,
)
from replay.simulate import Drive, write_drive


def _odometry_sequence(seq: Path, scans: list[Path]) -> None:
    (seq / "velodyne").mkdir(parents=True)
    for i, f in enumerate(scans):
        shutil.copy(f, seq / "velodyne" / f"{i:06d}.bin")
    (seq / "times.txt").write_text("".join(f"{i / 10}\n" for i in range(len(scans))))
    p = "7.1e+02 0 6.0e+02 0 0 7.1e+02 1.8e+02 0 0 0 1 0"
    (seq / "calib.txt").write_text("".join(f"P{i}: {p}\n" for i in range(4)) + "Tr: 0 -1 0 0 0 0 -1 0 1 0 0 0\n")


@pytest.fixture(scope="module")
def layouts(tmp_path_factory):
    """Two simulated scans in every layout: .bin folder, one .bin file, KITTI raw drive (two
    drives under one date), KITTI odometry (two sequences), rosbag2 bag folder and .mcap file."""
    from msgs import wire
    from replay.bag import BagRecorder

    root = tmp_path_factory.mktemp("layouts")
    drive = Drive(n_frames=2, seed=3, sensor=small_sensor())
    ddir = write_drive(drive, root / "raw", date="2011_09_26", drive_id="0001")
    write_drive(Drive(n_frames=2, seed=4, sensor=small_sensor()), root / "raw", date="2011_09_26", drive_id="0002")
    scans = sorted((ddir / "velodyne_points" / "data").glob("*.bin"))
    folder = root / "bins"
    folder.mkdir()
    for i, f in enumerate(scans):
        shutil.copy(f, folder / f"{i:06d}.bin")
    _odometry_sequence(root / "odometry" / "sequences" / "00", scans)
    _odometry_sequence(root / "odometry" / "sequences" / "07", scans)
    bag = root / "bag"
    with BagRecorder(bag) as rec:
        for i, f in enumerate(scans):
            pts = np.fromfile(f, dtype="<f4").reshape(-1, 4)
            rec.write_frames(wire.encode(wire.TOPIC_POINTS, pts, seq=i, stamp_ns=i), log_time_ns=i + 1)
    mcap = next(bag.glob("*.mcap"))
    return dict(
        root=root,
        scans=scans,
        folder=folder,
        file=folder / "000001.bin",
        raw=ddir,
        raw_date=ddir.parent,
        sequence=root / "odometry" / "sequences" / "07",
        odometry=root / "odometry",
        bag=bag,
        mcap=mcap,
    )


@pytest.mark.parametrize(
    "key, kinds, names",
    [
        ("folder", ["BinFolder"], ["folder {folder}"]),
        ("file", ["BinFile"], ["{file}"]),
        ("bag", ["Bag"], ["bag {bag}"]),
        ("mcap", ["Bag"], ["bag {mcap}"]),
        ("raw", ["KittiRaw"], ["KITTI raw 2011_09_26 drive 0001"]),
        ("raw_date", ["KittiRaw", "KittiRaw"], ["KITTI raw 2011_09_26 drive 0001", "KITTI raw 2011_09_26 drive 0002"]),
        ("sequence", ["KittiOdometry"], ["KITTI odometry sequence 07"]),
        ("odometry", ["KittiOdometry", "KittiOdometry"], ["KITTI odometry sequence 00", "KITTI odometry sequence 07"]),
    ],
)
def test_auto_detects_each_layout(layouts, key, kinds, names):
    found = open_path(layouts[key])
    assert [type(ds).__name__ for _, ds in found] == kinds
    assert [n for n, _ in found] == [n.format(**layouts) for n in names]
    ref = [np.fromfile(f, dtype="<f4").reshape(-1, 4) for f in layouts["scans"]]
    if key == "file":
        ref = ref[1:]
    ds = found[0][1]
    assert len(ds) == len(ref)
    for frame, want in zip(ds, ref):
        np.testing.assert_array_equal(frame.points, want)


def test_explicit_sources_and_their_options(layouts):
    """--source/--date/--drive/--sequence under a KITTI root, as replay and upsample-scan give them;
    with --date/--drive (--sequence) "auto" means raw (odometry)."""
    from msgs import wire

    raw_root, odo_root = layouts["raw_date"].parent, layouts["odometry"]
    for raw, odometry in (("raw", "odometry"), ("auto", "auto")):
        ((name, ds),) = open_path(raw_root, raw, date="2011_09_26", drive="0002")
        assert isinstance(ds, KittiRaw) and name == "KITTI raw 2011_09_26 drive 0002"
        ((name, ds),) = open_path(odo_root, odometry, sequence="00")
        assert isinstance(ds, KittiOdometry) and name == "KITTI odometry sequence 00"
    assert isinstance(open_one(layouts["folder"], "folder", rate_hz=5.0), BinFolder)
    assert open_one(layouts["folder"], "folder", rate_hz=5.0).frame(1).stamp_ns == 200_000_000
    assert isinstance(open_one(layouts["bag"], "bag", bag_topics=[wire.TOPIC_POINTS]), Bag)


@pytest.mark.parametrize(
    "args, kw, message",
    [
        (["{root}/nope"], {}, "{root}/nope: no such file or folder"),
        (["{root}/nope"], {"label": "--scans"}, "--scans {root}/nope: no such file or folder"),
        (["{root}/raw/2011_09_26/calib_cam_to_cam.txt"], {}, "nor a bag (.mcap/.db3)"),
        (["{root}/empty"], {}, "{root}/empty: a folder with no scan files, bag, KITTI raw drive or odometry sequence"),
        (["{root}/odo_empty"], {}, "odo_empty/sequences holds no <seq>/velodyne folder"),
        (
            ["{root}", "raw"],
            {"date": "2011_09_26"},
            "--source raw needs --date (e.g. 2011_09_26) and --drive (e.g. 0001)",
        ),
        (["{root}", "odometry"], {}, "--source odometry needs --sequence (e.g. 00)"),
        (["{root}/nope", "folder"], {}, "{root}/nope is not a folder of scan files"),
        (["{root}", "sim"], {}, "unknown --source 'sim'"),
    ],
)
def test_errors_are_one_line_input_errors(layouts, args, kw, message):
    root = layouts["root"]
    (root / "empty").mkdir(exist_ok=True)
    (root / "odo_empty" / "sequences" / "00").mkdir(parents=True, exist_ok=True)
    with pytest.raises(InputError) as err:
        open_path(*[a.format(root=root) for a in args], **kw)
    assert message.format(root=root) in str(err.value) and "\n" not in str(err.value)


def test_open_one_refuses_a_path_of_several_datasets(layouts):
    assert isinstance(open_one(layouts["raw"]), KittiRaw)
    with pytest.raises(
        InputError,
        match=r"holds 2 datasets \(KITTI raw 2011_09_26 drive 0001, KITTI raw "
        r"2011_09_26 drive 0002\); give one of their folders",
    ):
        open_one(layouts["raw_date"])


def test_the_three_commands_resolve_through_open_path(layouts, monkeypatch):
    """replay's open_dataset, upsample-scan's open_scan_dataset and train-scan's open_sources
    give the same dataloaders as open_path."""
    from argparse import Namespace

    from pipeline.app.dataset_job import open_scan_dataset
    from pipeline.training.scan_sources import open_sources
    from replay.datasets import open_dataset

    args = Namespace(
        source="raw",
        path=str(layouts["raw_date"].parent),
        date="2011_09_26",
        drive="0001",
        sequence="",
        bag_topics=None,
        rate=0.0,
    )
    a, b = open_dataset(args), open_scan_dataset(str(layouts["raw"]))
    ((_, c),) = open_sources(str(layouts["raw"]))
    assert a.raw.velo_files == b.raw.velo_files == c.raw.velo_files
    with pytest.raises(InputError, match="--source folder needs --path"):
        open_dataset(Namespace(source="folder", path="", rate=0.0))


def test_bin_folder_ignores_hidden_temporaries(tmp_path, layouts):
    """A folder an upsample-scan run writes (or was killed writing) holds .NAME.part.bin
    temporaries: they are neither scans of a BinFolder nor what makes a folder a .bin folder."""
    folder = tmp_path / "out"
    folder.mkdir()
    (folder / ".000001.part.bin").write_bytes(b"\0" * 20)  # torn: not a whole KITTI point
    with pytest.raises(InputError, match="holds no scan files"):
        BinFolder(str(folder))
    with pytest.raises(InputError, match="a folder with no scan files"):
        open_path(folder)
    shutil.copy(layouts["scans"][0], folder / "000000.bin")
    ds = BinFolder(str(folder))
    assert ds.files == [str(folder / "000000.bin")] == scan_files(folder)
    assert [len(f.points) for f in ds] == [len(np.fromfile(layouts["scans"][0], "<f4")) // 4]
    ((_, auto),) = open_path(folder)
    assert auto.files == ds.files


def test_bin_file_is_one_frame(layouts):
    ds = BinFile(str(layouts["file"]))
    assert len(ds) == 1 and ds.files == [str(layouts["file"])]
    with pytest.raises(InputError, match="is not a scan file"):
        BinFile(str(layouts["folder"]))
