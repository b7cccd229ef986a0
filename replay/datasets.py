"""Dataloaders behind one interface: `len(ds)`, `ds.frame(i) -> Frame`, `ds.iter(start, stop)`.

Formats: KITTI raw drives (pykitti.raw), KITTI odometry sequences (pykitti.odometry), plain
folders of scan files (KITTI .bin, nuScenes .pcd.bin, PCD: replay/scanfiles.py; stamps from a
given rate) or one such file, rosbag2 bags (PointCloud2, any fields), and the simulated drive
(replay/simulate.py). Every frame's points are named by its fields: x, y, z, intensity (0..1),
and ring / time where the data carries them (`Frame.scan()`, `Frame.rings()`).

`open_path` is the one place a path (and --source/--date/--drive/--sequence) becomes dataloaders:
`sapcu replay` (through `open_dataset`), `sapcu upsample-scan DATASET` (pipeline/app/dataset_job.py)
and `sapcu train-scan --scans` (pipeline/training/scan_sources.py) all go through it.
"""

from __future__ import annotations

import datetime as dt
import os
import re
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from replay.frame import Frame
from replay.scanfiles import SCAN_SUFFIXES, is_scan_file, read_scan, scan_suffix

_EPOCH = dt.datetime(1970, 1, 1)

SOURCES = ("auto", "folder", "raw", "odometry", "bag")  # what open_path reads ("sim" is not a path)
BAG_SUFFIXES = (".mcap", ".db3")
RAW_DRIVE = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_(\d{4})_(sync|extract)$")


class Dataset:
    """Base: subclasses set self.n and implement frame(i).

    recorded_topics: the topics the source recorded its frames on (a bag's PointCloud2 topics);
    () for sources without one. `sapcu replay` publishes on the one of them unless --topic is
    given (replay.replay.publish_topic)."""

    n: int = 0
    recorded_topics: tuple[str, ...] = ()

    def __len__(self) -> int:
        return self.n

    def frame(self, i: int) -> Frame:  # pragma: no cover - abstract
        raise NotImplementedError

    def iter(self, start: int = 0, stop: int | None = None):
        stop = self.n if stop is None else min(stop, self.n)
        if not 0 <= start < max(stop, 1) or start >= self.n:
            raise InputError(f"start index {start} is outside the {self.n} frames (stop {stop})")
        for i in range(start, stop):
            yield self.frame(i)

    def __iter__(self):
        return self.iter()


def scan_frame(path: str, stamp_ns: int, index: int) -> Frame:
    """The Frame of one scan file of any format (replay/scanfiles.py, told by its suffix)."""
    scan = read_scan(path)
    return Frame(scan.points, stamp_ns, index, scan.fields, rings_from=scan.rings_from)


class KittiRaw(Dataset):
    """A KITTI raw drive: <root>/<date>/<date>_drive_<drive>_sync (pykitti.raw).

    Stamps come from velodyne_points/timestamps.txt (nanoseconds) when present, else pykitti's
    oxts timestamps (microseconds).
    """

    def __init__(self, root: str, date: str, drive: str):
        import pykitti

        try:
            self.raw = pykitti.raw(str(root), date, drive)
        except (FileNotFoundError, KeyError, ValueError) as exc:
            raise InputError(f"cannot read KITTI raw drive {date} {drive} under {root}: {exc}") from None
        self.n = len(self.raw.velo_files)
        if self.n == 0:
            raise InputError(f"KITTI raw drive {date} {drive} under {root} has no velodyne .bin files")
        velo_ts = Path(self.raw.data_path) / "velodyne_points" / "timestamps.txt"
        if velo_ts.is_file():
            lines = [l for l in velo_ts.read_text().splitlines() if l.strip()]
            self.stamps = [_parse_kitti_time(l) for l in lines]
        else:
            self.stamps = [int((t - _EPOCH).total_seconds() * 1e6) * 1000 for t in self.raw.timestamps]
        if len(self.stamps) < self.n:
            raise InputError(f"{velo_ts}: {len(self.stamps)} timestamps for {self.n} scans")

    def frame(self, i: int) -> Frame:
        return scan_frame(self.raw.velo_files[i], self.stamps[i], i)


def _parse_kitti_time(line: str) -> int:
    """'2011-09-26 13:02:25.964389445' -> int ns since the epoch (UTC), nanoseconds kept."""
    try:
        day, frac = line.strip().split(".")
        secs = dt.datetime.strptime(day, "%Y-%m-%d %H:%M:%S").replace(tzinfo=dt.UTC).timestamp()
        return int(secs) * 1_000_000_000 + int(frac.ljust(9, "0")[:9])
    except ValueError:
        raise InputError(f"bad KITTI timestamp {line.strip()!r}") from None


class KittiOdometry(Dataset):
    """A KITTI odometry sequence: <root>/sequences/<seq>/velodyne/*.bin + times.txt (pykitti)."""

    def __init__(self, root: str, sequence: str):
        import pykitti

        try:
            self.odo = pykitti.odometry(str(root), sequence)
        except (FileNotFoundError, KeyError, ValueError) as exc:
            raise InputError(f"cannot read KITTI odometry sequence {sequence} under {root}: {exc}") from None
        self.n = len(self.odo.velo_files)
        if self.n == 0:
            raise InputError(f"odometry sequence {sequence} under {root} has no velodyne .bin files")
        self.stamps = [int(round(t.total_seconds() * 1e9)) for t in self.odo.timestamps]

    def frame(self, i: int) -> Frame:
        return scan_frame(self.odo.velo_files[i], self.stamps[i], i)


def scan_files(folder: str | os.PathLike) -> list[str]:
    """The scan files of a folder (KITTI .bin, nuScenes .pcd.bin, .pcd), sorted by name; hidden
    files (a writer's temporary .NAME.part.bin, which pathlib's glob matches unlike a shell's)
    are not scans."""
    return sorted(str(p) for p in Path(folder).iterdir() if p.is_file() and is_scan_file(p))


class BinFolder(Dataset):
    """A plain folder of scan files (replay/scanfiles.py: KITTI .bin, nuScenes .pcd.bin, .pcd),
    sorted by name; stamps i / rate_hz from start_ns."""

    def __init__(self, folder: str, rate_hz: float = 10.0, start_ns: int = 0):
        if not Path(folder).is_dir():
            raise InputError(f"{folder} is not a folder of scan files")
        self._set(scan_files(folder), rate_hz, start_ns)
        if self.n == 0:
            raise InputError(f"{folder} holds no scan files ({', '.join(SCAN_SUFFIXES)})")

    def _set(self, files: list[str], rate_hz: float, start_ns: int) -> None:
        if not rate_hz > 0:
            raise InputError(f"--rate must be > 0 Hz, got {rate_hz}")
        self.files, self.n = files, len(files)
        self.rate_hz, self.start_ns = rate_hz, start_ns

    def frame(self, i: int) -> Frame:
        return scan_frame(self.files[i], self.start_ns + int(round(i * 1e9 / self.rate_hz)), i)


class BinFile(BinFolder):
    """One scan file (any format of replay/scanfiles.py) as a one-frame dataset (stamp start_ns)."""

    def __init__(self, path: str, rate_hz: float = 10.0, start_ns: int = 0):
        if not Path(path).is_file() or scan_suffix(path) is None:
            raise InputError(f"{path} is not a scan file ({', '.join(SCAN_SUFFIXES)})")
        self._set([str(path)], rate_hz, start_ns)


class SimDrive(Dataset):
    """The simulated drive, generated in memory frame by frame (replay/simulate.py)."""

    def __init__(self, drive):
        self.drive = drive
        self.n = drive.n_frames

    def frame(self, i: int) -> Frame:
        return Frame(self.drive.scan(i), self.drive.stamp_ns(i), i)


class Bag(Dataset):
    """PointCloud2 messages of a rosbag2 bag (replay/bag.py), in log-time order, streamed."""

    def __init__(self, path: str, topics: list[str] | None = None):
        from replay.bag import bag_index

        self.path, self.topics = path, topics
        counts, _ = bag_index(path, topics)
        self.n, self.recorded_topics = sum(counts.values()), tuple(sorted(counts))
        if self.n == 0:
            raise InputError(f"{path} holds no PointCloud2 messages" + (f" on {topics}" if topics else ""))

    def iter(self, start: int = 0, stop: int | None = None):
        from replay.bag import iter_bag

        if not 0 <= start < self.n:
            raise InputError(f"start index {start} is outside the {self.n} messages")
        return iter_bag(self.path, self.topics, start, stop)

    def frame(self, i: int) -> Frame:
        return next(iter(self.iter(i, i + 1)))


def is_bag(path: str | os.PathLike) -> bool:
    """A rosbag2 bag: an .mcap/.db3 file, or a folder holding metadata.yaml or such files."""
    p = Path(path)
    if p.is_file():
        return p.suffix.lower() in BAG_SUFFIXES
    return (p / "metadata.yaml").is_file() or any(p.glob("*.mcap")) or any(p.glob("*.db3"))


def open_path(
    path: str | os.PathLike,
    source: str = "auto",
    date: str = "",
    drive: str = "",
    sequence: str = "",
    bag_topics: list[str] | None = None,
    rate_hz: float = 10.0,
    label: str = "",
) -> list[tuple[str, Dataset]]:
    """[(a name for messages, a Dataset)] that `path` names: one entry, or one per drive / sequence
    when the path is a KITTI raw date folder or an odometry root.

    source "auto" recognises the layout from the path alone:

    * a scan file (KITTI ``.bin``, nuScenes ``.pcd.bin``, ``.pcd``; replay/scanfiles.py):
      that one scan (`BinFile`);
    * a rosbag2 bag (an .mcap / .db3 file, or a folder holding metadata.yaml / .mcap / .db3):
      its PointCloud2 messages on bag_topics (`Bag`);
    * a KITTI raw drive folder ``<root>/<date>/<date>_drive_<id>_sync`` (`KittiRaw`, pykitti.raw;
      needs the drive's calibration files), or a date folder holding such drives: every drive;
    * a KITTI odometry sequence folder ``<root>/sequences/<seq>`` (`KittiOdometry`), or an odometry
      root holding ``sequences/``: every sequence;
    * any other folder of (non-hidden) scan files (`BinFolder`, stamps from rate_hz).

    With --date/--drive (or --sequence) "auto" means "raw" (or "odometry"). An explicit source
    ("folder", "raw" with date and drive under the KITTI root `path`, "odometry" with sequence,
    "bag") opens that dataloader, which reports what is wrong with the path. Errors are one-line
    InputErrors; label (e.g. "--scans") prefixes the path in those of the auto-detection.
    """
    where = f"{label} {path}" if label else str(path)
    if source == "auto" and (date or drive):
        source = "raw"
    elif source == "auto" and sequence:
        source = "odometry"
    if source == "folder":
        return [(f"folder {path}", BinFolder(str(path), rate_hz))]
    if source == "raw":
        if not (date and drive):
            raise InputError("--source raw needs --date (e.g. 2011_09_26) and --drive (e.g. 0001)")
        return [(f"KITTI raw {date} drive {drive}", KittiRaw(str(path), date, drive))]
    if source == "odometry":
        if not sequence:
            raise InputError("--source odometry needs --sequence (e.g. 00)")
        return [(f"KITTI odometry sequence {sequence}", KittiOdometry(str(path), sequence))]
    if source == "bag":
        return [(f"bag {path}", Bag(str(path), bag_topics))]
    if source != "auto":
        raise InputError(f"unknown --source {source!r}")

    p = Path(path)
    if not p.exists():
        raise InputError(f"{where}: no such file or folder")
    if p.is_file() and scan_suffix(p):
        return [(str(p), BinFile(str(p), rate_hz))]
    if is_bag(p):
        return open_path(p, "bag", bag_topics=bag_topics)
    if p.is_file():
        raise InputError(f"{where}: not a scan file ({', '.join(SCAN_SUFFIXES)}) nor a bag (.mcap/.db3)")
    m = RAW_DRIVE.match(p.name)
    if m and m.group(1) == p.parent.name:
        return open_path(p.parent.parent, "raw", date=m.group(1), drive=m.group(2))
    drives = sorted(d for d in p.iterdir() if d.is_dir() and (dm := RAW_DRIVE.match(d.name)) and dm.group(1) == p.name)
    if drives:
        return [s for d in drives for s in open_path(d, label=label)]
    if p.parent.name == "sequences" and (p / "velodyne").is_dir():
        return open_path(p.parent.parent, "odometry", sequence=p.name)
    if (p / "sequences").is_dir():
        seqs = sorted(d for d in (p / "sequences").iterdir() if (d / "velodyne").is_dir())
        if not seqs:
            raise InputError(f"{where}: {p / 'sequences'} holds no <seq>/velodyne folder")
        return [s for d in seqs for s in open_path(d, label=label)]
    if scan_files(p):
        return open_path(p, "folder", rate_hz=rate_hz)
    raise InputError(f"{where}: a folder with no scan files, bag, KITTI raw drive or odometry sequence")


def open_one(
    path: str | os.PathLike,
    source: str = "auto",
    date: str = "",
    drive: str = "",
    sequence: str = "",
    bag_topics: list[str] | None = None,
    rate_hz: float = 10.0,
    label: str = "",
) -> Dataset:
    """open_path for commands that take one dataset: a path naming several (a KITTI raw date
    folder with several drives, an odometry root with several sequences) is a one-line InputError
    naming them."""
    found = open_path(path, source, date, drive, sequence, bag_topics, rate_hz, label)
    if len(found) > 1:
        where = f"{label} {path}" if label else str(path)
        names = ", ".join(name for name, _ in found)
        raise InputError(f"{where} holds {len(found)} datasets ({names}); give one of their folders")
    return found[0][1]


def open_dataset(args) -> Dataset:
    """The dataset an argparse namespace names (`sapcu replay`; see replay/commands.py for the
    options): the simulated drive, or open_one of --path with --source and its options."""
    src = args.source
    if src == "sim":
        from replay.simulate import Drive

        return SimDrive(Drive(n_frames=args.frames, seed=args.seed, sensor=sim_sensor(args)))
    if src in SOURCES and not args.path:
        raise InputError(f"--source {src} needs --path")
    return open_one(args.path, src, args.date, args.drive, args.sequence, args.bag_topics, args.rate or 10.0)


def sim_sensor(args):
    """The simulator's Sensor from CLI options: the --sensor profile (replay.sensors.SENSORS),
    --beams lasers spread over its elevation range (0: the profile's own), --azimuth-step
    (0: the profile's), the azimuth window and max range."""
    from replay.sensors import DEFAULT_SENSOR, SENSORS, sensor_profile

    name = getattr(args, "sensor", "") or DEFAULT_SENSOR
    if name not in SENSORS:
        raise InputError(f"unknown --sensor {name!r}; use one of {', '.join(SENSORS)}")
    el = SENSORS[name]["elevations_deg"]
    if args.beams and args.beams != len(el):
        if not 1 <= args.beams <= 128:
            raise InputError(f"--beams must be 1..128, got {args.beams}")
        el = list(np.linspace(el[0], el[-1], args.beams).round(4))
    step = args.azimuth_step or SENSORS[name]["azimuth_step_deg"]
    if not step > 0:
        raise InputError(f"--azimuth-step must be > 0 degrees, got {args.azimuth_step}")
    fov = tuple(args.sim_fov) if args.sim_fov else (-180.0, 180.0)
    return sensor_profile(name, elevations_deg=el, azimuth_step_deg=step, fov_deg=fov, max_range=args.sim_max_range)
