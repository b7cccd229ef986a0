"""`sapcu node`, `sapcu view`, `sapcu launch FILE`."""

from __future__ import annotations

import argparse

from node import sockets, wire
from node.params import parse_with_params
from pipeline.errors import InputError


def add_socket_args(p: argparse.ArgumentParser) -> None:
    d = sockets.SocketOptions()
    p.add_argument("--sndhwm", type=int, default=d.sndhwm, help="send high-water mark, messages")
    p.add_argument("--rcvhwm", type=int, default=d.rcvhwm, help="receive high-water mark, messages")
    p.add_argument("--linger-ms", type=int, default=d.linger_ms, help="ms queued output may take on close")
    p.add_argument("--maxmsgsize", type=int, default=d.maxmsgsize, help="largest accepted message, bytes (-1: any)")


def socket_options(args) -> sockets.SocketOptions:
    for name in ("sndhwm", "rcvhwm"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name} must be >= 1, got {getattr(args, name)}")
    return sockets.SocketOptions(args.sndhwm, args.rcvhwm, args.linger_ms, args.maxmsgsize)


def register(subparsers) -> None:
    p = subparsers.add_parser("node", help="run the upsampler node (SUB scans -> PUB upsampled clouds)")
    p.add_argument("--params", help="TOML file of these parameters (same names); the command line wins")
    p.add_argument("--input", default="tcp://127.0.0.1:5555", help="endpoint to subscribe to")
    p.add_argument("--output", default="tcp://127.0.0.1:5556", help="endpoint to publish on (bound)")
    p.add_argument("--input-topic", default=wire.TOPIC_POINTS)
    p.add_argument("--output-topic", default=wire.TOPIC_UPSAMPLED)
    p.add_argument("--stats-topic", default=wire.TOPIC_STATS)
    p.add_argument("--credit", default="", help="replay's flow-control endpoint: pull scans as fast as the node takes them")
    p.add_argument("--wait-subscribers", type=int, default=0, help="output subscribers to wait for before pulling scans")
    p.add_argument("--stats-period", type=float, default=1.0, help="seconds between stats messages")
    p.add_argument("--max-frames", type=int, default=0, help="exit after this many outputs (0 = run until stopped)")
    p.add_argument("--name", default="upsampler")
    p.add_argument("--rate", type=float, default=8.0, help="upsampling rate (output = rate x points in range)")
    p.add_argument("--min-range", type=float, default=0.0, help="metres; 0 = no limit")
    p.add_argument("--max-range", type=float, default=0.0, help="metres; 0 = no limit")
    p.add_argument("--fov", type=float, nargs=2, metavar=("LO", "HI"), help="azimuth window, degrees (atan2(y, x))")
    p.add_argument("--model", default="", help="projector file (default: the shipped model)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1")
    p.add_argument("--batch-size", type=int, default=32768, help="seeds per network batch")
    p.add_argument("--threads", type=int, default=0, help="torch / kNN threads (0 = all cores)")
    add_socket_args(p)
    p.set_defaults(func=run_node, _parser=p)

    v = subparsers.add_parser("view", help="view upsampled clouds: PNG frames headless, an open3d window with --window")
    v.add_argument("--params", help="TOML file of these parameters (same names)")
    v.add_argument("--connect", default="tcp://127.0.0.1:5556", help="node output endpoint")
    v.add_argument("--input-connect", default="", help="replay endpoint, to show the input beside the output")
    v.add_argument("--topic", default=wire.TOPIC_UPSAMPLED)
    v.add_argument("--input-topic", default=wire.TOPIC_POINTS)
    v.add_argument("--stats-topic", default=wire.TOPIC_STATS)
    v.add_argument("--out", default="out/view", help="folder for PNG frames and summary.json")
    v.add_argument("--every", type=int, default=1, help="write a PNG every Nth output frame")
    v.add_argument("--color", choices=["height", "reflectance"], default="height")
    v.add_argument("--max-frames", type=int, default=0, help="exit after this many output frames (0 = until stopped)")
    v.add_argument("--timeout", type=float, default=0.0, help="fail if no frame arrives for this many seconds (0 = wait)")
    v.add_argument("--window", action="store_true", help="open3d window (needs a display)")
    add_socket_args(v)
    v.set_defaults(func=run_view, _parser=v)

    la = subparsers.add_parser("launch", help="start the processes of a launch file (launch/*.toml)")
    la.add_argument("file", help="launch file, e.g. launch/default.toml")
    la.add_argument("overrides", nargs="*", metavar="NAME:=VALUE", help="launch arguments, ROS 2 style")
    la.add_argument("--grace", type=float, default=15.0, help="seconds a process gets to stop before it is killed")
    la.add_argument("--dry-run", action="store_true", help="print the commands and exit")
    la.set_defaults(func=run_launch)


def node_params(args):
    from node.node import NodeParams
    from pipeline.config import ScanConfig, UpsampleConfig

    if args.rate <= 0:
        raise InputError(f"--rate must be > 0, got {args.rate}")
    if args.min_range < 0 or args.max_range < 0 or (args.max_range and args.max_range <= args.min_range):
        raise InputError(f"range limits must satisfy 0 <= min < max (0 = none), got {args.min_range}, {args.max_range}")
    if args.batch_size < 1 or args.threads < 0 or args.stats_period <= 0 or args.max_frames < 0:
        raise InputError("--batch-size >= 1, --threads >= 0, --stats-period > 0 and --max-frames >= 0 are required")
    up = UpsampleConfig(device=args.device, batch_size=args.batch_size, threads=args.threads)
    scan = ScanConfig(rate=args.rate, min_range=args.min_range, max_range=args.max_range,
                      fov_deg=tuple(args.fov) if args.fov else None, upsample=up)
    return NodeParams(
        input=args.input, output=args.output, input_topic=args.input_topic, output_topic=args.output_topic,
        stats_topic=args.stats_topic, credit=args.credit, wait_subscribers=args.wait_subscribers,
        stats_period=args.stats_period, max_frames=args.max_frames, name=args.name, scan=scan,
        model=args.model, socket=socket_options(args),
    )


def run_node(args) -> int:
    from node.lifecycle import stop_on_signals

    stop = stop_on_signals()  # first: a Ctrl-C during the slow imports still stops cleanly
    from node.node import UpsamplerNode

    args = parse_with_params(args._parser, args, "node")
    params = node_params(args)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    UpsamplerNode(params).run(stop)
    return 0


def run_view(args) -> int:
    from node.lifecycle import stop_on_signals

    stop = stop_on_signals()  # first: a Ctrl-C during the slow imports still stops cleanly
    from node.viewer import Viewer, ViewerParams

    args = parse_with_params(args._parser, args, "view")
    if args.every < 1 or args.max_frames < 0 or args.timeout < 0:
        raise InputError("--every >= 1, --max-frames >= 0 and --timeout >= 0 are required")
    params = ViewerParams(
        connect=args.connect, input_connect=args.input_connect, topic=args.topic, input_topic=args.input_topic,
        stats_topic=args.stats_topic, out=args.out, every=args.every, color=args.color,
        max_frames=args.max_frames, timeout_s=args.timeout, window=args.window, socket=socket_options(args),
    )
    return Viewer(params).run(stop)


def run_launch(args) -> int:
    from node.launch import launch

    return launch(args.file, args.overrides, grace_s=args.grace, dry_run=args.dry_run)
