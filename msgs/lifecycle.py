"""Process lifecycle shared by the long-running commands (node, replay, view, record).

Stop signals (stop_on_signals), the one summary line each process prints at exit for the
launcher (print_summary), and the bounded waits' error (StreamTimeout). `python -m
pipeline.app.run COMMAND ...` (the launcher's way to start a process) catches SIGINT/SIGTERM
from its first instruction and records one that comes early here (_early), so that
stop_on_signals() honours it.
"""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
import time

_pending = False  # a stop signal arrived before stop_on_signals() was called

SUMMARY = "sapcu.summary"  # prefix of the one stdout line each streaming command prints at exit


class StreamTimeout(Exception):
    """A bounded wait of the streaming system ran out (no subscriber, no input, no end
    acknowledgement); the text is one line naming the limit and its option."""


def print_summary(process: str, **counts) -> None:
    """One line `sapcu.summary {"process": ..., "frames_in": ..., ...}` on stdout: the launcher
    collects these into its end-of-launch table (frames in, out, dropped, rejected per process)."""
    print(f"{SUMMARY} {json.dumps({'process': process, **counts}, separators=(',', ':'))}", flush=True)


def timed_out(command: str, exc: StreamTimeout) -> int:
    """Report a StreamTimeout in one line on stderr (like an InputError) and give exit code 1."""
    print(f"sapcu {command}: error: {exc}", file=sys.stderr, flush=True)
    return 1


def _early(signum, frame):
    global _pending
    _pending = True


def stop_on_signals() -> threading.Event:
    """An Event set by SIGINT or SIGTERM, so loops finish their current item and exit 0.

    Only the main thread may install handlers; elsewhere (e.g. a test thread) the event is
    returned without handlers and the caller sets it.
    """
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        if _pending:
            stop.set()
    return stop


class RateLimitedLog:
    """One warning line per rejected message, but at most `per_s` a second: a flood of garbage
    must not turn into a flood of log (the counters still count every one)."""

    def __init__(self, logger: logging.Logger, per_s: int = 20):
        self.logger, self.per_s = logger, per_s
        self.window, self.lines, self.suppressed = 0, 0, 0
        self.lock = threading.Lock()

    def log(self, fmt: str, *args) -> None:
        with self.lock:
            now = int(time.monotonic())
            if now != self.window:
                if self.suppressed:
                    self.logger.warning(
                        "... %d more rejection(s) not logged (see rejected_by_reason in stats)", self.suppressed
                    )
                self.window, self.lines, self.suppressed = now, 0, 0
            if self.lines >= self.per_s:
                self.suppressed += 1
                return
            self.lines += 1
        self.logger.warning(fmt, *args)
