"""Pretext-task sampler (paper 3.2): sparse clouds, seeds and their labels, from meshes only.

For a mesh in the unit-cube frame, each draw gives one sparse cloud X (n, 3) and `seeds_per_cloud`
seeds c whose distance to the mesh lies in [D_l - eps, D_u + eps], with the labels
  f_n: n^ = normalise(mean of (q_k - c)) over 5 surface points q_k around c's nearest point,
  f_d: d^ = |c - q_0|, the distance to the nearest mesh point q_0.
No dense ground-truth cloud is used: labels come from the mesh via open3d's RaycastingScene.

Clouds and seeds are returned in the frame the inference normalises the cloud into (UnitCube.fit
of the cloud: bbox centre, max extent 1), optionally after a random rotation, so the networks see
exactly what they will see at inference; the band is applied in that frame.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from pipeline.method.common.config import UpsampleConfig
from pipeline.method.common.geometry import UnitCube
from pipeline.method.common.neighbours import build_tree, knn
from pipeline.synthetic.shapes import random_rotation

MODES = ("uniform", "poisson", "nonuniform", "noise", "ring")
LABEL_POINTS = 5  # paper: the nearest point and points around it, 5 in all


@dataclass
class MeshScene:
    """A triangle mesh prepared for sampling: face areas/normals and its RaycastingScene.

    Build once per mesh (`MeshScene.from_mesh`); building the BVH costs ~10-50 ms."""

    vertices: np.ndarray  # (V, 3) float64
    triangles: np.ndarray  # (T, 3) int64
    normals: np.ndarray  # (T, 3) float64, unit face normals
    cdf: np.ndarray  # (T,) float64, cumulative area fraction
    area: float
    scene: o3d.t.geometry.RaycastingScene
    threads: int = 0  # open3d query threads; 0 = all (use 1 in data-loader workers)

    @classmethod
    def from_mesh(cls, mesh: o3d.geometry.TriangleMesh, threads: int = 0) -> MeshScene:
        v = np.asarray(mesh.vertices, np.float64)
        t = np.asarray(mesh.triangles, np.int64)
        cross = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
        dbl = np.linalg.norm(cross, axis=1)
        if len(t) == 0 or dbl.sum() <= 0:
            raise ValueError("mesh has no area")
        normals = cross / np.maximum(dbl, 1e-300)[:, None]
        cdf = np.cumsum(dbl)
        scene = o3d.t.geometry.RaycastingScene(nthreads=threads)
        scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(t.astype(np.uint32)))
        return cls(v, t, normals, cdf / cdf[-1], float(cdf[-1] / 2), scene, threads)

    def sample_surface(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """n area-uniform surface points (n, 3) float64 and their triangle indices (n,)."""
        tri = np.minimum(np.searchsorted(self.cdf, rng.random(n)), len(self.cdf) - 1)
        r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
        a, b, c = (self.vertices[self.triangles[tri, k]] for k in range(3))
        pts = (1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * c
        return pts, tri

    def closest(self, queries: np.ndarray) -> np.ndarray:
        """Closest mesh points (Q, 3) float64 of queries (Q, 3)."""
        q = o3d.core.Tensor(np.ascontiguousarray(queries, np.float32))
        return self.scene.compute_closest_points(q, nthreads=self.threads)["points"].numpy().astype(np.float64)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(0), self.vertices.max(0)


# One MeshScene per TriangleMesh object, keyed by id(); the entry holds the mesh itself, so an id
# is never reused while cached. Meshes are not expected to change after they are sampled.
_SCENES: dict[int, tuple[o3d.geometry.TriangleMesh, MeshScene]] = {}


def as_scene(mesh) -> MeshScene:
    """The (cached) MeshScene of a TriangleMesh; a MeshScene is returned as is."""
    if isinstance(mesh, MeshScene):
        return mesh
    hit = _SCENES.get(id(mesh))
    if hit is None or hit[0] is not mesh:
        hit = _SCENES[id(mesh)] = (mesh, MeshScene.from_mesh(mesh))
    return hit[1]


# ---------------------------------------------------------------------------------------------
# Sparse clouds
# ---------------------------------------------------------------------------------------------


@dataclass
class RingScan:
    points: np.ndarray  # (n, 3) float64, ray hits in the mesh frame
    origin: np.ndarray  # (3,) virtual sensor position
    up: np.ndarray  # (3,) sensor vertical axis; rings are cones of fixed elevation about it
    ring: np.ndarray  # (n,) int, ring index of each point
    elevations: np.ndarray  # (R,) ring elevation angles, radians


def ring_scan(
    mesh, n: int, rng: np.random.Generator, rings: tuple[int, int] = (12, 40), aspect: tuple[float, float] = (4.0, 12.0)
) -> RingScan:
    """LiDAR-like anisotropic cloud of exactly n points: rays from a virtual sensor 1.5-4 bbox
    radii from the centre, on a fixed set of elevation rings over the object's angular extent
    (12-40 rings across it) and azimuth steps `aspect` times finer. The azimuth step is refined
    until the hits suffice, so the ring spacing stays fixed; surplus hits are thinned at random,
    and a shortfall (grazing views) is padded with hits again (repeats), keeping the count exact."""
    ms = as_scene(mesh)
    lo, hi = ms.bounds()
    centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2)
    fwd = rng.normal(size=3)
    fwd /= np.linalg.norm(fwd)
    dist = radius * rng.uniform(1.5, 4.0)
    origin = centre - fwd * dist
    up = rng.normal(size=3)
    up -= fwd * (up @ fwd)
    up /= np.linalg.norm(up)
    side = np.cross(up, fwd)
    half = float(np.arcsin(min(radius / dist, 1.0)))  # angular radius of the bounding sphere
    n_rings = int(rng.integers(rings[0], rings[1] + 1))
    d_el = 2 * half / n_rings
    elev = -half + d_el * (np.arange(n_rings) + rng.random())
    d_az = d_el / rng.uniform(*aspect)
    hits = np.zeros((0, 3))
    ring_id = np.zeros(0, int)
    for _ in range(6):
        az = np.arange(-half, half, d_az) + rng.random() * d_az
        e, a = np.meshgrid(elev, az, indexing="ij")
        ce = np.cos(e)[..., None]
        dirs = (ce * (np.cos(a)[..., None] * fwd + np.sin(a)[..., None] * side) + np.sin(e)[..., None] * up).reshape(
            -1, 3
        )
        rays = np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], 1).astype(np.float32)
        t = ms.scene.cast_rays(o3d.core.Tensor(rays), nthreads=ms.threads)["t_hit"].numpy()
        ok = np.isfinite(t)
        hits = origin + dirs[ok] * t[ok, None]
        ring_id = np.repeat(np.arange(n_rings), len(az))[ok]
        if len(hits) >= n or len(az) * n_rings > 400_000:
            break
        d_az *= max(len(hits), 1) / (1.3 * n)  # finer azimuth for the next pass
        d_az = max(d_az, 1e-5)
    if len(hits) == 0:
        raise ValueError("ring scan missed the mesh")
    pick = (
        rng.permutation(len(hits))[:n]
        if len(hits) >= n
        else np.concatenate([np.arange(len(hits)), rng.integers(0, len(hits), n - len(hits))])
    )
    return RingScan(hits[pick], origin, up, ring_id[pick], elev)


def sample_cloud(mesh, n: int, rng: np.random.Generator, mode: str = "mix", noise: float = 0.005) -> np.ndarray:
    """Sparse cloud (n, 3) float32 on the mesh (its frame), exactly n points.

    mode: "uniform" (area-weighted random), "poisson" (4x oversample thinned by a voxel grid of
    about the target spacing: blue-noise-like), "nonuniform" (density rising up to 20x along a
    random direction), "noise" (uniform + Gaussian noise, sigma up to `noise` x max extent),
    "ring" (LiDAR-like rings, `ring_scan`), "mix" (one of them at random).
    """
    ms = as_scene(mesh)
    if mode == "mix":
        mode = MODES[int(rng.integers(len(MODES)))]
    if mode == "uniform":
        pts = ms.sample_surface(n, rng)[0]
    elif mode == "poisson":
        cand = ms.sample_surface(4 * n, rng)[0]
        cell = np.sqrt(ms.area / n) * 0.7
        ijk = np.floor(cand / cell).astype(np.int64)
        ijk -= ijk.min(0)
        _, first = np.unique((ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2], return_index=True)
        kept = cand[np.sort(first)]
        if len(kept) >= n:
            pts = kept[rng.permutation(len(kept))[:n]]
        else:  # rare: top up from the rest
            rest = np.setdiff1d(np.arange(len(cand)), first)
            pts = np.concatenate([kept, cand[rng.choice(rest, n - len(kept), replace=False)]])
    elif mode == "nonuniform":
        cand = ms.sample_surface(4 * n, rng)[0]
        axis = rng.normal(size=3)
        s = cand @ (axis / np.linalg.norm(axis))
        s = (s - s.min()) / max(np.ptp(s), 1e-12)
        log_w = rng.uniform(1.0, 3.0) * s
        # Weighted sampling without replacement: Gumbel top-n.
        keys = log_w - np.log(-np.log(rng.random(len(cand))))
        pts = cand[np.argpartition(-keys, n)[:n]]
    elif mode == "noise":
        lo, hi = ms.bounds()
        sigma = rng.uniform(0.0, noise) * float((hi - lo).max())
        pts = ms.sample_surface(n, rng)[0] + rng.normal(0.0, sigma, (n, 3))
    elif mode == "ring":
        pts = ring_scan(ms, n, rng).points
    else:
        raise ValueError(f"unknown cloud mode {mode!r}; one of {MODES + ('mix',)}")
    return pts.astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Seeds and labels
# ---------------------------------------------------------------------------------------------


def sample_seeds(
    mesh,
    count: int,
    band: tuple[float, float],
    eps: float,
    rng: np.random.Generator,
    near: np.ndarray | None = None,
    max_gap: float | None = None,
    max_rounds: int = 50,
) -> np.ndarray:
    """count seeds (count, 3) float64 whose exact unsigned distance to the mesh lies in
    [band[0] - eps, band[1] + eps], on both sides of the surface.

    Candidates: area-uniform surface points pushed along +-(face normal + random tilt) by a
    random distance, kept where the exact distance (RaycastingScene) is in range; rejection in
    vectorised batches. With `near` (P, 3), only candidates within max_gap of a near point are
    kept, so seeds lie where the sparse cloud is (a ring scan sees one side only).
    """
    ms = as_scene(mesh)
    lo, hi = max(band[0] - eps, 0.0), band[1] + eps
    tree = build_tree(near) if near is not None else None
    out, have = [], 0
    for _ in range(max_rounds):
        m = max(2 * (count - have), 64)
        base, tri = ms.sample_surface(m, rng)
        direction = ms.normals[tri] * rng.choice([-1.0, 1.0], m)[:, None] + rng.normal(0, 0.3, (m, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        cand = base + direction * rng.uniform(lo, hi * 1.1, m)[:, None]
        d = np.linalg.norm(ms.closest(cand) - cand, axis=1)
        keep = (d >= lo) & (d <= hi)
        if tree is not None:
            keep &= knn(tree, cand, 1, workers=1)[0][:, 0] <= max_gap
        out.append(cand[keep])
        have += int(keep.sum())
        if have >= count:
            return np.concatenate(out)[:count]
    raise RuntimeError(f"only {have} of {count} seeds found in the band after {max_rounds} rounds")


def seed_labels(mesh, seeds: np.ndarray, radius: float = 0.002) -> tuple[np.ndarray, np.ndarray]:
    """Labels of seeds (S, 3): f_n direction (S, 3) unit, seed -> surface, and f_d distance (S,).

    Direction: the normalised mean vector from the seed c to 5 surface points around its
    closest point q_0 (paper 3.2): q_0 and the mesh points closest to q_0 +- radius * t1,
    q_0 +- radius * t2, with t1, t2 orthogonal to q_0 - c. The offsets are symmetric, so where
    the surface is smooth over `radius` the tangential parts cancel and the label is the exact
    projection direction; on a coarse or bumpy mesh it averages, as the paper intends. Within
    `radius` of a sharp edge the label leans towards the other face by up to ~radius / (4 d)
    rad; radius=0 gives the pure closest-point direction.
    """
    ms = as_scene(mesh)
    seeds = np.asarray(seeds, np.float64)
    q0 = ms.closest(seeds)
    v = q0 - seeds
    dist = np.linalg.norm(v, axis=1)
    n = v / np.maximum(dist, 1e-12)[:, None]
    # Any unit vector not parallel to n, then two tangents.
    helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    jitter = np.stack([t1, -t1, t2, -t2], 1) * radius  # (S, 4, 3)
    qk = ms.closest((q0[:, None] + jitter).reshape(-1, 3)).reshape(-1, 4, 3)
    mean = (q0 + qk.sum(1)) / LABEL_POINTS - seeds
    direction = mean / np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)
    return direction, dist


# ---------------------------------------------------------------------------------------------
# Batches
# ---------------------------------------------------------------------------------------------


@dataclass
class PretextBatch:
    """B sparse clouds and S seeds per cloud with labels, each cloud in its own unit-cube frame."""

    clouds: np.ndarray  # (B, n, 3) float32
    seeds: np.ndarray  # (B, S, 3) float32
    directions: np.ndarray  # (B, S, 3) float32 unit, seed -> surface (f_n label)
    distances: np.ndarray  # (B, S) float32, seed -> nearest surface point (f_d label)
    mesh_index: np.ndarray  # (B,) int64, which mesh each cloud came from
    modes: list[str]  # (B,) sampling mode of each cloud
    # Mesh frame -> cloud frame: x' = (rotations @ x - centres) / scales.
    rotations: np.ndarray  # (B, 3, 3) float64
    centres: np.ndarray  # (B, 3) float64
    scales: np.ndarray  # (B,) float64


class PretextSampler:
    """Samples batches from a fixed list of meshes (their MeshScenes are built once)."""

    def __init__(
        self,
        meshes,
        cfg: UpsampleConfig | None = None,
        eps: float = 0.005,
        label_radius: float = 0.002,
        threads: int = 0,
    ):
        # Shallow copies share the cached BVHs; only the query thread count is per sampler.
        self.scenes = [dataclasses.replace(as_scene(m), threads=threads) for m in meshes]
        if not self.scenes:
            raise ValueError("no meshes to sample from")
        self.band = (cfg or UpsampleConfig()).band
        self.eps = eps
        self.label_radius = label_radius

    def draw(
        self,
        index: int,
        n: int,
        seeds: int,
        rng: np.random.Generator,
        mode: str = "mix",
        rotate: bool = True,
        noise: float = 0.005,
    ) -> tuple[np.ndarray, ...]:
        """One cloud (n, 3), seeds (S, 3), directions (S, 3), distances (S,), all float32, the
        mode used and the frame (rotation, centre, scale). Work happens in the mesh frame with band, eps and radius scaled by the
        cloud's unit-cube scale, then everything is mapped by x -> (R x - centre) / scale."""
        ms = self.scenes[index]
        mode = MODES[int(rng.integers(len(MODES)))] if mode == "mix" else mode
        cloud = sample_cloud(ms, n, rng, mode, noise).astype(np.float64)
        rot = random_rotation(rng) if rotate else np.eye(3)
        frame = UnitCube.fit(cloud @ rot.T)
        s = frame.scale
        spacing = np.sqrt(ms.area / n)
        seeds_m = sample_seeds(
            ms, seeds, (self.band[0] * s, self.band[1] * s), self.eps * s, rng, near=cloud, max_gap=3.0 * spacing
        )
        dirs, dist = seed_labels(ms, seeds_m, self.label_radius * s)
        return (
            frame.to_unit(cloud @ rot.T),
            frame.to_unit(seeds_m @ rot.T),
            (dirs @ rot.T).astype(np.float32),
            (dist / s).astype(np.float32),
            mode,
            rot,
            frame.centre,
            s,
        )

    def batch(
        self,
        rng: np.random.Generator,
        n_clouds: int,
        seeds_per_cloud: int = 16,
        n_points: int | tuple[int, int] = 2048,
        mode: str = "mix",
        rotate: bool = True,
        noise: float = 0.005,
    ) -> PretextBatch:
        """n_clouds draws from random meshes; n_points may be a (lo, hi) range, one n per batch."""
        n = int(rng.integers(n_points[0], n_points[1] + 1)) if isinstance(n_points, tuple) else int(n_points)
        idx = rng.integers(0, len(self.scenes), n_clouds)
        draws = [self.draw(int(i), n, seeds_per_cloud, rng, mode, rotate, noise) for i in idx]
        clouds, seeds, dirs, dists, modes, rots, centres, scales = zip(*draws)
        return PretextBatch(
            np.stack(clouds),
            np.stack(seeds),
            np.stack(dirs),
            np.stack(dists),
            idx.astype(np.int64),
            list(modes),
            np.stack(rots),
            np.stack(centres),
            np.asarray(scales, np.float64),
        )


def _main(argv: list[str] | None = None) -> None:
    """Throughput check: python -m pipeline.training.pretext [--shapes 20] [--clouds 200] [--mode mix]."""
    import argparse
    import time

    from pipeline.synthetic.shapes import shape_library

    ap = argparse.ArgumentParser(description=_main.__doc__)
    ap.add_argument("--shapes", type=int, default=20)
    ap.add_argument("--clouds", type=int, default=200)
    ap.add_argument("--points", type=int, default=2048)
    ap.add_argument("--mode", default="mix", choices=MODES + ("mix",))
    ap.add_argument("--cache", default=None, help="shape library cache folder")
    ap.add_argument("--threads", type=int, default=1, help="open3d query threads (0 = all)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    sampler = PretextSampler(shape_library(args.shapes, seed=0, cache_dir=args.cache), threads=args.threads)
    t1 = time.perf_counter()
    rng = np.random.default_rng(0)
    sampler.batch(rng, 2, n_points=args.points, mode=args.mode)  # warm-up
    t2 = time.perf_counter()
    sampler.batch(rng, args.clouds, n_points=args.points, mode=args.mode)
    t3 = time.perf_counter()
    print(
        f"library + scenes: {t1 - t0:.1f} s for {args.shapes} shapes; "
        f"{args.clouds / (t3 - t2):.1f} clouds/s ({args.points} points, 16 seeds, mode {args.mode})"
    )


if __name__ == "__main__":
    _main()
