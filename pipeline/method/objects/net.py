"""Objects, "encode once, query many" (issue 9): kNN-graph seeds and small f_n / f_d heads.

The paper's object path (`pipeline.method.objects.upsample`, `method="paper"`) seeds a voxel band (4-8 seeds
per output point) and runs two networks over every seed's raw k = 32 neighbourhood (~0.5 MFLOP
per seed per network, ~2.6 s for 2048 -> 8192 points here). This path splits the work:

* `build_graph`, once per cloud: one KD-tree, each input point's K_POINT = 16 nearest
  neighbours, its canonical local frame (PCA; normal e3 towards the side where its neighbours
  lie, e1 the main tangent, signed by the third moment) and its RMS neighbour distance h.
* `graph_seeds`: seeds only where output is needed, ~`oversample` (1.5) per new point: points
  at t = m / L (m = 1 .. L-1, L = floor(sqrt(r)) >= 2) on the unique kNN edges (EDGE_K = 8),
  i.e. the vertices of an L-fold subdivision (4x: the edge midpoints), topped up by
  area-proportional points on the fan triangles of each point's tangent-plane umbrella.
* `ObjectNet.encoder`, once per cloud: each input point's 16 neighbour offsets (own frame, / h)
  through a small PointNet to a D = 8 descriptor.
* `ObjectNet.heads`, once per seed: the seed reads its K_SEED = 6 nearest inputs: their offsets
  and normals in the seed's frame (units of s, the RMS offset) and their descriptors. f_n gives
  the direction n; f_d reads the same offsets and normals rotated by W_r (n -> (1, 0, 0)), as in
  the paper, and gives d / s and the distance the projected point is still expected to be from
  the surface (units of s), which the outlier test reads. ~25 kFLOP per seed for both.

The projected point is c + n d (paper 2.2). Every feature is in a canonical local frame and in
units of a local spacing, so the networks are invariant to rotation, translation and scale.
Frames, seeds and features are plain numpy and shared by inference and training
(`pipeline.training.object_train`), so the two cannot drift apart.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree
from torch import nn

from pipeline.errors import InputError
from pipeline.method.common.networks import in_frame, load_model_file, mlp, normal_frame
from pipeline.method.objects.kernels import eigh3, neighbour_covariances, orient_frames

OBJECT_MODEL = Path(__file__).parents[2] / "models" / "sapcu_object.pt"
FORMAT = "sapcu-object-projector-1"
K_POINT = 16  # neighbours each input point's descriptor reads
K_SEED = 6  # nearest inputs each seed's heads read
EDGE_K = 8  # kNN edges (and umbrella fans) the seeds are placed on
OUTPUT_SCALE = 0.1  # d and err are OUTPUT_SCALE x the last layer: seeds move ~0.03 s, start near 0
MAX_EDGE = 2.5  # edges longer than MAX_EDGE x the shorter end's h are not seeded (thin parts, gaps)


# ------------------------------------------------------------------------------ geometry
@dataclass
class CloudGraph:
    """The one neighbour structure of a cloud, reused by every stage."""

    points: np.ndarray  # (n, 3) float64, the cloud (unit-cube frame)
    tree: cKDTree
    nb: np.ndarray  # (n, K_POINT) int64, nearest neighbours, self excluded, nearest first
    frames: np.ndarray  # (n, 3, 3) float64, rows e1, e2, e3 (e3 = canonical normal)
    h: np.ndarray  # (n,) float64, RMS distance to the K_POINT neighbours
    point_off: np.ndarray  # (n, K_POINT, 3) float32, neighbour offsets in the point's frame / h


def canonical_frames(off: np.ndarray) -> np.ndarray:
    """Frames (M, 3, 3) (rows e1, e2, e3) of neighbourhoods given as offsets off (M, K, 3) from
    their centre point: e3 the PCA normal, signed so the neighbours' mean offset has e3 >= 0
    (the side the surface curves to); e1 the main PCA axis, signed so the third moment along
    it is >= 0; e2 = e3 x e1."""
    mu = off.mean(1)
    cen = off - mu[:, None]
    _, vec = np.linalg.eigh(np.einsum("mki,mkj->mij", cen, cen))  # ascending eigenvalues
    e3, e1 = vec[:, :, 0], vec[:, :, 2]
    e3 = e3 * np.where((mu * e3).sum(1) < 0, -1.0, 1.0)[:, None]
    x = (cen * e1[:, None]).sum(-1)
    e1 = e1 * np.where((x**3).sum(1) < 0, -1.0, 1.0)[:, None]
    return np.stack([e1, np.cross(e3, e1), e3], 1)


def build_graph(points: np.ndarray, workers: int = 1) -> CloudGraph:
    """CloudGraph of (n, 3) points (n > K_SEED); one KD-tree query for the whole cloud. Clouds
    of n <= K_POINT points get n - 1 neighbours per point (the encoder pools, any count works)."""
    pts = np.ascontiguousarray(points[:, :3], np.float64)
    if len(pts) <= K_SEED:
        raise InputError(f"the graph method needs more than {K_SEED} points, got {len(pts)}")
    tree = cKDTree(pts, balanced_tree=False, compact_nodes=False)
    _, idx = tree.query(pts, min(K_POINT, len(pts) - 1) + 1, workers=workers)
    nb = np.ascontiguousarray(idx[:, 1:], np.int64)
    mu, cov, h = neighbour_covariances(pts, nb)  # canonical_frames' frames, in numba (tested)
    frames, local = orient_frames(pts, nb, mu, eigh3(cov), h)
    return CloudGraph(pts, tree, nb, frames, h, local)


def unique_edges(g: CloudGraph, k: int = EDGE_K, max_edge: float = MAX_EDGE) -> np.ndarray:
    """(E, 2) int64 unique undirected kNN edges (i < j) no longer than max_edge x min(h_i, h_j)."""
    n = len(g.points)
    k = min(k, g.nb.shape[1])
    i = np.repeat(np.arange(n), k)
    j = g.nb[:, :k].ravel()
    key = np.unique(np.minimum(i, j) * n + np.maximum(i, j))
    a, b = key // n, key % n
    length = np.linalg.norm(g.points[a] - g.points[b], axis=1)
    ok = length <= max_edge * np.minimum(g.h[a], g.h[b])
    return np.stack([a[ok], b[ok]], 1)


def fan_triangles(g: CloudGraph, k: int = EDGE_K, max_gap_deg: float = 135.0) -> np.ndarray:
    """(T, 3) int64 unique triangles (i, j_a, j_{a+1}) of each point's umbrella: its k nearest
    neighbours sorted by angle in its tangent plane, consecutive pairs less than max_gap_deg
    apart (a wider gap is a boundary or a hole, not surface)."""
    n = len(g.points)
    k = min(k, g.nb.shape[1])
    off = g.points[g.nb[:, :k]] - g.points[:, None]
    ang = np.arctan2((off * g.frames[:, None, 1]).sum(-1), (off * g.frames[:, None, 0]).sum(-1))
    order = np.argsort(ang, 1)
    j = np.take_along_axis(g.nb[:, :k], order, 1)
    a = np.take_along_axis(ang, order, 1)
    gap = (np.roll(a, -1, 1) - a) % (2 * np.pi)
    tri = np.stack([np.repeat(np.arange(n), k), j.ravel(), np.roll(j, -1, 1).ravel()], 1)
    tri = np.sort(tri[gap.ravel() < np.radians(max_gap_deg)], 1)
    _, first = np.unique((tri[:, 0] * n + tri[:, 1]) * n + tri[:, 2], return_index=True)
    return tri[np.sort(first)]


def graph_seeds(
    g: CloudGraph, rate: float, oversample: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """About oversample x (floor(rate n) - n) seeds (S, 3) float64 for rate r >= 1, and each
    seed's two anchors (S, 2) int64 (its edge's ends, or its triangle's first two corners):
    the vertices of an L-fold subdivision of the kNN edges (L = max(2, floor(sqrt(r)))), a
    random subset when there are more than needed, else all of them plus area-proportional
    points (systematic sampling over the cumulative area, uniform in each triangle) on the fan
    triangles."""
    n = len(g.points)
    want = int(math.ceil(oversample * max(math.floor(rate * n + 1e-9) - n, 0)))
    if want == 0:
        return np.zeros((0, 3)), np.zeros((0, 2), np.int64)
    e = unique_edges(g)
    L = max(2, int(math.floor(math.sqrt(rate) + 1e-9)))
    t = np.arange(1, L) / L
    p = g.points
    on_edges = (p[e[:, 0], None] * (1 - t)[None, :, None] + p[e[:, 1], None] * t[None, :, None]).reshape(-1, 3)
    anchors = np.repeat(e, L - 1, axis=0)
    if len(on_edges) >= want:
        pick = np.sort(rng.choice(len(on_edges), want, replace=False))
        return on_edges[pick], anchors[pick]
    tri = fan_triangles(g)
    rest = want - len(on_edges)
    if len(tri) == 0:
        return on_edges, anchors
    a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    cum = np.cumsum(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1))
    if cum[-1] <= 0:
        return on_edges, anchors
    k = np.minimum(np.searchsorted(cum, (np.arange(rest) + rng.random()) / rest * cum[-1]), len(tri) - 1)
    r1, r2 = np.sqrt(rng.random(rest)), rng.random(rest)
    inside = (1 - r1)[:, None] * a[k] + (r1 * (1 - r2))[:, None] * b[k] + (r1 * r2)[:, None] * c[k]
    return np.concatenate([on_edges, inside]), np.concatenate([anchors, tri[k, :2]])


@dataclass
class SeedInputs:
    """What the heads read for S seeds."""

    idx: np.ndarray  # (S, K_SEED) int64, the nearest inputs, nearest first
    off: np.ndarray  # (S, K_SEED, 3) float32, their offsets from the seed, seed frame, / s
    nrm: np.ndarray  # (S, K_SEED, 3) float32, their canonical normals in the seed frame
    s: np.ndarray  # (S,) float64, RMS offset (cloud units)
    frame: np.ndarray  # (S, 3, 3) float64, rows e1, e2, e3 of the seed frame


def seed_inputs(g: CloudGraph, seeds: np.ndarray, anchors: np.ndarray | None = None) -> SeedInputs:
    """What the heads read for seeds (S, 3). Neighbours: the K_SEED nearest inputs among the
    seed's two anchors (S, 2) and their graph neighbours (the structure gives them; equal to a
    KD-tree query up to ties on >= 99.7 % of seeds), or a KD-tree query without anchors.
    Seed frame: e3 the mean of the neighbours' canonical normals (each signed like the nearest
    one's), flipped so the neighbours' mean offset has e3 >= 0; e1 the tangent part of the
    offset to the nearest input; e2 = e3 x e1 (`kernels.seed_frames`)."""
    from pipeline.method.objects.kernels import seed_frames, seed_neighbours

    seeds = np.ascontiguousarray(seeds, np.float64)
    if anchors is None:
        _, idx = g.tree.query(seeds, K_SEED)
        idx = np.asarray(idx, np.int64).reshape(len(seeds), K_SEED)
    else:
        idx = seed_neighbours(g.points, g.nb, np.ascontiguousarray(anchors, np.int64), seeds, K_SEED)
    off, nrm, s, frame = seed_frames(g.points, np.ascontiguousarray(g.frames[:, 2]), idx, seeds)
    return SeedInputs(idx, off, nrm, s, frame)


# ------------------------------------------------------------------------------ networks
@dataclass
class ObjectNetSpec:
    point_widths: list[int] = field(default_factory=lambda: [32, 32])  # per-neighbour MLP
    feature: int = 8  # descriptor per input point
    head: list[int] = field(default_factory=lambda: [64, 64])  # f_n / f_d hidden layers

    def to_dict(self) -> dict:
        return asdict(self)


class ObjectNet(nn.Module):
    """Encoder (once per input point) and the two heads (once per seed)."""

    def __init__(self, spec: ObjectNetSpec | None = None):
        super().__init__()
        self.spec = spec or ObjectNetSpec()
        w = self.spec.point_widths
        self.enc_mlp = mlp([4] + w)
        self.enc_out = nn.Linear(2 * w[-1], self.spec.feature)
        width = K_SEED * (6 + self.spec.feature)
        self.f_n = nn.Sequential(mlp([width] + self.spec.head), nn.Linear(self.spec.head[-1], 3))
        self.f_d = nn.Sequential(mlp([width] + self.spec.head), nn.Linear(self.spec.head[-1], 2))

    def encoder(self, point_off: torch.Tensor) -> torch.Tensor:
        """(N, K_POINT, 3) neighbour offsets (own frame / h) -> (N, feature) descriptors."""
        f = self.enc_mlp(torch.cat([point_off, point_off.norm(dim=-1, keepdim=True)], -1))
        return self.enc_out(torch.cat([f.amax(1), f.mean(1)], -1))

    def heads(self, feat: torch.Tensor, off: torch.Tensor, nrm: torch.Tensor):
        """feat (S, K_SEED, F) descriptors of the seed's inputs, off / nrm (S, K_SEED, 3) in the
        seed frame -> n (S, 3) unit (seed frame), d (S,) and err (S,), both in units of s."""
        flat = lambda o, m: torch.cat([o, m, feat], -1).flatten(1)  # noqa: E731
        n = F.normalize(self.f_n(flat(off, nrm)), dim=1)
        w_r = normal_frame(n.detach() if self.training else n)  # W_r: n -> (1, 0, 0)
        out = self.f_d(flat(in_frame(off, w_r), in_frame(nrm, w_r))) * OUTPUT_SCALE
        return n, out[:, 0], out[:, 1]


class GraphProjector:
    """What the graph method reads of a projector: `project_with_directions(g, seeds, anchors,
    frame, timings)` -> projected (S, 3) float64, expected error (S,) float64 (units of the
    nearest input's h) and unit projection directions (S, 3) float64 (0 = none; the plane
    test's agreement gate, upsample.plane_normals); `project` is its first two."""

    method = "graph"

    def project(self, g: CloudGraph, seeds: np.ndarray, anchors=None, frame=None, timings: dict | None = None):
        return self.project_with_directions(g, seeds, anchors, frame, timings)[:2]

    def project_with_directions(self, g, seeds, anchors=None, frame=None, timings=None):
        raise NotImplementedError


class ObjectProjector(GraphProjector):
    """The trained ObjectNet behind the object pipeline's `method="graph"` (CPU torch)."""

    def __init__(self, net: ObjectNet, meta: dict | None = None, threads: int = 1):
        self.net = net.eval()
        self.meta = meta or {}
        # torch threads while projecting (restored after): the layers are ~10k x 84 products,
        # where a second thread gains little and, on a loaded 2-core CPU, cost 5-20x (measured).
        self.threads = threads

    @torch.inference_mode()
    def project_with_directions(
        self, g: CloudGraph, seeds: np.ndarray, anchors=None, frame=None, timings: dict | None = None
    ):
        """Seeds (S, 3) with their anchors (S, 2) (`frame` unused) -> projected points (S, 3)
        float64, the expected error (S,) float64 >= 0, in units of h of the seed's nearest
        input (its local input spacing), and f_n's unit direction (S, 3) (sign free: the seed
        moved by d along it), cloud frame. Descriptors once for the whole cloud (torch), then
        the heads over all seeds at once (numba geometry in kernels, torch layers)."""
        prev = torch.get_num_threads()
        if self.threads and self.threads != prev:
            torch.set_num_threads(self.threads)
        try:
            return self._project(g, seeds, anchors, timings)
        finally:
            if torch.get_num_threads() != prev:
                torch.set_num_threads(prev)

    def _project(self, g: CloudGraph, seeds: np.ndarray, anchors, timings: dict | None):
        import time

        from pipeline.method.objects.kernels import rotate_by_normal

        t0 = time.perf_counter()
        si = seed_inputs(g, seeds, anchors)
        t1 = time.perf_counter()
        feats = self.net.encoder(torch.from_numpy(g.point_off)).numpy()
        t2 = time.perf_counter()
        fi = feats[si.idx]
        x = np.concatenate([si.off, si.nrm, fi], -1).reshape(len(seeds), -1)
        n = self.net.f_n(torch.from_numpy(x)).numpy()
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        ro, rn = rotate_by_normal(si.off, si.nrm, n)
        x = np.concatenate([ro, rn, fi], -1).reshape(len(seeds), -1)
        out = self.net.f_d(torch.from_numpy(x)).numpy() * OUTPUT_SCALE
        d, e = out[:, 0].astype(np.float64) * si.s, out[:, 1].astype(np.float64) * si.s
        move = np.einsum("si,sij->sj", n.astype(np.float64), si.frame)
        projected = seeds + move * d[:, None]
        err = np.abs(e) / g.h[si.idx[:, 0]]
        t3 = time.perf_counter()
        if timings is not None:
            for k, v in (("seed inputs", t1 - t0), ("encode", t2 - t1), ("f_n+f_d", t3 - t2)):
                timings[k] = timings.get(k, 0.0) + v
        return projected, err, move

    def save(self, path: str | Path, meta: dict | None = None) -> None:
        state = {k: v.detach().cpu() for k, v in self.net.state_dict().items()}
        torch.save(
            {"format": FORMAT, "spec": self.net.spec.to_dict(), "net": state, "meta": {**self.meta, **(meta or {})}},
            path,
        )


def load_object_projector(path: str | Path | None = None) -> ObjectProjector:
    """The shipped object model (pipeline/models/sapcu_object.pt) unless `path` names another."""
    path = Path(path) if path else OBJECT_MODEL
    if not path.is_file():
        raise InputError(f"{path}: no model file (train one with `sapcu train --method graph`)")
    net, meta = load_model_file(path, FORMAT, lambda spec: ObjectNet(ObjectNetSpec(**spec)), "object model")
    return ObjectProjector(net, meta)


class OracleGraphProjector(GraphProjector):
    """Exact closest points of an analytic surface (given in the cloud's original frame): tests
    the graph path's geometry without learning. `frame` (UnitCube) maps the cloud frame to it."""

    def __init__(self, surface):
        self.surface = surface

    def project_with_directions(
        self, g: CloudGraph, seeds: np.ndarray, anchors=None, frame=None, timings: dict | None = None
    ):
        """The closest points (S, 3), zero errors (S,) and the unit seed-to-closest-point
        directions (S, 3) (zero for a seed on the surface), as ObjectProjector's."""
        world = frame.from_unit(seeds) if frame is not None else seeds
        cp = self.surface.closest_point(world)
        out = frame.to_unit(cp).astype(np.float64) if frame is not None else np.asarray(cp, np.float64)
        move = out - seeds
        ln = np.linalg.norm(move, axis=1, keepdims=True)
        return out, np.zeros(len(seeds)), np.where(ln > 1e-12, move / np.maximum(ln, 1e-12), 0.0)
