"""`sapcu` console script: one entry point, subcommands registered by the package they drive.

Like `ros2 run / launch / bag`: each package (pipeline, node, replay) owns a `commands` module with
`register(subparsers)`; every handler returns an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from msgs.params import CommandParser
from pipeline.errors import InputError

# Modules that add subcommands; each has register(subparsers) -> None.
COMMAND_MODULES = ["pipeline.app.commands", "pipeline.bench.commands", "node.commands", "replay.commands"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sapcu", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=CommandParser)
    sub.required = True
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:  # a package not built yet must not break the others
            if exc.name != name:
                raise
            continue
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"sapcu {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # never a traceback for the user; SAPCU_DEBUG=1 shows it
        if os.environ.get("SAPCU_DEBUG"):
            raise
        print(f"sapcu {args.command}: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
