"""`sapcu upsample`, `sapcu upsample-scan`, `sapcu train`, `sapcu demo`: the pipeline's commands."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.method.common.config import ObjectConfig, ScanConfig, UpsampleConfig
from pipeline.method.common.options import (
    add_device_options,
    add_region_options,
    add_seed_option,
    add_seeding_option,
    add_selection_options,
    apply_threads,
    scan_config,
)
from pipeline.method.common.timing import format_timings

log = logging.getLogger("sapcu")


def _add_exec_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model",
        help="model file (default: the shipped one, pipeline/models/sapcu_object.pt for objects, "
        "sapcu_default.pt for objects with --method paper and scans with --seeding voxel, sapcu_scan.pt for scans)",
    )
    add_device_options(p)
    add_seed_option(p)
    p.add_argument(
        "--seed-ratio",
        type=float,
        default=None,
        help="seeds per output point (0 = the paper's fixed voxel l=0.004; "
        f"default {UpsampleConfig.seed_ratio:g} for objects, {ScanConfig().upsample.seed_ratio:g} for scans)",
    )


def _add_method_option(p: argparse.ArgumentParser) -> None:
    from pipeline.method.objects.upsample import METHODS

    p.add_argument(
        "--method",
        choices=METHODS,
        default=UpsampleConfig.method,
        help="graph: seeds on the input's kNN graph, descriptors once per point, small f_n / f_d "
        "heads per seed (models/sapcu_object.pt); paper: voxel-band seeds, per-seed networks over "
        "k raw neighbours (models/sapcu_default.pt), the reference (default: %(default)s)",
    )


def _upsample_config(args, base: UpsampleConfig | None = None) -> UpsampleConfig:
    """The command line's options over `base` (objects: UpsampleConfig(); scans: ScanConfig's)."""
    if args.batch_size < 1:
        raise InputError("--batch-size must be >= 1")
    base = base or UpsampleConfig()
    if args.seed_ratio is not None and args.seed_ratio < 0:
        raise InputError("--seed-ratio must be >= 0")
    return base.replace(
        device=args.device,
        batch_size=args.batch_size,
        seed=args.seed,
        seed_ratio=base.seed_ratio if args.seed_ratio is None else args.seed_ratio,
        progress=sys.stderr.isatty(),
        method=getattr(args, "method", base.method),
    )


def register(sub) -> None:
    """Add upsample, upsample-scan, train, train-scan, train-context, train-image and demo, one parser
    builder each."""
    for add in (
        _add_upsample,
        _add_upsample_scan,
        _add_train,
        _add_train_scan,
        _add_train_context,
        _add_train_image,
        _add_demo,
    ):
        add(sub)


def _add_upsample(sub) -> None:
    p = sub.add_parser("upsample", help="upsample an object point cloud by any rate r >= 1")
    p.add_argument("input", help=".xyz/.txt, .ply, .pcd, .npy or KITTI .bin")
    p.add_argument(
        "-r", "--rate", type=float, default=ObjectConfig.rate, help="upsampling rate (output = floor(r * n))"
    )
    p.add_argument("-o", "--output", required=True, help="output file (format from the suffix)")
    p.add_argument(
        "--oracle",
        choices=["sphere", "torus", "box"],
        help="project onto an analytic surface instead of the networks (testing)",
    )
    _add_method_option(p)
    _add_exec_options(p)
    p.set_defaults(func=cmd_upsample)


def _add_upsample_scan(sub) -> None:
    p = sub.add_parser(
        "upsample-scan",
        help="upsample a LiDAR scan (N x 4: x, y, z, reflectance) by r (default 8), "
        "or every scan of a dataset (folder of .bin, bag, KITTI raw/odometry)",
    )
    p.add_argument(
        "input", help="KITTI .bin, .npy, .pcd or .ply; or a dataset: .bin folder, bag, KITTI root (--source)"
    )
    p.add_argument("-r", "--rate", type=float, default=ScanConfig.rate)
    p.add_argument("-o", "--output", required=True, help="output file; for a dataset, the output folder")
    add_region_options(p)
    add_seeding_option(p)
    add_selection_options(p)
    _add_exec_options(p)
    from pipeline.app.dataset_job import add_dataset_options

    add_dataset_options(p)  # issue 12: whole datasets, --engine ray (pipeline/app/dataset_job.py)
    p.set_defaults(func=cmd_upsample_scan)


def _add_train(sub) -> None:
    p = sub.add_parser("train", help="train f_n and f_d on the self-supervised pretext tasks")
    from pipeline.method.objects.upsample import METHODS
    from pipeline.training.config import ObjectTrainConfig, TrainConfig

    d, o = TrainConfig, ObjectTrainConfig  # the classes: their defaults, without building a spec
    p.add_argument(
        "--method",
        choices=METHODS,
        default=UpsampleConfig.method,
        help="graph: the encode-once networks of the default object method (pipeline/training/object_train.py); "
        "paper: the per-seed networks of the paper's method (pipeline/training/train.py) (default: %(default)s)",
    )
    p.add_argument("--out", default=None, help=f"run folder: model.pt, loss.csv, loss.png (default {o.out} / {d.out})")
    p.add_argument("--steps", type=int, default=None, help=f"default {o.steps} (graph) / {d.steps} (paper)")
    p.add_argument("--batch", type=int, default=None, help=f"seeds per step (default {o.seeds_per_step} / {d.batch})")
    p.add_argument("--lr", type=float, default=None, help=f"Adam learning rate (default {o.lr:g} / {d.lr:g})")
    p.add_argument("--no-cosine", action="store_true", help="constant learning rate (paper)")
    p.add_argument("--shapes", type=int, default=None, help=f"procedural shapes in the library (default {d.shapes})")
    p.add_argument(
        "--clouds", type=int, default=None, help=f"pretext draws (sparse clouds) (default {o.clouds} / {d.clouds})"
    )
    p.add_argument(
        "--seeds-per-cloud", type=int, default=None, help=f"default {o.seeds_per_cloud} / {d.seeds_per_cloud}"
    )
    p.add_argument("--mesh-dir", help="folder of extra meshes (.off/.obj/.ply/.stl)")
    p.add_argument(
        "--encoder", choices=["pointnet", "dgcnn"], default="pointnet", help="paper: dgcnn = the paper's architecture"
    )
    p.add_argument("--resume", action="store_true", help="paper: continue from OUT/train.pt")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--device", default=d.device, help="auto (CUDA when present), cpu, cuda, cuda:N")
    p.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads (0 = all cores)")
    p.set_defaults(func=cmd_train)


def _add_train_scan(sub) -> None:
    p = sub.add_parser(
        "train-scan",
        help="train the scan networks (encode-once f_n, f_d) on simulated streets and/or "
        "the user's own raw scans (self-supervised)",
    )
    add_train_scan_options(p)
    p.set_defaults(func=cmd_train_scan)


def _add_train_context(sub) -> None:
    p = sub.add_parser(
        "train-context",
        help="train the scene-context range model (a CNN over the range image, queried per seed) on "
        "the user's own raw scans and/or simulated streets (self-supervised: dropped rows and points)",
    )
    add_train_context_options(p)
    p.set_defaults(func=cmd_train_context)


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="upsample the bundled sample shape 4x and write the result and a PNG")
    p.add_argument("--out", default="out/demo", help="output folder")
    p.add_argument("-r", "--rate", type=float, default=ObjectConfig.rate)
    _add_method_option(p)
    _add_exec_options(p)
    p.set_defaults(func=cmd_demo)


def _projector(args):
    from pipeline.method.objects.upsample import load_method_projector

    return load_method_projector(getattr(args, "method", "paper"), args.model, device=args.device)


def _oracle(name: str, method: str = "paper"):
    from pipeline.method.common.projector import OracleProjector
    from pipeline.method.objects.net import OracleGraphProjector
    from pipeline.synthetic.surfaces import Box, Sphere, Torus

    surface = {"sphere": Sphere(), "torus": Torus(), "box": Box()}[name]
    return OracleGraphProjector(surface) if method == "graph" else OracleProjector(surface)


def cmd_upsample(args) -> int:
    from pipeline.method.common.io import read_points, write_points
    from pipeline.method.objects.upsample import upsample

    cfg = _upsample_config(args)
    apply_threads(args.threads)
    pts = read_points(args.input)
    projector = _oracle(args.oracle, args.method) if args.oracle else _projector(args)
    t0 = time.perf_counter()
    res = upsample(pts, ObjectConfig(rate=args.rate, upsample=cfg), projector)
    res.timings["total"] = time.perf_counter() - t0
    write_points(args.output, res.points)
    print(
        f"{args.input}: {len(pts)} -> {len(res.points)} points ({cfg.method}: {res.seeds} seeds"
        + (f", voxel {res.voxel:.4f}" if cfg.method == "paper" else "")
        + f") -> {args.output}"
    )
    print(format_timings(res.timings))
    return 0


def cmd_upsample_scan(args) -> int:
    from pipeline.method.common.io import write_points

    cfg = scan_config(args, _upsample_config(args, ScanConfig().upsample))
    apply_threads(args.threads)
    from pipeline.app.dataset_job import cmd_dataset, is_dataset_input
    from pipeline.app.scan_worker import ScanUpsampler

    if is_dataset_input(args.input, args.source):
        return cmd_dataset(args, cfg)
    if args.engine != "local":
        raise InputError(f"--engine {args.engine} runs datasets; {args.input} is one scan file")
    scan, rings, rings_from = read_scan_input(args.input)
    res = ScanUpsampler(cfg, args.model).upsample(scan, rings)
    write_points(args.output, res.points, res.ring)
    print(f"{args.input}: {len(scan)} -> {len(res.points)} points -> {args.output}")
    print(format_timings(res.timings) + ring_note(res.ring_source, rings_from))
    return 0


def read_scan_input(path: str) -> tuple[np.ndarray, np.ndarray | None, str]:
    """(scan (N, 4) float32, rings from the data (N,) or None, where they came from) of one
    scan file: the scan formats through replay/scanfiles.py (KITTI .bin, nuScenes .pcd.bin,
    PCD with any fields), the other point-cloud files through pipeline.method.common.io."""
    from pipeline.method.common.io import read_points
    from replay.datasets import scan_frame
    from replay.scanfiles import scan_suffix

    if scan_suffix(path) is None:
        return read_points(path, channels=4), None, ""
    frame = scan_frame(path, 0, 0)
    return frame.scan(), frame.rings(), frame.rings_from


def ring_note(ring_source: str, rings_from: str = "") -> str:
    """' | rings from ...' for a stage line: where the range image's rings came from."""
    if not ring_source:
        return ""
    return f" | rings from {ring_source}" + (f" ({rings_from})" if ring_source == "data" and rings_from else "")


def cmd_train(args) -> int:
    from pipeline.method.common.networks import NetSpec
    from pipeline.training.object_train import ObjectTrainConfig, train_object
    from pipeline.training.train import TrainConfig, train

    pick = lambda v, default: default if v is None else v  # noqa: E731
    t0 = time.perf_counter()
    if args.method == "graph":
        if args.resume:
            raise InputError("--resume is for --method paper")
        o = ObjectTrainConfig()
        cfg = ObjectTrainConfig(
            out=pick(args.out, o.out),
            steps=pick(args.steps, o.steps),
            seeds_per_step=pick(args.batch, o.seeds_per_step),
            lr=pick(args.lr, o.lr),
            shapes=pick(args.shapes, o.shapes),
            clouds=pick(args.clouds, o.clouds),
            seeds_per_cloud=pick(args.seeds_per_cloud, o.seeds_per_cloud),
            mesh_dir=args.mesh_dir,
            seed=args.seed,
            threads=args.threads,
        )
        if cfg.seeds_per_step < 1 or cfg.seeds_per_cloud < 1:
            raise InputError("--batch and --seeds-per-cloud must be >= 1")
        model = train_object(cfg)
        print(f"trained in {time.perf_counter() - t0:.0f} s -> {model}")
        return 0
    d = TrainConfig()
    spec = NetSpec() if args.encoder == "pointnet" else NetSpec.paper()
    cfg = TrainConfig(
        out=pick(args.out, d.out),
        steps=pick(args.steps, d.steps),
        batch=pick(args.batch, d.batch),
        lr=pick(args.lr, d.lr),
        cosine=not args.no_cosine,
        shapes=pick(args.shapes, d.shapes),
        clouds=pick(args.clouds, d.clouds),
        seeds_per_cloud=pick(args.seeds_per_cloud, d.seeds_per_cloud),
        mesh_dir=args.mesh_dir,
        spec=spec.to_dict(),
        seed=args.seed,
        device=args.device,
        threads=args.threads,
    )
    if cfg.steps < 1 or cfg.batch < 1 or cfg.lr <= 0:
        raise InputError("--steps and --batch must be >= 1 and --lr > 0")
    model = train(cfg, resume=args.resume, progress=sys.stderr.isatty())
    print(
        f"trained in {time.perf_counter() - t0:.0f} s -> {model} (losses: {Path(cfg.out) / 'loss.csv'}, plot: {Path(cfg.out) / 'loss.png'})"
    )
    return 0


def cmd_train_scan(args) -> int:
    """`sapcu train-scan`: bad options and unreadable --scans are one InputError line (exit 2)."""
    from pipeline.training.config import ScanTrainConfig
    from pipeline.training.scan_train import check_config, train_scan

    cfg = ScanTrainConfig(
        out=args.out,
        scenes=args.scenes,
        frames=args.frames,
        steps=args.steps,
        batch=args.batch,
        lr=args.lr,
        seed=args.seed,
        threads=args.threads,
        scans=tuple(args.scans),
        scan_frames=args.scan_frames,
        scan_repeats=args.scan_repeats,
        mix=args.mix,
        decimations=tuple(args.decimations),
        init=args.init,
        ckpt_every=args.ckpt_every,
        width=args.width,
    )
    check_config(cfg)
    if cfg.init:
        from pipeline.method.scan.net import load_scan_net

        load_scan_net(cfg.init, device="cpu", backend="torch")  # a bad model fails before the data is built
    from pipeline.training.scan_sources import open_sources

    for path in cfg.scans:  # a bad path fails before the data is built
        open_sources(path)
    train_scan(cfg, resume=args.resume, progress=sys.stderr.isatty())
    return 0


def _add_train_image(sub) -> None:
    p = sub.add_parser(
        "train-image",
        help="train the sensor-image model (a CNN over a denser sensor's range image that fills the rows "
        "the input lacks; `--seeding grid --model`) on raw scans and/or simulated streets (self-supervised: "
        "dropped rows)",
    )
    add_train_image_options(p)
    p.set_defaults(func=cmd_train_image)


def cmd_train_image(args) -> int:
    from pipeline.training.config import ImageTrainConfig
    from pipeline.training.image_train import train_image

    keys = ("out", "scans", "scan_frames", "scenes", "frames", "grid", "keep_every", "other_p", "steps", "lr")
    cfg = ImageTrainConfig(
        **{k: getattr(args, k) for k in keys + ("seed", "threads", "init")}, lasers=not args.no_lasers
    )
    cfg.spec = _spec_overrides(cfg.spec, args.spec)
    train_image(cfg)
    return 0


def _spec_overrides(spec: dict, text: str | None) -> dict:
    """The network spec with --spec's JSON object over it, or one InputError naming what is wrong."""
    import json

    if not text:
        return spec
    try:
        over = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"--spec {text!r}: not JSON ({e.msg})") from None
    if not isinstance(over, dict) or set(over) - set(spec):
        raise InputError(f"--spec {text!r}: want a JSON object of some of {sorted(spec)}")
    return {**spec, **over}


def _add_raw_scan_training_options(p, d, what: str) -> None:
    """The options train-context and train-image share (d: their config's dataclass fields):
    the run folder and the raw scans / simulated streets they label themselves from."""
    p.add_argument("--out", default=d["out"].default, help="run folder: model.pt, loss.csv, config.json")
    p.add_argument(
        "--scans",
        nargs="*",
        default=[],
        metavar="PATH",
        help=f"full-resolution scans whose {what} label the model: KITTI .bin files, .bin folders, "
        "KITTI raw drives or odometry sequences, bags",
    )
    p.add_argument("--scan-frames", type=int, default=d["scan_frames"].default, help="frames per dataset (0 = all)")
    p.add_argument("--scenes", type=int, default=d["scenes"].default, help="simulated streets (0 = --scans only)")
    p.add_argument("--frames", type=int, default=d["frames"].default, help="scans per street")


def _add_image_option(p, flag: str, default, what: str) -> None:
    """A uniform-elevation range image's DOWN UP ROWS COLS option."""
    p.add_argument(
        flag,
        type=float,
        nargs=4,
        default=default,
        metavar=("DOWN", "UP", "ROWS", "COLS"),
        help=f"{what}: lowest and highest rows' elevations (deg), rows, columns "
        "(default: the HDL-64E's, KITTI's range-image convention)",
    )


def _add_run_options(p, d, model: str) -> None:
    """--steps --lr --seed --threads --init of train-context and train-image."""
    p.add_argument("--steps", type=int, default=d["steps"].default)
    p.add_argument("--lr", type=float, default=d["lr"].default)
    p.add_argument("--seed", type=int, default=d["seed"].default)
    p.add_argument("--threads", type=int, default=d["threads"].default, help="torch CPU threads (0 = all cores)")
    p.add_argument("--init", default=None, help=f"a {model} to fine-tune")


def add_train_image_options(p) -> None:
    """`sapcu train-image`'s options (defaults: pipeline.training.config.ImageTrainConfig)."""
    from pipeline.training.config import ImageTrainConfig

    d = ImageTrainConfig.__dataclass_fields__
    _add_raw_scan_training_options(p, d, "dropped rows")
    _add_image_option(p, "--grid", d["grid"].default, "the denser sensor's image")
    p.add_argument("--keep-every", type=int, default=d["keep_every"].default, help="one row in K kept (4: 16 -> 64)")
    p.add_argument("--other-p", type=float, default=d["other_p"].default, help="share of crops keeping 1 in 2..8")
    p.add_argument(
        "--no-lasers",
        action="store_true",
        help="no laser table: the network is not told where the sensor's lasers fall (an ablation)",
    )
    p.add_argument(
        "--spec",
        default=None,
        metavar="JSON",
        help="the network, over the defaults (pipeline.method.scan.image_model.ImageSpec), e.g. "
        "'{\"dilations\": [[1, 1], [1, 1]]}'; a fine-tune (--init) keeps its model's",
    )
    _add_run_options(p, d, "sensor-image model")


def cmd_train_context(args) -> int:
    from pipeline.training.config import ContextTrainConfig
    from pipeline.training.context_train import train_context

    keys = (
        "out",
        "scans",
        "scan_frames",
        "scenes",
        "frames",
        "mix",
        "bins_p",
        "bins_image",
        "steps",
        "lr",
        "queries",
        "seed",
        "threads",
        "init",
    )
    train_context(ContextTrainConfig(**{k: getattr(args, k) for k in keys}))
    return 0


def add_train_context_options(p) -> None:
    """`sapcu train-context`'s options (defaults: pipeline.training.config.ContextTrainConfig)."""
    from pipeline.training.config import ContextTrainConfig

    d = ContextTrainConfig.__dataclass_fields__
    _add_raw_scan_training_options(p, d, "decimations")
    p.add_argument("--mix", type=float, default=d["mix"].default, help="share of steps on --scans")
    p.add_argument(
        "--bins-p",
        type=float,
        default=d["bins_p"].default,
        help="share of the ring decimations that keep rows of a uniform-elevation image instead "
        "(the range-image protocol's input)",
    )
    _add_image_option(p, "--bins-image", d["bins_image"].default, "the uniform image of --bins-p")
    p.add_argument("--queries", type=int, default=d["queries"].default, help="labelled rays per step")
    _add_run_options(p, d, "context model")


def cmd_demo(args) -> int:
    """The README's main command for objects: bundled shape -> 4x -> .xyz + PNG."""
    import numpy as np

    from node.viz import save_side_by_side
    from pipeline.method.common.io import write_points
    from pipeline.method.objects.upsample import upsample

    sample = Path(__file__).parents[1] / "data" / "sample_shape.xyz"
    pts = np.loadtxt(sample, dtype=np.float32)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = _upsample_config(args)
    apply_threads(args.threads)
    t0 = time.perf_counter()
    res = upsample(pts, ObjectConfig(rate=args.rate, upsample=cfg), _projector(args))
    res.timings["total"] = time.perf_counter() - t0
    write_points(out / "upsampled.xyz", res.points)
    save_side_by_side(
        pts,
        res.points,
        out / "input_vs_output.png",
        titles=(f"input ({len(pts)})", f"{args.rate:g}x ({len(res.points)})"),
    )
    print(
        f"{sample.name}: {len(pts)} -> {len(res.points)} points -> {out / 'upsampled.xyz'}, {out / 'input_vs_output.png'}"
    )
    print(format_timings(res.timings))
    return 0


def add_train_scan_options(p) -> None:
    """`sapcu train-scan`'s options (defaults: pipeline.training.config.ScanTrainConfig)."""
    from pipeline.training.config import ScanTrainConfig

    d = ScanTrainConfig()
    p.add_argument("--out", default=d.out, help="run folder: model.pt, train.pt, loss.csv, loss.png, config.json")
    p.add_argument(
        "--width",
        type=int,
        default=d.width,
        help="hidden units per layer of the networks (new models; default %(default)s)",
    )
    p.add_argument("--scenes", type=int, default=d.scenes, help="procedural streets (0 = train on --scans only)")
    p.add_argument("--frames", type=int, default=d.frames, help="scans per street")
    p.add_argument(
        "--scans",
        nargs="*",
        default=[],
        metavar="PATH",
        help="full-resolution scans that label their own decimations (no mesh needed): KITTI .bin files, "
        ".bin folders, KITTI raw drive (<date>_drive_<id>_sync) or odometry (sequences/<seq>) folders, bags",
    )
    p.add_argument(
        "--scan-frames",
        type=int,
        default=d.scan_frames,
        help="frames read per dataset of --scans, evenly spaced (0 = all; default %(default)s)",
    )
    p.add_argument(
        "--scan-repeats",
        type=int,
        default=d.scan_repeats,
        help="decimations of each kind per --scans source, spread over its frames (default %(default)s)",
    )
    p.add_argument(
        "--mix",
        type=float,
        default=None,
        metavar="W",
        help="share of steps drawn from --scans, the rest from the streets (0..1; default: every episode "
        "equally likely)",
    )
    p.add_argument(
        "--decimations",
        nargs="+",
        default=list(d.decimations),
        metavar="KIND:M",
        help="pretext decimations: beams:M (1 ring in M), random:M (1/M of the points), range:M (dropout "
        "rising with range, 1/M kept); default: %(default)s",
    )
    p.add_argument(
        "--init",
        default=None,
        metavar="MODEL",
        help="start from this scan model (fine-tune), e.g. pipeline/models/sapcu_scan.pt",
    )
    p.add_argument("--resume", action="store_true", help="continue the run of OUT/train.pt (same options)")
    p.add_argument("--ckpt-every", type=int, default=d.ckpt_every, help="steps between OUT/train.pt checkpoints")
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--batch", type=int, default=d.batch, help="seeds per step")
    p.add_argument("--lr", type=float, default=d.lr, help="Adam learning rate (cosine decay)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--threads", type=int, default=d.threads)
