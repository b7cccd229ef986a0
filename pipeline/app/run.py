"""`python -m pipeline.app.run COMMAND ...`: `sapcu COMMAND ...` with SIGINT/SIGTERM caught from
its first instruction.

A stop request that comes while the CLI is still importing (seconds, for torch/open3d) is
remembered (msgs.lifecycle) and honoured as soon as the command calls stop_on_signals(), instead
of a KeyboardInterrupt traceback. The launcher (node/launch.py) starts its processes this way,
with both signals blocked until then, so not even one sent during interpreter start-up is lost
or fatal.
"""

from __future__ import annotations

import signal
import sys

from msgs import lifecycle  # light: the flag an early signal sets, nothing of the CLI yet


def main() -> int:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lifecycle._early)
    # The launcher starts us with both blocked (so one sent during interpreter start-up waits):
    # now that the handler is in place, let a pending one in.
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    from pipeline.app.cli import main as cli_main

    return cli_main(sys.argv[1:])


if __name__ == "__main__":
    sys.exit(main())
