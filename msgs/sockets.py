"""Every ZeroMQ socket of the system is made here (one place to add CURVE, PUSH/PULL scale-out, ...).

Publishers are XPUB sockets: they send like PUB but also see subscriptions, so a publisher can wait
until its subscribers are connected instead of losing the first messages (ZeroMQ's "slow joiner").
Flow control ("as fast as the subscriber takes them") is credit based: the publisher binds a PULL
socket, each consumer PUSHes one credit message per frame it is ready for (docs/wire_format.md).
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

import zmq

from msgs.errors import InputError

CREDIT = b"credit"  # one more frame, please
RETRY = b"retry"  # "retry SEQ": nothing came since my last credit; SEQ = last seq I received
END_ACK = b"end"  # the end of stream reached me: the replay may exit
log = logging.getLogger("sapcu.sockets")


@dataclass
class SocketOptions:
    """Options shared by all sockets. HWMs count messages; maxmsgsize is bytes (-1 = no limit).

    Reconnection is ZeroMQ's own: a connecting socket retries every reconnect_ivl_ms, backing off
    to reconnect_ivl_max_ms, for ever, so a restarted peer is found again without our help.
    Heartbeats (ZMTP PING) notice a peer that vanished without closing its TCP connection (a
    crashed machine, a pulled cable) within heartbeat_timeout_ms.

    CURVE (docs/scale_out.md): curve_secret is this process's key file from `sapcu keys`;
    binding sockets then are CURVE servers that admit only the public keys in the folder
    curve_allow; connecting sockets are clients that need the server's public key file
    curve_server. Empty strings: plain TCP.
    """

    sndhwm: int = 4  # a few full scans; beyond that newest-wins happens at the receiver
    rcvhwm: int = 4
    linger_ms: int = 200  # let queued output leave on close, but never hang shutdown
    maxmsgsize: int = 256 << 20  # 256 MiB: a 2M-point x 8-float cloud fits, a garbage length does not
    reconnect_ivl_ms: int = 100
    reconnect_ivl_max_ms: int = 2000
    heartbeat_ivl_ms: int = 1000
    heartbeat_timeout_ms: int = 5000
    curve_secret: str = ""  # own key file (NAME.key_secret)
    curve_server: str = ""  # connecting sockets: the server's public key file (NAME.key)
    curve_allow: str = ""  # binding sockets: folder of allowed clients' public key files


_context: zmq.Context | None = None
_auth = None  # the process's ZAP authenticator (zmq.auth.thread), started for the first CURVE server
LOOPBACK = ("127.0.0.1", "localhost", "::1", "[::1]")


def context() -> zmq.Context:
    """The process-wide context (one I/O thread is plenty for loopback point clouds)."""
    global _context
    if _context is None or _context.closed:
        _context = zmq.Context.instance()
    return _context


def _apply(sock: zmq.Socket, opts: SocketOptions) -> None:
    sock.setsockopt(zmq.SNDHWM, opts.sndhwm)
    sock.setsockopt(zmq.RCVHWM, opts.rcvhwm)
    sock.setsockopt(zmq.LINGER, opts.linger_ms)
    sock.setsockopt(zmq.MAXMSGSIZE, opts.maxmsgsize)
    sock.setsockopt(zmq.RECONNECT_IVL, opts.reconnect_ivl_ms)
    sock.setsockopt(zmq.RECONNECT_IVL_MAX, opts.reconnect_ivl_max_ms)
    sock.setsockopt(zmq.HEARTBEAT_IVL, opts.heartbeat_ivl_ms)
    sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, opts.heartbeat_timeout_ms)


def _load_key(path: str, secret: bool) -> tuple[bytes, bytes | None]:
    import zmq.auth

    try:
        public, sec = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read CURVE key file {path}: {exc}") from None
    if secret and sec is None:
        raise InputError(f"{path} holds no secret key; give the NAME.key_secret file `sapcu keys` wrote")
    return public, sec


def _curve(sock: zmq.Socket, opts: SocketOptions, bind: bool) -> None:
    """Make sock a CURVE server (bind) or client (connect) when opts ask for it."""
    global _auth
    if not (opts.curve_secret or opts.curve_server or opts.curve_allow):
        return
    if not opts.curve_secret:
        raise InputError("CURVE needs --curve-secret (this process's key file from `sapcu keys`)")
    public, secret = _load_key(opts.curve_secret, True)
    sock.curve_publickey, sock.curve_secretkey = public, secret
    if bind:
        if not opts.curve_allow:
            raise InputError("a CURVE server needs --curve-allow (folder of allowed clients' public keys)")
        folder = Path(opts.curve_allow)
        if not folder.is_dir():
            raise InputError(f"--curve-allow {folder} is not a folder")
        if _auth is None:
            from zmq.auth.thread import ThreadAuthenticator

            _auth = ThreadAuthenticator(context(), log=logging.getLogger("sapcu.auth"))
            _auth.start()
        # One ZAP domain per allowed-keys folder, so sockets with different folders coexist.
        domain = str(folder.resolve())
        _auth.configure_curve(domain=domain, location=domain)
        sock.zap_domain = domain.encode("utf-8")
        sock.curve_server = True
    else:
        if not opts.curve_server:
            raise InputError("a CURVE client needs --curve-server (the public key file of the peer it connects to)")
        sock.curve_serverkey = _load_key(opts.curve_server, False)[0]


def _attach(sock: zmq.Socket, endpoint: str, bind: bool, opts: SocketOptions | None = None) -> None:
    try:
        if opts is not None:
            _curve(sock, opts, bind)
        if bind:
            host = urlparse(endpoint).hostname if endpoint.startswith("tcp://") else "127.0.0.1"
            if host not in LOOPBACK:  # the user asked for it explicitly: allowed, but said aloud
                log.warning(
                    "binding %s: reachable from other machines%s",
                    endpoint,
                    "" if opts is not None and opts.curve_secret else " WITHOUT encryption (see --curve-secret)",
                )
        if bind:
            _bind(sock, endpoint)
        else:
            sock.connect(endpoint)
    except zmq.ZMQError as exc:
        sock.close(0)
        raise InputError(f"cannot {'bind' if bind else 'connect'} {endpoint}: {exc}") from None
    except InputError:
        sock.close(0)
        raise


BIND_RETRY_S = 5.0  # a port a process (or an earlier socket of ours) just closed may take a moment


def _bind(sock: zmq.Socket, endpoint: str) -> None:
    """bind, retrying while the address is still in use for up to BIND_RETRY_S: ZeroMQ closes a
    socket's listener in its I/O thread, so a process restarted at once (or a replay re-created
    on the same endpoint) can find the port still held for a moment, longer on a busy CPU."""
    deadline = time.monotonic() + BIND_RETRY_S
    while True:
        try:
            sock.bind(endpoint)
            return
        except zmq.ZMQError as exc:
            if exc.errno != zmq.EADDRINUSE or time.monotonic() > deadline:
                raise
            time.sleep(0.05)


class Publisher:
    """XPUB wrapper: send messages, count subscriptions, wait for subscribers."""

    def __init__(self, sock: zmq.Socket, endpoint: str):
        self.sock = sock
        self.endpoint = endpoint
        self.subscriptions: dict[bytes, int] = {}

    def poll_subscriptions(self, timeout_ms: int = 0) -> None:
        """Read pending (un)subscription messages: b'\\x01' + topic, b'\\x00' + topic."""
        while self.sock.poll(timeout_ms, zmq.POLLIN):
            msg = self.sock.recv()
            if msg:
                delta = 1 if msg[0] == 1 else -1
                self.subscriptions[msg[1:]] = max(0, self.subscriptions.get(msg[1:], 0) + delta)
            timeout_ms = 0

    def subscribers(self, topic: str) -> int:
        """Subscriptions whose prefix matches topic (a subscriber may hold several)."""
        t = topic.encode("utf-8")
        return sum(n for prefix, n in self.subscriptions.items() if t.startswith(prefix))

    def subscribed_topics(self) -> list[str]:
        """The topic prefixes subscribed to now, sorted ("" is a subscription to everything)."""
        return sorted(t.decode("utf-8", "replace") for t, n in self.subscriptions.items() if n > 0)

    def wait_for_subscribers(self, topic: str, n: int, timeout_s: float | None = None, stop=None) -> bool:
        """Block until n subscriptions cover topic; False on timeout or when stop() is true."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while self.subscribers(topic) < n:
            if stop is not None and stop():
                return False
            if deadline is not None and time.monotonic() > deadline:
                return False
            self.poll_subscriptions(50)
        return True

    def send(self, frames) -> bool:
        """Send without ever blocking; False (the caller counts it) when ZeroMQ would block.

        A PUB socket drops a message for each subscriber whose queue is full (SNDHWM) on its own,
        so one slow or vanished subscriber costs the others nothing; they see it as a seq gap.
        The frames are copied into ZeroMQ's own buffers (a few ms for an 8x full scan): sent
        zero-copy, a message still queued when the process exits (a node's last output after
        SIGTERM, within the socket's linger) was read by ZeroMQ's I/O thread from Python
        buffers the interpreter's teardown had freed, and the process died (SIGSEGV, or SIGABRT
        "Bad address (src/tcp.cpp)"; tests/test_node.py's SIGTERM test under load).
        """
        try:
            self.sock.send_multipart(frames, copy=True, flags=zmq.NOBLOCK)
            return True
        except zmq.Again:
            return False

    def close(self) -> None:
        self.sock.close()


def make_pub(endpoint: str, *, bind: bool = True, opts: SocketOptions | None = None) -> Publisher:
    """A publisher on endpoint (binds by default, e.g. tcp://127.0.0.1:5555)."""
    opts = opts or SocketOptions()
    sock = context().socket(zmq.XPUB)
    _apply(sock, opts)
    sock.setsockopt(zmq.XPUB_VERBOSER, 1)  # report every (un)subscription, not just the first
    _attach(sock, endpoint, bind, opts)
    if bind:  # a wildcard port (tcp://127.0.0.1:*) resolves to the real one here
        endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
    return Publisher(sock, endpoint)


def make_sub(
    endpoints: str | list[str],
    topics: list[str],
    *,
    bind: bool = False,
    opts: SocketOptions | None = None,
    conflate: bool = False,
) -> zmq.Socket:
    """A SUB socket subscribed to topics (prefix match: check the topic frame exactly on receipt)."""
    return _sub(endpoints, topics, bind, opts, conflate, guarded=False)[0]


def make_guarded_sub(
    endpoints: str | list[str], topics: list[str], *, opts: SocketOptions | None = None
) -> tuple[zmq.Socket, ConnectionGuard]:
    """A connecting SUB socket and its ConnectionGuard, the guard watching the socket *before*
    it connects: a connection ZeroMQ cuts at once (a message over --maxmsgsize sent as soon as
    the subscription arrived) is then seen and made again. A guard made after connect() can
    miss that drop, and the stream stops for good (tests/test_security.py, beside a busy CPU)."""
    return _sub(endpoints, topics, False, opts, False, guarded=True)


def _sub(endpoints, topics, bind, opts, conflate, guarded):
    opts = opts or SocketOptions()
    eps = [endpoints] if isinstance(endpoints, str) else list(endpoints)
    sock = context().socket(zmq.SUB)
    _apply(sock, opts)
    if conflate:
        sock.setsockopt(zmq.CONFLATE, 1)
    for t in topics:
        sock.setsockopt(zmq.SUBSCRIBE, t.encode("utf-8"))
    guard = ConnectionGuard(sock, eps) if guarded else None
    try:
        for ep in eps:
            _attach(sock, ep, bind, opts)
    except InputError:
        if guard is not None:
            guard.close()
        raise
    return sock, guard


def make_credit_source(endpoint: str, *, opts: SocketOptions | None = None) -> zmq.Socket:
    """The consumer side of flow control: a PUSH socket that sends one CREDIT per wanted frame."""
    opts = opts or SocketOptions()
    sock = context().socket(zmq.PUSH)
    _apply(sock, opts)
    sock.setsockopt(zmq.SNDHWM, 1000)  # credits are tiny; never block the worker on them
    sock.setsockopt(zmq.IMMEDIATE, 1)  # queue only on live connections: no stale burst for a restarted replay
    _attach(sock, endpoint, False, opts)
    return sock


def make_credit_sink(endpoint: str, *, opts: SocketOptions | None = None) -> zmq.Socket:
    """The publisher side of flow control: a bound PULL socket counting credits."""
    opts = opts or SocketOptions()
    sock = context().socket(zmq.PULL)
    _apply(sock, opts)
    sock.setsockopt(zmq.RCVHWM, 1000)
    sock.setsockopt(zmq.MAXMSGSIZE, 1024)
    _attach(sock, endpoint, True, opts)
    return sock


def send_credit(sock: zmq.Socket, msg: bytes = CREDIT) -> bool:
    """Send one flow-control message without blocking; False when it could not leave (no live
    connection: the producer is gone or not connected yet). A lost credit is recovered by the
    consumer's retry (send_retry) after --credit-timeout."""
    try:
        sock.send(msg, zmq.NOBLOCK)
        return True
    except zmq.Again:
        return False


def send_retry(sock: zmq.Socket, last_seq: int | None) -> bool:
    """Repeat a credit that may have been lost, naming the last seq received (None: none yet),
    so the producer sends that frame's successor again rather than a new frame."""
    return send_credit(sock, RETRY if last_seq is None else RETRY + b" %d" % last_seq)


def recv_frames(sock: zmq.Socket, timeout_ms: int):
    """recv_multipart(copy=False) with a timeout; None when nothing came."""
    if sock.poll(timeout_ms, zmq.POLLIN):
        return sock.recv_multipart(copy=False)
    return None


def tcp(port: int, host: str = "127.0.0.1") -> str:
    return f"tcp://{host}:{port}"


def make_socket(kind: int, endpoint: str, *, bind: bool, opts: SocketOptions | None = None) -> zmq.Socket:
    """Any other socket type (scale-out: ROUTER/DEALER/PUSH/PULL) with the shared options applied."""
    opts = opts or SocketOptions()
    sock = context().socket(kind)
    _apply(sock, opts)
    _attach(sock, endpoint, bind, opts)
    return sock


def write_keypair(folder: str, name: str) -> tuple[Path, Path]:
    """A new CURVE keypair: (FOLDER/NAME.key public, FOLDER/NAME.key_secret); never overwrites."""
    import zmq.auth

    d = Path(folder)
    pub, sec = d / f"{name}.key", d / f"{name}.key_secret"
    if pub.exists() or sec.exists():
        raise InputError(f"{pub} or {sec} exists already; keys are never overwritten")
    d.mkdir(parents=True, exist_ok=True)
    pub_file, sec_file = zmq.auth.create_certificates(str(d), name)
    Path(sec_file).chmod(0o600)  # the secret key: owner only
    return Path(pub_file), Path(sec_file)


class ConnectionGuard:
    """Re-connects what ZeroMQ gives up on, and tells a connection that broke from a peer that left.

    A connection dropped for a protocol error (a message over ZMQ_MAXMSGSIZE, a broken or hostile
    peer) is not retried by ZeroMQ; one whose peer went away (closed, exited, killed, restarted)
    is: ZeroMQ then reports CONNECT_RETRIED and reconnects by itself. The guard watches the
    socket's events and connects an endpoint again when a DISCONNECTED is not followed by a
    CONNECTED within grace_s (once per drop; where the peer is simply gone, the new connect()
    retries like the old one). Such a drop counts as broken, unless ZeroMQ was retrying it
    (CONNECT_RETRIED seen since): then the peer left. Use it from the socket's thread.
    """

    def __init__(self, sock: zmq.Socket, endpoints: str | list[str], grace_s: float = 1.0):
        self.sock, self.grace = sock, grace_s
        self.endpoints = [endpoints] if isinstance(endpoints, str) else list(endpoints)
        self.mon = sock.get_monitor_socket(zmq.EVENT_DISCONNECTED | zmq.EVENT_CONNECT_RETRIED | zmq.EVENT_CONNECTED)
        self.pending: dict[str, float] = {}  # endpoint -> when it was dropped without a retry (yet)
        self.retried: set[str] = set()  # pending endpoints ZeroMQ is retrying: their peer left
        self.drops = 0

    def check(self) -> tuple[int, int]:
        """Handle pending events; returns (connections that broke and were made again, peers
        that left) since the last call."""
        from zmq.utils.monitor import recv_monitor_message

        now = time.monotonic()
        while self.mon.poll(0):
            ev = recv_monitor_message(self.mon)
            ep = ev["endpoint"].decode("utf-8", "replace")
            if ev["event"] == zmq.EVENT_DISCONNECTED:
                self.pending[ep] = now
                self.retried.discard(ep)
            elif ev["event"] == zmq.EVENT_CONNECTED:  # up again: nothing to do
                self.pending.pop(ep, None)
                self.retried.discard(ep)
            elif ep in self.pending:  # CONNECT_RETRIED: ZeroMQ reconnects by itself, the peer is gone
                self.retried.add(ep)
            # CONNECT_RETRIED is no proof of recovery: counting it as one left the stream stopped
            # for good after a message over --maxmsgsize in 1 of 4 runs beside a CPU-bound process
            # (tests/test_security.py); waiting for CONNECTED, 0 of 5. So both kinds are connected again.
        broke = left = 0
        for ep, t in list(self.pending.items()):
            if now - t < self.grace:
                continue
            del self.pending[ep]
            gone = ep in self.retried
            self.retried.discard(ep)
            for target in [ep] if ep in self.endpoints else self.endpoints:
                try:
                    self.sock.disconnect(target)
                except zmq.ZMQError:
                    pass  # not connected any more
                self.sock.connect(target)
            if gone:
                left += 1
                log.info("the peer at %s left (ZeroMQ retries it): connecting again", ep)
            else:
                broke += 1
                log.info(
                    "connection to %s dropped and not made again by ZeroMQ within %g s (a message over "
                    "--maxmsgsize, or a peer that broke the protocol): connecting again",
                    ep,
                    self.grace,
                )
        self.drops += broke
        return broke, left

    def close(self) -> None:
        try:
            self.sock.disable_monitor()
        except zmq.ZMQError:
            pass
        self.mon.close(0)


# --------------------------------------------------------------------------------------------
# The same options on every process's command line (node, view, replay, record, scale-out)


def add_socket_args(p: argparse.ArgumentParser) -> None:
    d = SocketOptions()
    p.add_argument("--sndhwm", type=int, default=d.sndhwm, help="send high-water mark, messages")
    p.add_argument("--rcvhwm", type=int, default=d.rcvhwm, help="receive high-water mark, messages")
    p.add_argument("--linger-ms", type=int, default=d.linger_ms, help="ms queued output may take on close")
    p.add_argument(
        "--maxmsgsize",
        type=int,
        default=d.maxmsgsize,
        help="largest accepted message, bytes (-1: any); a peer sending more is disconnected",
    )
    p.add_argument(
        "--reconnect-ivl-max-ms",
        type=int,
        default=d.reconnect_ivl_max_ms,
        help="longest wait between reconnection attempts, ms (ZeroMQ retries for ever)",
    )
    p.add_argument(
        "--heartbeat-timeout-ms",
        type=int,
        default=d.heartbeat_timeout_ms,
        help="drop a connection whose peer answers no heartbeat for this long, ms",
    )
    p.add_argument(
        "--curve-secret", default="", help="CURVE: this process's key file (NAME.key_secret from `sapcu keys`)"
    )
    p.add_argument("--curve-server", default="", help="CURVE: public key file of the servers this process connects to")
    p.add_argument("--curve-allow", default="", help="CURVE: folder of client public keys the bound sockets admit")


def socket_options(args) -> SocketOptions:
    for name in ("sndhwm", "rcvhwm", "reconnect_ivl_max_ms", "heartbeat_timeout_ms"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.maxmsgsize == 0 or args.maxmsgsize < -1:
        raise InputError(f"--maxmsgsize must be > 0 bytes or -1 (no limit), got {args.maxmsgsize}")
    return SocketOptions(
        args.sndhwm,
        args.rcvhwm,
        args.linger_ms,
        args.maxmsgsize,
        reconnect_ivl_max_ms=args.reconnect_ivl_max_ms,
        heartbeat_timeout_ms=args.heartbeat_timeout_ms,
        heartbeat_ivl_ms=max(1, min(1000, args.heartbeat_timeout_ms // 3)),
        curve_secret=args.curve_secret,
        curve_server=args.curve_server,
        curve_allow=args.curve_allow,
    )
