"""The step loop train-context and train-image share: optimise, average, log, checkpoint."""

from __future__ import annotations

import csv
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch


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
