"""Self-supervised training of the scene-context range model (issue 23,
`pipeline.method.scan.context`): raw scans label their own decimations.

Each step takes one full-resolution scan (a real one from --scans, read by the replay
dataloaders, or a simulated HDL-64E street scan), crops it to a random arc of azimuth (camera-FOV
crops as they come), and drops part of it the ways users' scans are sparse:

* `beams:k`: keep one ring in k (k = 2..8, any phase): the 16 -> 64 beam task and its kin;
  a share `bins_p` of them keeps one row in k of a uniform-elevation image instead (what the
  range-image protocol keeps: rows of 0.42 deg hold pieces of several wandering rings);
* `random:m`: keep a random 1/m of the points;
* with probability `block_p`, also drop 1-3 azimuth blocks of 2-15 degrees from what is kept
  (missing returns: black cars, glass, sky holes).

The dropped returns are the labels of the range along their rays, and the pixels of the full
scan that hold no return (within one column either side) are the labels of "no return". The
model reads only the sparse scan. No dense ground truth, no other sensor, no mesh.

    sapcu train-context --out runs/ctx --scans A.bin B.bin --scenes 8 --steps 4000
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from pipeline.errors import InputError
from pipeline.method.scan.context import LOG_R0, ContextImage, ContextNet, ContextProjector, ContextSpec, context_image
from pipeline.method.scan.rangeimage import RangeImage, rings_look_valid
from pipeline.training.config import ContextTrainConfig
from pipeline.training.steps import optimise, run_steps, start_run


@dataclass
class FullScan:
    """One full-resolution scan, prepared once: xyz (N, 3) float64 metres in firing order, its
    RangeImage and ContextImage (the labels' grid)."""

    name: str
    xyz: np.ndarray
    img: RangeImage
    cim: ContextImage
    rings: np.ndarray | None  # (N,) the data's ring ids, None where the firing order gives them

    @staticmethod
    def of(name: str, xyz: np.ndarray, cfg: ContextTrainConfig, rings: np.ndarray | None = None) -> FullScan | None:
        r = np.linalg.norm(xyz, axis=1)
        inside = (r >= cfg.min_range) & (r <= cfg.max_range)
        xyz, rings = xyz[inside], None if rings is None else rings[inside]
        if len(xyz) < 256:
            return None
        img = RangeImage.from_points(xyz, rings)
        if not rings_look_valid(img.ring, len(xyz)) or int(img.ring.max()) < 7:
            return None
        return FullScan(name, xyz, img, context_image(img, margin=0), rings)


@dataclass
class Batch:
    """One episode: the sparse scan's network input and its labelled rays."""

    x: np.ndarray  # (IN_CHANNELS, R, C) float32
    wrap: bool
    row: np.ndarray  # (Q,) float32 query positions
    col: np.ndarray
    base: np.ndarray  # (Q,) float32 the chord's log range / 10 m there
    target: np.ndarray  # (Q,) float32 range, metres (0 where no return)
    has: np.ndarray  # (Q,) bool


def arc_mask(scan: FullScan, rng: np.random.Generator, cfg: ContextTrainConfig) -> np.ndarray:
    """(N,) bool: a random arc of a 360-degree scan (all of it with probability full_p); a crop
    as it is."""
    if not scan.cim.wrap or rng.random() < cfg.full_p:
        return np.ones(len(scan.xyz), bool)
    width = np.radians(rng.uniform(*cfg.arc_deg))
    start = rng.uniform(0, 2 * np.pi)
    return (scan.img.azimuth - start) % (2 * np.pi) < width


def decimation(scan: FullScan, arc: np.ndarray, rng: np.random.Generator, cfg: ContextTrainConfig):
    """(kept (N,) bool, labelled rows (R_full,) bool, bin holes (B, 3) unit rays): the pretext's
    sparse scan inside the arc, the full image's rows whose empty pixels are labels of no
    return, and (a bins decimation only) its dropped bins' empty pixels between returns
    (`bin_holes`), more labels of no return."""
    row = scan.cim.row_of_ring[scan.img.ring]
    n_rows = len(scan.cim.row_el)
    beams = rng.random() < cfg.beams_p
    holes = np.zeros((0, 3))
    if beams and cfg.bins_p > 0 and rng.random() < cfg.bins_p:  # (no draw at bins_p 0: the same runs as before)
        # every k-th row of the uniform-elevation image (the range-image protocol's 16 of 64):
        # its rows hold pieces of several rings where rings wander in elevation. The image is
        # the sensor's fixed grid, so a bin the lasers skip is the same bin in every scan.
        k = int(rng.choice(cfg.beams))
        el0, height, n_bins, cols = bins_grid(cfg.bins_image)
        bins = np.round((scan.img.elevation - el0) / height).astype(np.int64)
        phase = int(rng.integers(k))
        keep = arc & (bins % k == phase) & (bins >= 0) & (bins < n_bins)
        label_rows = np.ones(n_rows, bool)
        holes = bin_holes(scan, arc, bins, (el0, height, n_bins, cols), (np.arange(n_bins) % k) != phase)
    elif beams:
        k = int(rng.choice(cfg.beams))
        kept_rows = (np.arange(n_rows) % k) == rng.integers(k)
        keep = arc & kept_rows[row]
        label_rows = ~kept_rows
    else:
        m = int(rng.choice(cfg.random))
        keep = arc & (rng.random(len(arc)) < 1.0 / m)
        label_rows = np.ones(n_rows, bool)
    if rng.random() < cfg.block_p:
        for _ in range(int(rng.integers(1, 4))):
            start, width = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(2.0, 15.0))
            keep &= (scan.img.azimuth - start) % (2 * np.pi) >= width
    return keep, label_rows, holes


def bins_grid(image: tuple) -> tuple[float, float, int, int]:
    """(lowest row's elevation rad, row height rad, rows, columns) of a uniform image given as
    (lowest, highest row's elevation deg, rows, columns)."""
    down, up, rows, cols = image
    return np.radians(down), np.radians(up - down) / max(int(rows) - 1, 1), int(rows), int(cols)


def bin_holes(scan: FullScan, arc: np.ndarray, bins: np.ndarray, grid: tuple, dropped: np.ndarray) -> np.ndarray:
    """(B, 3) unit rays through the centres of the uniform-elevation image's empty pixels that
    have a return within two bins above and below in their column: where no laser of the full
    scan fell although the surface goes on (rings wander across bins). A denser sensor's image
    of the range-image protocol has these holes, so they are labels of "no return" at the
    bins' own elevations. bins (N,) each point's row of the image grid (`bins_grid`: el0, row
    height rad, rows, columns), dropped (rows,) bool the rows the decimation dropped; in the arc."""
    el0, height, n_bins, cols = grid
    c = np.floor(scan.img.azimuth * cols / (2 * np.pi)).astype(np.int64) % cols
    inside = (bins >= 0) & (bins < n_bins)
    occ = np.zeros((n_bins, cols), bool)
    occ[bins[inside], c[inside]] = True
    in_arc = np.zeros(cols, bool)
    in_arc[c[arc]] = True
    above, below = np.zeros_like(occ), np.zeros_like(occ)
    for d in (1, 2):
        above[d:] |= occ[:-d]
        below[:-d] |= occ[d:]
    r, cc = np.nonzero(~occ & above & below & dropped[:, None] & in_arc[None, :])
    el, az = el0 + r * height, (cc + 0.5) * (2 * np.pi / cols)
    return _unit_rays(el, az)


def _unit_rays(el: np.ndarray, az: np.ndarray) -> np.ndarray:
    """(A, 3) unit rays at elevations el (A,) and azimuths az (A,), rad."""
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)


def absences(scan: FullScan, arc: np.ndarray, label_rows: np.ndarray) -> np.ndarray:
    """(A, 3) unit rays of the full image's empty pixels (no return within one column either
    side) in labelled rows, inside the arc's columns."""
    cim = scan.cim
    occ = cim.valid
    near = occ | np.roll(occ, 1, 1) | np.roll(occ, -1, 1)
    cols = (np.floor(scan.img.azimuth[arc] * cim.width / (2 * np.pi)).astype(np.int64) - cim.col0) % cim.width
    in_arc = np.zeros(occ.shape[1], bool)
    in_arc[cols[cols < occ.shape[1]]] = True
    r, c = np.nonzero(~near & label_rows[:, None] & in_arc[None, :])
    el = cim.el[r, c]  # the ring's own elevation there
    az = (cim.col0 + c + 0.5) * (2 * np.pi / cim.width)
    return _unit_rays(el, az)


def make_batch(scan: FullScan, rng: np.random.Generator, cfg: ContextTrainConfig) -> Batch | None:
    """One pretext episode of a full scan, or None when its sparse version holds no rings."""
    arc = arc_mask(scan, rng, cfg)
    keep, label_rows, holes = decimation(scan, arc, rng, cfg)
    sparse = scan.xyz[keep]
    if len(sparse) < 64:
        return None
    img = RangeImage.from_points(sparse, None if scan.rings is None else scan.rings[keep])  # as the scan path reads it
    if not rings_look_valid(img.ring, len(sparse)) or int(img.ring.max()) < 1:
        return None
    cim = context_image(img)
    dropped = scan.xyz[arc & ~keep]
    empty = np.concatenate([absences(scan, arc, label_rows), holes])
    rays = np.concatenate([dropped, empty])
    target = np.r_[np.linalg.norm(dropped, axis=1), np.zeros(len(empty))]
    pick = rng.choice(len(rays), min(cfg.queries, len(rays)), replace=False) if len(rays) else np.zeros(0, np.int64)
    row, col, base, _ = cim.places(rays[pick])
    inside = (col >= -1) & (col <= cim.logr.shape[1])  # a crop's rays outside its columns say nothing
    pick, row, col, base = pick[inside], row[inside], col[inside], base[inside]
    if len(pick) == 0:
        return None
    return Batch(
        cim.channels(),
        cim.wrap,
        row,
        col,
        base,
        target[pick].astype(np.float32),
        target[pick] > 0,
    )


def batch_loss(net: ContextNet, b: Batch, cfg: ContextTrainConfig) -> tuple[torch.Tensor, dict]:
    """On rays with a return: the range's absolute error in metres (the benchmarks' MAE: an
    occlusion edge costs what it costs) and the Laplace negative log-likelihood of that error
    under the expected error, which trains only the expected error (a shared NLL lets the model
    shrug off the hard rays by claiming a large error). On all labelled rays: the return /
    no-return cross-entropy."""
    grid = net(torch.from_numpy(b.x[None]), b.wrap)
    v = ContextNet.lookup(grid, torch.from_numpy(b.row), torch.from_numpy(b.col), b.wrap, net.spec.sub_rows)
    lr, logit, log_b = torch.from_numpy(b.base) + v[:, 0], v[:, 1], v[:, 2]
    has = torch.from_numpy(b.has)
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logit, has.float())
    if has.any():
        pred = torch.exp(lr[has] + LOG_R0)
        abs_err = (pred - torch.from_numpy(b.target)[has]).abs()
        log_b = log_b[has].clamp(math.log(0.003), math.log(20.0))
        l1 = abs_err.mean()
        nll = (abs_err.detach() / log_b.exp() + log_b).mean()
        mae = float(l1.detach())
    else:
        l1 = nll = torch.zeros(())
        mae = 0.0
    loss = l1 + nll + cfg.absent_weight * bce
    return loss, {"nll": float(nll.detach()), "bce": float(bce.detach()), "mae": mae}


def load_full_scans(cfg: ContextTrainConfig, log=print) -> tuple[list[FullScan], list[FullScan]]:
    """(real scans from cfg.scans, simulated street scans)."""
    from pipeline.training.scan_sources import frames_of, open_sources
    from replay.simulate import Drive

    real: list[FullScan] = []
    for path in cfg.scans:
        for name, src in open_sources(path):
            before = len(real)
            for i, xyz, rings in frames_of(src, cfg.scan_frames):
                s = FullScan.of(f"{name}[{i}]", xyz, cfg, rings)
                if s is not None:
                    real.append(s)
            if len(real) == before:
                raise InputError(f"--scans {name}: no full-resolution spinning-LiDAR scan in firing order")
            log(f"{name}: {len(real) - before} scans")
    sim: list[FullScan] = []
    for k in range(cfg.scenes):
        drive = Drive(n_frames=max(cfg.frames, 1) * 5, seed=1000 + k)
        for f in range(cfg.frames):
            s = FullScan.of(f"street{k}[{f * 5}]", drive.scan(f * 5)[:, :3].astype(np.float64), cfg)
            if s is not None:
                sim.append(s)
    if cfg.scenes:
        log(f"{cfg.scenes} streets: {len(sim)} scans")
    if not real and not sim:
        raise InputError("train-context: no training scans (give --scans or --scenes > 0)")
    return real, sim


def train_context(cfg: ContextTrainConfig, log=print) -> Path:
    """Train (or fine-tune from cfg.init) and write OUT/model.pt, loss.csv, config.json."""
    from pipeline.method.scan.context import load_context_projector

    rng, out = start_run(cfg)
    real, sim = load_full_scans(cfg, log)
    net = load_context_projector(cfg.init).net.train() if cfg.init else ContextNet(ContextSpec(**cfg.spec))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=cfg.steps, pct_start=0.05)

    def step() -> list[float] | None:
        pool = real if real and (not sim or rng.random() < cfg.mix) else sim
        b = make_batch(pool[int(rng.integers(len(pool)))], rng, cfg)
        if b is None:
            return None
        loss, parts = batch_loss(net, b, cfg)
        optimise(loss, net, opt, sched)
        return [float(loss.detach()), parts["nll"], parts["bce"], parts["mae"]]

    save = lambda done, seconds: _save(net, out / "model.pt", cfg, done, seconds)  # noqa: E731
    seconds = run_steps(cfg.steps, step, out / "loss.csv", ["loss", "nll", "bce", "mae_m"], save, log)
    log(f"wrote {out / 'model.pt'} ({seconds:.1f} s)")
    return out / "model.pt"


def _save(net: ContextNet, path: Path, cfg: ContextTrainConfig, step: int, seconds: float) -> None:
    """OUT/model.pt as the product loads it, with how it was trained (written every 500 steps,
    so a long run can be scored before it ends)."""
    meta = {"steps": step, "of": cfg.steps, "seconds": round(seconds, 1), "config": asdict(cfg)}
    ContextProjector(net, device="cpu").save(path, meta={"train": meta})
    net.train()
