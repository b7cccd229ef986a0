"""Property-based fuzzing of a running upsampler node over loopback, with the cases tests/support/malformed.py
derives from the rules of docs/wire_format.md: each one is rejected and counted once, under the
reason its rule names, nothing is published for them, and the node still upsamples a good scan
afterwards."""

from __future__ import annotations

import collections
import threading
import time

import pytest
from hypothesis import HealthCheck, given, settings
from stream_helpers import Background, endpoint, free_port
from support import malformed

from msgs import sockets, wire
from node.node import NodeParams, UpsamplerNode
from pipeline.method.common.config import ScanConfig


def _stats(sub, until, timeout_s=5.0):
    """The latest stats message once until(stats) holds (None on timeout); clouds seen meanwhile."""
    deadline, last, clouds = time.monotonic() + timeout_s, None, []
    while time.monotonic() < deadline:
        frames = sockets.recv_frames(sub, 50)
        if frames is None:
            continue
        if wire.topic_of(frames) == wire.TOPIC_STATS:
            last = wire.decode_stats(frames)[1]
            if until(last):
                return last, clouds
        elif wire.topic_of(frames) == wire.TOPIC_UPSAMPLED:
            clouds.append(wire.decode(frames))
    return None, clouds


@pytest.mark.slow
def test_fuzzed_messages_are_each_rejected_and_the_node_keeps_working():
    p = NodeParams(
        input=endpoint(free_port()),
        output=endpoint(free_port()),
        stats_period=0.05,
        scan=ScanConfig(rate=4.0),
        method="midpoint",
        max_points=malformed.MAX_POINTS,
    )
    pub = sockets.make_pub(p.input, opts=sockets.SocketOptions(sndhwm=1000))
    sub = sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    stop = threading.Event()
    node = Background(UpsamplerNode(p).run, stop)
    sent, published, by_reason = [], [], collections.Counter()
    try:
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=20), "node never subscribed"

        @settings(max_examples=200, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        @given(malformed.messages())
        def throw(case):
            category, reason, msg = case
            pub.send(msg)
            sent.append(msg)
            stats, clouds = _stats(sub, lambda s: s["rejected"] >= len(sent))
            published.extend(clouds)
            assert stats is not None, f"{category} message {len(sent)} was not counted: {[bytes(f)[:120] for f in msg]}"
            assert stats["rejected"] == len(sent), "one message counted more than once"
            got = collections.Counter(stats["rejected_by_reason"]) - by_reason
            assert sum(got.values()) == 1 and (reason is None or got[reason] == 1), (category, reason, dict(got))
            by_reason.update(got)
            assert node.is_alive() and node.error is None

        throw()
        # Still working: a good scan goes through, and nothing was ever published for the bad ones.
        head, data = malformed.template(200)
        head["seq"] = 777
        pub.send(malformed.message(head, data))
        stats, clouds = _stats(sub, lambda s: s["frames_out"] >= 1, timeout_s=20)
    finally:
        stop.set()
        node.join(10)
        pub.close()
        sub.close(0)
    assert node.error is None
    assert stats is not None and len(sent) >= 100
    assert not published and [c.seq for c in clouds] == [777] and clouds[0].n_points == 4 * 200
    assert stats["rejected"] == len(sent) == node.result["rejected"]
    assert sum(stats["rejected_by_reason"].values()) == len(sent)
    assert stats["frames_in"] == 1 and stats["frames_out"] == 1
    print(f"fuzzed {len(sent)} messages, rejected {stats['rejected']}: {stats['rejected_by_reason']}")


@pytest.mark.slow
def test_every_rule_of_the_wire_page_is_enforced_by_node_distributor_and_recorder():
    """The CI run of scripts/bench_fuzz.py (the benchmark sends 10,000): 600 malformed messages
    drawn by hypothesis from the rules (tests/support/malformed.py, every category), at a real node,
    distributor (+ worker and merger) and recorder at once: each rejects every one, under its
    reason, and publishes nothing; node, merger and recorder finish on the end of stream."""
    import importlib.util

    from stream_helpers import REPO

    spec = importlib.util.spec_from_file_location("bench_fuzz", REPO / "scripts" / "bench_fuzz.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    res = bench.run(600, seed=3, timeout_s=120)
    assert res["errors"] == {} and res["clouds_published_downstream"] == 0
    for name, row in res["receivers"].items():
        assert row["exact"] and row["published"] == 0 and row["rejected"] == row["sent"], (name, row)
    assert res["receivers"]["node"]["sent"] == res["receivers"]["distributor"]["sent"] == 600
    assert set(res["by_category"]) == set(bench.malformed.CATEGORIES)  # every rule, every reason
    assert set(res["receivers"]["node"]["rejected_by_reason"]) == set(wire.REASONS) - {"upsampler"}
    assert res["node_finished_on_end"] and res["recorder_finished_on_end"] and res["merger_forwarded_end"]
    assert res["exact"]
