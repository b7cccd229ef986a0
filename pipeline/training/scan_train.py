"""Self-supervised training of the scan networks (issue 9): pretext tasks on meshes, no dense GT.

Pretext (paper 3.2, for scans): a procedural street mesh (`pipeline.synthetic.shapes.street_scene`) is
scanned by the simulated HDL-64E (`replay.simulate`), the scan is decimated the way users'
scans are sparse (keep 1 ring in m, or a random 1/m of the points, m in 2, 4, 8), the product's
own seeding runs on the sparse scan, and each seed's label is its closest point on the mesh:
n = direction, d = distance, as in the paper. The only supervision is the mesh.

A second pretext needs no mesh at all (issue 11's idea): a full-resolution scan is decimated
the same ways, and the labels come from that scan's own surface, the zipper triangulation of
its full-resolution rings (`pipeline.bench.lidar.build_gt_mesh`, "GT mesh" in docs/benchmarks.md).
The full scan supervises its own sparse version: still no dense ground truth, no other sensor.
So a user adapts the networks to their own sensor from its raw scans alone: `--scans` takes .bin
files and whole datasets (a .bin folder, a KITTI raw drive or odometry sequence, a rosbag2 bag;
`pipeline.training.scan_sources`), `--init` starts from a trained model (fine-tuning), and `--mix` sets
the share of steps drawn from those scans rather than from the procedural streets.

A third decimation, 'range:m', is range-dependent dropout: a point is dropped with a probability
rising with its range (weak far returns), 1/m of the points kept on average.

Runs are resumable: OUT/train.pt (weights, Adam and schedule state, the step, the sampler's
random state) is written every `ckpt_every` steps; `--resume` continues from it, and loss.csv,
written as it goes, continues where the checkpoint stands.

    sapcu train-scan --out runs/scan --scenes 16 --frames 3 --steps 6000 [--scans A.bin B.bin ...]
    sapcu train-scan --out runs/mine --scenes 0 --scans /data/my_drive_bins --init pipeline/models/sapcu_scan.pt --steps 1000
"""

from __future__ import annotations

import csv
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from pipeline.errors import InputError
from pipeline.method.common.config import TriangleTests
from pipeline.method.common.options import apply_threads
from pipeline.method.scan.net import ScanNet, ScanNetSpec, ScanProjector, point_inputs, seed_inputs
from pipeline.method.scan.rangeimage import RangeImage, rings_look_valid
from pipeline.method.scan.seeds import surface_triangles, triangle_seeds
from pipeline.training.config import ScanTrainConfig
from pipeline.training.train import plot_losses

AUX_DIRECTION = 0.05  # weight of the paper's direction loss beside the displacement loss


@dataclass
class Episode:
    """One decimated scan: what the encoder reads, and labelled seeds."""

    point_off: np.ndarray  # (N, 8, 3) float32
    verts: np.ndarray  # (S, 3) int64
    bary: np.ndarray  # (S, 3) float32
    off: np.ndarray  # (S, 3, 3) float32
    log_s: np.ndarray  # (S,) float32
    target: np.ndarray  # (S, 3) float32: closest mesh point - seed, seed ray frame, / s


DECIMATIONS = ("beams", "random", "range")


def parse_decimation(how: str) -> tuple[str, int]:
    """'kind:m' -> (kind, m); InputError unless kind is beams / random / range and m an integer >= 2."""
    kind, _, m = str(how).partition(":")
    if kind not in DECIMATIONS or not m.isdigit() or int(m) < 2:
        raise InputError(
            f"decimation {how!r}: expected KIND:M, KIND one of {', '.join(DECIMATIONS)}, M an integer >= 2"
        )
    return kind, int(m)


def range_keep_probability(r: np.ndarray, m: int) -> np.ndarray:
    """(N,) probability of keeping each point of ranges r (N,) metres under 'range:m': falling
    linearly with the point's range rank, 2/m for the nearest to 0 for the farthest, so 1/m of
    the points are kept on average, whatever the scene's scale. Its complement, the dropout
    probability, rises with range, as a sensor's weak far returns drop out."""
    rank = np.empty(len(r), np.float64)
    rank[np.argsort(r, kind="stable")] = (np.arange(len(r)) + 0.5) / max(len(r), 1)  # empirical CDF
    return (2.0 / m) * (1.0 - rank)


def decimate(scan: np.ndarray, how: str, rng: np.random.Generator, ring: np.ndarray) -> np.ndarray:
    """Row indices (scan order) of a sparse version of scan (N, 3) metres: 'beams:m' keeps 1 ring
    in m (random phase), 'random:m' a random 1/m of the points, 'range:m' each point with
    `range_keep_probability` (dropout rising with range, 1/m kept on average)."""
    kind, m = parse_decimation(how)
    if kind == "beams":
        return np.flatnonzero(ring % m == rng.integers(m))
    if kind == "range":
        p = range_keep_probability(np.linalg.norm(scan, axis=1), m)
        return np.flatnonzero(rng.random(len(scan)) < p)
    keep = np.sort(rng.choice(len(scan), len(scan) // m, replace=False))
    return keep


def make_episode(
    scan_xyz: np.ndarray,
    origin: np.ndarray,
    caster,
    how: str,
    rng: np.random.Generator,
    count: int,
    tests: TriangleTests,
    ring: np.ndarray | None = None,
) -> Episode | None:
    """A decimated version of a full scan (N, 3) in scan order, with up to `count` labelled seeds.
    caster: anything with an open3d RaycastingScene `.scene` over the true surface in the frame
    of scan + origin (a simulator's Raycaster, or a MeshDistance over the scan's own surface).
    ring (N,): the scan's rings where known (the data's, or its elevations'), else the firing order's."""
    import open3d as o3d

    from pipeline.method.scan.rangeimage import estimate_rings

    given = ring is not None
    ring = ring if given else estimate_rings(scan_xyz)
    keep = decimate(scan_xyz, how, rng, ring)
    sparse = scan_xyz[keep]
    if len(sparse) < 16:  # nothing left to triangulate
        return None
    img = RangeImage.from_points(sparse, ring[keep] if given else None)
    if not rings_look_valid(img.ring, len(sparse)):
        return None
    T = surface_triangles(img, tests)
    if len(T) == 0:
        return None
    m = parse_decimation(how)[1]
    seeds = triangle_seeds(img, T, (m - 1) * len(sparse), seed=int(rng.integers(2**31)))
    pick = rng.choice(len(seeds.xyz), min(count, len(seeds.xyz)), replace=False)
    xyz, tri, bary = seeds.xyz[pick], seeds.corners[pick], seeds.bary[pick]
    with torch.no_grad():
        P = torch.from_numpy(img.xyz.astype(np.float32))
        tri_t = torch.from_numpy(tri)
        order, b, off, s, frame = seed_inputs(P[tri_t], torch.from_numpy(xyz), torch.from_numpy(bary))
        point_off = point_inputs(P, torch.from_numpy(img.neighbours))
    q = o3d.core.Tensor((xyz.astype(np.float64) + origin).astype(np.float32))
    closest = caster.scene.compute_closest_points(q)["points"].numpy().astype(np.float64) - origin
    v = torch.from_numpy((closest - xyz).astype(np.float32))
    target = torch.stack([(v * e).sum(1) for e in frame], 1) / s[:, None]
    return Episode(
        point_off.numpy(),
        torch.take_along_dim(tri_t, order, 1).numpy(),
        b.numpy(),
        off.numpy(),
        s.log().numpy(),
        target.numpy(),
    )


def scan_episodes(
    xyz: np.ndarray,
    cfg: ScanTrainConfig,
    rng: np.random.Generator,
    tests: TriangleTests,
    repeats: int,
    rings: np.ndarray | None = None,
) -> list[Episode]:
    """Episodes of one full-resolution scan xyz (N, 3) metres, labelled by its own zipper surface
    (in-range points, 2-50 m): `repeats` of each decimation. rings (N,): from the data (a ring
    field, an organised cloud's rows; the points are then taken ring by ring, whatever their
    order), else the scan's own (`scan_rings`: the firing order, or the elevations). None when
    the scan is no spinning scan (its rings do not look valid) or has no surface."""
    from pipeline.bench.lidar import build_gt_mesh, in_range
    from pipeline.bench.metrics import MeshDistance
    from pipeline.method.scan.rangeimage import ring_major, scan_rings

    if len(xyz) < 64:
        return []
    if rings is None:
        ring = scan_rings(xyz)
    else:
        order, ring = ring_major(xyz, rings)
        xyz = xyz[order]
    if not rings_look_valid(ring, len(xyz)):
        return []
    V, T = build_gt_mesh(xyz, ring)  # the in-range points (2-50 m) and their surface
    ring = ring[in_range(xyz)]
    if len(T) == 0:
        return []
    labels = MeshDistance(V, T)  # its RaycastingScene gives the closest points
    eps = []
    for how in cfg.decimations:
        for _ in range(repeats):
            ep = make_episode(V, np.zeros(3), labels, how, rng, cfg.seeds_per_episode, tests, ring)
            if ep is not None:
                eps.append(ep)
    return eps


def build_episodes(cfg: ScanTrainConfig, log=print) -> tuple[list[Episode], list[Episode]]:
    """(scan episodes, street episodes): the decimations of every frame read from cfg.scans
    (`pipeline.training.scan_sources`), and of cfg.frames simulated scans of cfg.scenes procedural streets.
    A source that gives no episode at all is an InputError."""
    from pipeline.training.scan_sources import frames_of, open_sources, pick
    from replay.simulate import Drive

    rng = np.random.default_rng(cfg.seed)
    tests = TriangleTests()
    scan_eps: list[Episode] = []
    for path in cfg.scans:
        for name, src in open_sources(path):
            n_frames = len(pick(len(src), cfg.scan_frames))
            repeats = max(1, round(cfg.scan_repeats / n_frames))
            before, used = len(scan_eps), 0
            for _, xyz, rings in frames_of(src, cfg.scan_frames):
                got = scan_episodes(xyz, cfg, rng, tests, repeats, rings)
                used += bool(got)
                scan_eps += got
            if len(scan_eps) == before:
                raise InputError(
                    f"--scans {name}: no frame gave a training episode (not full-resolution "
                    "spinning-LiDAR scans: no rings in the data, the firing order or the elevations?)"
                )
            log(f"{name}: {used}/{n_frames} frames, {len(scan_eps) - before} episodes")
    street_eps: list[Episode] = []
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
                    street_eps.append(ep)
        log(f"scene {k + 1}/{cfg.scenes}: {len(street_eps)} episodes")
    return scan_eps, street_eps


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
    loss_vec, loss_n, loss_err = displacement_losses(n, d, err, torch.from_numpy(ep.target[idx]))
    return loss_vec + loss_err, loss_n


def displacement_losses(n: torch.Tensor, d: torch.Tensor, err: torch.Tensor, v: torch.Tensor):
    """(|n d - v|^2, the direction loss, f_d's confidence loss), each a mean over the seeds, of
    heads' outputs n (S, 3) unit, d (S,), err (S,) against offsets v (S, 3) to the closest surface
    point (all in the same units): the losses of both the scan and the object networks. The
    direction loss is weighted by how defined the direction is (|v| / (|v| + 0.05))."""
    dt = v.norm(dim=1)
    nt = v / dt.clamp_min(1e-9)[:, None]
    w = dt / (dt + 0.05)
    residual = n * d[:, None] - v
    loss_vec = (residual**2).sum(1).mean()
    loss_n = (w * ((n - nt) ** 2).sum(1)).mean()
    loss_err = ((err - residual.detach().norm(dim=1)) ** 2).mean()  # f_d's confidence output
    return loss_vec, loss_n, loss_err


def check_config(cfg: ScanTrainConfig) -> None:
    """InputError (one line) for a config that cannot train."""
    if cfg.steps < 1 or cfg.batch < 1 or not cfg.lr > 0 or cfg.scenes < 0 or cfg.frames < 1:
        raise InputError("--steps, --batch and --frames must be >= 1, --scenes >= 0 and --lr > 0")
    if cfg.ckpt_every < 1 or cfg.scan_frames < 0 or cfg.scan_repeats < 1:
        raise InputError("--ckpt-every and --scan-repeats must be >= 1, --scan-frames >= 0")
    if cfg.width < 4:
        raise InputError(f"--width must be >= 4, got {cfg.width}")
    if not cfg.decimations:
        raise InputError("--decimations: give at least one KIND:M")
    for how in cfg.decimations:
        parse_decimation(how)
    if cfg.scenes == 0 and not cfg.scans:
        raise InputError("nothing to train on: give --scenes >= 1 and/or --scans")
    if cfg.mix is not None:
        if not 0.0 <= cfg.mix <= 1.0:
            raise InputError(f"--mix must be within 0..1 (the share of steps on --scans), got {cfg.mix:g}")
        if cfg.mix > 0 and not cfg.scans:
            raise InputError(f"--mix {cfg.mix:g} draws from --scans, but none are given")
        if cfg.mix < 1 and cfg.scenes == 0:
            raise InputError(f"--mix {cfg.mix:g} draws {1 - cfg.mix:g} of the steps from streets, but --scenes is 0")


# Options a resumed run must share with its checkpoint (they decide the data or the optimisation).
RESUME_KEYS = (
    "scenes",
    "frames",
    "decimations",
    "scans",
    "scan_repeats",
    "scan_frames",
    "seeds_per_episode",
    "min_range",
    "max_range",
    "steps",
    "batch",
    "lr",
    "seed",
    "mix",
    "init",
    "width",
)


def _checkpoint(path: Path, net, opt, sched, step: int, rng: np.random.Generator, counts: dict, cfg) -> None:
    """OUT/train.pt, written atomically: everything a resumed run needs to continue as if never stopped."""
    tmp = path.with_suffix(".pt.tmp")
    torch.save(
        {
            "net": net.state_dict(),
            "spec": net.spec.to_dict(),
            "opt": opt.state_dict(),
            "sched": sched.state_dict(),
            "step": step,
            "rng": rng.bit_generator.state,
            "counts": dict(counts),
            "config": _jsonable(cfg),
        },
        tmp,
    )
    tmp.replace(path)


def _jsonable(cfg: ScanTrainConfig) -> dict:
    return json.loads(json.dumps(asdict(cfg), default=str))


class _Progress:
    """One stderr line updated in place (tqdm), or nothing."""

    def __init__(self, total: int, initial: int, enabled: bool):
        from tqdm import tqdm

        self.bar = tqdm(
            total=total,
            initial=initial,
            desc="train-scan",
            unit="step",
            file=sys.stderr,
            disable=not enabled,
            dynamic_ncols=True,
        )

    def update(self, **post) -> None:
        if post:
            self.bar.set_postfix(post, refresh=False)
        self.bar.update(1)

    def write(self, msg: str, log) -> None:
        if self.bar.disable:
            log(msg)
        else:
            self.bar.write(msg)

    def close(self) -> None:
        self.bar.close()


def train_scan(cfg: ScanTrainConfig, log=print, resume: bool = False, progress: bool = False) -> Path:
    """Train the scan networks; writes OUT/model.pt, OUT/train.pt (resumable), OUT/loss.csv
    (step, displacement, direction, source, seconds; one row at step 1, every 50 steps and at the
    end), OUT/loss.png and OUT/config.json. resume: continue from OUT/train.pt (InputError when
    absent or made with other data / optimisation options). progress: a tqdm bar on stderr."""
    check_config(cfg)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    state_path, csv_path = out / "train.pt", out / "loss.csv"
    state = _resume_state(cfg, state_path) if resume else None
    apply_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    net = _initial_net(cfg)
    t0 = time.perf_counter()
    scan_eps, street_eps, t_data = _episodes(cfg, log, t0)
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    rng = np.random.default_rng(cfg.seed + 1)
    counts = {"scans": 0, "streets": 0}
    step = 0
    if state is not None:
        step, counts = _restore(state, state_path, net, opt, sched, rng)
        log(f"resumed at step {step} from {state_path}")
    _trim_csv(csv_path, step)  # rows past the checkpoint (a run killed after it) go
    new_file = not csv_path.exists()
    fh = open(csv_path, "a", newline="")
    writer = csv.writer(fh)
    if new_file:
        writer.writerow(["step", "displacement", "direction", "source", "seconds"])
    bar = _Progress(cfg.steps, step, progress)
    recent: list[tuple[float, float]] = []
    try:
        while step < cfg.steps:
            step += 1
            src, ep = _draw(cfg, rng, scan_eps, street_eps)
            counts[src] += 1
            recent = (recent + [_step(cfg, net, opt, sched, rng, ep)])[-50:]
            if step == 1 or step % 50 == 0 or step == cfg.steps:
                writer.writerow(
                    [step, f"{recent[-1][0]:.6g}", f"{recent[-1][1]:.6g}", src, f"{time.perf_counter() - t0:.1f}"]
                )
                fh.flush()
            bar.update(**({"disp": f"{recent[-1][0]:.4f}", "dir": f"{recent[-1][1]:.4f}"} if step % 10 == 0 else {}))
            if step % 500 == 0 or step == cfg.steps:
                m = np.mean(recent, axis=0)
                bar.write(f"step {step}: displacement {m[0]:.4f} direction {m[1]:.4f}", log)
            if step % cfg.ckpt_every == 0 or step == cfg.steps:
                _checkpoint(state_path, net, opt, sched, step, rng, counts, cfg)
    finally:
        bar.close()
        fh.close()
    net.eval()
    return _write_model(cfg, out, net, t0, t_data, counts, (len(scan_eps), len(street_eps)), log)


def _resume_state(cfg: ScanTrainConfig, state_path: Path) -> dict:
    """OUT/train.pt's contents; InputError when absent, unreadable or made with other options
    (RESUME_KEYS)."""
    if not state_path.is_file():
        raise InputError(f"--resume: {state_path} does not exist (no checkpoint to continue)")
    try:
        state = torch.load(state_path, map_location="cpu", weights_only=False)
        saved = state["config"]
    except Exception as exc:
        raise InputError(f"--resume: {state_path} is not a train-scan checkpoint ({type(exc).__name__})") from None
    now = _jsonable(cfg)
    default = _jsonable(ScanTrainConfig())  # a key older checkpoints lack had its default
    diff = [k for k in RESUME_KEYS if saved.get(k, default.get(k)) != now.get(k)]
    if diff:
        raise InputError(
            f"--resume: {state_path} was made with other options: "
            + ", ".join(f"{k} {saved.get(k)!r} (now {now.get(k)!r})" for k in diff)
        )
    return state


def _initial_net(cfg: ScanTrainConfig) -> ScanNet:
    """--init's networks, or new ones cfg.width wide (drawn from torch's generator)."""
    if cfg.init:
        from pipeline.method.scan.net import load_scan_net

        return load_scan_net(cfg.init, device="cpu", backend="torch").net
    return ScanNet(ScanNetSpec(point_widths=[cfg.width] * 2, head=[cfg.width] * 2))


def _episodes(cfg: ScanTrainConfig, log, t0: float) -> tuple[list, list, float]:
    """(scan episodes, street episodes, seconds since t0 to build them), logged; InputError when
    there are none, or none of a kind --mix draws from."""
    scan_eps, street_eps = build_episodes(cfg, log)
    t_data = time.perf_counter() - t0
    eps = scan_eps + street_eps
    log(
        f"pretext data: {len(scan_eps)} scan + {len(street_eps)} street episodes, "
        f"{sum(len(e.verts) for e in eps)} labelled seeds, {t_data:.0f} s"
    )
    if cfg.mix is not None and ((cfg.mix > 0 and not scan_eps) or (cfg.mix < 1 and not street_eps)):
        raise InputError(f"--mix {cfg.mix:g}: no {'scan' if not scan_eps else 'street'} episodes to draw from")
    if not eps:
        raise InputError("no training episodes could be made")
    return scan_eps, street_eps, t_data


def _restore(state: dict, state_path: Path, net, opt, sched, rng: np.random.Generator) -> tuple[int, dict]:
    """Load a checkpoint into the networks, optimiser, schedule and sampler; (step, counts)."""
    if state["spec"] != net.spec.to_dict():
        raise InputError(f"--resume: {state_path} holds networks of another shape than --init's")
    net.load_state_dict(state["net"])
    opt.load_state_dict(state["opt"])
    sched.load_state_dict(state["sched"])
    rng.bit_generator.state = state["rng"]
    return int(state["step"]), dict(state["counts"])


def _draw(cfg: ScanTrainConfig, rng: np.random.Generator, scan_eps: list, street_eps: list):
    """(source "scans" | "streets", episode) of one step: any episode equally likely, or with
    --mix the scans' share of the steps."""
    if cfg.mix is None:
        eps = scan_eps + street_eps
        k = int(rng.integers(len(eps)))
        return ("scans" if k < len(scan_eps) else "streets"), eps[k]
    src = "scans" if rng.random() < cfg.mix else "streets"
    pool = scan_eps if src == "scans" else street_eps
    return src, pool[int(rng.integers(len(pool)))]


def _step(cfg: ScanTrainConfig, net, opt, sched, rng: np.random.Generator, ep) -> tuple[float, float]:
    """One Adam step on cfg.batch seeds of ep; (displacement loss, direction loss) before it."""
    idx = rng.choice(len(ep.verts), min(cfg.batch, len(ep.verts)), replace=False)
    loss_disp, loss_dir = losses(net, ep, idx)
    opt.zero_grad()
    (loss_disp + AUX_DIRECTION * loss_dir).backward()
    opt.step()
    sched.step()
    return loss_disp.item(), loss_dir.item()


def _write_model(cfg: ScanTrainConfig, out: Path, net, t0: float, t_data: float, counts: dict, n_eps, log) -> Path:
    """OUT/model.pt with its metadata, OUT/loss.png and OUT/config.json; returns the model path.
    n_eps: (scan episodes, street episodes)."""
    rows = list(csv.DictReader(open(out / "loss.csv")))
    meta = dict(
        trained_by="sapcu train-scan",
        config=asdict(cfg),
        data_seconds=round(t_data, 1),
        total_seconds=round(time.perf_counter() - t0, 1),
        final_displacement=float(rows[-1]["displacement"]),
        final_direction=float(rows[-1]["direction"]),
        steps_per_source=counts,
        episodes=dict(scans=n_eps[0], streets=n_eps[1]),
        data=(
            "simulated HDL-64E scans of procedural streets (replay.simulate), labels from the meshes"
            if cfg.scenes
            else ""
        )
        + ("; " if cfg.scenes and cfg.scans else "")
        + ("full-resolution scans of --scans, labels from their own zipper surface" if cfg.scans else ""),
    )
    ScanProjector(net, device="cpu").save(out / "model.pt", meta)
    plot_losses(
        out / "loss.csv",
        out / "loss.png",
        {"displacement": "displacement + confidence (MSE, units of s)", "direction": "direction (weighted MSE)"},
        log_scale=("displacement", "direction"),
    )
    (out / "config.json").write_text(json.dumps(meta, indent=1, default=str))
    log(
        f"wrote {out / 'model.pt'} ({meta['total_seconds']:.0f} s; steps on scans {counts['scans']}, "
        f"on streets {counts['streets']})"
    )
    return out / "model.pt"


def _trim_csv(path: Path, step: int) -> None:
    """Keep loss.csv's rows up to `step` (0: remove the file): a resumed run continues it."""
    if not path.exists():
        return
    if step == 0:
        path.unlink()
        return
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    keep = [rows[0]] + [r for r in rows[1:] if r and int(r[0]) <= step]
    with open(path, "w", newline="") as fh:
        csv.writer(fh).writerows(keep)
