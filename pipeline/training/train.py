"""Self-supervised training of f_n and f_d on pretext tasks (paper section 3).

Data: procedural meshes (`pipeline.synthetic.shapes`, optionally plus a folder of the user's meshes).
For each draw, a sparse cloud X of the mesh and seeds in the band around it, labelled from the
mesh surface alone (`pipeline.training.pretext`): no dense ground-truth point cloud is used anywhere.

The pretext draws are made once into an in-memory pool (k_max sorted neighbour offsets per
seed), and every step reads a random batch of it with a fresh random rotation and a random
neighbourhood size k, so the nets see endless variations at the cost of a matrix product.

Losses: f_n, MSE between the normalised prediction and the unit label (paper); f_d, MSE of the
scale-normalised distance d / s, read from the neighbourhood rotated by W_r of the label
direction jittered by a few degrees (at inference W_r comes from the predicted n).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.method.common.geometry import rotation_to_x
from pipeline.method.common.networks import ImplicitNet, NetSpec
from pipeline.method.common.options import apply_threads
from pipeline.method.common.projector import resolve_device, save_projector
from pipeline.training.config import TrainConfig

log = logging.getLogger(__name__)


@dataclass
class Pool:
    offsets: np.ndarray  # (S, k_max, 3) float32: neighbours minus seed, nearest first
    direction: np.ndarray  # (S, 3) unit label
    distance: np.ndarray  # (S,) label, cloud units

    def save(self, path: Path) -> None:
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, **asdict(self))
        tmp.replace(path)

    @staticmethod
    def load(path: Path) -> Pool:
        with np.load(path) as z:
            return Pool(z["offsets"], z["direction"], z["distance"])


def build_pool(cfg: TrainConfig, cache: Path | None = None) -> Pool:
    """Pretext draws from the shape library (cached on disk, deterministic for cfg.seed)."""
    from pipeline.method.common.neighbours import build_tree, knn
    from pipeline.synthetic import shapes
    from pipeline.training import pretext

    key = (
        f"pool_v{shapes.LIBRARY_VERSION}_s{cfg.seed}_n{cfg.shapes}_c{cfg.clouds}x{cfg.seeds_per_cloud}_p{cfg.cloud_points[0]}-{cfg.cloud_points[1]}"
        f"_k{cfg.k_max}_e{cfg.eps}_{'user' if cfg.mesh_dir else 'proc'}.npz"
    )
    if cache is not None and (cache / key).exists():
        return Pool.load(cache / key)
    meshes = shapes.shape_library(cfg.shapes, seed=cfg.seed, cache_dir=cache)
    if cfg.mesh_dir:
        meshes += shapes.load_mesh_folder(cfg.mesh_dir)
    rng = np.random.default_rng(cfg.seed)
    sampler = pretext.PretextSampler(meshes, eps=cfg.eps)
    offs, dirs, dists = [], [], []
    from tqdm import tqdm

    group = 16  # clouds per draw call (one point count each)
    for _ in tqdm(range(0, cfg.clouds, group), desc="pretext draws", unit=f"x{group} clouds"):
        b = sampler.batch(rng, group, cfg.seeds_per_cloud, n_points=cfg.cloud_points)
        for cloud, seeds in zip(b.clouds, b.seeds):
            _, idx = knn(build_tree(cloud), seeds, cfg.k_max)
            offs.append((cloud[idx] - seeds[:, None, :]).astype(np.float32))
        dirs.append(b.directions.reshape(-1, 3).astype(np.float32))
        dists.append(b.distances.reshape(-1).astype(np.float32))
    pool = Pool(np.concatenate(offs), np.concatenate(dirs), np.concatenate(dists))
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        pool.save(cache / key)
    return pool


def random_rotations(n: int, gen: torch.Generator) -> torch.Tensor:
    """(n, 3, 3) uniformly random rotations (QR of Gaussian matrices, sign-fixed)."""
    q, r = torch.linalg.qr(torch.randn(n, 3, 3, generator=gen))
    q = q * torch.sign(torch.diagonal(r, dim1=1, dim2=2)).unsqueeze(1)
    det = torch.det(q)
    q[det < 0, :, 0] *= -1
    return q


def batch_losses(f_n, f_d, offsets, direction, distance, jitter_rad, gen):
    """Losses and metrics for one batch: offsets (B, k, 3), direction (B, 3), distance (B,)."""
    scale = offsets.pow(2).sum(-1).mean(-1).sqrt().clamp_min(1e-12)
    x = offsets / scale[:, None, None]
    n_pred = F.normalize(f_n(x), dim=1)
    loss_n = F.mse_loss(n_pred, direction)
    noisy = F.normalize(direction + jitter_rad * torch.randn(direction.shape, generator=gen), dim=1)
    rot = rotation_to_x(noisy)
    d_pred = f_d(torch.einsum("bij,bkj->bki", rot, x))[:, 0]
    target = distance / scale
    loss_d = F.mse_loss(d_pred, target)
    with torch.no_grad():
        angle = torch.rad2deg(torch.acos((n_pred * direction).sum(1).clamp(-1, 1))).mean()
        rel = ((d_pred - target).abs() / target.clamp_min(1e-6)).mean()
    return loss_n, loss_d, float(angle), float(rel)


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True) -> Path:
    """Train and write OUT/model.pt (the shippable projector), OUT/train.pt (resumable),
    OUT/loss.csv and OUT/loss.png. Returns the model path."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    apply_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    device = resolve_device(cfg.device)
    spec = NetSpec(**cfg.spec)
    f_n, f_d = ImplicitNet(3, spec).to(device), ImplicitNet(1, spec).to(device)
    params = list(f_n.parameters()) + list(f_d.parameters())
    opt = torch.optim.Adam(params, lr=cfg.lr, betas=(0.9, 0.999), eps=1e-8, weight_decay=0)
    state_path, csv_path = out / "train.pt", out / "loss.csv"
    if resume and state_path.exists():
        step = _resume(state_path, f_n, f_d, opt)
    else:
        step = 0
        csv_path.unlink(missing_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
    pool = _pool_tensors(cfg, out)
    gen = torch.Generator().manual_seed(cfg.seed * 7919 + step)  # resume continues a fresh stream
    jitter = math.radians(cfg.direction_jitter_deg)

    new_file = not csv_path.exists()
    fh = open(csv_path, "a", newline="")
    writer = csv.writer(fh)
    if new_file:
        writer.writerow(["step", "loss_n", "loss_d", "angle_deg", "dist_rel_err", "lr", "seconds"])
    f_n.train()
    f_d.train()
    from tqdm import tqdm

    bar = tqdm(total=cfg.steps, initial=step, desc="training", unit="step", disable=not progress)
    t0 = time.perf_counter()
    acc = np.zeros(4)
    while step < cfg.steps:
        lr = cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * step / cfg.steps))) if cfg.cosine else cfg.lr
        acc += _step(cfg, f_n, f_d, opt, lr, pool, gen, jitter, device)
        step += 1
        bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            m = acc / max(1, (step - 1) % cfg.log_every + 1)
            row = [f"{m[0]:.6f}", f"{m[1]:.6f}", f"{m[2]:.3f}", f"{m[3]:.4f}", f"{lr:.2e}"]
            writer.writerow([step, *row, f"{time.perf_counter() - t0:.1f}"])
            fh.flush()
            bar.set_postfix(loss_n=f"{m[0]:.4f}", loss_d=f"{m[1]:.4f}", deg=f"{m[2]:.1f}")
            acc[:] = 0
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            _checkpoint(out, f_n, f_d, opt, step, cfg)
    bar.close()
    fh.close()
    plot_losses(csv_path, out / "loss.png")
    return out / "model.pt"


def _resume(state_path: Path, f_n, f_d, opt) -> int:
    """Load OUT/train.pt into the networks and the optimiser; returns its step."""
    state = torch.load(state_path, map_location="cpu", weights_only=False)
    f_n.load_state_dict(state["f_n"])
    f_d.load_state_dict(state["f_d"])
    opt.load_state_dict(state["opt"])
    log.info("resumed at step %d", state["step"])
    return state["step"]


def _pool_tensors(cfg: TrainConfig, out: Path) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The pretext pool (cached under OUT/cache) as tensors: offsets (S, k, 3), direction (S, 3),
    distance (S,)."""
    t_pool = time.perf_counter()
    pool = build_pool(cfg, cache=out / "cache")
    log.info("pool: %d seeds in %.1f s", len(pool.distance), time.perf_counter() - t_pool)
    return torch.from_numpy(pool.offsets), torch.from_numpy(pool.direction), torch.from_numpy(pool.distance)


def _step(cfg: TrainConfig, f_n, f_d, opt, lr: float, pool, gen, jitter: float, device) -> list[float]:
    """One Adam step at learning rate lr on a batch of the pool, randomly rotated, with a random
    k in cfg.k_range; [loss_n, loss_d, angle deg, distance relative error] of the batch."""
    offsets, direction, distance = pool
    for g in opt.param_groups:
        g["lr"] = lr
    idx = torch.randint(len(distance), (cfg.batch,), generator=gen)
    k = int(torch.randint(cfg.k_range[0], cfg.k_range[1] + 1, (1,), generator=gen))
    rot = random_rotations(cfg.batch, gen)
    offs = torch.einsum("bij,bkj->bki", rot, offsets[idx, :k])
    dirs = torch.einsum("bij,bj->bi", rot, direction[idx])
    loss_n, loss_d, angle, rel = batch_losses(
        f_n, f_d, offs.to(device), dirs.to(device), distance[idx].to(device), jitter, gen
    )
    opt.zero_grad(set_to_none=True)
    (loss_n + loss_d).backward()
    opt.step()
    return [loss_n.item(), loss_d.item(), angle, rel]


def _checkpoint(out: Path, f_n, f_d, opt, step: int, cfg: TrainConfig) -> None:
    tmp = out / "train.pt.tmp"
    torch.save({"f_n": f_n.state_dict(), "f_d": f_d.state_dict(), "opt": opt.state_dict(), "step": step}, tmp)
    tmp.replace(out / "train.pt")
    save_projector(out / "model.tmp", f_n, f_d, k=cfg.k_infer, meta={"step": step, "train_config": asdict(cfg)})
    (out / "model.tmp").replace(out / "model.pt")


def plot_losses(csv_path: Path, png: Path, columns: dict[str, str] | None = None, log_scale=("loss",)) -> None:
    """A PNG of loss.csv: one panel per column (name -> title) against `step`; columns whose name
    contains one of `log_scale` on a log axis. Default: the object networks' columns."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = columns or {
        "loss_n": "f_n loss (MSE)",
        "loss_d": "f_d loss (MSE of d/s)",
        "angle_deg": "direction error (deg)",
    }
    data = np.genfromtxt(csv_path, delimiter=",", names=True)
    if data.size < 2:
        return
    fig, ax = plt.subplots(1, len(columns), figsize=(4.4 * len(columns), 3.5), squeeze=False)
    for a, (col, title) in zip(ax[0], columns.items()):
        plot = a.semilogy if any(k in col for k in log_scale) else a.plot
        plot(data["step"], data[col])
        a.set_title(title)
        a.set_xlabel("step")
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)
