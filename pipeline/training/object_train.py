"""Self-supervised training of the object path's encode-once networks (`pipeline.method.objects.net`).

Pretext task (paper 3.2, on the graph path's own seeds): a procedural mesh of
`pipeline.synthetic.shapes.shape_library` (plus --mesh-dir meshes) gives a sparse cloud
(`pretext.sample_cloud`: Poisson-like, uniform, non-uniform, noisy or ring-scanned, 1024-4096
points); the cloud's kNN graph gives seeds exactly as at inference (`graph_seeds` at a random
rate in RATES); each seed's label is its offset v to the closest mesh point (open3d
RaycastingScene). No dense ground-truth point cloud is used: labels come from the mesh.

Loss (as the scan path's, `pipeline.training.scan_train.losses`): |n d - v|^2 in units of s, f_d's
second output against the residual left after the move, and the paper's direction term as a
small auxiliary. Nothing here depends on rotation or scale: features are in canonical local
frames and units of local spacing (see object_net).
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from pipeline.errors import InputError
from pipeline.method.common.options import apply_threads
from pipeline.method.objects.net import ObjectNet, ObjectNetSpec, ObjectProjector, build_graph, graph_seeds, seed_inputs
from pipeline.training.config import ObjectTrainConfig
from pipeline.training.scan_train import displacement_losses

RATES = (2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0)
MODES = {"poisson": 0.45, "uniform": 0.25, "nonuniform": 0.15, "noise": 0.1, "ring": 0.05}
AUX_DIRECTION = 0.1


@dataclass
class Episode:
    """One pretext cloud with its labelled seeds (what a training step reads)."""

    point_off: np.ndarray  # (n, K_POINT, 3) float32, encoder input of every input point
    idx: np.ndarray  # (S, K_SEED) int64, each seed's nearest inputs
    off: np.ndarray  # (S, K_SEED, 3) float32, seed frame / s
    nrm: np.ndarray  # (S, K_SEED, 3) float32, seed frame
    target: np.ndarray  # (S, 3) float32, offset to the closest mesh point, seed frame / s


def make_episode(scene, rng: np.random.Generator, cfg: ObjectTrainConfig) -> Episode:
    """A pretext cloud of a MeshScene and up to cfg.seeds_per_cloud labelled graph seeds."""
    from pipeline.training.pretext import sample_cloud

    n = int(rng.integers(cfg.cloud_points[0], cfg.cloud_points[1] + 1))
    mode = str(rng.choice(list(MODES), p=np.array(list(MODES.values())) / sum(MODES.values())))
    cloud = sample_cloud(scene, n, rng, mode=mode).astype(np.float64)
    cloud = cloud[np.isfinite(cloud).all(1)]
    g = build_graph(cloud)
    seeds, anchors = graph_seeds(g, float(rng.choice(RATES)), cfg.oversample, rng)
    if len(seeds) > cfg.seeds_per_cloud:
        pick = rng.choice(len(seeds), cfg.seeds_per_cloud, replace=False)
        seeds, anchors = seeds[pick], anchors[pick]
    si = seed_inputs(g, seeds, anchors)
    v = scene.closest(seeds) - seeds
    target = np.einsum("sj,sij->si", v, si.frame) / si.s[:, None]
    return Episode(g.point_off, si.idx, si.off, si.nrm, target.astype(np.float32))


def build_episodes(cfg: ObjectTrainConfig, log=print) -> list[Episode]:
    from pipeline.synthetic import shapes
    from pipeline.training.pretext import MeshScene

    meshes = shapes.shape_library(cfg.shapes, seed=cfg.seed, cache_dir=Path(cfg.out) / "cache")
    if cfg.mesh_dir:
        meshes += shapes.load_mesh_folder(cfg.mesh_dir)
    scenes = [MeshScene.from_mesh(m, threads=1) for m in meshes]
    rng = np.random.default_rng([cfg.seed, 1])
    eps = []
    t0 = time.perf_counter()
    for i in range(cfg.clouds):
        try:
            eps.append(make_episode(scenes[int(rng.integers(len(scenes)))], rng, cfg))
        except (ValueError, RuntimeError):  # a degenerate draw (too few points): skip it
            continue
        if (i + 1) % 200 == 0:
            log(f"pretext clouds: {i + 1}/{cfg.clouds} ({time.perf_counter() - t0:.0f} s)")
    if not eps:
        raise InputError("no pretext clouds could be made")
    return eps


def losses(net: ObjectNet, batch: list[tuple[Episode, np.ndarray]]):
    """(displacement + confidence loss, direction loss) over seeds sel of each (episode, sel)."""
    feats, offs, nrms, targets = [], [], [], []
    for ep, sel in batch:
        idx = ep.idx[sel]
        uniq, inv = np.unique(idx, return_inverse=True)
        f = net.encoder(torch.from_numpy(ep.point_off[uniq]))
        feats.append(f[torch.from_numpy(inv.reshape(idx.shape))])
        offs.append(ep.off[sel])
        nrms.append(ep.nrm[sel])
        targets.append(ep.target[sel])
    n, d, err = net.heads(
        torch.cat(feats), torch.from_numpy(np.concatenate(offs)), torch.from_numpy(np.concatenate(nrms))
    )
    loss_vec, loss_n, loss_err = displacement_losses(n, d, err, torch.from_numpy(np.concatenate(targets)))
    return loss_vec + loss_err, loss_n, loss_vec


def train_object(cfg: ObjectTrainConfig, log=print) -> Path:
    """Train; writes OUT/model.pt (the shippable file), OUT/loss.csv, OUT/loss.png, OUT/config.json."""
    if cfg.steps < 1 or cfg.clouds < 1 or cfg.lr <= 0:
        raise InputError("--steps and --clouds must be >= 1 and --lr > 0")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    apply_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    t0 = time.perf_counter()
    eps = build_episodes(cfg, log)
    t_data = time.perf_counter() - t0
    log(f"pretext data: {len(eps)} clouds, {sum(len(e.idx) for e in eps)} labelled seeds, {t_data:.0f} s")
    net = ObjectNet(ObjectNetSpec(**cfg.spec)).train()
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    rng = np.random.default_rng([cfg.seed, 2])
    per = max(1, cfg.seeds_per_step // cfg.clouds_per_step)
    with open(out / "loss.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["step", "displacement", "direction", "seconds"])
        recent = []
        for step in range(1, cfg.steps + 1):
            batch = []
            for k in rng.choice(len(eps), min(cfg.clouds_per_step, len(eps)), replace=False):
                ep = eps[int(k)]
                batch.append((ep, rng.choice(len(ep.idx), min(per, len(ep.idx)), replace=False)))
            loss, loss_n, loss_vec = losses(net, batch)
            opt.zero_grad()
            (loss + AUX_DIRECTION * loss_n).backward()
            opt.step()
            sched.step()
            recent = (recent + [(loss_vec.item(), loss_n.item())])[-50:]
            if step == 1 or step % 50 == 0 or step == cfg.steps:
                m = np.mean(recent, axis=0)
                writer.writerow([step, f"{m[0]:.6g}", f"{m[1]:.6g}", f"{time.perf_counter() - t0:.1f}"])
                fh.flush()
            if step % 1000 == 0 and step < cfg.steps:  # a usable model while it runs
                ObjectProjector(net).save(out / "model_partial.pt", {"step": step})
            if step % 500 == 0 or step == cfg.steps:
                log(f"step {step}: displacement {m[0]:.4f} direction {m[1]:.4f} ({time.perf_counter() - t0:.0f} s)")
    net.eval()
    meta = dict(
        trained_by="sapcu train --method graph",
        config=asdict(cfg),
        data_seconds=round(t_data, 1),
        total_seconds=round(time.perf_counter() - t0, 1),
        final_displacement=float(recent[-1][0]),
        data="procedural meshes (pipeline.synthetic.shapes.shape_library"
        + (" + --mesh-dir" if cfg.mesh_dir else "")
        + "), labels = closest mesh points",
    )
    ObjectProjector(net).save(out / "model.pt", meta)
    try:
        from pipeline.training.train import plot_losses

        plot_losses(
            out / "loss.csv",
            out / "loss.png",
            {"displacement": "displacement |n d - v|^2 (units of s)", "direction": "direction (weighted MSE)"},
            log_scale=("displacement", "direction"),
        )
    except Exception as exc:  # a plot is not worth failing a finished run for
        log(f"no loss plot: {exc}")
    (out / "config.json").write_text(json.dumps(meta, indent=1, default=str))
    log(f"wrote {out / 'model.pt'} ({meta['total_seconds']:.0f} s)")
    return out / "model.pt"
