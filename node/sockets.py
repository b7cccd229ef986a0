"""Every ZeroMQ socket of the system is made here (one place to add CURVE, PUSH/PULL scale-out, ...).

Publishers are XPUB sockets: they send like PUB but also see subscriptions, so a publisher can wait
until its subscribers are connected instead of losing the first messages (ZeroMQ's "slow joiner").
Flow control ("as fast as the subscriber takes them") is credit based: the publisher binds a PULL
socket, each consumer PUSHes one credit message per frame it is ready for (docs/wire_format.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import zmq

from pipeline.errors import InputError

CREDIT = b"credit"


@dataclass
class SocketOptions:
    """Options shared by all sockets. HWMs count messages; maxmsgsize is bytes (-1 = no limit)."""

    sndhwm: int = 4            # a few full scans; beyond that newest-wins happens at the receiver
    rcvhwm: int = 4
    linger_ms: int = 200       # let queued output leave on close, but never hang shutdown
    maxmsgsize: int = 256 << 20  # 256 MiB: a 2M-point x 8-float cloud fits, a garbage length does not


_context: zmq.Context | None = None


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


def _attach(sock: zmq.Socket, endpoint: str, bind: bool) -> None:
    try:
        sock.bind(endpoint) if bind else sock.connect(endpoint)
    except zmq.ZMQError as exc:
        sock.close(0)
        raise InputError(f"cannot {'bind' if bind else 'connect'} {endpoint}: {exc}") from None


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

    def send(self, frames) -> None:
        self.sock.send_multipart(frames, copy=False)

    def close(self) -> None:
        self.sock.close()


def make_pub(endpoint: str, *, bind: bool = True, opts: SocketOptions | None = None) -> Publisher:
    """A publisher on endpoint (binds by default, e.g. tcp://127.0.0.1:5555)."""
    opts = opts or SocketOptions()
    sock = context().socket(zmq.XPUB)
    _apply(sock, opts)
    sock.setsockopt(zmq.XPUB_VERBOSER, 1)  # report every (un)subscription, not just the first
    _attach(sock, endpoint, bind)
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
    opts = opts or SocketOptions()
    sock = context().socket(zmq.SUB)
    _apply(sock, opts)
    if conflate:
        sock.setsockopt(zmq.CONFLATE, 1)
    for t in topics:
        sock.setsockopt(zmq.SUBSCRIBE, t.encode("utf-8"))
    for ep in [endpoints] if isinstance(endpoints, str) else endpoints:
        _attach(sock, ep, bind)
    return sock


def make_credit_source(endpoint: str, *, opts: SocketOptions | None = None) -> zmq.Socket:
    """The consumer side of flow control: a PUSH socket that sends one CREDIT per wanted frame."""
    opts = opts or SocketOptions()
    sock = context().socket(zmq.PUSH)
    _apply(sock, opts)
    sock.setsockopt(zmq.SNDHWM, 1000)  # credits are tiny; never block the worker on them
    _attach(sock, endpoint, False)
    return sock


def make_credit_sink(endpoint: str, *, opts: SocketOptions | None = None) -> zmq.Socket:
    """The publisher side of flow control: a bound PULL socket counting credits."""
    opts = opts or SocketOptions()
    sock = context().socket(zmq.PULL)
    _apply(sock, opts)
    sock.setsockopt(zmq.RCVHWM, 1000)
    sock.setsockopt(zmq.MAXMSGSIZE, 1024)
    _attach(sock, endpoint, True)
    return sock


def send_credit(sock: zmq.Socket) -> None:
    try:
        sock.send(CREDIT, zmq.NOBLOCK)
    except zmq.Again:  # the producer is gone or saturated with credits already: nothing to wait for
        pass


def recv_frames(sock: zmq.Socket, timeout_ms: int):
    """recv_multipart(copy=False) with a timeout; None when nothing came."""
    if sock.poll(timeout_ms, zmq.POLLIN):
        return sock.recv_multipart(copy=False)
    return None


def tcp(port: int, host: str = "127.0.0.1") -> str:
    return f"tcp://{host}:{port}"
