"""`sapcu upsample-scan DATASET -o FOLDER`: every scan of a dataset, one KITTI .bin each.

The dataset is any of replay/datasets.py's dataloaders (KITTI raw drive, KITTI odometry sequence,
folder of .bin scans, rosbag2 bag); each scan goes through the same entry as the single-file
command, `ScanUpsampler` (pipeline/app/scan_worker.py).

Output folder:

    <name>.bin      one per scan, KITTI layout (N x 4 little-endian float32: x, y, z metres,
                    reflectance), named after its input file (bags: the message index, 000000.bin)
    manifest.csv    one row per finished scan, appended as it finishes: index, name, input and
                    output point counts, seconds spent upsampling, the worker that did it
    manifest.json   the run: counts, seconds, scans/s, failed scans and why, the options

Resumable: a scan whose .bin exists is skipped. A .bin only ever appears by an atomic rename of a
complete, fsynced temporary file (.NAME.part.bin), so a killed run leaves no half file that
counts as done; leftovers of a killed run are removed on the next start.

Engines: "local" (this process, one model load) or "ray" (pipeline/app/ray_engine.py: one actor per
worker, one model load each). Both write through `ScanWriter` in the driver, so the files are
the same bytes whatever the engine (tests/test_dataset_job.py compares them).
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from pipeline.app.scan_worker import ScanUpsampler, read_error
from pipeline.errors import InputError
from pipeline.method.common.config import ScanConfig

MANIFEST_CSV = "manifest.csv"
MANIFEST_JSON = "manifest.json"
CSV_FIELDS = ("index", "name", "input_points", "output_points", "seconds", "worker")
ENGINES = ("local", "ray")  # this process; Ray actors (pipeline/app/ray_engine.py)
SOURCES = ("auto", "file", "folder", "raw", "odometry", "bag")  # replay.datasets.SOURCES + "file": one scan


# --------------------------------------------------------------------------------------------
# Inputs


def is_dataset_input(path: str, source: str = "auto") -> bool:
    """True when `path` (with --source) names a dataset rather than one scan file: a folder, a
    bag file, or a missing path that is not a scan file name (replay.datasets.open_path says why)."""
    if source not in ("auto", "file"):
        return True
    if source == "file":
        return False
    from pipeline.method.common.io import FORMATS
    from replay.datasets import BAG_SUFFIXES

    p = Path(path)
    if not p.exists() and p.suffix.lower() not in FORMATS:
        return True  # a missing folder: say so, not "unknown point-cloud format"
    return p.is_dir() or p.suffix.lower() in BAG_SUFFIXES


def open_scan_dataset(
    path: str,
    source: str = "auto",
    date: str = "",
    drive: str = "",
    sequence: str = "",
    bag_topics: list[str] | None = None,
):
    """The one replay dataloader (replay/datasets.py) that `path` names: `open_one`, the layout
    recognised from the path unless --source says it (see replay.datasets.open_path)."""
    from replay.datasets import open_one

    return open_one(path, source, date, drive, sequence, bag_topics)


def input_files(ds) -> list[str] | None:
    """The .bin file of every scan of ds (folders, KITTI raw/odometry), None for a bag."""
    files = getattr(ds, "files", None)
    for attr in ("raw", "odo"):
        if files is None and hasattr(ds, attr):
            files = getattr(ds, attr).velo_files
    return None if files is None else list(files)


def scan_names(ds) -> list[str]:
    """Output file name per scan of ds: the input .bin's name, or NNNNNN.bin (bags: log order)."""
    files = input_files(ds)
    if files is not None:
        names = [Path(f).stem + ".bin" for f in files]
        if len(set(names)) == len(names):
            return names
    return [f"{i:06d}.bin" for i in range(len(ds))]


def iter_scans(ds, indices: list[int]):
    """(index, scan (N, 4) float32 or None, its rings from the data (N,) or None, error line or
    None) for each wanted index, in order (`replay.frame.Frame.scan`, `.rings`). A bag is
    streamed once (its messages cannot be seeked); files are read one by one."""
    from replay.datasets import Bag

    if not indices:
        return
    if isinstance(ds, Bag):
        wanted, last = set(indices), indices[0] - 1
        try:
            for i, frame in enumerate(ds.iter(indices[0]), start=indices[0]):
                last = i
                if i in wanted:
                    yield i, frame.scan(), frame.rings(), None
        except InputError as exc:  # a bag cannot be read past a broken message: the rest fails with it
            for i in indices:
                if i > last:
                    yield i, None, None, f"bag unreadable from message {last + 1} on: {exc}"
        return
    for i in indices:
        try:
            frame = ds.frame(i)
        except InputError as exc:
            yield i, None, None, str(exc)
        except OSError as exc:
            yield i, None, None, f"{getattr(exc, 'filename', '') or 'scan'}: cannot read ({exc.strerror or exc})"
        else:
            yield i, frame.scan(), frame.rings(), None


# --------------------------------------------------------------------------------------------
# Outputs


class ScanWriter:
    """The output folder: atomic .bin files, the append-only manifest.csv, resume bookkeeping."""

    def __init__(self, out: str | os.PathLike):
        self.out = Path(out)
        if self.out.exists() and not self.out.is_dir():
            raise InputError(f"{out}: exists and is not a folder (a dataset's output is a folder)")
        try:
            self.out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"{out}: cannot create the output folder ({exc.strerror or exc})") from None
        for stale in self.out.glob(".*.part.bin"):  # a killed run's unfinished file
            stale.unlink(missing_ok=True)
        self.rows: dict[str, dict] = self._read_rows()
        self._rewrite_csv()  # drops a torn last line of a killed run
        self._csv = open(self.out / MANIFEST_CSV, "a", newline="")

    def done(self, name: str) -> bool:
        return (self.out / name).is_file()

    def recover_row(self, index: int, name: str) -> None:
        """A finished .bin without its manifest row (killed between the two): rebuild the row."""
        if name not in self.rows:
            self._append(
                {
                    "index": index,
                    "name": name,
                    "input_points": "",
                    "output_points": (self.out / name).stat().st_size // 16,
                    "seconds": "",
                    "worker": "",
                }
            )

    def write(self, index: int, name: str, points: np.ndarray, input_points: int, seconds: float, worker: str) -> None:
        """points (M, 4) float32 -> NAME.bin (fsynced temporary, then renamed), then its row."""
        final, tmp = self.out / name, self.out / f".{Path(name).stem}.part.bin"
        data = np.ascontiguousarray(points, dtype="<f4")
        if data.ndim != 2 or data.shape[1] != 4:
            raise ValueError(f"expected (M, 4) points, got {data.shape}")
        try:
            with open(tmp, "wb") as f:
                data.tofile(f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, final)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise InputError(f"{final}: cannot write ({exc.strerror or exc})") from None
        self._append(
            {
                "index": index,
                "name": name,
                "input_points": input_points,
                "output_points": len(data),
                "seconds": f"{seconds:.4f}",
                "worker": worker,
            }
        )

    def write_summary(self, summary: dict) -> Path:
        path = self.out / MANIFEST_JSON
        tmp = self.out / f".{MANIFEST_JSON}.part"
        tmp.write_text(json.dumps(summary, indent=1))
        os.replace(tmp, path)
        return path

    def close(self) -> None:
        self._csv.close()

    def _append(self, row: dict) -> None:
        self.rows[row["name"]] = row
        csv.DictWriter(self._csv, CSV_FIELDS).writerow(row)
        self._csv.flush()

    def _read_rows(self) -> dict[str, dict]:
        path = self.out / MANIFEST_CSV
        if not path.is_file():
            return {}
        rows = {}
        with open(path, newline="") as f:
            for row in csv.DictReader(f):
                # a row is kept only if complete and its file is there
                if None in row.values() or len(row) != len(CSV_FIELDS) or not row.get("name"):
                    continue
                if (self.out / row["name"]).is_file():
                    rows[row["name"]] = row
        return rows

    def _rewrite_csv(self) -> None:
        tmp = self.out / f".{MANIFEST_CSV}.part"
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, CSV_FIELDS)
            w.writeheader()
            w.writerows(self.rows.values())
        os.replace(tmp, self.out / MANIFEST_CSV)


# --------------------------------------------------------------------------------------------
# The job


@dataclass
class JobOptions:
    """What `sapcu upsample-scan DATASET -o FOLDER` was asked to do."""

    engine: str = "local"  # one of ENGINES
    workers: int = 0  # Ray actors (0 = one per CPU of the cluster, or per GPU when it has GPUs)
    address: str = ""  # Ray cluster address ("" = start a local Ray)
    cpus_per_worker: float = 1.0  # Ray CPUs an actor reserves
    gpus_per_worker: float = -1.0  # Ray GPUs an actor reserves (-1 = 1 when the cluster has a GPU each, else 0)
    threads: int = 0  # torch threads per worker (0 = default: all cores locally, Ray's OMP_NUM_THREADS)
    model: str | None = None
    progress: bool = True


@dataclass
class JobSummary:
    scans: int = 0
    done: int = 0  # upsampled in this run
    skipped: int = 0  # already in the output folder
    failed: list[dict] = field(default_factory=list)
    input_points: int = 0  # of the scans done in this run
    output_points: int = 0
    seconds_wall: float = 0.0  # this run, worker start and model loads included
    seconds_upsample: float = 0.0  # summed over workers
    scans_per_s: float = 0.0  # done / seconds_wall


def check_resume_config(out: str | os.PathLike, config: dict) -> None:
    """Refuse to resume into a folder whose manifest.json was made with other options (rate,
    seeding, region, seed, model): its finished scans would be skipped and mixed with new ones."""
    path = Path(out) / MANIFEST_JSON
    if not path.is_file():
        return
    try:
        before = json.loads(path.read_text()).get("config")
    except (ValueError, OSError, AttributeError):
        return  # unreadable: the .bin files still decide
    if isinstance(before, dict):
        before = {k: tuple(v) if isinstance(v, list) else v for k, v in before.items()}
        diff = [f"{k} {before.get(k)!r} -> {v!r}" for k, v in config.items() if before.get(k) != v]
        if diff:
            raise InputError(
                f"{out} holds scans made with other options ({'; '.join(diff)}); "
                "give another output folder, or the same options to resume"
            )


def run_job(ds, out: str, cfg: ScanConfig, opts: JobOptions, source: str = "") -> JobSummary:
    """Upsample every scan of ds (a replay.datasets.Dataset) not yet in `out` (a folder)."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    files = input_files(ds)
    if files and Path(out).resolve() in {Path(f).resolve().parent for f in files}:
        raise InputError(f"{out} is the input folder: its scans would be overwritten; give another output folder")
    check_resume_config(out, _config_dict(cfg, opts))
    writer = ScanWriter(out)
    names = scan_names(ds)
    summary = JobSummary(scans=len(names))
    todo = []
    for i, name in enumerate(names):
        if writer.done(name):
            writer.recover_row(i, name)
            summary.skipped += 1
        else:
            todo.append(i)
    bar = tqdm(
        total=len(names),
        initial=summary.skipped,
        unit="scan",
        desc="upsample-scan",
        file=sys.stderr,
        disable=not opts.progress,
        dynamic_ncols=True,
    )

    def finish(res: dict) -> None:
        i = res["index"]
        if res["error"] is None:
            writer.write(i, names[i], res["points"], res["input_points"], res["seconds"], res["worker"])
            summary.done += 1
            summary.input_points += res["input_points"]
            summary.output_points += len(res["points"])
            summary.seconds_upsample += res["seconds"]
        else:
            summary.failed.append({"index": i, "name": names[i], "error": res["error"]})
            line = f"sapcu upsample-scan: error: scan {names[i]}: {res['error']}"
            if opts.progress:
                bar.write(line, file=sys.stderr)  # above the bar, not through it
            else:
                print(line, file=sys.stderr)
        bar.update(1)

    extra: dict = {}
    try:
        if opts.engine == "local":
            worker = ScanUpsampler(cfg, opts.model, opts.threads) if todo else None
            extra = {
                "workers": 1,
                "devices": [worker.device()] if worker else [],
                "seconds_start": time.perf_counter() - t0,
            }
            for i, pts, rings, err in iter_scans(ds, todo):
                finish(worker.job(i, pts, rings) if err is None else read_error(i, err))
        elif opts.engine == "ray":
            from pipeline.app.ray_engine import run_on_ray

            extra = run_on_ray(iter_scans(ds, todo), len(todo), cfg, opts, finish)
        else:
            raise InputError(f"unknown --engine {opts.engine!r} (local or ray)")
    finally:
        bar.close()
        _close(writer, summary, extra, time.perf_counter() - t0, source, cfg, opts)
    return summary


def _close(
    writer: ScanWriter, summary: JobSummary, extra: dict, wall_s: float, source: str, cfg: ScanConfig, opts: JobOptions
) -> None:
    """Fill in the summary's rates (wall_s: the whole run, seconds) and write manifest.json."""
    summary.seconds_wall = wall_s
    summary.scans_per_s = summary.done / summary.seconds_wall if summary.seconds_wall > 0 else 0.0
    steady = summary.seconds_wall - extra.get("seconds_start", 0.0)
    extra["scans_per_s_after_start"] = summary.done / steady if summary.done and steady > 0 else 0.0
    record = asdict(summary) | {
        "source": source,
        "engine": opts.engine,
        **extra,
        "address": opts.address,
        "config": _config_dict(cfg, opts),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    record["manifest_rows"] = len(writer.rows)
    writer.write_summary(record)
    writer.close()


def _config_dict(cfg: ScanConfig, opts: JobOptions) -> dict:
    """The options that decide an output's bytes (a resumed run must repeat them)."""
    return {
        "rate": cfg.rate,
        "seeding": cfg.seeding,
        "min_range": cfg.min_range,
        "max_range": cfg.max_range,
        "fov_deg": tuple(cfg.fov_deg) if cfg.fov_deg else None,
        "seed": cfg.upsample.seed,
        "seed_ratio": cfg.upsample.seed_ratio,
        "model": opts.model or "(shipped)",
    }


# --------------------------------------------------------------------------------------------
# CLI glue (pipeline/app/commands.py calls these)


def add_dataset_options(p) -> None:
    """The dataset form's options of `sapcu upsample-scan`; defaults from JobOptions."""
    d = JobOptions()
    g = p.add_argument_group("datasets (INPUT a folder, bag or KITTI root; -o a folder)")
    g.add_argument(
        "--source",
        choices=SOURCES,
        default="auto",
        help="auto: a scan file -> one scan; a bag folder/.mcap -> bag; a KITTI raw drive folder "
        "(<date>/<date>_drive_<id>_sync) -> raw; an odometry sequences/<seq> folder -> odometry; "
        "a folder of .bin -> folder; raw / odometry: a KITTI root with --date/--drive or --sequence",
    )
    g.add_argument("--date", default="", help="KITTI raw date, e.g. 2011_09_26")
    g.add_argument("--drive", default="", help="KITTI raw drive, e.g. 0001")
    g.add_argument("--sequence", default="", help="KITTI odometry sequence, e.g. 00")
    g.add_argument("--bag-topics", nargs="*", default=None, help="bag topics (default: all PointCloud2)")
    g.add_argument(
        "--engine",
        choices=ENGINES,
        default=d.engine,
        help="local: this process; ray: Ray actors, one model load each (pip install '.[ray]')",
    )
    g.add_argument(
        "--workers", type=int, default=d.workers, help="Ray actors (0 = one per cluster CPU, or per GPU if it has GPUs)"
    )
    g.add_argument(
        "--address",
        default=d.address,
        help="Ray cluster to join, e.g. ray://head:10001 or auto (default: start a local one)",
    )
    g.add_argument("--cpus-per-worker", type=float, default=d.cpus_per_worker, help="Ray CPUs each actor reserves")
    g.add_argument(
        "--gpus-per-worker",
        type=float,
        default=d.gpus_per_worker,
        help="Ray GPUs each actor reserves (-1 = 1 if the cluster has a GPU per worker, else 0)",
    )
    g.add_argument("--no-progress", action="store_true", help="no progress bar")


def cmd_dataset(args, cfg: ScanConfig) -> int:
    """`sapcu upsample-scan DATASET -o FOLDER` with the scan config the single-file form builds."""
    if args.workers < 0 or args.cpus_per_worker <= 0:
        raise InputError("--workers must be >= 0 and --cpus-per-worker > 0")
    if args.engine != "ray" and (args.address or args.workers):
        raise InputError("--address and --workers are options of --engine ray")
    ds = open_scan_dataset(args.input, args.source, args.date, args.drive, args.sequence, args.bag_topics)
    opts = JobOptions(
        engine=args.engine,
        workers=args.workers,
        address=args.address,
        cpus_per_worker=args.cpus_per_worker,
        gpus_per_worker=args.gpus_per_worker,
        threads=args.threads,
        model=args.model or None,
        progress=not args.no_progress and sys.stderr.isatty(),
    )
    s = run_job(
        ds,
        args.output,
        cfg.replace(upsample=cfg.upsample.replace(progress=False)),
        opts,
        source=f"{type(ds).__name__} {args.input}",
    )
    print(
        f"{args.input}: {s.scans} scans: {s.done} upsampled, {s.skipped} already done, {len(s.failed)} failed; "
        f"{s.input_points} -> {s.output_points} points in {s.seconds_wall:.1f} s "
        f"({s.scans_per_s:.3f} scans/s, engine {opts.engine}) -> {args.output}/ ({MANIFEST_JSON}, {MANIFEST_CSV})"
    )
    return 2 if s.failed else 0
