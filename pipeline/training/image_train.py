"""Self-supervised training of the sensor-image model (issue 23, `pipeline.method.scan.image_model`):
raw scans label their own missing rows.

Each step bins full-resolution scans (real ones from --scans, read by the replay dataloaders,
and simulated HDL-64E streets) into the model's sensor grid, takes `batch` random crops of
`crop` columns (camera-FOV scans: within their arc; mirrored in azimuth half the time), and keeps
one row in `keep_every` (on a share `other_p` of the crops one in k = 2..8), at the lowest row or
any phase. The dropped rows' pixels are the labels: their returns label the range along their
rays (L1 in metres, as the range-image protocol's MAE), their empty pixels "no return" (binary
cross-entropy), the columns the scan covers only. No dense ground truth, no other sensor, no mesh.
The sensor's laser table (image_model.fit_lasers) is fitted on the same raw scans, per laser the
median over the ones showing every laser (360-degree scans), and kept in the model; a simulated
street's sensor has its own.

    sapcu train-image --out runs/img --scans A.bin B.bin --scenes 2 --steps 2000
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.errors import InputError
from pipeline.method.scan.image_model import (
    LOG_R0,
    ImageNet,
    ImageProjector,
    ImageSpec,
    SensorGrid,
    fit_lasers,
    input_rows,
    network_input,
    scan_image,
    with_lasers,
)
from pipeline.training.config import ImageTrainConfig
from pipeline.training.steps import optimise, run_steps, start_run


@dataclass
class BinnedScan:
    """One full-resolution scan on the sensor grid: image (rows, cols) float32 metres (0: no
    return), its returns' offsets within their rows (rows, cols), the columns it covers (cols,)
    bool and its sensor's laser table (K, 2) (`fit_lasers`; a simulated street's own, None for
    a real scan until train_image gives it the model's)."""

    name: str
    image: np.ndarray
    offset: np.ndarray
    columns: np.ndarray
    lasers: np.ndarray | None = None


def binned(name: str, xyz: np.ndarray, grid: SensorGrid, cfg: ImageTrainConfig) -> BinnedScan | None:
    """The scan xyz (N, 3) metres on the grid, ranges outside cfg's limits dropped; None when
    it covers too little of the grid to teach anything (under 8 rows or 16 columns)."""
    r = np.linalg.norm(xyz, axis=1)
    img, offset = scan_image(xyz[(r >= cfg.min_range) & (r <= cfg.max_range)], grid)
    cols = (img > 0).any(0)
    if input_rows(img).sum() < 8 or cols.sum() < 16:
        return None
    return BinnedScan(name, img, offset, cols)


def load_scans(cfg: ImageTrainConfig, grid: SensorGrid, log=print) -> tuple[list[BinnedScan], np.ndarray]:
    """The real scans of cfg.scans, then cfg.scenes simulated streets (cfg.frames scans each),
    and the laser table of the sensor the model learns (`real_lasers`; the simulated one's
    without real scans)."""
    from pipeline.method.scan.rangeimage import scan_rings
    from pipeline.training.scan_sources import frames_of, open_sources
    from replay.simulate import Drive

    scans: list[BinnedScan] = []
    tables: list[np.ndarray] = []
    for path in cfg.scans:
        for name, src in open_sources(path):
            before = len(scans)
            for i, xyz, rings in frames_of(src, cfg.scan_frames):
                xyz = np.asarray(xyz, np.float64)
                s = binned(f"{name}[{i}]", xyz, grid, cfg)
                if s is not None:
                    scans.append(s)
                    tables.append(fit_lasers(xyz, scan_rings(xyz) if rings is None else rings))
            if len(scans) == before:
                raise InputError(f"--scans {name}: no scan covering 8 rows of the sensor grid")
            log(f"{name}: {len(scans) - before} scans")
    for k in range(cfg.scenes):
        drive = Drive(n_frames=max(cfg.frames, 1) * 5, seed=1000 + k)
        for f in range(cfg.frames):
            pts, laser = drive.sweep(f * 5)
            s = binned(f"street{k}[{f * 5}]", pts[:, :3].astype(np.float64), grid, cfg)
            if s is not None:
                s.lasers = fit_lasers(pts[:, :3], laser)
                scans.append(s)
    if not scans:
        raise InputError("train-image: no training scans (give --scans or --scenes > 0)")
    lasers = real_lasers(tables)
    return scans, lasers if lasers is not None else scans[-1].lasers  # no real scan: all simulated


def real_lasers(tables: list[np.ndarray]) -> np.ndarray | None:
    """The real sensor's laser table (K, 2): per laser the median over the scans that show the
    most lasers (full 360-degree scans; a camera-FOV crop misses the lowest), None without any."""
    if not tables:
        return None
    most = max(len(t) for t in tables)
    return np.median(np.stack([t for t in tables if len(t) == most]), 0)


def make_crop(scan: BinnedScan, rng: np.random.Generator, cfg: ImageTrainConfig, grid: SensorGrid, lasers: bool):
    """One labelled crop: network input (channels, R, crop; with `lasers` the scan's laser
    channels), start log range (R, crop), target ranges (R, crop) metres (0: no return) and the
    labelled pixels (R, crop) bool."""
    R, C = scan.image.shape
    covered = np.flatnonzero(scan.columns)
    idx = (np.arange(cfg.crop) + covered[rng.integers(len(covered))] - cfg.crop // 2) % C
    target, offset, cols = scan.image[:, idx], scan.offset[:, idx], scan.columns[idx]
    if rng.random() < 0.5:
        target, offset, cols = target[:, ::-1], offset[:, ::-1], cols[::-1]
    k = int(rng.integers(2, 9)) if rng.random() < cfg.other_p else cfg.keep_every
    phase = 0 if rng.random() < cfg.phase_p else int(rng.integers(k))
    rows = np.arange(R)
    sparse = np.where(((rows - phase) % k == 0)[:, None], target, 0)
    kept = input_rows(sparse)  # as inference finds them: an empty kept row is a row to fill
    x, log_start, _ = network_input(sparse, offset, kept, grid, scan.lasers if lasers else None)
    labelled = ~kept[:, None] & cols[None, :]
    return x, log_start, np.ascontiguousarray(target), labelled


def batch_loss(net: ImageNet, crops: list, cfg: ImageTrainConfig) -> tuple[torch.Tensor, dict]:
    """L1 in metres on the labelled pixels with a return + absent_weight x the return BCE."""
    x, log_start, target, labelled = (torch.from_numpy(np.stack(a).astype(np.float32)) for a in zip(*crops))
    out = net(x)
    has = (target > 0).float()
    m = labelled
    bce = (F.binary_cross_entropy_with_logits(out[:, 1], has, reduction="none") * m).sum() / m.sum().clamp(min=1)
    rng = torch.exp(log_start + out[:, 0] + LOG_R0)
    on = m * has
    l1 = ((rng - target).abs() * on).sum() / on.sum().clamp(min=1)
    return l1 + cfg.absent_weight * bce, {"l1": float(l1.detach()), "bce": float(bce.detach())}


def train_image(cfg: ImageTrainConfig, log=print) -> Path:
    """Train (or fine-tune from cfg.init) and write OUT/model.pt, loss.csv, config.json."""
    from pipeline.method.scan.image_model import load_image_projector

    rng, out = start_run(cfg)
    spec = ImageSpec(**{**cfg.spec, "grid": list(cfg.grid)})
    net = load_image_projector(cfg.init).net.train() if cfg.init else ImageNet(spec)
    if net.spec.sensor_grid != spec.sensor_grid:  # a fine-tune keeps its model's grid
        raise InputError(f"--init {cfg.init}: its grid {net.spec.grid} is not --grid {list(cfg.grid)}")
    scans, fitted = load_scans(cfg, net.spec.sensor_grid, log)
    if cfg.lasers and not net.spec.lasers and len(fitted):  # a new model, or one without a table yet
        net = with_lasers(net, fitted).train()
    for s in scans:  # the real scans are the model's sensor
        s.lasers = np.asarray(net.spec.lasers) if s.lasers is None else s.lasers
    use_lasers = bool(net.spec.lasers)
    log(f"laser table: {len(net.spec.lasers)} lasers" if use_lasers else "no laser table")
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=cfg.steps, pct_start=0.1)

    def step() -> list[float]:
        pick = [scans[int(rng.integers(len(scans)))] for _ in range(cfg.batch)]
        crops = [make_crop(s, rng, cfg, net.spec.sensor_grid, use_lasers) for s in pick]
        loss, parts = batch_loss(net, crops, cfg)
        optimise(loss, net, opt, sched)
        return [float(loss.detach()), parts["l1"], parts["bce"]]

    save = lambda done, seconds: _save(net, out / "model.pt", cfg, done, seconds)  # noqa: E731
    seconds = run_steps(cfg.steps, step, out / "loss.csv", ["loss", "l1_m", "bce"], save, log, log_every=250)
    log(f"wrote {out / 'model.pt'} ({seconds:.1f} s)")
    return out / "model.pt"


def _save(net: ImageNet, path: Path, cfg: ImageTrainConfig, step: int, seconds: float) -> None:
    """OUT/model.pt as the product loads it, with how it was trained (every 250 steps, so a
    long run can be scored before it ends)."""
    meta = {"steps": step, "of": cfg.steps, "seconds": round(seconds, 1), "config": asdict(cfg)}
    ImageProjector(net, device="cpu").save(path, meta={"train": meta})
    net.train()
