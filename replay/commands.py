"""`sapcu replay` (publish a dataset or the simulated drive) and `sapcu record` (topics -> rosbag2)."""

from __future__ import annotations

import logging

from msgs import wire
from msgs.params import parse_with_params
from msgs.sockets import add_socket_args, socket_options
from pipeline.errors import InputError

log = logging.getLogger("sapcu.replay")


def register(subparsers) -> None:
    """Add replay and record, one parser builder each."""
    _add_replay(subparsers)
    _add_record(subparsers)


def _add_replay(subparsers) -> None:
    from replay.datasets import SOURCES
    from replay.replay import ReplayOptions

    d = ReplayOptions()
    p = subparsers.add_parser(
        "replay", help="publish scans: simulated drive (default), KITTI raw/odometry/.bin folder, rosbag2"
    )
    p.add_argument("--params", help="TOML file of these parameters (same names); the command line wins")
    p.add_argument("--source", choices=["sim", *(s for s in SOURCES if s != "auto")], default="sim")
    p.add_argument("--path", default="", help="dataset root (raw/odometry), .bin folder, or bag")
    p.add_argument("--date", default="", help="KITTI raw date, e.g. 2011_09_26")
    p.add_argument("--drive", default="", help="KITTI raw drive number, e.g. 0001")
    p.add_argument("--sequence", default="", help="KITTI odometry sequence, e.g. 00")
    p.add_argument(
        "--bag-topics", nargs="*", default=None, help="the bag topic to publish (default: its one PointCloud2 topic)"
    )
    p.add_argument("--bind", default=d.endpoint, help="endpoint to publish on")
    p.add_argument(
        "--topic",
        default=d.topic,
        help="topic of every frame and of the end of stream: a bag's recorded topic remapped (like ros2 bag play "
        f"--remap); default: a bag's recorded topic, else {wire.TOPIC_POINTS} (the node's default --input-topic)",
    )
    p.add_argument("--frame-id", default=d.frame_id)
    p.add_argument(
        "--rate",
        type=float,
        default=0.0,
        help=f"replay clock, Hz: stamps of a .bin folder (default {d.rate_hz:g}) and the publish pace unless --pull; "
        "default: the recorded timestamps",
    )
    p.add_argument(
        "--pull", action="store_true", help="publish one frame per consumer credit (as fast as it takes them)"
    )
    p.add_argument("--credit", default=d.credit_endpoint, help="flow-control endpoint bound with --pull")
    p.add_argument("--loop", action="store_true")
    p.add_argument("--start", type=int, default=d.start, help="first frame index")
    p.add_argument("--stop", type=int, default=None, help="frame index to stop before (0: the end of the source)")
    p.add_argument(
        "--wait-subscribers",
        type=int,
        default=None,
        help="subscribers to wait for before the first frame (default 1 with --pull, else 0)",
    )
    p.add_argument(
        "--wait-timeout",
        type=float,
        default=d.wait_timeout_s,
        help="seconds to wait for them; then exit 1 with one line naming the topic a node needs (0 = forever)",
    )
    p.add_argument(
        "--end-timeout",
        type=float,
        default=d.end_timeout_s,
        help="--pull: seconds to wait, after the end of stream, for the consumer's acknowledgement",
    )
    _add_sim_options(p)
    add_socket_args(p)
    p.set_defaults(func=run_replay, _parser=p)


def _add_sim_options(p) -> None:
    """The simulated drive's options; defaults from replay.sensors (the drive's, the sensor's)."""
    from replay.sensors import DEFAULT_SENSOR, DRIVE_FRAMES, DRIVE_SEED, SENSORS, Sensor

    g = p.add_argument_group("simulated drive (--source sim)")
    g.add_argument("--frames", type=int, default=DRIVE_FRAMES, help="frames in the drive")
    g.add_argument("--seed", type=int, default=DRIVE_SEED, help="street and noise seed")
    g.add_argument(
        "--sensor",
        default=DEFAULT_SENSOR,
        choices=list(SENSORS),
        help="sensor profile: elevations and azimuth step (replay/sensors.py SENSORS; vlp32c: non-uniform beams)",
    )
    g.add_argument(
        "--beams", type=int, default=0, help="lasers, spread over the profile's elevation range (0: the profile's own)"
    )
    g.add_argument("--azimuth-step", type=float, default=0.0, help="degrees between firings (0: the profile's)")
    g.add_argument("--sim-fov", type=float, nargs=2, metavar=("LO", "HI"), help="azimuth window, degrees")
    g.add_argument("--sim-max-range", type=float, default=Sensor.max_range, help="metres")
    g.add_argument(
        "--write-drive",
        default="",
        metavar="ROOT",
        help="write the drive in KITTI raw layout under ROOT (date 2011_09_30, drive 0001) and exit",
    )


def _add_record(subparsers) -> None:
    from replay.bag import RECORD_END_TIMEOUT_S

    r = subparsers.add_parser("record", help="record topics to a rosbag2 bag (MCAP, sensor_msgs/msg/PointCloud2)")
    r.add_argument("output", help="bag folder to create")
    r.add_argument("--connect", nargs="+", default=[wire.EP_POINTS], help="publisher endpoints")
    r.add_argument("--topics", nargs="+", default=[wire.TOPIC_POINTS], help="exact topics to record")
    r.add_argument("--max-messages", type=int, default=0, help="stop after this many (0 = until stopped)")
    r.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0 = until stopped)")
    r.add_argument(
        "--end-timeout",
        type=float,
        default=RECORD_END_TIMEOUT_S,
        help="after a first end of stream, seconds to wait for the other recorded streams' ends",
    )
    r.add_argument("--ignore-end", action="store_true", help="keep recording past the end of stream")
    add_socket_args(r)
    r.set_defaults(func=run_record)


def run_replay(args) -> int:
    from msgs.lifecycle import StreamTimeout, print_summary, stop_on_signals, timed_out

    stop = stop_on_signals()  # first: a Ctrl-C during the slow imports still stops cleanly
    from replay.datasets import open_dataset
    from replay.replay import ReplayOptions, ReplayStats, replay

    args = parse_with_params(args._parser, args, "replay")
    if args.rate < 0 or args.frames < 1 or args.start < 0:
        raise InputError("--rate >= 0, --frames >= 1 and --start >= 0 are required")
    if args.wait_timeout < 0 or not args.end_timeout > 0:
        raise InputError("--wait-timeout >= 0 and --end-timeout > 0 are required")
    if args.write_drive:
        if args.source != "sim":
            raise InputError("--write-drive writes the simulated drive; use it with --source sim")
        from replay.simulate import write_drive

        ds = open_dataset(args)
        print(write_drive(ds.drive, args.write_drive))
        return 0
    ds = open_dataset(args)
    wait = args.wait_subscribers if args.wait_subscribers is not None else (1 if args.pull else 0)
    opts = ReplayOptions(
        endpoint=args.bind,
        topic=args.topic,
        frame_id=args.frame_id,
        pace="pull" if args.pull else ("fixed" if args.rate else "recorded"),
        rate_hz=args.rate or ReplayOptions.rate_hz,
        credit_endpoint=args.credit,
        loop=args.loop,
        start=args.start,
        stop=args.stop or None,
        wait_subscribers=wait,
        wait_timeout_s=args.wait_timeout,
        end_timeout_s=args.end_timeout,
        socket=socket_options(args),
    )
    stats = ReplayStats()
    try:
        stats = replay(ds, opts, stop, stats=stats)
    except StreamTimeout as exc:
        return timed_out("replay", exc)
    finally:
        print_summary(
            "replay",
            frames_in=stats.read,
            frames_out=stats.sent,
            dropped=0,
            rejected=0,
            resent=stats.resent,
            ended=stats.ended,
        )
    return 0


def run_record(args) -> int:
    from msgs.lifecycle import print_summary, stop_on_signals

    stop = stop_on_signals()
    from replay.bag import record

    if args.max_messages < 0 or args.duration < 0 or not args.end_timeout > 0:
        raise InputError("--max-messages >= 0, --duration >= 0 and --end-timeout > 0 are required")
    counts = record(
        args.output,
        args.connect,
        args.topics,
        stop=stop,
        max_messages=args.max_messages,
        duration_s=args.duration,
        opts=socket_options(args),
        stop_at_end=not args.ignore_end,
        end_timeout_s=args.end_timeout,
    )
    log.info("recorded %d message(s) to %s, %d rejected", counts["recorded"], args.output, counts["rejected"])
    print_summary(
        "recorder",
        frames_in=counts["received"],
        frames_out=counts["recorded"],
        dropped=0,
        rejected=counts["rejected"],
        ended=counts["ended"],
    )
    return 1 if counts.get("end_timed_out") else 0
