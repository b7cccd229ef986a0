"""Parameters from a TOML file and the command line, with the same names (like ROS 2 params).

`--params FILE.toml` holds a flat table of option names (dashes or underscores), or a table named
after the command (`[node]`). The rule is ROS 2's: command line > params file > defaults, decided by
whether an option was *given* on the command line, whatever its value (`--rate 8` wins over
`rate = 4` in the file even when 8 is the default). Each file value goes through its option's own
`type`, `nargs` and `choices`, so a bad one is one line (InputError: exit 2) like a bad flag.

`CommandParser` is the parser class of every subcommand (pipeline.app.cli): it notes, on the parsed
namespace, which options the command line gave (`given_options`).
"""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

from msgs.errors import InputError

_GIVEN = "_given_options"  # namespace attribute: frozenset of the dests the command line set
_NOT_PARAMS = ("help", "params", "func", "_parser", _GIVEN)  # dests a params file may not set


class CommandParser(argparse.ArgumentParser):
    """An ArgumentParser that records which options the command line gave: a second parse of the
    same strings with every default suppressed (argparse.SUPPRESS) sets only those. The innermost
    subcommand's record is kept."""

    def parse_known_args(self, args=None, namespace=None):
        ns, extras = super().parse_known_args(args, namespace)
        if _GIVEN not in vars(ns):
            actions = list(_actions(self).values())
            saved = [a.default for a in actions]
            try:
                for a in actions:
                    a.default = argparse.SUPPRESS
                probe, _ = super().parse_known_args(args, None)
            finally:
                for a, d in zip(actions, saved, strict=True):
                    a.default = d
            ns.__dict__[_GIVEN] = frozenset(a.dest for a in actions if hasattr(probe, a.dest))
        return ns, extras


def given_options(args: argparse.Namespace) -> frozenset:
    """The dests the command line gave (parsed by a CommandParser); empty when unknown."""
    return vars(args).get(_GIVEN, frozenset())


def _actions(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    # argparse has no public list of a parser's options; _actions is stable since Python 3.2.
    return {a.dest: a for a in parser._actions if a.dest not in _NOT_PARAMS}


def load_params_file(path: str, parser: argparse.ArgumentParser, section: str | None = None) -> dict:
    """{dest: value} from a TOML file (optionally its [section]), each value converted and checked
    as its option's command-line strings would be; InputError (one line) for an unknown name or a
    bad value."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(f"params file {path} does not exist") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, IsADirectoryError) as exc:
        raise InputError(f"params file {path}: {exc}") from None
    if section and isinstance(data.get(section), dict):
        data = data[section]
    actions = _actions(parser)
    out = {}
    for key, value in data.items():
        dest = key.replace("-", "_")
        if dest not in actions:
            raise InputError(f"params file {path}: unknown parameter {key!r}")
        try:
            out[dest] = file_value(actions[dest], value)
        except ValueError as exc:
            raise InputError(f"params file {path}: {key} = {value!r}: {exc}") from None
    return out


def file_value(action: argparse.Action, value):
    """A TOML value for `action`, as if it had been typed: a flag (store_true/false) takes a
    boolean; a list option (nargs) a list of its length; each item its `type` (from its string,
    so 4.5 is no int and true no float) and one of its `choices`. ValueError says what is wrong."""
    if action.nargs == 0:  # store_true / store_false / store_const
        if not isinstance(value, bool) or action.const not in (True, False):
            raise ValueError("expected true or false")
        return value  # the dest's value, as the name in the file is the dest's
    many = action.nargs not in (None, "?")
    if many:
        if not isinstance(value, list):
            raise ValueError("expected a list")
        n = action.nargs
        if (isinstance(n, int) and len(value) != n) or (n == "+" and not value):
            raise ValueError(f"expected {n if isinstance(n, int) else 'at least 1'} values, got {len(value)}")
        return [_one(action, v) for v in value]
    return _one(action, value)


def _one(action: argparse.Action, value):
    if isinstance(value, (list, dict, bool)) or (action.type is None and not isinstance(value, str)):
        kind = "a string" if action.type is None else f"a {getattr(action.type, '__name__', 'value')}"
        raise ValueError(f"expected {kind}")
    try:
        out = action.type(str(value)) if action.type is not None else value
    except (TypeError, ValueError, argparse.ArgumentTypeError) as exc:  # what argparse catches
        name = getattr(action.type, "__name__", "")
        raise ValueError(f"invalid {name} value" if name in ("int", "float") else str(exc)) from None
    if action.choices is not None and out not in action.choices:
        raise ValueError(f"not one of {', '.join(map(str, action.choices))}")
    return out


def parse_with_params(parser: argparse.ArgumentParser, args: argparse.Namespace, section: str | None = None):
    """Apply a --params file to args under the options the command line gave."""
    if not getattr(args, "params", None):
        return args
    given = given_options(args)
    for dest, value in load_params_file(args.params, parser, section).items():
        if dest not in given:
            setattr(args, dest, value)
    return args
