"""LiDAR benchmark (KITTI HDL-64E, 8x; docs/benchmarks.md "LiDAR"), ported exactly from
the benchmark's reference `lidar/protocol.py` and `run_bench.py`, at any rate R (8 by default:
the KITTI protocol) and on KITTI files or on simulated scans of a sensor profile.

A scan is (N,4) float32 KITTI rows (x, y, z metres, reflectance) with its ring ids: a source
(`KittiScans`, `SimulatedScans`) gives (rows, ring), ring None where the rings come from the
firing order (KITTI), the simulator's lasers otherwise. Both the sparse input and the GT keep
only 2 m <= |p| <= 50 m. 'beams' keeps the rings with ring % R == 0; 'random' keeps round(M/R)
of the M in-range points (default_rng(0)). The GT mesh joins consecutive rings zipper-style and
keeps the triangles passing the gap, depth-jump and grazing tests.
"""

from __future__ import annotations

import json
import os
import resource
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline.bench.metrics import NEW_EPS, SURF_TAUS, MeshDistance, lidar_scores
from pipeline.errors import InputError
from pipeline.method.scan.rangeimage import azimuth, candidate_triangles, estimate_rings  # noqa: F401  (re-exported: the protocol's rings)

R_MIN, R_MAX = 2.0, 50.0  # m, 3-D distance from the sensor
PROTOCOLS = ("beams", "random")
UP = 8
SCAN_DIRS = ("full", "fov")  # listing order of the dev split (360 deg scans, then FOV crops)

MESH_MAX_ANG = 0.04  # rad: an edge subtends at most max(0.04 rad, 0.3 m / range)
MESH_MIN_LAT = 0.3  # m
MESH_MIN_GRAZE = 1.5  # deg between the triangle plane and the ray to each vertex
MESH_GROUND_H = 1.73  # m: KITTI Velodyne height above the road
MESH_JUMP_FACTOR = 2.0  # allowed range jump = this x the flat-ground jump
MESH_VERSION = "zipper-v2"


# ------------------------------------------------------------------------------ protocol
def load_scan(path: str | os.PathLike) -> np.ndarray:
    """(N,4) float32 KITTI velodyne rows from a .bin file."""
    try:
        raw = np.fromfile(path, dtype="<f4")
    except OSError as e:
        raise InputError(f"{path}: cannot read scan ({e.strerror or e})") from None
    if raw.size == 0 or raw.size % 4:
        raise InputError(f"{path}: not a KITTI .bin (float32 N x 4); {raw.size} values")
    return raw.reshape(-1, 4)


def scan_files(data: str | os.PathLike, scans: list[str] | None, folders: tuple[str, ...]) -> list[Path]:
    """KITTI .bin files: each of `scans` as a file, or a name full/000000 / full_000000 under
    DATA/kitti; without `scans`, every .bin of DATA/kitti/<folder> for the given folders."""
    if not data and not scans:
        raise InputError("no scans: give --data DIR holding kitti/, or --scans FILE ...")
    root = Path(data) / "kitti" if data else None
    if not scans:
        files = [f for d in folders for f in sorted((root / d).glob("*.bin"))]
        if not files:
            where = " or ".join(str(root / d) for d in folders)
            raise InputError(f"no .bin scans in {where} (give --data DIR holding kitti/, or --scans FILE ...)")
        return files
    out = []
    for s in scans:
        cands = [Path(s)] + ([root / f"{s}.bin", root / (s.replace("_", "/", 1) + ".bin")] if root else [])
        hit = next((c for c in cands if c.is_file()), None)
        if hit is None:
            raise InputError(f"scan {s}: no such file" + (f" (nor {cands[1]})" if root else " (no --data to look in)"))
        out.append(hit)
    return out


def check_rate(rate) -> int:
    """The protocol's rate, a whole number >= 2 (beams keeps ring % rate == 0); else one InputError line."""
    if isinstance(rate, bool) or not isinstance(rate, (int, np.integer)) or rate < 2:
        raise InputError(f"--rate must be a whole number >= 2, got {rate!r}")
    return int(rate)


def in_range(xyz: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(xyz, axis=1)
    return (d >= R_MIN) & (d <= R_MAX)


def sparse_rows(
    xyz: np.ndarray, protocol: str, ring: np.ndarray | None = None, seed: int = 0, rate: int = UP
) -> np.ndarray:
    """Row indices (scan order) of the sparse input of a protocol at `rate`; xyz (N,3) float64,
    ring (N,) ring ids (None: estimated from the firing order)."""
    rows = np.nonzero(in_range(xyz))[0]
    if protocol == "beams":
        ring = estimate_rings(xyz) if ring is None else ring
        return rows[ring[rows] % rate == 0]
    if protocol == "random":
        rng = np.random.default_rng(seed)
        return rows[np.sort(rng.choice(len(rows), int(round(len(rows) / rate)), replace=False))]
    raise InputError(f"unknown protocol {protocol!r}; choose from {', '.join(PROTOCOLS)}")


def triangle_tests(P: np.ndarray, T: np.ndarray, ring: np.ndarray) -> tuple[np.ndarray, dict]:
    """(len(T),) bool keep mask and the per-test masks {gap_ok, jump_ok, graze_ok}, for the
    triangles T (K,3) over the points P (M,3) metres with ring ids ring (M,) (r = mean range of
    the edge or triangle):
    gap: every edge subtends <= max(0.04 rad, 0.3 m / r) from the sensor;
    depth jump: |r_u - r_v| <= max(0.3 m, 0.04 r, 2 r^2 dtheta / 1.73 m) per edge, dtheta = the
    difference of the rings' median elevations (flat ground passes, occlusion edges fail);
    grazing: the plane makes >= 1.5 deg with the ray to each vertex."""
    r = np.linalg.norm(P, axis=1)
    el = np.arctan2(P[:, 2], np.linalg.norm(P[:, :2], axis=1))
    nr = int(ring.max()) + 1
    med_el = np.array([np.median(el[ring == k]) if np.any(ring == k) else np.nan for k in range(nr)])
    u = P / r[:, None]
    A, B, C = P[T[:, 0]], P[T[:, 1]], P[T[:, 2]]
    n = np.cross(B - A, C - A)
    nl = np.linalg.norm(n, axis=1)
    n = n / np.maximum(nl, 1e-300)[:, None]
    uT = u[T]  # (T,3,3)
    cosang = np.stack([np.einsum("ni,ni->n", uT[:, a], uT[:, b]) for a, b in ((0, 1), (1, 2), (2, 0))], 1)
    ang = np.arccos(np.clip(cosang, -1, 1)).max(1)
    gap_ok = ang <= np.maximum(MESH_MAX_ANG, MESH_MIN_LAT / r[T].mean(1))
    jump_ok = np.ones(len(T), bool)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        ra, rb = r[T[:, a]], r[T[:, b]]
        re = 0.5 * (ra + rb)
        dth = np.abs(med_el[ring[T[:, a]]] - med_el[ring[T[:, b]]])
        lim = np.maximum(np.maximum(MESH_MIN_LAT, MESH_MAX_ANG * re), MESH_JUMP_FACTOR * re**2 * dth / MESH_GROUND_H)
        jump_ok &= np.abs(ra - rb) <= lim
    graze = np.degrees(np.arcsin(np.clip(np.abs(np.einsum("ni,nki->nk", n, uT)), 0, 1))).min(1)
    graze_ok = (graze >= MESH_MIN_GRAZE) & (nl > 0)
    return gap_ok & jump_ok & graze_ok, dict(gap_ok=gap_ok, jump_ok=jump_ok, graze_ok=graze_ok)


def build_gt_mesh(xyz: np.ndarray, ring: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """GT mesh of one full-resolution scan xyz (N,3) float64: vertices = the in-range points in
    scan order (= the GT points), triangles (K,3) int32 = the zipper triangles that pass."""
    ring = estimate_rings(xyz) if ring is None else ring
    keep = in_range(xyz)
    P, rg = xyz[keep], ring[keep]
    T = candidate_triangles(P, rg)
    keep, _ = triangle_tests(P, T, rg)
    return P, T[keep].astype(np.int32)


# ------------------------------------------------------------------------------ a bound, not a method
def direction_oracle(xyz: np.ndarray, ring: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(M, 3) float64 metres: the sparse input xyz[idx] plus every other in-range point of the full
    scan xyz (N, 3), at its own true direction and at the range the input gives it by linear
    interpolation: along its ring between the kept points on either side in azimuth where its
    ring has kept points (`random`), else between the nearest kept rings above and below at its
    azimuth, weighted by ring index (`beams`); beyond the outermost kept rings, the nearest one's.

    It reads the GT (every missing point's direction, the ring ids), so it is a reference for
    what the input's ranges allow, like docs/benchmarks.md's oracle_poisson, not a method."""
    keep = np.zeros(len(xyz), bool)
    keep[idx] = True
    miss = ~keep & in_range(xyz)
    az, rng = azimuth(xyz), np.linalg.norm(xyz, axis=1)
    kept_rings = np.unique(ring[idx][np.bincount(ring[idx])[ring[idx]] >= 2])  # rings with 2+ kept points
    lines = {}  # each kept ring's input points in azimuth order, sorted once (several missing rings read one)
    for k in kept_rings:
        on = idx[ring[idx] == k]
        lines[int(k)] = on[np.argsort(az[on])]

    def range_on(k: int, q: np.ndarray) -> np.ndarray:
        """The input's range along kept ring k at the azimuths of points q, linear and circular."""
        on = lines[int(k)]
        return np.interp(az[q], az[on], rng[on], period=2 * np.pi)

    out = np.full(len(xyz), np.nan)
    for g in np.unique(ring[miss]):
        q = np.flatnonzero(miss & (ring == g))
        below, above = kept_rings[kept_rings <= g], kept_rings[kept_rings >= g]
        if len(below) and below[-1] == g:
            out[q] = range_on(g, q)
        elif len(below) and len(above):
            k0, k1 = below[-1], above[0]
            f = (g - k0) / (k1 - k0)
            out[q] = (1 - f) * range_on(k0, q) + f * range_on(k1, q)
        elif len(kept_rings):
            out[q] = range_on(below[-1] if len(below) else above[0], q)
    q = np.flatnonzero(miss & np.isfinite(out))
    return np.vstack([xyz[idx], xyz[q] * (out[q] / rng[q])[:, None]])


REFERENCES = {"oracle_direction": direction_oracle}


# ------------------------------------------------------------------------------ the run
def kitti_dir(data: str | os.PathLike) -> Path:
    root = Path(data) / "kitti"
    if not root.is_dir():
        raise InputError(f"data dir {data} has no KITTI split: {root} is missing (give --data DIR holding kitti/)")
    return root


def dev_scans(root: Path) -> list[str]:
    """Scan names 'full/000000', ... (KITTI .bin files one folder down)."""
    subs = sorted(
        (d for d in os.listdir(root) if (root / d).is_dir()),
        key=lambda d: (SCAN_DIRS.index(d) if d in SCAN_DIRS else len(SCAN_DIRS), d),
    )
    return [f"{d}/{f[:-4]}" for d in subs for f in sorted(os.listdir(root / d)) if f.endswith(".bin")]


class KittiScans:
    """The KITTI dev scans of DATA/kitti (every one, or `scans` by name: full/000000 or
    full_000000), each (rows (N, 4) float32, None): their rings come from the firing order."""

    def __init__(self, data: str | os.PathLike, scans: list[str] | None = None):
        self.root = kitti_dir(data)
        known = dev_scans(self.root)
        self.names = [s.replace("_", "/", 1) if "/" not in s else s for s in (scans or known)]
        unknown = [s for s in self.names if s not in known]
        if unknown:
            raise InputError(f"unknown scan(s) {' '.join(unknown)}; {self.root} has: {' '.join(known)}")
        self.meta = dict(source="kitti", root=str(self.root), order="firing order")

    def load(self, name: str) -> tuple[np.ndarray, np.ndarray | None]:
        return load_scan(self.root / f"{name}.bin"), None


class SimulatedScans:
    """Frames 0 .. frames-1 of the simulated drive (replay/simulate.py, street seed DRIVE_SEED,
    fixed noise seeds) seen by `sensor` (a replay.sensors.Sensor; `label` names it), each
    (rows (N, 4) float32, ring (N,) int64): the sweep column by column, as nuScenes stores it,
    with its lasers (0 = the top one) as the data's ring column."""

    def __init__(self, sensor, label: str, frames: int):
        from replay.simulate import DRIVE_SEED, Drive

        self.drive = Drive(n_frames=frames, seed=DRIVE_SEED, sensor=sensor)
        self.names = [f"{label}/{i:06d}" for i in range(frames)]
        self.meta = dict(
            source="simulated",
            sensor=label,
            frames=frames,
            seed=DRIVE_SEED,
            order="column-major (ring column not written)",
        )

    def load(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        from replay.simulate import column_major

        scan, laser = self.drive.sweep(self.names.index(name))
        order = column_major(scan, laser, self.drive.sensor.azimuth_step_deg)
        return scan[order], laser[order]


def fname(scan: str, protocol: str) -> str:
    return f"{scan.replace('/', '_')}_{protocol}"


def load_pred(d: str | os.PathLike, scan: str, protocol: str) -> np.ndarray:
    """(P,3) float64 from d/<scan>_<protocol>.bin (KITTI float32 Nx4, 4th column ignored) or .npy."""
    return load_pred_file(d, fname(scan, protocol))


def load_pred_file(d: str | os.PathLike, stem: str) -> np.ndarray:
    """(P,3) float64 from d/<stem>.bin (KITTI float32 Nx4, 4th column ignored) or d/<stem>.npy
    (N x >=3); exactly one of the two must exist."""
    b, n = Path(d) / (stem + ".bin"), Path(d) / (stem + ".npy")
    have = [p for p in (b, n) if p.exists()]
    if len(have) != 1:
        raise InputError(f"{'no' if not have else 'both .bin and .npy'} prediction {stem} in {d}")
    if have[0] == b:
        return load_scan(b)[:, :3].astype(np.float64)
    try:
        a = np.load(n)
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read {n}: {exc}") from None
    if a.ndim != 2 or a.shape[1] < 3 or len(a) == 0:
        raise InputError(f"{n}: expected an (N,3) array, got {a.shape}")
    return a[:, :3].astype(np.float64)


def emit_inputs(source, out_dir: str | os.PathLike, protocols, rate: int = UP) -> list[dict]:
    """Write the sparse inputs of a source (KittiScans, SimulatedScans) at `rate` as
    out_dir/<scan>_<protocol>.bin (KITTI rows, the source's order) + manifest.json."""
    check_rate(rate)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    man = []
    for name in source.names:
        scan, ring = source.load(name)
        for proto in protocols:
            rows = scan[sparse_rows(scan[:, :3].astype(np.float64), proto, ring, rate=rate)]
            f = fname(name, proto) + ".bin"
            rows.astype("<f4").tofile(out / f)
            man.append(
                dict(
                    file=f,
                    scan=name,
                    protocol=proto,
                    n_points=len(rows),
                    n_target=rate * len(rows),
                    expected_output=fname(name, proto) + ".bin|.npy",
                )
            )
    with open(out / "manifest.json", "w") as fh:
        json.dump(
            dict(
                format=f"KITTI velodyne: little-endian float32, rows x y z reflectance, {source.meta['order']}",
                range_m=[R_MIN, R_MAX],
                up=rate,
                inputs=man,
            ),
            fh,
            indent=1,
        )
    return man


def _peak_rss_mib() -> float:
    """Process resident-set high-water mark (getrusage ru_maxrss, KiB on Linux), MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# A method maps the sparse KITTI rows (N,4) float32 (and, where the source has them, their
# ring ids (N,)) to (pred (P,3) float64, stage timings dict).
Method = Callable[..., tuple[np.ndarray, dict]]


def run_lidar(
    data,
    protocols,
    methods: dict[str, Method],
    pred_dirs: dict[str, str] | None = None,
    scans: list[str] | None = None,
    out_dir: str | os.PathLike | None = None,
    log: Callable[[str], None] = print,
    references: tuple[str, ...] = (),
    rate: int = UP,
) -> dict:
    """Score every (scan, protocol, method) at `rate`; returns {"per_scan": [...], "summary": [...], "meta": {...}}.

    data: a source (KittiScans, SimulatedScans), or a data dir holding kitti/ (KittiScans(data, scans)).
    references: names in REFERENCES (bounds that read the full scan), scored like the methods.

    out_dir: when given, each method's output is also written as out_dir/<method>/<scan>_<protocol>.npy
    (float64, exact), which `bench/lidar/run_bench.py --methods none --pred-dir` scores alike.
    """
    source = data if hasattr(data, "load") else KittiScans(data, scans)
    pred_dirs = dict(pred_dirs or {})
    _check_run(source.names, protocols, methods, pred_dirs, references, rate)
    rows = []
    for name in source.names:
        scan, data_ring = source.load(name)
        xyz = scan[:, :3].astype(np.float64)
        ring = estimate_rings(xyz) if data_ring is None else np.asarray(data_ring, np.int64)
        V, T = build_gt_mesh(xyz, ring)
        mesh = MeshDistance(V, T)
        gt = V  # the in-range points, as the protocol defines the GT
        for proto in protocols:
            idx = sparse_rows(xyz, proto, ring, rate=rate)
            sp = xyz[idx]
            sp_in = (scan[idx],) if data_ring is None else (scan[idx], ring[idx])  # the method's input
            for meth in list(methods) + list(references) + list(pred_dirs):
                pred, dt, stages, rss = _predict(
                    meth, methods, references, pred_dirs, name, proto, out_dir, sp_in, xyz, ring, idx
                )
                m = lidar_scores(pred, gt, sp, mesh)
                row = dict(
                    scan=name,
                    protocol=proto,
                    method=meth,
                    n_raw=len(scan),
                    n_rings=int(ring.max()) + 1,
                    n_gt=len(gt),
                    n_sparse=len(sp),
                    n_mesh_tri=len(T),
                    seconds=dt,
                    stage_seconds={k: float(v) for k, v in (stages or {}).items()},
                    **rss,
                    **m,
                )
                rows.append(row)
                log(
                    f"{name:12s} {proto:6s} {meth:8s} gt={len(gt):6d} sparse={len(sp):5d} pred={len(pred):6d} "
                    f"acc={m['acc_mean']:.4f} comp={m['comp_mean']:.4f} F.1={m['sf@0.1']:.4f} t={dt:.2f}s"
                )
    return dict(meta={**_meta(rate), **source.meta}, per_scan=rows, summary=summarise(rows))


def _check_run(names, protocols, methods, pred_dirs, references, rate) -> None:
    """One InputError line for a bad protocol, reference, --pred-dir or rate, before the long run."""
    check_rate(rate)
    bad = [p for p in protocols if p not in PROTOCOLS]
    if bad:
        raise InputError(f"unknown protocol(s) {' '.join(bad)}; choose from {' '.join(PROTOCOLS)}")
    bad = [r for r in references if r not in REFERENCES]
    if bad:
        raise InputError(f"unknown reference(s) {' '.join(bad)}; choose from {' '.join(REFERENCES)}")
    clash = sorted(set(pred_dirs) & (set(methods) | set(references)))
    if clash:
        raise InputError(f"--pred-dir name(s) {' '.join(clash)} clash with --methods or --references")
    for d in pred_dirs.values():  # fail before the long run, not half-way through it
        for s in names:
            for p in protocols:
                load_pred(d, s, p)


def _predict(meth, methods, references, pred_dirs, name, proto, out_dir, sp_in, xyz, ring, idx):
    """(pred (M, 3+), seconds (nan unless run here), stage seconds, peak RSS) of one method, reference
    or --pred-dir on one sparse input: sp_in = (rows (n, 4),) or (rows, their ring ids (n,)) where
    the source gives rings, the rows idx of the full scan, whose points are xyz (N, 3) float64
    and rings ring (N,)."""
    stages, rss = {}, {}
    if meth in methods:
        rss0 = _peak_rss_mib()
        t0 = time.perf_counter()
        pred, stages = methods[meth](*sp_in)
        dt = time.perf_counter() - t0
        rss = dict(peak_rss_mib=_peak_rss_mib(), peak_rss_growth_mib=_peak_rss_mib() - rss0)
        if out_dir is not None:
            (Path(out_dir) / meth).mkdir(parents=True, exist_ok=True)
            np.save(Path(out_dir) / meth / (fname(name, proto) + ".npy"), pred)
    elif meth in references:
        pred, dt = REFERENCES[meth](xyz, ring, idx), float("nan")
    else:
        pred, dt = load_pred(pred_dirs[meth], name, proto), float("nan")
    return pred, dt, stages, rss


SUMMARY_COLS = [
    "acc_mean",
    "acc_median",
    "acc_p95",
    "comp_mean",
    "new_frac",
    "new_acc_mean",
    "new_acc_median",
    "new_acc_p95",
    "ratio",
    "seconds",
    "cd",
] + [f"{p}@{t}" for p in ("acc_prec", "comp_rec", "sf", "new_acc_prec") for t in SURF_TAUS]


def summarise(rows: list[dict]) -> list[dict]:
    """Plain means over scans per (protocol, method); NaN entries propagate, as in the reference."""
    out = []
    for key in dict.fromkeys((r["protocol"], r["method"]) for r in rows):
        rs = [r for r in rows if (r["protocol"], r["method"]) == key]
        s = dict(
            protocol=key[0],
            method=key[1],
            n_scans=len(rs),
            **{c: float(np.mean([r[c] for r in rs])) for c in SUMMARY_COLS},
        )
        stages = sorted({k for r in rs for k in r["stage_seconds"]})
        s["stage_seconds"] = {k: float(np.mean([r["stage_seconds"].get(k, 0.0) for r in rs])) for k in stages}
        if "peak_rss_mib" in rs[0]:
            s["peak_rss_mib"] = max(r["peak_rss_mib"] for r in rs)
            s["peak_rss_growth_mib"] = max(r["peak_rss_growth_mib"] for r in rs)
        out.append(s)
    return out


def _meta(rate: int = UP) -> dict:
    return dict(
        range_m=[R_MIN, R_MAX],
        up=rate,
        protocols=list(PROTOCOLS),
        mesh=dict(
            version=MESH_VERSION,
            max_ang_rad=MESH_MAX_ANG,
            min_lat_m=MESH_MIN_LAT,
            min_graze_deg=MESH_MIN_GRAZE,
            ground_h_m=MESH_GROUND_H,
            jump_factor=MESH_JUMP_FACTOR,
        ),
        acc="min(dist to GT mesh [open3d RaycastingScene], NN dist to GT points), pred->GT",
        comp="NN dist GT point -> pred",
        sf="2PR/(P+R), P=acc_prec@tau, R=comp_rec@tau",
        new_points=f"pred points with NN dist to sparse input > {NEW_EPS} m",
        memory="peak_rss_mib: process RSS high-water (getrusage ru_maxrss) after the call; "
        "peak_rss_growth_mib: how much the call raised that high-water mark",
        means="per protocol/method: plain mean over scans; NaN entries propagate",
    )


def _f(v, d=4) -> str:
    return "–" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.{d}f}"


def format_table(res: dict) -> str:
    """Markdown: the headline table, then per-stage timings / peak memory of methods reporting stages."""
    L = [
        f"LiDAR {res['meta']['up']}x, mean over scans (metres; s/scan = the method call only)",
        "",
        "| protocol | method | F@0.05 | F@0.1 | F@0.2 | P@0.1 | R@0.1 | compl mean | acc mean | new pts "
        "| new acc mean | new P@0.1 | pred/sparse | s/scan |",
        "|---|" + "---|" * 13,
    ]
    for s in res["summary"]:
        L.append(
            f"| {s['protocol']} | {s['method']} | "
            + " | ".join(
                _f(s[c])
                for c in ("sf@0.05", "sf@0.1", "sf@0.2", "acc_prec@0.1", "comp_rec@0.1", "comp_mean", "acc_mean")
            )
            + f" | {s['new_frac'] * 100:.0f} % | {_f(s['new_acc_mean'])} | {_f(s['new_acc_prec@0.1'])} | "
            f"{s['ratio']:.2f} | {_f(s['seconds'], 2)} |"
        )
    staged = [s for s in res["summary"] if s["stage_seconds"]]
    if staged:
        L += [
            "",
            "Per-stage seconds per scan (ScanResult.timings) and memory "
            "(process peak RSS after the call / the call's rise of that peak, MiB)",
            "",
        ]
        for s in staged:
            st = ", ".join(f"{k} {v:.2f}" for k, v in s["stage_seconds"].items())
            L.append(
                f"- {s['protocol']} / {s['method']}: {st}; peak RSS {s.get('peak_rss_mib', float('nan')):.0f} MiB "
                f"(+{s.get('peak_rss_growth_mib', float('nan')):.0f} MiB)"
            )
    return "\n".join(L)
