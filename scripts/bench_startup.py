#!/usr/bin/env python
"""Start-up benchmark: seconds from starting a `sapcu node` process to its "ready" log line (ready
to take a frame: model loaded, kernels compiled or loaded from the cache by the warm-up scan).

    .venv/bin/python scripts/bench_startup.py              # 3 starts, the shipped sapcu method
    NUMBA_CACHE_DIR=$(mktemp -d) .venv/bin/python scripts/bench_startup.py --runs 1   # a cold cache

Prints one JSON object: per run, the wall seconds to the line and the node's own ready_s and
warm-up seconds; exit 1 when a node does not get ready within --timeout.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
READY = re.compile(r"ready in ([\d.]+|None) s after the process started \(warm-up scan ([\d.]+) s\)")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_once(args, timeout_s: float) -> dict:
    """One node process: seconds to its ready line; then SIGTERM."""
    cmd = [sys.executable, "-m", "pipeline.app.cli", "node", "--method", args.method]
    cmd += ["--model", args.model] if args.model else []
    cmd += ["--input", f"tcp://127.0.0.1:{_port()}", "--output", f"tcp://127.0.0.1:{_port()}"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    found = None
    try:
        for line in proc.stdout:  # the node logs to stderr, merged here
            m = READY.search(line)
            if m:
                found = (time.monotonic() - t0, m.group(1), float(m.group(2)))
                break
            if time.monotonic() - t0 > timeout_s:
                break
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
    if found is None:
        raise TimeoutError(f"bench_startup: no ready line within {timeout_s:g} s (exit {proc.returncode})")
    wall, ready, warm = found
    return {"wall_to_ready_s": round(wall, 2), "ready_s": None if ready == "None" else float(ready), "warmup_s": warm}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--method", default="sapcu", choices=["sapcu", "midpoint"])
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds a start may take")
    ap.add_argument("--model", default="", help="the node's --model (default: the shipped one)")
    args = ap.parse_args()
    try:
        runs = [start_once(args, args.timeout) for _ in range(args.runs)]
    except TimeoutError as exc:
        print(exc, file=sys.stderr)
        return 1
    walls = [r["wall_to_ready_s"] for r in runs]
    out = {
        "method": args.method,
        "numba_cache_dir": os.environ.get("NUMBA_CACHE_DIR", ""),
        "runs": runs,
        "max_wall_to_ready_s": max(walls),
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
