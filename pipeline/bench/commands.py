"""`sapcu bench objects`, `lidar`, `rings16`, `speed`: the benchmarks of docs/benchmarks.md, run by the product.

The benchmark data (PU-GAN shapes, KITTI scans) are not part of the repository: --data DIR names
the folder holding pugan/ and kitti/ (`speed` times a simulated scan without it; `lidar --sensor NAME`
scores simulated scans instead).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.method.common.config import ObjectConfig, ScanConfig, UpsampleConfig
from pipeline.method.common.options import (
    add_seed_option,
    add_seeding_option,
    add_selection_options,
    add_threads_option,
    apply_threads,
    selection,
)

OBJECT_METHODS = ("sapcu", "sapcu_paper", "midpoint", "midpoint_4x4x")  # sapcu = the default method
# sapcu / interp: the product's scan path with the networks / with plain interpolation on the
# same seeds; *_grid: the same with --seeding grid (a denser sensor's beams, pipeline.method.scan.grid).
LIDAR_METHODS = ("sapcu", "interp", "sparse", "midpoint", "mls")
LIDAR_REFERENCES = ("oracle_direction",)  # the keys of pipeline.bench.lidar.REFERENCES (not imported here: scipy)
RINGS16_METHODS = ("sapcu", "interp", "sapcu_grid", "interp_grid", "nearest", "linear", "midpoint")
SCAN_METHODS = ("sapcu", "interp", "sapcu_grid", "interp_grid")


def register(subparsers) -> None:
    bench = subparsers.add_parser(
        "bench", help="run the object / LiDAR benchmarks (docs/benchmarks.md)", description=__doc__.splitlines()[0]
    )
    sub = bench.add_subparsers(dest="bench_command", metavar="BENCH")
    sub.required = True
    for add in (_add_objects, _add_lidar, _add_rings16, _add_speed):
        add(sub)


def _add_objects(sub) -> None:
    o = sub.add_parser("objects", help="PU-GAN meshes, 4x / 16x: CD, HD, P2F (x1e-3)")
    o.add_argument("--rates", type=int, nargs="+", default=[4, 16], choices=[4, 16])
    which = o.add_mutually_exclusive_group()
    which.add_argument("--shapes", nargs="+", default=None, help="dev shape names (default: the split's)")
    which.add_argument(
        "--split",
        default="all",
        choices=["all", "tune", "report"],
        help="tune: the 7 shapes settings are chosen on; report: the 7 they are reported on, each "
        "kind of geometry on both sides (pipeline/bench/objects.py SPLITS); all: the 14 (default)",
    )
    o.add_argument(
        "--methods",
        nargs="+",
        default=["sapcu", "midpoint", "midpoint_4x4x"],
        choices=OBJECT_METHODS,
        help="sapcu: the default object method (UpsampleConfig.method); sapcu_paper: the paper's "
        "voxel seeds and per-seed networks (models/sapcu_default.pt; --model applies to sapcu only)",
    )
    o.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="FIELD=VALUE",
        help="override UpsampleConfig fields of the sapcu methods (pipeline/method/common/config.py), "
        "e.g. --set plane_tau=0.3 graph_oversample=2",
    )
    o.add_argument(
        "--reference",
        default=None,
        metavar="FILE",
        help="the benchmark's per-shape reference figures (JSON, e.g. reference_dev.json beside its data): "
        "Grad-PU's rows as the means over the shapes run; without it, its fixed 14-shape rows",
    )
    o.add_argument("--out", default=None, help="write OUT/<method>_<rate>x/NAME.xyz (default: a temporary dir)")
    _common(o)
    o.set_defaults(func=cmd_objects)


def _add_lidar(sub) -> None:
    from replay.sensors import Sensor

    li = sub.add_parser(
        "lidar",
        help="KITTI HDL-64E, 8x (or --rate R, or simulated scans of --sensor NAME): F@tau, accuracy, "
        "completeness, new-point accuracy",
    )
    li.add_argument("--protocols", nargs="+", default=["beams", "random"], choices=["beams", "random"])
    li.add_argument(
        "--rate",
        type=int,
        default=None,
        help="upsampling rate R >= 2: beams keeps the rings with ring %% R == 0, random 1/R of the points "
        "(default: the KITTI protocol's 8)",
    )
    li.add_argument(
        "--sensor",
        default="",
        metavar="NAME",
        help="score simulated scans of this sensor profile (replay/sensors.py SENSORS) instead of KITTI "
        "files: column-major sweeps with their lasers as the ring column; no --data needed",
    )
    li.add_argument("--frames", type=int, default=3, help="--sensor: frames of the simulated drive (seeds fixed)")
    li.add_argument(
        "--azimuth-step", type=float, default=0.0, help="--sensor: degrees between firings (0: the profile's)"
    )
    li.add_argument("--sim-fov", type=float, nargs=2, metavar=("LO", "HI"), help="--sensor: azimuth window, degrees")
    li.set_defaults(beams=0, sim_max_range=Sensor.max_range)  # replay.datasets.sim_sensor's other options
    li.add_argument("--scans", nargs="+", default=None, help="e.g. full/000000 or full_000000 (default: all)")
    li.add_argument(
        "--methods",
        nargs="*",
        default=list(LIDAR_METHODS),
        choices=LIDAR_METHODS,
        help="methods run here (give none with --pred-dir to score outputs only)",
    )
    li.add_argument(
        "--pred-dir",
        action="append",
        default=[],
        metavar="NAME=DIR",
        help="also score DIR/<scan>_<protocol>.bin|.npy under the name NAME",
    )
    li.add_argument(
        "--emit-inputs",
        default=None,
        metavar="DIR",
        help="write the sparse inputs DIR/<scan>_<protocol>.bin + manifest.json, then exit",
    )
    li.add_argument(
        "--references",
        nargs="+",
        default=[],
        choices=LIDAR_REFERENCES,
        help="also score bounds that read the full scan, not methods: oracle_direction puts every "
        "missing point at its true direction, at the range the input interpolates there",
    )
    li.add_argument("--out", default=None, help="also write each method's output OUT/<method>/<scan>_<protocol>.npy")
    _common(li)
    add_seeding_option(li)
    add_selection_options(li)
    add_seed_option(li)
    li.set_defaults(func=cmd_lidar)


def _add_rings16(sub) -> None:
    r16 = sub.add_parser(
        "rings16", help="KITTI 4x range-image protocol, 16 -> 64 beams: MAE, CD, voxel IoU/P/R/F1 (TULIP)"
    )
    r16.add_argument(
        "--scans",
        nargs="+",
        default=None,
        help="KITTI .bin files or names full/000000 (default: every scan of DATA/kitti/full)",
    )
    r16.add_argument(
        "--methods",
        nargs="*",
        default=list(RINGS16_METHODS),
        choices=RINGS16_METHODS,
        help="methods run here (give none with --pred-dir to score outputs only)",
    )
    r16.add_argument(
        "--pred-dir",
        action="append",
        default=[],
        metavar="NAME=DIR",
        help="also score DIR/<frame>_rings16.bin|.npy (e.g. full_000000_rings16.bin) under NAME",
    )
    r16.add_argument(
        "--emit-inputs", default=None, metavar="DIR", help="write the 16-beam inputs DIR/<frame>_rings16.bin, then exit"
    )
    _common(r16)
    add_seeding_option(r16)
    add_selection_options(r16)
    add_seed_option(r16)
    r16.set_defaults(func=cmd_rings16)


def _add_speed(sub) -> None:
    sp = sub.add_parser("speed", help="seconds per stage and peak RSS at full resolution, midpoint in the same run")
    sp.add_argument(
        "--scans",
        nargs="+",
        default=None,
        help="scan files of any format: KITTI .bin, nuScenes .pcd.bin, PCD, with the rings their data carries "
        "(default: the dev scans of --data, or a simulated HDL-64E scan without them)",
    )
    sp.add_argument(
        "--sensor", default="", help="time a simulated scan of this sensor profile instead (replay/sensors.py SENSORS)"
    )
    sp.add_argument("--rate", type=float, default=ScanConfig.rate)
    sp.add_argument("--repeat", type=int, default=3, help="timed runs per scan after one warm-up (mean reported)")
    sp.add_argument("--no-midpoint", action="store_true", help="skip the baseline")
    add_threads_option(sp)
    _common(sp)
    add_seeding_option(sp)
    sp.set_defaults(func=cmd_speed)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", default=None, help="folder holding pugan/ and kitti/ (the benchmark data)")
    p.add_argument("--json", default=None, help="also write the results (raw values, per item) here")
    p.add_argument("--model", default=None, help="projector weights for the sapcu method (default: shipped)")
    p.add_argument("--device", default=UpsampleConfig.device, help="torch device of the sapcu method: auto, cpu, cuda")


def config_overrides(items: list[str]) -> dict:
    """{field: value} from FIELD=VALUE strings naming scalar UpsampleConfig fields, each value
    cast to the field's type; one InputError line for an unknown field or a bad value."""
    defaults = UpsampleConfig()
    out = {}
    for item in items:
        name, eq, text = item.partition("=")
        default = getattr(defaults, name, None)
        if not eq or name.startswith("_") or not isinstance(default, (bool, int, float, str)):
            raise InputError(f"--set wants FIELD=VALUE with a scalar UpsampleConfig field, got {item!r}")
        try:
            if isinstance(default, bool):
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(text)
                value = text.lower() in ("true", "1")
            else:
                value = type(default)(text)
        except ValueError:
            raise InputError(f"--set {name}: {text!r} is not a {type(default).__name__}") from None
        out[name] = value
    return out


def _check_data(data: str | None) -> None:
    if not data:
        raise InputError("no benchmark data: give --data DIR holding pugan/ and kitti/")
    if not Path(data).is_dir():
        raise InputError(f"data dir {data} does not exist (give --data DIR holding pugan/ and kitti/)")


def _object_parts(method: str, model, device: str):
    """(pipeline.method.objects.upsample.upsample, the object method's projector), imported only when a sapcu
    method runs, so the baselines work without them."""
    try:
        from pipeline.method.objects.upsample import load_method_projector, upsample
    except ImportError as exc:
        raise InputError(f"the sapcu method is not available ({exc}); run the baselines with --methods") from None
    return upsample, load_method_projector(method, model, device)


def _write_json(path: str, res: dict) -> None:
    Path(path).resolve().parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        json.dump(res, fh, indent=1)
    print(f"wrote {path}")


def cmd_objects(args) -> int:
    from pipeline.bench import objects
    from pipeline.method.objects import baselines

    _check_data(args.data)
    if args.reference and not Path(args.reference).is_file():
        raise InputError(f"--reference {args.reference}: no such file")
    root = objects.pugan_dir(args.data)  # fail on a bad data dir or split before loading a model
    if not args.shapes:
        objects.split_shapes(root, args.split)
    overrides = config_overrides(args.set)
    methods = {}
    for m in args.methods:
        if m in ("sapcu", "sapcu_paper"):
            cfg = UpsampleConfig(device=args.device).replace(**overrides)
            if m == "sapcu_paper":
                cfg = cfg.replace(method="paper")
            upsample, projector = _object_parts(cfg.method, args.model if m == "sapcu" else None, args.device)

            def run_sapcu(x, r, upsample=upsample, projector=projector, cfg=cfg):
                res = upsample(np.asarray(x, np.float32), ObjectConfig(rate=r, upsample=cfg), projector)
                return res.points, res.timings

            methods[m] = run_sapcu
        else:
            methods[m] = (lambda fn: lambda x, r: (fn(x, r), {}))(baselines.OBJECT_BASELINES[m])
    with tempfile.TemporaryDirectory(prefix="sapcu_bench_") as tmp:
        out = Path(args.out) if args.out else Path(tmp)
        res = objects.run_objects(
            args.data, args.rates, methods, out, shapes=args.shapes, split=args.split, reference=args.reference
        )
        res["config_overrides"] = overrides
        if not args.out:
            for run in res["runs"].values():
                run["out_dir"] = None  # the temporary dir is gone after this
    print()
    print(objects.format_table(res))
    print(objects.format_per_shape(res))
    if args.json:
        _write_json(args.json, res)
    # like the reference scorer: exit 3 when any point count is wrong
    return 0 if all(r["mean"]["all_counts_ok"] for r in res["runs"].values()) else 3


def cmd_lidar(args) -> int:
    from pipeline.bench import lidar
    from pipeline.method.scan import baselines

    rate = lidar.check_rate(lidar.UP if args.rate is None else args.rate)
    source = _lidar_source(args)
    if args.emit_inputs:
        man = lidar.emit_inputs(source, args.emit_inputs, args.protocols, rate)
        for m in man:
            print(f"{m['file']}: {m['n_points']} pts -> write {m['n_target']} pts as {m['expected_output']}")
        return 0
    pred_dirs = _pred_dirs(args, args.methods + args.references)
    methods = {}
    for m in args.methods:
        if m in SCAN_METHODS:
            methods[m] = _scan_method(m, rate, args)
        elif m == "sparse":
            methods[m] = lambda rows, ring=None: (baselines.lidar_sparse(rows[:, :3].astype(np.float64)), {})
        else:
            methods[m] = (lambda fn: lambda rows, ring=None: (fn(rows[:, :3].astype(np.float64), up=rate), {}))(
                baselines.LIDAR_BASELINES[m]
            )
    res = lidar.run_lidar(
        source, args.protocols, methods, pred_dirs, out_dir=args.out, references=args.references, rate=rate
    )
    print()
    print(lidar.format_table(res))
    if args.json:
        _write_json(args.json, res)
    return 0


def _lidar_source(args):
    """The scans `bench lidar` scores: simulated ones of --sensor (replay.datasets.sim_sensor's
    profile, --frames of the drive), else the KITTI files of --data (--scans of them)."""
    from pipeline.bench import lidar

    if not args.sensor:
        _check_data(args.data)
        return lidar.KittiScans(args.data, args.scans)
    if args.data or args.scans:
        raise InputError("--sensor scores simulated scans: give --data / --scans or --sensor, not both")
    from replay.datasets import sim_sensor

    sensor = sim_sensor(args)  # one line for an unknown sensor or a bad --azimuth-step
    return lidar.SimulatedScans(sensor, args.sensor, args.frames)


def _pred_dirs(args, run_here: list[str]) -> dict[str, str]:
    """--pred-dir NAME=DIR (or DIR, named by its folder) -> {name: dir}; with `run_here` (the
    methods and references the command runs itself) something must be scored."""
    pred_dirs = {}
    for p in args.pred_dir:
        name, d = p.split("=", 1) if "=" in p else (Path(p).name, p)
        if name in pred_dirs:
            raise InputError(f"duplicate --pred-dir name {name}")
        pred_dirs[name] = d
    if not run_here and not pred_dirs:
        raise InputError("nothing to score: give --methods and/or --pred-dir")
    return pred_dirs


def _scan_method(name: str, rate: float, args):
    """The product's scan path as a bench method (SCAN_METHODS): KITTI rows (N, 4) float32 and
    their ring ids (N,) where the data gives them (None: found from the order) ->
    (points (P, 3) float64, stage timings). "interp" is the same path with
    pipeline.method.scan.baselines.RangeInterpolation; a "_grid" name runs --seeding grid."""
    from pipeline.method.scan import baselines
    from pipeline.method.scan.upsample import load_scan_projector, upsample_scan

    base, _, layout = name.partition("_")
    seeding = "grid" if layout == "grid" else "rangeimage" if base == "interp" else args.seeding
    cfg = ScanConfig(rate=float(rate), seeding=seeding, **selection(args))
    cfg.upsample = cfg.upsample.replace(device=args.device, seed=args.seed)
    projector = baselines.RangeInterpolation() if base == "interp" else load_scan_projector(cfg, args.model)

    def run(rows, ring=None):
        t0 = time.perf_counter()
        res = upsample_scan(np.ascontiguousarray(rows, np.float32), cfg, projector, ring)
        st = dict(res.timings)
        st.setdefault("total", time.perf_counter() - t0)
        return np.asarray(res.points[:, :3], np.float64), st

    return run


def cmd_rings16(args) -> int:
    from pipeline.bench import rings16

    files = rings16.resolve_scans(args.data, args.scans)
    if args.emit_inputs:
        for m in rings16.emit_inputs(files, args.emit_inputs):
            print(f"{m['file']}: {m['n_points']} pts -> target {m['n_target']} pts")
        return 0
    pred_dirs = _pred_dirs(args, args.methods)
    methods = {}
    for m in args.methods:
        if m in ("nearest", "linear"):
            methods[m] = m
        elif m == "midpoint":
            methods[m] = rings16.midpoint_points
        else:  # SCAN_METHODS
            methods[m] = (lambda run: lambda rows: run(rows)[0])(_scan_method(m, rings16.UP, args))
    res = rings16.run_rings16(files, methods, pred_dirs)
    print()
    print(rings16.format_table(res))
    if args.json:
        _write_json(args.json, res)
    return 0


def cmd_speed(args) -> int:
    from pipeline.bench import speed

    if args.repeat < 1 or not args.rate >= 1:
        raise InputError("--repeat must be >= 1 and --rate >= 1")
    if args.sensor and args.scans:
        raise InputError("give --scans or --sensor, not both")
    apply_threads(args.threads)
    res = speed.run_speed(
        args.scans,
        args.data,
        args.rate,
        args.repeat,
        args.seeding,
        args.model,
        args.device,
        midpoint=not args.no_midpoint,
        sensor=args.sensor,
    )
    print()
    print(speed.format_table(res))
    if args.json:
        _write_json(args.json, res)
    return 0
