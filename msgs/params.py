"""Parameters from a TOML file and the command line, with the same names (like ROS 2 params).

`--params FILE.toml` holds a flat table of option names (dashes or underscores); values on the
command line win over the file, the file over the defaults.
"""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

from pipeline.errors import InputError


def load_params_file(path: str, parser: argparse.ArgumentParser, section: str | None = None) -> dict:
    """{dest: value} from a TOML file (optionally its [section]); InputError for unknown names."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(f"params file {path} does not exist") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"params file {path}: {exc}") from None
    if section and isinstance(data.get(section), dict):
        data = data[section]
    known = {a.dest for a in parser._actions}
    out = {}
    for key, value in data.items():
        dest = key.replace("-", "_")
        if dest not in known or dest in ("help", "params", "func"):
            raise InputError(f"params file {path}: unknown parameter {key!r}")
        out[dest] = value
    return out


def parse_with_params(parser: argparse.ArgumentParser, args: argparse.Namespace, section: str | None = None):
    """Re-apply a --params file under the explicit command-line values of args."""
    if not getattr(args, "params", None):
        return args
    file_vals = load_params_file(args.params, parser, section)
    defaults = {a.dest: a.default for a in parser._actions}
    for dest, value in file_vals.items():
        if getattr(args, dest, None) == defaults.get(dest):  # not given on the command line
            setattr(args, dest, value)
    return args
