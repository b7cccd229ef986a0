"""The node's --drop-policy on real loopback sockets: under a burst faster than the node, newest
publishes the newest scan and counts the stale ones it dropped; fifo publishes every scan in
order while they fit its queue, and counts the ones that found it full."""

from __future__ import annotations

import numpy as np
import pytest
from stream_helpers import midpoint_node, node_in_process, recv_until

from msgs import sockets, wire
from node.startup import warm_scan


def _burst(n: int, **kw):
    """Send n scans back to back (pre-encoded: as fast as the socket takes them) to a midpoint
    node with params kw; returns (seqs published in arrival order, the stats once every scan is
    accounted for (frames_out + dropped == n), the node's final counters)."""
    p = midpoint_node(socket=sockets.SocketOptions(rcvhwm=256), **kw)  # no loss before the node's queue
    scan = np.array(warm_scan())  # ~5.8k points: tens of ms a scan for the midpoint method
    msgs = [[bytes(f) for f in wire.encode(wire.TOPIC_POINTS, scan, seq=s, stamp_ns=s)] for s in range(n)]
    with node_in_process(p, sndhwm=256) as (pub, sub, node):
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=60), "node never subscribed"
        assert sub.poll(60_000), "node never published stats"  # it is running: its socket is connected
        for m in msgs:
            pub.send(m)

        def accounted(_, stats):
            return stats and stats[-1]["frames_in"] == n and stats[-1]["frames_out"] + stats[-1]["dropped"] == n

        clouds, stats = recv_until(sub, accounted, 120)
    assert stats and accounted(clouds, stats), stats[-1:] or "no stats"
    # every output counted in those stats was published before them, on the same socket
    assert len(clouds) == stats[-1]["frames_out"]
    return [c[0] for c in clouds], stats[-1], node.result


@pytest.mark.slow
def test_newest_policy_publishes_the_newest_scan_of_a_burst_and_counts_the_stale_ones():
    n = 20
    seqs, s, final = _burst(n)
    assert seqs[-1] == n - 1  # the newest scan is always processed
    assert seqs == sorted(set(seqs))  # never an older scan after a newer one
    assert s["dropped"] >= 1 and s["dropped"] == n - len(seqs)  # the burst outran the node
    assert s["dropped_by_reason"] == {"stale": s["dropped"]}
    assert s["queue_peak"] == 1 and s["rejected"] == 0 and s["failed"] == 0
    assert final["dropped"] == s["dropped"]


@pytest.mark.slow
def test_fifo_policy_publishes_every_scan_of_a_burst_in_order():
    n = 8  # fits: one in the worker, up to 7 waiting in a queue of 8
    seqs, s, _ = _burst(n, drop_policy="fifo", queue_size=8)
    assert seqs == list(range(n))  # every scan, in order
    assert s["dropped"] == 0 and s["dropped_by_reason"] == {}
    assert s["queue_peak"] >= 2  # the scans did wait for the node: a queue, not a node keeping up


@pytest.mark.slow
def test_fifo_policy_keeps_order_and_counts_scans_that_find_its_queue_full():
    n, size = 20, 3
    seqs, s, _ = _burst(n, drop_policy="fifo", queue_size=size)
    assert seqs[0] == 0  # the oldest scan is never the one dropped: it found the queue empty
    assert seqs == sorted(set(seqs))
    assert s["dropped"] >= 1 and s["dropped"] == n - len(seqs)
    assert s["dropped_by_reason"] == {"queue_full": s["dropped"]}
    assert 2 <= s["queue_peak"] <= size


def test_drop_policy_and_queue_size_parameters():
    from node.commands import node_params
    from pipeline.app.cli import build_parser

    parser = build_parser()
    p = node_params(parser.parse_args(["node"]))
    assert (p.drop_policy, p.queue_size) == ("newest", 8)
    p = node_params(parser.parse_args(["node", "--drop-policy", "fifo", "--queue-size", "3"]))
    assert (p.drop_policy, p.queue_size) == ("fifo", 3)
    with pytest.raises(wire.InputError, match="--queue-size >= 1"):
        node_params(parser.parse_args(["node", "--queue-size", "0"]))
    with pytest.raises(SystemExit):
        parser.parse_args(["node", "--drop-policy", "lifo"])


def test_a_params_file_drop_policy_goes_through_its_choices(tmp_path):
    from msgs.params import parse_with_params
    from pipeline.app.cli import build_parser

    f = tmp_path / "p.toml"
    f.write_text('drop_policy = "lifo"\n')
    args = build_parser().parse_args(["node", "--params", str(f)])
    with pytest.raises(wire.InputError, match="drop_policy = 'lifo': not one of newest, fifo"):
        parse_with_params(args._parser, args, "node")
