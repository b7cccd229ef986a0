"""`sapcu node`, `sapcu view`, `sapcu launch FILE`."""

from __future__ import annotations

import argparse

from msgs import sockets
from msgs.params import parse_with_params
from pipeline.errors import InputError
from pipeline.method.common.options import apply_threads, scan_config


def add_upsample_args(p: argparse.ArgumentParser) -> None:
    """The processing options, shared by `sapcu node` and `sapcu worker`; defaults from the config
    dataclasses (pipeline.method.common.config, NodeParams), choices from the registries (METHODS,
    SEEDINGS): the one place each is defined."""
    from node.methods import METHODS
    from node.node import NodeParams
    from pipeline.method.common.config import ScanConfig
    from pipeline.method.common.options import (
        add_device_options,
        add_region_options,
        add_seeding_option,
        add_selection_options,
    )

    p.add_argument(
        "--rate", type=float, default=ScanConfig.rate, help="upsampling rate (output = rate x points in range)"
    )
    add_region_options(p)
    p.add_argument("--model", default=NodeParams.model, help="projector file (default: the shipped model)")
    p.add_argument(
        "--method",
        choices=METHODS,
        default=NodeParams.method,
        help="sapcu (default, the neural projector) or midpoint (the training-free baseline: no model, milliseconds a scan)",
    )
    p.add_argument(
        "--max-points",
        type=int,
        default=NodeParams.max_points,
        help="reject clouds with more points (0 = no limit)",
    )
    add_seeding_option(p)
    add_selection_options(p)
    add_device_options(p)


def register(subparsers) -> None:
    """Add node, view, keys, distributor, worker, merger and launch, one parser builder each."""
    for add in (_add_node, _add_view, _add_keys, _add_distributor, _add_worker, _add_merger, _add_launch):
        add(subparsers)


def _add_node(subparsers) -> None:
    from node.node import DROP_POLICIES, NodeParams

    n = NodeParams()
    p = subparsers.add_parser("node", help="run the upsampler node (SUB scans -> PUB upsampled clouds)")
    p.add_argument("--params", help="TOML file of these parameters (same names); the command line wins")
    p.add_argument("--input", default=n.input, help="endpoint to subscribe to")
    p.add_argument("--output", default=n.output, help="endpoint to publish on (bound)")
    p.add_argument("--input-topic", default=n.input_topic)
    p.add_argument("--output-topic", default=n.output_topic)
    p.add_argument("--stats-topic", default=n.stats_topic)
    p.add_argument(
        "--credit", default=n.credit, help="replay's flow-control endpoint: pull scans as fast as the node takes them"
    )
    p.add_argument(
        "--credit-timeout",
        type=float,
        default=n.credit_timeout,
        help="seconds without a scan after a credit before the node sends another (a lost credit)",
    )
    p.add_argument(
        "--wait-subscribers",
        type=int,
        default=n.wait_subscribers,
        help="output subscribers to wait for before pulling scans",
    )
    p.add_argument(
        "--wait-timeout",
        type=float,
        default=n.wait_timeout,
        help="seconds to wait for them; then exit 1 with one line (0 = as long as it takes)",
    )
    p.add_argument(
        "--input-timeout",
        type=float,
        default=n.input_timeout,
        help="exit 1 with one line after this many seconds without any input message (0 = never)",
    )
    p.add_argument(
        "--keep-running",
        action="store_true",
        help="after forwarding an end of stream, wait for the next stream instead of exiting",
    )
    p.add_argument(
        "--end-timeout",
        type=float,
        default=n.end_timeout,
        help="seconds to wait for frames an end of stream names but that never came, and for "
        "room at every subscriber to deliver the end",
    )
    p.add_argument("--stats-period", type=float, default=n.stats_period, help="seconds between stats messages")
    p.add_argument(
        "--max-frames", type=int, default=n.max_frames, help="exit after this many outputs (0 = run until stopped)"
    )
    p.add_argument("--name", default=n.name)
    p.add_argument(
        "--drop-policy",
        choices=DROP_POLICIES,
        default=n.drop_policy,
        help="a node slower than its input: newest (keep the latest scan, drop stale ones) or fifo "
        "(every scan in order, up to --queue-size waiting; one finding the queue full is dropped)",
    )
    p.add_argument("--queue-size", type=int, default=n.queue_size, help="fifo: scans waiting at most")
    add_upsample_args(p)
    sockets.add_socket_args(p)
    p.set_defaults(func=run_node, _parser=p)


def _add_view(subparsers) -> None:
    from node.foxglove_view import add_foxglove_options
    from node.viewer import ViewerParams
    from node.viz import COLORS

    v = subparsers.add_parser(
        "view", help="view upsampled clouds: PNG frames headless, or live in the Foxglove app with --foxglove"
    )
    v.add_argument("--params", help="TOML file of these parameters (same names)")
    vd = ViewerParams()
    v.add_argument("--connect", default=vd.connect, help="node output endpoint")
    v.add_argument(
        "--input-connect", default=vd.input_connect, help="replay endpoint, to show the input beside the output"
    )
    v.add_argument("--topic", default=vd.topic)
    v.add_argument("--input-topic", default=vd.input_topic)
    v.add_argument("--stats-topic", default=vd.stats_topic)
    v.add_argument("--out", default=vd.out, help="folder for PNG frames and summary.json")
    v.add_argument("--every", type=int, default=vd.every, help="write a PNG every Nth output frame")
    v.add_argument("--color", choices=COLORS, default=vd.color)
    v.add_argument(
        "--max-frames", type=int, default=vd.max_frames, help="exit after this many output frames (0 = until stopped)"
    )
    v.add_argument(
        "--timeout",
        type=float,
        default=vd.timeout_s,
        help="exit 1 with one line if no frame arrives for this many seconds (0 = wait)",
    )
    add_foxglove_options(v)  # issue 12: --foxglove live view (node/foxglove_view.py)
    sockets.add_socket_args(v)
    v.set_defaults(func=run_view, _parser=v)


def _add_keys(subparsers) -> None:
    k = subparsers.add_parser(
        "keys", help="write a CURVE keypair (NAME.key public, NAME.key_secret) for encrypted links"
    )
    k.add_argument("folder", help="folder for the key files (created)")
    k.add_argument("--name", default="sapcu", help="file name stem, e.g. the machine or process name")
    k.set_defaults(func=run_keys)


def _add_distributor(subparsers) -> None:
    from node.scaleout import DistributorParams

    d = subparsers.add_parser("distributor", help="scale-out: hand scans to N workers (ROUTER), newest wins")
    d.add_argument("--params", help="TOML file of these parameters (same names)")
    dd = DistributorParams()
    d.add_argument("--input", default=dd.input, help="endpoint to subscribe to (the replay)")
    d.add_argument("--input-topic", default=dd.input_topic)
    d.add_argument("--work", default=dd.work, help="endpoint to bind for the workers")
    d.add_argument("--results", default=dd.results, help="the merger's results endpoint")
    d.add_argument(
        "--max-points", type=int, default=dd.max_points, help="reject clouds with more points (0 = no limit)"
    )
    d.add_argument("--stats-period", type=float, default=dd.stats_period)
    sockets.add_socket_args(d)
    d.set_defaults(func=run_distributor, _parser=d)


def _add_worker(subparsers) -> None:
    from node.scaleout import WorkerParams

    w = subparsers.add_parser(
        "worker", help="scale-out: an upsampler worker (jobs from a distributor, results to a merger)"
    )
    w.add_argument("--params", help="TOML file of these parameters (same names)")
    wd = WorkerParams()
    w.add_argument("--work", default=wd.work, help="the distributor's endpoint")
    w.add_argument("--results", default=wd.results, help="the merger's results endpoint")
    w.add_argument("--input-topic", default=wd.node.input_topic)
    w.add_argument("--output-topic", default=wd.node.output_topic)
    w.add_argument("--max-jobs", type=int, default=wd.max_jobs, help="exit after this many jobs (0 = until stopped)")
    w.add_argument("--name", default="worker")
    add_upsample_args(w)
    sockets.add_socket_args(w)
    w.set_defaults(func=run_worker, _parser=w)


def _add_merger(subparsers) -> None:
    from node.scaleout import MergerParams

    m = subparsers.add_parser("merger", help="scale-out: publish the workers' results in seq order")
    m.add_argument("--params", help="TOML file of these parameters (same names)")
    md = MergerParams()
    m.add_argument("--results", default=md.results, help="endpoint to bind for results")
    m.add_argument("--output", default=md.output, help="endpoint to publish on (bound)")
    m.add_argument("--output-topic", default=md.output_topic)
    m.add_argument("--stats-topic", default=md.stats_topic)
    m.add_argument("--window", type=int, default=md.window, help="later results held before a missing one is given up")
    m.add_argument("--timeout", type=float, default=md.timeout_s, help="seconds a missing result is waited for")
    m.add_argument("--stats-period", type=float, default=md.stats_period)
    m.add_argument(
        "--wait-subscribers", type=int, default=md.wait_subscribers, help="output subscribers to wait for first"
    )
    m.add_argument(
        "--max-frames", type=int, default=md.max_frames, help="exit after this many outputs (0 = until stopped)"
    )
    m.add_argument("--name", default=md.name)
    m.add_argument(
        "--keep-running",
        action="store_true",
        help="after forwarding an end of stream, wait for the next stream instead of exiting",
    )
    m.add_argument(
        "--end-timeout",
        type=float,
        default=md.end_timeout,
        help="seconds to wait for room at every subscriber to deliver the end of stream",
    )
    sockets.add_socket_args(m)
    m.set_defaults(func=run_merger, _parser=m)


def _add_launch(subparsers) -> None:
    from node.launch import FINISH_TIMEOUT_S, GRACE_S, TIMEOUT_S

    la = subparsers.add_parser("launch", help="start the processes of a launch file (launch/*.toml)")
    la.add_argument("file", help="launch file, e.g. launch/default.toml")
    la.add_argument("overrides", nargs="*", metavar="NAME:=VALUE", help="launch arguments, ROS 2 style")
    la.add_argument("--grace", type=float, default=GRACE_S, help="seconds a process gets to stop before it is killed")
    la.add_argument(
        "--finish-timeout",
        type=float,
        default=FINISH_TIMEOUT_S,
        help="seconds the others may take to finish after a required process did (the stream ended)",
    )
    la.add_argument("--timeout", type=float, default=TIMEOUT_S, help="seconds the whole launch may take (0 = no limit)")
    la.add_argument("--dry-run", action="store_true", help="print the commands and exit")
    la.set_defaults(func=run_launch)


def node_params(args):
    from node.node import NodeParams
    from pipeline.method.common.config import ScanConfig

    if args.rate <= 0:
        raise InputError(f"--rate must be > 0, got {args.rate}")
    if args.batch_size < 1 or args.threads < 0 or args.stats_period <= 0 or args.max_frames < 0:
        raise InputError("--batch-size >= 1, --threads >= 0, --stats-period > 0 and --max-frames >= 0 are required")
    if args.max_points < 0 or not args.credit_timeout > 0 or args.queue_size < 1:
        raise InputError("--max-points >= 0, --credit-timeout > 0 and --queue-size >= 1 are required")
    if args.wait_timeout < 0 or args.input_timeout < 0 or not args.end_timeout > 0:
        raise InputError("--wait-timeout >= 0, --input-timeout >= 0 and --end-timeout > 0 are required")
    if args.method == "midpoint" and (args.rate != int(args.rate) or args.rate < 2):
        raise InputError(f"--method midpoint needs an integer --rate >= 2, got {args.rate}")
    scan = scan_config(args, ScanConfig().upsample.replace(device=args.device, batch_size=args.batch_size))
    return NodeParams(
        input=args.input,
        output=args.output,
        input_topic=args.input_topic,
        output_topic=args.output_topic,
        stats_topic=args.stats_topic,
        credit=args.credit,
        wait_subscribers=args.wait_subscribers,
        stats_period=args.stats_period,
        max_frames=args.max_frames,
        name=args.name,
        scan=scan,
        model=args.model,
        method=args.method,
        max_points=args.max_points,
        credit_timeout=args.credit_timeout,
        wait_timeout=args.wait_timeout,
        input_timeout=args.input_timeout,
        exit_on_end=not args.keep_running,
        end_timeout=args.end_timeout,
        drop_policy=args.drop_policy,
        queue_size=args.queue_size,
        socket=sockets.socket_options(args),
    )


def run_node(args) -> int:
    from msgs.lifecycle import StreamTimeout, print_summary, stop_on_signals, timed_out

    stop = stop_on_signals()  # first: a Ctrl-C during the slow imports still stops cleanly
    from node.node import UpsamplerNode

    args = parse_with_params(args._parser, args, "node")
    params = node_params(args)
    apply_threads(args.threads)
    node = UpsamplerNode(params)
    try:
        node.run(stop)
    except StreamTimeout as exc:
        return timed_out("node", exc)
    finally:
        t = node.counters.total
        print_summary(
            params.name,
            frames_in=t["frames_in"],
            frames_out=t["frames_out"],
            dropped=t["dropped"],
            rejected=t["rejected"],
            failed=t["failed"],
            lost_before=t["seq_gaps"],
            ended=node.ended,
        )
    return 0


def run_view(args) -> int:
    from msgs.lifecycle import StreamTimeout, print_summary, stop_on_signals, timed_out

    stop = stop_on_signals()  # first: a Ctrl-C during the slow imports still stops cleanly
    from node.viewer import Viewer, ViewerParams

    args = parse_with_params(args._parser, args, "view")
    if args.every < 1 or args.max_frames < 0 or args.timeout < 0:
        raise InputError("--every >= 1, --max-frames >= 0 and --timeout >= 0 are required")
    if args.foxglove:
        from node.foxglove_view import run_foxglove_view

        return run_foxglove_view(args, stop)
    params = ViewerParams(
        connect=args.connect,
        input_connect=args.input_connect,
        topic=args.topic,
        input_topic=args.input_topic,
        stats_topic=args.stats_topic,
        out=args.out,
        every=args.every,
        color=args.color,
        max_frames=args.max_frames,
        timeout_s=args.timeout,
        socket=sockets.socket_options(args),
    )
    viewer = Viewer(params)
    try:
        return viewer.run(stop)
    except StreamTimeout as exc:
        return timed_out("view", exc)
    finally:
        print_summary(
            "viewer",
            frames_in=viewer.frames,
            frames_out=len(viewer.pngs),
            dropped=viewer.missed,
            rejected=viewer.rejected,
            ended=viewer.end is not None,
        )


def _positive(**vals) -> None:
    bad = [k for k, v in vals.items() if not v > 0]
    if bad:
        raise InputError(f"{', '.join('--' + k.replace('_', '-') for k in bad)} must be > 0")


def run_distributor(args) -> int:
    from msgs.lifecycle import stop_on_signals

    stop = stop_on_signals()
    from node.scaleout import DistributorParams
    from node.scaleout import run_distributor as run

    args = parse_with_params(args._parser, args, "distributor")
    _positive(stats_period=args.stats_period)
    if args.max_points < 0:
        raise InputError("--max-points must be >= 0")
    run(
        DistributorParams(
            input=args.input,
            input_topic=args.input_topic,
            work=args.work,
            results=args.results,
            max_points=args.max_points,
            stats_period=args.stats_period,
            socket=sockets.socket_options(args),
        ),
        stop,
    )
    return 0


def run_worker(args) -> int:
    from msgs.lifecycle import stop_on_signals

    stop = stop_on_signals()
    from node.node import NodeParams
    from node.scaleout import WorkerParams
    from node.scaleout import run_worker as run

    args = parse_with_params(args._parser, args, "worker")
    # node_params needs the node-only options, which a worker does not read: NodeParams' defaults
    # (and no input/output sockets of its own).
    n = NodeParams()
    for k in (
        "stats_topic",
        "credit",
        "wait_subscribers",
        "stats_period",
        "max_frames",
        "credit_timeout",
        "wait_timeout",
        "input_timeout",
        "end_timeout",
        "drop_policy",
        "queue_size",
    ):
        setattr(args, k, getattr(n, k))
    args.input = args.output = ""
    args.keep_running = not n.exit_on_end
    if args.max_jobs < 0:
        raise InputError("--max-jobs must be >= 0")
    apply_threads(args.threads)
    run(WorkerParams(work=args.work, results=args.results, node=node_params(args), max_jobs=args.max_jobs), stop)
    return 0


def run_merger(args) -> int:
    from msgs.lifecycle import stop_on_signals

    stop = stop_on_signals()
    from node.scaleout import MergerParams
    from node.scaleout import run_merger as run

    args = parse_with_params(args._parser, args, "merger")
    _positive(window=args.window, timeout=args.timeout, stats_period=args.stats_period, end_timeout=args.end_timeout)
    if args.max_frames < 0 or args.wait_subscribers < 0:
        raise InputError("--max-frames and --wait-subscribers must be >= 0")
    run(
        MergerParams(
            results=args.results,
            output=args.output,
            output_topic=args.output_topic,
            stats_topic=args.stats_topic,
            window=args.window,
            timeout_s=args.timeout,
            stats_period=args.stats_period,
            wait_subscribers=args.wait_subscribers,
            max_frames=args.max_frames,
            name=args.name,
            exit_on_end=not args.keep_running,
            end_timeout=args.end_timeout,
            socket=sockets.socket_options(args),
        ),
        stop,
    )
    return 0


def run_keys(args) -> int:
    pub, sec = sockets.write_keypair(args.folder, args.name)
    print(f"public key {pub} (copy it to the peers' --curve-allow folder or give it as their --curve-server)")
    print(f"secret key {sec} (this process's --curve-secret; keep it private)")
    return 0


def run_launch(args) -> int:
    from node.launch import launch

    if args.grace < 0 or not args.finish_timeout > 0 or args.timeout < 0:
        raise InputError("--grace >= 0, --finish-timeout > 0 and --timeout >= 0 are required")
    return launch(
        args.file,
        args.overrides,
        grace_s=args.grace,
        dry_run=args.dry_run,
        finish_timeout_s=args.finish_timeout,
        timeout_s=args.timeout,
    )
