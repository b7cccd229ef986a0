"""Process lifecycle shared by the long-running commands (node, replay, view, record).

`python -m msgs.lifecycle COMMAND ...` runs `sapcu COMMAND ...` with SIGINT/SIGTERM caught from
its first instruction: a stop request that comes while the CLI is still importing (seconds, for
torch/open3d) is remembered and honoured as soon as the command calls stop_on_signals(), instead
of a KeyboardInterrupt traceback. The launcher starts its processes this way, with both signals
blocked until then, so not even one sent during interpreter start-up is lost or fatal.
"""

from __future__ import annotations

import json
import signal
import sys
import threading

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


def main() -> int:
    from msgs import lifecycle  # the importable module (not this __main__ copy) holds the flag

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lifecycle._early)
    # The launcher starts us with both blocked (so one sent during interpreter start-up waits):
    # now that the handler is in place, let a pending one in.
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    from pipeline.app.cli import main as cli_main

    return cli_main(sys.argv[1:])


if __name__ == "__main__":
    sys.exit(main())
