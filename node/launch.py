"""The launcher: start the processes of a declarative launch file (launch/*.toml), like ROS 2 launch.

A launch file has an optional [arguments] table (defaults, overridable as `name:=value` on the
command line, used as ${name} in any string; ${launch_dir} is the file's folder) and a list of
[[process]] tables:

    [[process]]
    name = "upsampler"          # log prefix [upsampler]
    command = "node"            # a sapcu subcommand
    args = []                   # positional arguments (optional)
    required = false            # true: when it exits 0, the stream has ended: the others get
                                #       --finish-timeout seconds to finish by themselves
    stop_at_end = false         # true: a process that never finishes by itself (scale-out roles):
                                #       stopped, without error, once the stream has ended
    [process.params]            # options: key -> --key value (true -> --key, false -> omitted,
    rate = 8.0                  #          a list -> --key v1 v2 ...)

Every process runs as `python -m pipeline.app.run <command> ...` (the sapcu CLI, with stop signals
caught from the first instruction) in its own session, its output prefixed with [name].

The launch ends when every process has exited. Nothing waits for ever: a process that fails
(non-zero exit) stops everything; after a required process finishes, one that is still running
--finish-timeout seconds later is stopped and reported; --timeout bounds the whole launch; a
stopped process gets --grace seconds after SIGINT before SIGKILL. Each limit that runs out is
one `[launch] error: ...` line. At the end a table gives each process's frames in, out, dropped
and rejected (from the `sapcu.summary` line each streaming command prints as it exits). The exit
code is 0 when every process finished or was stopped cleanly and no limit ran out, 1 otherwise.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.errors import InputError

_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")

# The launch's limits, seconds (`sapcu launch --grace --finish-timeout --timeout` defaults):
GRACE_S = 15.0  # SIGINT to SIGKILL for a process being stopped
FINISH_TIMEOUT_S = 30.0  # how long the others may take to finish after a required process did
TIMEOUT_S = 0.0  # the whole launch (0 = no limit)


@dataclass
class ProcessSpec:
    name: str
    command: str
    argv: list[str]
    required: bool = False
    stop_at_end: bool = False


@dataclass
class Running:
    spec: ProcessSpec
    proc: subprocess.Popen
    reader: threading.Thread
    code: int | None = None
    stopping: bool = False
    lines: list[str] = field(default_factory=list)
    summary: dict | None = None  # its `sapcu.summary` line, once printed


def _substitute(value, env: dict[str, str], where: str):
    if isinstance(value, str):

        def repl(m):
            if m.group(1) not in env:
                raise InputError(f"{where}: unknown launch argument ${{{m.group(1)}}}")
            return env[m.group(1)]

        return _VAR.sub(repl, value)
    if isinstance(value, list):
        return [_substitute(v, env, where) for v in value]
    return value


def _to_argv(params: dict, env: dict[str, str], where: str) -> list[str]:
    argv: list[str] = []
    for key, value in params.items():
        flag = "--" + key.replace("_", "-")
        value = _substitute(value, env, f"{where}.{key}")
        if value is True or (isinstance(value, str) and value.lower() == "true"):
            argv.append(flag)
        elif value is False or (isinstance(value, str) and value.lower() == "false"):
            continue
        elif isinstance(value, list):
            argv += [flag, *(str(v) for v in value)]
        elif isinstance(value, dict):
            raise InputError(f"{where}.{key}: nested tables are not parameters")
        else:
            argv += [flag, str(value)]
    return argv


def load_launch(path: str, overrides: list[str] = ()) -> list[ProcessSpec]:
    """Parse a launch file and its `name:=value` overrides into process specs (InputError if bad)."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise InputError(f"launch file {path} does not exist") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"launch file {path}: {exc}") from None
    unknown = set(data) - {"arguments", "process", "description"}
    if unknown:
        raise InputError(f"launch file {path}: unknown table(s) {sorted(unknown)}")
    env = {k: str(v).lower() if isinstance(v, bool) else str(v) for k, v in data.get("arguments", {}).items()}
    for item in overrides:
        name, sep, value = item.partition(":=")
        if not sep or name not in env:
            raise InputError(f"launch argument {item!r}: expected NAME:=VALUE with NAME one of {sorted(env)}")
        env[name] = value
    env["launch_dir"] = str(p.resolve().parent)
    procs = data.get("process", [])
    if not isinstance(procs, list) or not procs:
        raise InputError(f"launch file {path}: no [[process]] entries")
    specs, names = [], set()
    for i, entry in enumerate(procs):
        where = f"{path}: process {i}"
        bad = set(entry) - {"name", "command", "args", "params", "required", "stop_at_end"}
        if bad or "name" not in entry or "command" not in entry:
            raise InputError(
                f"{where}: needs name and command (and optional args, params, required, stop_at_end), "
                f"got {sorted(entry)}"
            )
        if entry["name"] in names:
            raise InputError(f"{where}: duplicate name {entry['name']!r}")
        names.add(entry["name"])
        args = [str(a) for a in _substitute(list(entry.get("args", [])), env, where)]
        argv = [entry["command"], *args, *_to_argv(entry.get("params", {}), env, where)]
        specs.append(
            ProcessSpec(
                entry["name"],
                entry["command"],
                argv,
                bool(entry.get("required", False)),
                bool(entry.get("stop_at_end", False)),
            )
        )
    return specs


def _pump(run: Running, lock: threading.Lock) -> None:
    from msgs.lifecycle import SUMMARY

    for line in run.proc.stdout:
        if line.startswith(SUMMARY + " "):
            try:
                run.summary = json.loads(line[len(SUMMARY) + 1 :])
                continue
            except ValueError:
                pass  # not ours after all: print it
        with lock:
            sys.stdout.write(f"[{run.spec.name}] {line}")
            sys.stdout.flush()


def launch(
    path: str,
    overrides: list[str] = (),
    *,
    grace_s: float = GRACE_S,
    dry_run: bool = False,
    finish_timeout_s: float = FINISH_TIMEOUT_S,
    timeout_s: float = TIMEOUT_S,
) -> int:
    """Run a launch file to its end (docs above); returns the exit code. finish_timeout_s: how
    long the others may take to finish after a required process did; timeout_s: the whole
    launch (0 = no limit); grace_s: SIGINT to SIGKILL."""
    specs = load_launch(path, overrides)
    base = [sys.executable, "-m", "pipeline.app.run"]  # = sapcu, with stop signals caught from the start
    if dry_run:
        for s in specs:
            print(f"[{s.name}] sapcu " + " ".join(s.argv))
        return 0
    stop = threading.Event()
    prev = (
        {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
        if threading.current_thread() is threading.main_thread()
        else {}
    )
    lock = threading.Lock()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    running: list[Running] = []
    failed = False
    t0 = time.monotonic()
    try:
        for s in specs:
            # Blocked stop signals are inherited: one sent before the child's handlers exist stays
            # pending until pipeline.app.run unblocks them (instead of killing a half-started child).
            mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
            try:
                proc = subprocess.Popen(
                    base + s.argv,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.STDOUT,
                    text=True,
                    bufsize=1,
                    env=env,
                    start_new_session=True,
                )
            finally:
                signal.pthread_sigmask(signal.SIG_SETMASK, mask)
            run = Running(s, proc, threading.Thread(target=lambda: None))
            run.reader = threading.Thread(target=_pump, args=(run, lock), daemon=True)
            run.reader.start()
            running.append(run)
            print(f"[launch] started {s.name} (pid {proc.pid}): sapcu {' '.join(s.argv)}", flush=True)
        failed = _supervise(running, stop, grace_s, finish_timeout_s, timeout_s, t0)
    finally:
        failed |= _stop_all(running, grace_s)
        for sig, handler in prev.items():
            signal.signal(sig, handler)
        for r in running:
            r.reader.join(2.0)
        _print_summary(running, time.monotonic() - t0)
    return 1 if failed else 0


def _supervise(
    running: list[Running], stop: threading.Event, grace_s: float, finish_timeout_s: float, timeout_s: float, t0: float
) -> bool:
    """Watch the processes until all have exited (or a stop / limit); True if the launch failed."""
    failed = False
    t_end = None  # when a required process finished: the stream has ended
    while not stop.is_set():
        now = time.monotonic()
        for r in running:
            if r.code is None and (code := r.proc.poll()) is not None:
                r.code = code
                print(f"[launch] {r.spec.name} exited with code {code}", flush=True)
                if code != 0:
                    print(f"[launch] {r.spec.name} failed: stopping all", flush=True)
                    return True
                if r.spec.required and t_end is None:
                    t_end = now
                    print(f"[launch] {r.spec.name} (required) finished: the stream has ended", flush=True)
        alive = [r for r in running if r.code is None]
        if not alive:
            print("[launch] every process finished", flush=True)
            return failed
        if t_end is not None:
            for r in alive:
                if r.spec.stop_at_end and not r.stopping:
                    _interrupt(r)
            late = [r for r in alive if not r.spec.stop_at_end]
            if late and now - t_end > finish_timeout_s:
                names = ", ".join(r.spec.name for r in late)
                print(
                    f"[launch] error: {names} still running {finish_timeout_s:g} s after the stream ended "
                    f"(--finish-timeout): stopping",
                    flush=True,
                )
                return True
        if timeout_s and now - t0 > timeout_s:
            names = ", ".join(r.spec.name for r in alive)
            print(f"[launch] error: {names} still running after {timeout_s:g} s (--timeout): stopping", flush=True)
            return True
        time.sleep(0.05)
    print("[launch] stop requested: stopping all", flush=True)
    return failed


def _interrupt(r: Running) -> None:
    r.stopping = True
    try:
        r.proc.send_signal(signal.SIGINT)
    except ProcessLookupError:
        pass


def _stop_all(running: list[Running], grace_s: float) -> bool:
    """SIGINT every live process (last started first), SIGKILL stragglers; True if any failed."""
    failed = False
    for r in reversed(running):
        if r.proc.poll() is None and not r.stopping:
            _interrupt(r)
    deadline = time.monotonic() + grace_s
    for r in running:
        try:
            r.proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            print(
                f"[launch] error: {r.spec.name} did not stop within {grace_s:g} s of SIGINT (--grace): killing it",
                flush=True,
            )
            r.proc.kill()
            r.proc.wait()
            failed = True
        if r.code is None:
            r.code = r.proc.returncode
            if r.code != 0:
                print(f"[launch] {r.spec.name} exited with code {r.code} while stopping", flush=True)
                failed = True
    return failed


def _print_summary(running: list[Running], wall_s: float) -> None:
    """The end-of-launch table: per process, its exit and frames in / out / dropped / rejected."""
    rows = [("process", "exit", "in", "out", "dropped", "rejected", "end")]
    for r in running:
        s = r.summary or {}
        get = lambda k, s=s: "-" if k not in s else str(s[k])
        code = "-" if r.code is None else ("stopped" if r.stopping and r.code == 0 else str(r.code))
        rows.append(
            (
                r.spec.name,
                code,
                get("frames_in"),
                get("frames_out"),
                get("dropped"),
                get("rejected"),
                "-" if "ended" not in s else ("yes" if s["ended"] else "no"),
            )
        )
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    print(f"[launch] summary after {wall_s:.1f} s:", flush=True)
    for row in rows:
        print(
            "[launch]   " + "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths))),
            flush=True,
        )
