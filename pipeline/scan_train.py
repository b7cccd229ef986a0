"""Self-supervised training of the scan networks (issue 9): pretext tasks on meshes, no dense GT.

Pretext (paper 3.2, for scans): a procedural street mesh (`pipeline.shapes.street_scene`) is
scanned by the simulated HDL-64E (`replay.simulate`), the scan is decimated the way users'
scans are sparse (keep 1 ring in m, or a random 1/m of the points, m in 2, 4, 8), the product's
own seeding runs on the sparse scan, and each seed's label is its closest point on the mesh:
n = direction, d = distance, as in the paper. The only supervision is the mesh.

A second pretext needs no mesh at all (issue 11's idea): a full-resolution scan is decimated
the same ways, and the labels come from that scan's own surface, the zipper triangulation of
its full-resolution rings (`pipeline.bench.lidar.build_gt_mesh`, "GT mesh" in BENCHMARK.md).
The full scan supervises its own sparse version: still no dense ground truth, no other sensor.

    sapcu train-scan --out runs/scan --scenes 16 --frames 3 --steps 6000 [--scans A.bin B.bin ...]
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from pipeline.rangeimage import RangeImage, range_neighbours, rings_look_valid
from pipeline.scan_net import ScanNet, ScanNetSpec, ScanProjector, point_inputs, seed_inputs
from pipeline.scan_seeds import TriangleTests, surface_triangles, triangle_seeds
from pipeline.train import plot_losses


@dataclass
class ScanTrainConfig:
    out: str = "runs/scan"
    scenes: int = 12              # procedural streets (seeds 1000.. so none is the demo's drive)
    frames: int = 3               # scans per street
    decimations: tuple = ("beams:8", "beams:4", "beams:2", "random:8", "random:4", "random:2")
    scans: tuple = ()             # full-resolution KITTI .bin scans: their own surface labels them
    scan_repeats: int = 4         # decimations of each scan per kind (other phases / subsets)
    seeds_per_episode: int = 40000
    min_range: float = 2.0
    max_range: float = 50.0
    steps: int = 4000
    batch: int = 4096             # seeds per step
    lr: float = 2e-3
    seed: int = 0
    threads: int = 0


AUX_DIRECTION = 0.05      # weight of the paper's direction loss beside the displacement loss


@dataclass
class Episode:
    """One decimated scan: what the encoder reads, and labelled seeds."""

    point_off: np.ndarray   # (N, 8, 3) float32
    verts: np.ndarray       # (S, 3) int64
    bary: np.ndarray        # (S, 3) float32
    off: np.ndarray         # (S, 3, 3) float32
    log_s: np.ndarray       # (S,) float32
    target: np.ndarray      # (S, 3) float32: closest mesh point - seed, seed ray frame, / s


def decimate(scan: np.ndarray, how: str, rng: np.random.Generator, ring: np.ndarray) -> np.ndarray:
    """Row indices (scan order) of a sparse version of scan: 'beams:m' keeps 1 ring in m (random
    phase), 'random:m' a random 1/m of the points."""
    kind, m = how.split(":")
    m = int(m)
    if kind == "beams":
        return np.flatnonzero(ring % m == rng.integers(m))
    keep = np.sort(rng.choice(len(scan), len(scan) // m, replace=False))
    return keep


def make_episode(scan_xyz: np.ndarray, origin: np.ndarray, caster, how: str, rng: np.random.Generator,
                 count: int, tests: TriangleTests) -> Episode | None:
    """A decimated version of a full scan (N, 3) in scan order, with up to `count` labelled seeds.
    caster: anything with an open3d RaycastingScene `.scene` over the true surface in the frame
    of scan + origin (a simulator's Raycaster, or a MeshDistance over the scan's own surface)."""
    from pipeline.rangeimage import estimate_rings
    import open3d as o3d

    ring = estimate_rings(scan_xyz)
    sparse = scan_xyz[decimate(scan_xyz, how, rng, ring)]
    img = RangeImage.from_points(sparse)
    if not rings_look_valid(img.ring, len(sparse)):
        return None
    T = surface_triangles(img, tests)
    m = int(how.split(":")[1])
    seeds = triangle_seeds(img, T, (m - 1) * len(sparse), seed=int(rng.integers(2**31)))
    pick = rng.choice(len(seeds.xyz), min(count, len(seeds.xyz)), replace=False)
    xyz, tri, bary = seeds.xyz[pick], seeds.corners[pick], seeds.bary[pick]
    with torch.no_grad():
        P = torch.from_numpy(img.xyz.astype(np.float32))
        tri_t = torch.from_numpy(tri)
        order, b, off, s, frame = seed_inputs(P[tri_t], torch.from_numpy(xyz), torch.from_numpy(bary))
        point_off = point_inputs(P, torch.from_numpy(range_neighbours(img)))
    q = o3d.core.Tensor((xyz.astype(np.float64) + origin).astype(np.float32))
    closest = caster.scene.compute_closest_points(q)["points"].numpy().astype(np.float64) - origin
    v = torch.from_numpy((closest - xyz).astype(np.float32))
    target = torch.stack([(v * e).sum(1) for e in frame], 1) / s[:, None]
    return Episode(point_off.numpy(), torch.take_along_dim(tri_t, order, 1).numpy(), b.numpy(), off.numpy(),
                   s.log().numpy(), target.numpy())


def build_episodes(cfg: ScanTrainConfig, log=print) -> list[Episode]:
    from pipeline.bench.lidar import build_gt_mesh, load_scan
    from pipeline.metrics import MeshDistance
    from replay.simulate import Drive

    rng = np.random.default_rng(cfg.seed)
    tests = TriangleTests()
    eps: list[Episode] = []
    for path in cfg.scans:
        xyz = load_scan(path)[:, :3].astype(np.float64)
        V, T = build_gt_mesh(xyz)          # the in-range points (2-50 m) and their surface
        labels = MeshDistance(V, T)        # its RaycastingScene gives the closest points
        for how in cfg.decimations:
            for _ in range(cfg.scan_repeats):
                ep = make_episode(V, np.zeros(3), labels, how, rng, cfg.seeds_per_episode, tests)
                if ep is not None:
                    eps.append(ep)
        log(f"scan {path}: {len(eps)} episodes")
    for k in range(cfg.scenes):
        drive = Drive(n_frames=max(cfg.frames, 1) * 5, seed=1000 + k)
        for f in range(cfg.frames):
            i = f * 5 + int(rng.integers(5))
            scan = drive.scan(i)[:, :3].astype(np.float64)
            r = np.linalg.norm(scan, axis=1)
            scan = scan[(r >= cfg.min_range) & (r <= cfg.max_range)]
            origin = drive.pose(i)[:3, 3]
            for how in cfg.decimations:
                ep = make_episode(scan, origin, drive.caster, how, rng, cfg.seeds_per_episode, tests)
                if ep is not None:
                    eps.append(ep)
        log(f"scene {k + 1}/{cfg.scenes}: {len(eps)} episodes")
    return eps


def losses(net: ScanNet, ep: Episode, idx: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """The training losses on seeds idx of an episode: (the displacement loss |n d - v|^2, the
    paper's direction loss). v is the seed's offset to its closest surface point, in units of s.

    Why not the paper's two separate MSEs: these seeds start on the input's chords, so most are
    within noise of the surface and it is ambiguous on which side. A direction trained alone
    then points ~40 deg off on average and f_d, trained on |v| alone, still moves the seed by the
    full distance: on held-out KITTI scans that made the output worse than the chords it started
    from. Trained jointly on the displacement, n d shrinks towards 0 where the networks cannot
    tell (the MSE-optimal estimate), and moves seeds where they can. The direction loss, weighted
    by how defined the direction is, stays as a small auxiliary term. f_d's second output learns
    the distance still left after the move (MSE), which the outlier test reads."""
    verts = ep.verts[idx]
    uniq, inv = np.unique(verts, return_inverse=True)
    feats = net.encoder(torch.from_numpy(ep.point_off[uniq]))[torch.from_numpy(inv.reshape(verts.shape))]
    bary = torch.from_numpy(ep.bary[idx])
    feat = (feats * bary[:, :, None]).sum(1)
    n, d, err = net.heads(feat, torch.from_numpy(ep.off[idx]), bary, torch.from_numpy(ep.log_s[idx]))
    v = torch.from_numpy(ep.target[idx])
    dt = v.norm(dim=1)
    nt = v / dt.clamp_min(1e-9)[:, None]
    w = dt / (dt + 0.05)
    residual = n * d[:, None] - v
    loss_vec = (residual**2).sum(1).mean()
    loss_n = (w * ((n - nt) ** 2).sum(1)).mean()
    loss_err = ((err - residual.detach().norm(dim=1)) ** 2).mean()   # f_d's confidence output
    return loss_vec + loss_err, loss_n


def train_scan(cfg: ScanTrainConfig, log=print) -> Path:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    t0 = time.perf_counter()
    eps = build_episodes(cfg, log)
    t_data = time.perf_counter() - t0
    log(f"pretext data: {len(eps)} episodes, {sum(len(e.verts) for e in eps)} labelled seeds, {t_data:.0f} s")
    net = ScanNet(ScanNetSpec())
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    rng = np.random.default_rng(cfg.seed + 1)
    rows = []
    net.train()
    for step in range(1, cfg.steps + 1):
        ep = eps[int(rng.integers(len(eps)))]
        idx = rng.choice(len(ep.verts), min(cfg.batch, len(ep.verts)), replace=False)
        loss_disp, loss_dir = losses(net, ep, idx)
        opt.zero_grad()
        (loss_disp + AUX_DIRECTION * loss_dir).backward()
        opt.step()
        sched.step()
        if step == 1 or step % 50 == 0 or step == cfg.steps:
            rows.append((step, loss_disp.item(), loss_dir.item(), time.perf_counter() - t0))
            if step % 500 == 0 or step == cfg.steps:
                log(f"step {step}: displacement {np.mean([r[1] for r in rows[-10:]]):.4f} "
                    f"direction {np.mean([r[2] for r in rows[-10:]]):.4f}")
    net.eval()
    with open(out / "loss.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["step", "displacement", "direction", "seconds"])
        w.writerows(rows)
    meta = dict(trained_by="sapcu train-scan", config=asdict(cfg), data_seconds=round(t_data, 1),
                total_seconds=round(time.perf_counter() - t0, 1), final_displacement=rows[-1][1], final_direction=rows[-1][2],
                data="simulated HDL-64E scans of procedural streets (replay.simulate), labels from the meshes")
    ScanProjector(net, device="cpu").save(out / "model.pt", meta)
    plot_losses(out / "loss.csv", out / "loss.png",
                {"displacement": "displacement + confidence (MSE, units of s)", "direction": "direction (weighted MSE)"},
                log_scale=("displacement", "direction"))
    (out / "config.json").write_text(json.dumps(meta, indent=1, default=str))
    log(f"wrote {out / 'model.pt'} ({meta['total_seconds']:.0f} s)")
    return out / "model.pt"
