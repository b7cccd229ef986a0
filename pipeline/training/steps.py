"""What train-context and train-image share: the run's start, the step loop (optimise,
average, log, checkpoint)."""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch


def start_run(cfg) -> tuple[np.random.Generator, Path]:
    """Threads, seeds and the run folder with config.json, for a training config cfg (its
    threads, seed, out): (the run's random generator, the folder)."""
    from pipeline.method.common.options import apply_threads

    apply_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=1, default=list))
    return np.random.default_rng(cfg.seed), out


def optimise(loss: torch.Tensor, net: torch.nn.Module, opt, sched, clip: float = 5.0) -> None:
    """One step of opt (then sched) on loss, gradients clipped to norm `clip`."""
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(net.parameters(), clip)
    opt.step()
    sched.step()


def run_steps(
    steps: int,
    step: Callable[[], list[float] | None],
    csv_path: Path,
    columns: list[str],
    save: Callable[[int, float], None],
    log=print,
    log_every: int = 500,
    every: int = 50,
) -> float:
    """Call step() until it has returned `steps` lists of floats (None: an episode that taught
    nothing, not counted). csv_path gets the means of each `every` steps (step, columns...,
    seconds); every `log_every` steps and at the end one log line and save(step, seconds).
    Returns the seconds it took."""
    t0, done, window = time.perf_counter(), 0, []
    with open(csv_path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["step", *columns, "seconds"])
        while done < steps:
            parts = step()
            if parts is None:
                continue
            done += 1
            window.append(parts)
            if done % every == 0 or done == steps:
                m = np.mean(window, 0)
                w.writerow([done, *np.round(m, 5), round(time.perf_counter() - t0, 1)])
                fh.flush()
                window = []
                if done % log_every == 0 or done == steps:
                    log(f"step {done}/{steps} " + " ".join(f"{c} {v:.4f}" for c, v in zip(columns, m)))
                    save(done, time.perf_counter() - t0)
    return time.perf_counter() - t0
