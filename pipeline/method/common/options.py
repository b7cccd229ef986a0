"""The upsampler's command-line options, each defined once.

`sapcu upsample`, `upsample-scan`, `demo`, `node`, `worker` and the benches add them from here;
their defaults and choices are read from the config dataclasses (pipeline.method.common.config) and the
registries beside them (config.SEEDINGS), never written out again.
"""

from __future__ import annotations

import argparse

from pipeline.method.common.config import SEEDINGS, ScanConfig, UpsampleConfig, beam_count


def add_seeding_option(p: argparse.ArgumentParser) -> None:
    """--seeding for every scan entry point (upsample-scan, node, worker, bench lidar / speed)."""
    p.add_argument(
        "--seeding",
        choices=SEEDINGS,
        default=ScanConfig.seeding,
        help="rangeimage: seeds on the scan's range-image triangles, encode-once networks "
        "(models/sapcu_scan.pt; default); grid: the same networks on the virtual beams of a sensor "
        "with r times the beams (whole-number rates; for range-image outputs, 16 -> 64 beams); "
        "voxel: the paper's voxel-band seeds, per-seed networks (models/sapcu_default.pt)",
    )


def add_selection_options(p: argparse.ArgumentParser) -> None:
    """--max-error, --confidence: which projected seeds of the range-image path become points
    (ScanConfig): the scan path's trade between accuracy and coverage."""
    p.add_argument(
        "--max-error",
        type=float,
        default=ScanConfig.max_error,
        help="metres; drop the seeds f_d expects to end farther than this from the surface",
    )
    p.add_argument(
        "--confidence",
        type=float,
        default=ScanConfig.confidence,
        help="how strongly thinning prefers the seeds f_d is surest of (0 = the same share of "
        "every triangle); higher: new points closer to the surface, a little less coverage",
    )


def selection(args: argparse.Namespace) -> dict:
    """{max_error, confidence} of add_selection_options, or one InputError line unless max_error
    > 0 and confidence >= 0 (both finite)."""
    import math

    from pipeline.errors import InputError

    if not (math.isfinite(args.max_error) and args.max_error > 0):
        raise InputError(f"--max-error must be > 0 metres, got {args.max_error}")
    if not (math.isfinite(args.confidence) and args.confidence >= 0):
        raise InputError(f"--confidence must be >= 0, got {args.confidence}")
    return dict(max_error=args.max_error, confidence=args.confidence)


def add_region_options(p: argparse.ArgumentParser) -> None:
    """--min-range, --max-range, --fov: a scan's region of interest (ScanConfig)."""
    p.add_argument(
        "--min-range", type=float, default=ScanConfig.min_range, help="metres; drop closer points (0 = no limit)"
    )
    p.add_argument(
        "--max-range", type=float, default=ScanConfig.max_range, help="metres; drop farther points (0 = no limit)"
    )
    p.add_argument(
        "--fov", type=float, nargs=2, metavar=("MIN_DEG", "MAX_DEG"), help="azimuth window, atan2(y, x) in degrees"
    )


def scan_config(args: argparse.Namespace, upsample: UpsampleConfig) -> ScanConfig:
    """The ScanConfig of a scan command's options (-r/--rate, add_region_options,
    add_seeding_option, add_selection_options) over the stage parameters `upsample`; one
    InputError line for range limits that are not 0 <= min < max (0 = none), a grid seeding's
    rate that is not a whole number of beams, or a bad selection option, before the command
    loads a model."""
    from pipeline.errors import InputError

    if args.min_range < 0 or args.max_range < 0 or (args.max_range and args.max_range <= args.min_range):
        raise InputError(f"range limits must satisfy 0 <= min < max (0 = none), got {args.min_range}, {args.max_range}")
    if args.seeding == "grid":
        beam_count(args.rate)
    return ScanConfig(
        rate=args.rate,
        min_range=args.min_range,
        max_range=args.max_range,
        fov_deg=tuple(args.fov) if args.fov else None,
        upsample=upsample,
        seeding=args.seeding,
        **selection(args),
    )


def add_device_options(p: argparse.ArgumentParser) -> None:
    """--device, --batch-size (UpsampleConfig) and --threads (the process's CPU threads)."""
    p.add_argument("--device", default=UpsampleConfig.device, help="auto (CUDA when present), cpu, cuda, cuda:N")
    p.add_argument("--batch-size", type=int, default=UpsampleConfig.batch_size, help="seeds per network batch")
    add_threads_option(p)


def add_seed_option(p: argparse.ArgumentParser) -> None:
    """--seed (UpsampleConfig.seed): the random draw of the seeding, for upsample, upsample-scan
    and the scan benches. The same seed gives the same points; a difference between two settings
    smaller than what a few seeds move is the draw, not the setting."""
    p.add_argument(
        "--seed", type=int, default=UpsampleConfig.seed, help="random seed (deterministic output for a seed)"
    )


def add_threads_option(p: argparse.ArgumentParser) -> None:
    """--threads: torch's CPU threads for this process (apply_threads); 0 = torch's default, all cores.

    A property of the process, not of one call (torch.set_num_threads is global), so it is an
    option of the commands and not a field of UpsampleConfig."""
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = all cores)")


def apply_threads(threads: int) -> None:
    """Set torch's CPU threads for this process (0 = leave torch's default)."""
    if threads:
        import torch

        torch.set_num_threads(threads)
