"""Security: loopback-only defaults, CURVE encryption + authentication (a peer without an allowed
key receives nothing), and ZMQ_MAXMSGSIZE (an oversized message is dropped, the node goes on)."""

from __future__ import annotations

import logging
import socket
import threading
import time

import numpy as np
import pytest
from stream_helpers import Background, endpoint, free_port, recv_until

from msgs import sockets, wire
from node.node import NodeParams, UpsamplerNode
from pipeline.errors import InputError
from pipeline.method.common.config import ScanConfig


def _scan(seq, n=200):
    pts = np.random.default_rng(seq).normal(size=(n, 4)).astype(np.float32)
    return wire.encode(wire.TOPIC_POINTS, pts, seq=seq, stamp_ns=seq)


def test_every_default_endpoint_is_loopback():
    from pipeline.app.cli import build_parser

    parser = build_parser()
    subs = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices
    found = []
    for name, sub in subs.items():
        for action in sub._actions:
            values = action.default if isinstance(action.default, list) else [action.default]
            for v in values:
                if isinstance(v, str) and "://" in v:
                    found.append((name, action.dest, v))
    assert len(found) >= 10  # replay, node, view, record, distributor, worker, merger all have some
    assert all(v.startswith("tcp://127.0.0.1:") for _, _, v in found), found
    from node.scaleout import DistributorParams, MergerParams, WorkerParams

    for obj in (NodeParams(), DistributorParams(), MergerParams(), WorkerParams()):
        eps = [v for v in vars(obj).values() if isinstance(v, str) and "://" in v]
        assert eps and all(e.startswith("tcp://127.0.0.1:") for e in eps), obj


def _outside_address() -> str | None:
    """A non-loopback IPv4 address of this machine, if it has one."""
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("192.0.2.1", 9))  # TEST-NET: no packet is sent for a UDP connect
            ip = s.getsockname()[0]
    except OSError:
        return None
    return None if ip.startswith("127.") else ip


@pytest.mark.slow
def test_a_default_bind_is_not_reachable_from_another_interface_and_an_explicit_one_is_announced(caplog):
    port = free_port()
    pub = sockets.make_pub(endpoint(port))
    try:
        ip = _outside_address()
        if ip is None:
            pytest.skip("this machine has no non-loopback address to test from")
        with pytest.raises(OSError):
            socket.create_connection((ip, port), timeout=2).close()
        socket.create_connection(("127.0.0.1", port), timeout=2).close()
    finally:
        pub.close()
    caplog.set_level(logging.WARNING, logger="sapcu.sockets")
    wide = sockets.make_pub(f"tcp://0.0.0.0:{free_port()}")  # the user asked: allowed, and said aloud
    wide.close()
    assert any(
        "reachable from other machines" in r.getMessage() and "WITHOUT encryption" in r.getMessage()
        for r in caplog.records
    )


@pytest.fixture
def keys(tmp_path):
    """Keypairs written by `sapcu keys`; allowed/ admits the node and the viewer, not the intruder."""
    import shutil

    from pipeline.app.cli import main

    k = tmp_path / "keys"
    for name in ("replay", "node", "viewer", "intruder"):
        assert main(["keys", str(k), "--name", name]) == 0
    assert (k / "node.key_secret").stat().st_mode & 0o077 == 0  # secret: owner only
    allowed = tmp_path / "allowed"
    allowed.mkdir()
    for name in ("node", "viewer"):
        shutil.copy(k / f"{name}.key", allowed)
    with pytest.raises(InputError, match="exists already"):
        sockets.write_keypair(str(k), "node")
    return k, allowed


@pytest.mark.slow
def test_curve_only_peers_with_an_allowed_key_receive_anything(keys):
    k, allowed = keys
    secure = dict(curve_allow=str(allowed))
    replay_opts = sockets.SocketOptions(curve_secret=str(k / "replay.key_secret"), **secure)
    p = NodeParams(
        input=endpoint(free_port()),
        output=endpoint(free_port()),
        stats_period=0.1,
        scan=ScanConfig(rate=4.0),
        method="midpoint",
        socket=sockets.SocketOptions(
            curve_secret=str(k / "node.key_secret"), curve_server=str(k / "replay.key"), **secure
        ),
    )

    def client(name, **kw):
        opts = sockets.SocketOptions(curve_secret=str(k / f"{name}.key_secret"), curve_server=str(k / "node.key"), **kw)
        return sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS], opts=opts)

    pub = sockets.make_pub(p.input, opts=replay_opts)
    viewer, intruder = client("viewer"), client("intruder")
    plain = sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])  # no CURVE at all
    stop = threading.Event()
    node = Background(UpsamplerNode(p).run, stop)
    try:
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=20), "the allowed node never got in"
        _, stats = recv_until(viewer, lambda c, s: s, 15)  # the viewer is in (its handshake is done)
        pub.send(_scan(5))
        clouds, _ = recv_until(viewer, lambda c, s: c, 15)
        # Five more stats messages reached the admitted viewer; an admitted intruder would have
        # had them (and the cloud) too, connected as early as the viewer.
        _, more = recv_until(viewer, lambda c, s: len(s) >= 5, 15)
        leaked = [sockets.recv_frames(s, 0) for s in (intruder, plain)]
    finally:
        stop.set()
        node.join(10)
        for s in (viewer, intruder, plain):
            s.close(0)
        pub.close()
    assert node.error is None
    assert clouds == [(5, 800)] and stats and len(more) >= 5  # the allowed viewer gets clouds and stats
    assert leaked == [None, None]  # the wrong key and no key: nothing at all


@pytest.mark.slow
def test_curve_misconfiguration_is_one_clear_input_error(keys, tmp_path):
    k, allowed = keys
    ep = endpoint(free_port())
    with pytest.raises(InputError, match="no secret key"):
        sockets.make_pub(ep, opts=sockets.SocketOptions(curve_secret=str(k / "node.key"), curve_allow=str(allowed)))
    with pytest.raises(InputError, match="curve-allow"):
        sockets.make_pub(ep, opts=sockets.SocketOptions(curve_secret=str(k / "node.key_secret")))
    with pytest.raises(InputError, match="curve-server"):
        sockets.make_sub(ep, ["/x"], opts=sockets.SocketOptions(curve_secret=str(k / "node.key_secret")))
    with pytest.raises(InputError, match="cannot read"):
        sockets.make_sub(ep, ["/x"], opts=sockets.SocketOptions(curve_secret=str(tmp_path / "missing")))


@pytest.mark.slow
def test_an_oversized_message_is_dropped_and_the_node_keeps_running():
    limit = 64 << 10
    p = NodeParams(
        input=endpoint(free_port()),
        output=endpoint(free_port()),
        stats_period=0.1,
        scan=ScanConfig(rate=4.0),
        method="midpoint",
        socket=sockets.SocketOptions(maxmsgsize=limit, reconnect_ivl_ms=50, reconnect_ivl_max_ms=100),
    )
    pub = sockets.make_pub(p.input, opts=sockets.SocketOptions(sndhwm=100))
    sub = sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    stop = threading.Event()
    node = Background(UpsamplerNode(p).run, stop)
    try:
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=20)
        big = _scan(1, n=limit // 16 * 4)  # 4x the limit: ZeroMQ drops the connection on the frame header
        assert len(big[2]) > limit
        pub.send(big)
        # The node's SUB reconnects by itself; keep offering a small scan until one comes through.
        clouds, stats = [], []
        deadline = time.monotonic() + 20
        while not clouds and time.monotonic() < deadline:
            pub.send(_scan(2))
            c, s = recv_until(sub, lambda c, s: c, 0.3)
            clouds += c
            stats += s
        _, stats = recv_until(sub, lambda c, s: s and s[-1]["frames_out"] >= 1, 5)
    finally:
        stop.set()
        node.join(10)
        pub.close()
        sub.close(0)
    assert node.error is None
    assert clouds and {c[0] for c in clouds} == {2}  # the oversized scan never reached the upsampler
    assert stats[-1]["points_in"] % 200 == 0 and stats[-1]["rejected"] == 0
    assert stats[-1]["connections_dropped"] >= 1  # ZeroMQ cut the sender off; the node connected again
    assert stats[-1]["connections_left"] == 0  # the sender never left


@pytest.mark.slow
def test_a_publisher_that_leaves_is_counted_apart_from_a_connection_that_broke():
    """connections_dropped is for a connection ZeroMQ cut (and the node made again); a publisher
    that simply closed (ZeroMQ retries it by itself) counts as connections_left, and a new
    publisher on the same endpoint is received again."""
    p = NodeParams(
        input=endpoint(free_port()),
        output=endpoint(free_port()),
        stats_period=0.1,
        scan=ScanConfig(rate=4.0),
        method="midpoint",
        socket=sockets.SocketOptions(reconnect_ivl_ms=50, reconnect_ivl_max_ms=100),
    )
    sub = sockets.make_sub(p.output, [wire.TOPIC_UPSAMPLED, wire.TOPIC_STATS])
    stop = threading.Event()
    node = Background(UpsamplerNode(p).run, stop)
    pub = sockets.make_pub(p.input)
    try:
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=20)
        pub.close()  # leaves
        _, stats = recv_until(sub, lambda c, s: s and s[-1]["connections_left"] >= 1, 20)
        pub = sockets.make_pub(p.input)  # a new one on the same endpoint
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=20)
        clouds = []
        while not clouds and pub.subscribers(wire.TOPIC_POINTS):
            pub.send(_scan(3))
            clouds, more = recv_until(sub, lambda c, s: c, 0.5)
            stats += more
    finally:
        stop.set()
        node.join(10)
        pub.close()
        sub.close(0)
    assert node.error is None and clouds and clouds[0][0] == 3
    assert stats[-1]["connections_left"] == 1 and stats[-1]["connections_dropped"] == 0, stats[-1]


def _until(cond, timeout_s: float, step=None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if step is not None:
            step()
        if cond():
            return True
        time.sleep(0.01)
    return cond()


@pytest.mark.slow
def test_a_connection_cut_before_its_guard_first_looks_is_made_again():
    """The cause of the oversized-message test's flakes beside a busy CPU: the node's receiver
    thread made its ConnectionGuard (a monitor) after the socket had connected, so when the
    oversized message came first and ZeroMQ cut the connection before the thread got the CPU,
    the guard never saw the drop and the stream stopped for good. make_guarded_sub watches the
    socket before it connects: the drop is seen whenever the guard is first checked."""
    limit = 64 << 10
    ep = endpoint(free_port())
    pub = sockets.make_pub(ep, opts=sockets.SocketOptions(sndhwm=100))
    opts = sockets.SocketOptions(maxmsgsize=limit, reconnect_ivl_ms=50, reconnect_ivl_max_ms=100)
    big = _scan(1, n=limit // 16 * 4)
    late_sub = sockets.make_sub(ep, [wire.TOPIC_POINTS], opts=opts)  # the old order: connect, then guard
    sub, guard = sockets.make_guarded_sub(ep, [wire.TOPIC_POINTS], opts=opts)
    late = None
    try:
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 2, timeout_s=20)
        pub.send(big)  # both connections are cut at once (the XPUB sees both unsubscribe) ...
        assert _until(lambda: pub.subscribers(wire.TOPIC_POINTS) == 0, 20, lambda: pub.poll_subscriptions(10))
        late = sockets.ConnectionGuard(late_sub, ep)  # ... before either guard looked
        # The guard made before connect() saw the drop and connects again after its 1 s grace.
        assert _until(
            lambda: pub.subscribers(wire.TOPIC_POINTS) >= 1,
            20,
            lambda: (guard.check(), late.check(), pub.poll_subscriptions(10)),
        )
        assert guard.drops == 1
        # The late one saw nothing: two graces later its socket is still cut off.
        t_end = time.monotonic() + 2 * guard.grace
        while time.monotonic() < t_end:
            late.check()
            pub.poll_subscriptions(10)
        assert late.drops == 0 and pub.subscribers(wire.TOPIC_POINTS) == 1
        pub.send(_scan(2))
        got = sockets.recv_frames(sub, 10_000)
        assert got is not None and wire.decode(got).seq == 2
    finally:
        for g in (guard, late):
            if g is not None:
                g.close()
        sub.close(0)
        late_sub.close(0)
        pub.close()


class _Relay(threading.Thread):
    """A TCP relay on loopback: accepts one connection on .port and joins it to 127.0.0.1:target,
    keeping every byte that travels target -> client (what an eavesdropper on the wire sees)."""

    def __init__(self, target: int):
        super().__init__(daemon=True)
        self.target, self.seen, self.stop = target, bytearray(), threading.Event()
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.start()

    def run(self):
        import select

        self.listener.settimeout(20)
        client, _ = self.listener.accept()
        server = socket.create_connection(("127.0.0.1", self.target))
        peer = {client: server, server: client}
        with client, server:
            while not self.stop.is_set():
                for s in select.select([client, server], [], [], 0.05)[0]:
                    data = s.recv(65536)
                    if not data:
                        return
                    if s is server:
                        self.seen += data
                    peer[s].sendall(data)


def _through_relay(pub_opts, sub_opts) -> tuple[list | None, bytes, bytes]:
    """One scan with a marker frame_id from a publisher to a subscriber that connects through a
    _Relay: (the frames received, every byte the publisher sent on the wire, the points' bytes)."""
    port = free_port()
    pub = sockets.make_pub(endpoint(port), opts=pub_opts)
    relay = _Relay(port)
    sub = sockets.make_sub(endpoint(relay.port), [wire.TOPIC_POINTS], opts=sub_opts)
    try:
        assert pub.wait_for_subscribers(wire.TOPIC_POINTS, 1, timeout_s=20), "no subscription came through"
        pts = np.random.default_rng(0).normal(size=(200, 4)).astype(np.float32)
        pub.send(wire.encode(wire.TOPIC_POINTS, pts, seq=1, stamp_ns=1, frame_id="plaintext-marker-7c1f"))
        got = sockets.recv_frames(sub, 15_000)
        frames = None if got is None else [bytes(f) for f in got]
    finally:
        sub.close(0)
        pub.close()
        relay.stop.set()
        relay.join(5)
        relay.listener.close()
    return frames, bytes(relay.seen), pts.tobytes()


@pytest.mark.slow
def test_curve_encrypts_the_stream_on_the_wire(keys):
    """What travels between a CURVE publisher and its admitted subscriber, read off a relay
    between them: the subscriber gets the scan, and neither its header (topic, schema, the
    frame_id) nor its point bytes appear in the bytes on the wire; the same setup without CURVE
    shows all three (the relay would have seen them)."""
    k, allowed = keys
    server = sockets.SocketOptions(curve_secret=str(k / "node.key_secret"), curve_allow=str(allowed))
    client = sockets.SocketOptions(curve_secret=str(k / "viewer.key_secret"), curve_server=str(k / "node.key"))
    secret = [b"plaintext-marker-7c1f", b"sapcu.pointcloud2", wire.TOPIC_POINTS.encode()]
    frames, wire_bytes, pts = _through_relay(server, client)
    assert frames is not None and b"plaintext-marker-7c1f" in frames[1] and frames[2] == pts  # delivered
    assert len(wire_bytes) > len(pts)  # the scan went through the relay ...
    assert not any(s in wire_bytes for s in secret) and pts[:64] not in wire_bytes  # ... encrypted
    frames, wire_bytes, pts = _through_relay(None, None)
    assert frames is not None and all(s in wire_bytes for s in secret) and pts[:64] in wire_bytes
