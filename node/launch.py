"""The launcher: start the processes of a declarative launch file (launch/*.toml), like ROS 2 launch.

A launch file has an optional [arguments] table (defaults, overridable as `name:=value` on the
command line, used as ${name} in any string; ${launch_dir} is the file's folder) and a list of
[[process]] tables:

    [[process]]
    name = "upsampler"          # log prefix [upsampler]
    command = "node"            # a sapcu subcommand
    args = []                   # positional arguments (optional)
    required = false            # true: when it exits, whatever its code, everything stops
    [process.params]            # options: key -> --key value (true -> --key, false -> omitted,
    rate = 8.0                  #          a list -> --key v1 v2 ...)

Every process runs as `python -m node.lifecycle <command> ...` (the sapcu CLI, with stop signals
caught from the first instruction) in its own session, its output
prefixed with [name]. Everything is stopped (SIGINT, then SIGKILL after the grace period) on
Ctrl-C / SIGTERM, when a process fails (non-zero exit) or when a required one exits. The exit
code is 0 when nothing failed, 1 otherwise.
"""

from __future__ import annotations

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


@dataclass
class ProcessSpec:
    name: str
    command: str
    argv: list[str]
    required: bool = False


@dataclass
class Running:
    spec: ProcessSpec
    proc: subprocess.Popen
    reader: threading.Thread
    code: int | None = None
    stopping: bool = False
    lines: list[str] = field(default_factory=list)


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
        bad = set(entry) - {"name", "command", "args", "params", "required"}
        if bad or "name" not in entry or "command" not in entry:
            raise InputError(f"{where}: needs name and command (and optional args, params, required), got {sorted(entry)}")
        if entry["name"] in names:
            raise InputError(f"{where}: duplicate name {entry['name']!r}")
        names.add(entry["name"])
        args = [str(a) for a in _substitute(list(entry.get("args", [])), env, where)]
        argv = [entry["command"], *args, *_to_argv(entry.get("params", {}), env, where)]
        specs.append(ProcessSpec(entry["name"], entry["command"], argv, bool(entry.get("required", False))))
    return specs


def _pump(run: Running, lock: threading.Lock) -> None:
    for line in run.proc.stdout:
        with lock:
            sys.stdout.write(f"[{run.spec.name}] {line}")
            sys.stdout.flush()


def launch(path: str, overrides: list[str] = (), *, grace_s: float = 15.0, dry_run: bool = False) -> int:
    specs = load_launch(path, overrides)
    base = [sys.executable, "-m", "node.lifecycle"]  # = sapcu, with stop signals caught from the start
    if dry_run:
        for s in specs:
            print(f"[{s.name}] sapcu " + " ".join(s.argv))
        return 0
    stop = threading.Event()
    reason = {"text": ""}
    prev = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)} \
        if threading.current_thread() is threading.main_thread() else {}
    lock = threading.Lock()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    running: list[Running] = []
    failed = False
    try:
        for s in specs:
            # Blocked stop signals are inherited: one sent before the child's handlers exist stays
            # pending until node.lifecycle unblocks them (instead of killing a half-started child).
            mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
            try:
                proc = subprocess.Popen(base + s.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                        bufsize=1, env=env, start_new_session=True)
            finally:
                signal.pthread_sigmask(signal.SIG_SETMASK, mask)
            run = Running(s, proc, threading.Thread(target=lambda: None))
            run.reader = threading.Thread(target=_pump, args=(run, lock), daemon=True)
            run.reader.start()
            running.append(run)
            print(f"[launch] started {s.name} (pid {proc.pid}): sapcu {' '.join(s.argv)}", flush=True)
        while not stop.is_set():
            for r in running:
                if r.code is None and (code := r.proc.poll()) is not None:
                    r.code = code
                    print(f"[launch] {r.spec.name} exited with code {code}", flush=True)
                    if code != 0:
                        failed = True
                        reason["text"] = f"{r.spec.name} failed"
                        stop.set()
                    elif r.spec.required:
                        reason["text"] = f"{r.spec.name} (required) finished"
                        stop.set()
            if all(r.code is not None for r in running):
                break
            time.sleep(0.05)
        if reason["text"]:
            print(f"[launch] {reason['text']}: stopping all", flush=True)
    finally:
        failed |= _stop_all(running, grace_s)
        for sig, handler in prev.items():
            signal.signal(sig, handler)
    return 1 if failed else 0


def _stop_all(running: list[Running], grace_s: float) -> bool:
    """SIGINT every live process (last started first), SIGKILL stragglers; True if any failed."""
    failed = False
    for r in reversed(running):
        if r.proc.poll() is None:
            r.stopping = True
            try:
                r.proc.send_signal(signal.SIGINT)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + grace_s
    for r in running:
        try:
            r.proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            print(f"[launch] {r.spec.name} did not stop within {grace_s:.0f} s: killing it", flush=True)
            r.proc.kill()
            r.proc.wait()
            failed = True
        if r.stopping:
            r.code = r.proc.returncode
            if r.code != 0:
                print(f"[launch] {r.spec.name} exited with code {r.code} while stopping", flush=True)
                failed = True
        r.reader.join(2.0)
    return failed
