"""Benchmark metrics, ported exactly from the benchmark's reference scorers (docs/benchmarks.md).

Objects (PU-GCN `evaluate.py` convention, `bench/objects/score.py`): CD and HD on SQUARED
nearest-neighbour distances, pred and GT each put in their own unit sphere; P2F = Euclidean
distance of each raw pred point to the mesh (open3d RaycastingScene, float32 queries).

LiDAR (`bench/lidar/metrics.py`, metres, NOT squared): accuracy against the GT mesh,
completeness against the GT points, P/R/F@tau, and the accuracy of the new (non-copied) points.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

SURF_TAUS = (0.05, 0.1, 0.2)  # m: thresholds of the LiDAR P/R/F
NEW_EPS = 1e-6  # m: a pred point this close to a sparse input point is a copy


# ------------------------------------------------------------------------------ shared parts
def nn_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a),) float64: Euclidean distance from each point of a (N,3) to its nearest point of b."""
    return cKDTree(b).query(a, k=1, workers=-1)[0]


class MeshDistance:
    """Unsigned point-to-triangle-mesh distance (open3d RaycastingScene: exact, float32 inside).

    V: (M,3) vertices, T: (K,3) triangle vertex indices. Calling it on (N,3) points returns
    (N,) float64 distances in the units of V.
    """

    def __init__(self, V: np.ndarray, T: np.ndarray):
        import open3d as o3d

        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(V, np.float32)), o3d.core.Tensor(np.ascontiguousarray(T, np.uint32))
        )

    @classmethod
    def from_file(cls, path: str) -> MeshDistance:
        """Mesh file readable by open3d (.off, .ply, .obj)."""
        import open3d as o3d

        mesh = o3d.io.read_triangle_mesh(str(path))
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.triangles))

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        q = self._o3d.core.Tensor(np.ascontiguousarray(pts, np.float32))
        return self.scene.compute_distance(q).numpy().astype(np.float64)


# ------------------------------------------------------------------------------ objects
def unit_sphere(x: np.ndarray) -> np.ndarray:
    """(N,3) points moved to their own centroid and scaled so the furthest is at distance 1."""
    y = x - x.mean(0, keepdims=True)
    return y / np.sqrt((y**2).sum(1)).max()


def object_scores(pred: np.ndarray, gt: np.ndarray, mesh: MeshDistance) -> tuple[dict, np.ndarray]:
    """Raw (unscaled) CD, HD, P2F of one shape; pred (N,3) and gt (M,3) float64 in the mesh frame.

    Returns the scores and the per-point P2F distances (N,) for the pooled split mean.
    """
    p, g = unit_sphere(pred), unit_sphere(gt)
    d_pg, d_gp = nn_dist(p, g) ** 2, nn_dist(g, p) ** 2
    p2f = mesh(pred)
    return {
        "n_pred": int(len(pred)),
        "n_gt": int(len(gt)),
        "CD": float(d_pg.mean() + d_gp.mean()),
        "HD": float(d_pg.max() + d_gp.max()),
        "P2F": float(np.nanmean(p2f)),
        "P2F_std": float(np.nanstd(p2f)),
    }, p2f


def object_split_mean(per_shape: dict[str, dict], p2f_pooled: list[np.ndarray]) -> dict:
    """CD, HD: plain mean over shapes; P2F: mean over all pred points of all shapes pooled."""
    if not per_shape:
        return {}
    cat = np.concatenate(p2f_pooled)
    return {
        "CD": float(np.mean([r["CD"] for r in per_shape.values()])),
        "HD": float(np.mean([r["HD"] for r in per_shape.values()])),
        "P2F": float(np.nanmean(cat)),
        "P2F_std": float(np.nanstd(cat)),
        "n_shapes": len(per_shape),
    }


# ------------------------------------------------------------------------------ LiDAR
def _acc_stats(d: np.ndarray, prefix: str, taus) -> dict:
    if len(d) == 0:  # e.g. no new points: NaN, which propagates into the split means
        out = {f"{prefix}_{s}": float("nan") for s in ("mean", "median", "p95")}
        out.update({f"{prefix}_prec@{t}": float("nan") for t in taus})
        return out
    out = {
        f"{prefix}_mean": float(d.mean()),
        f"{prefix}_median": float(np.median(d)),
        f"{prefix}_p95": float(np.percentile(d, 95)),
    }
    for t in taus:
        out[f"{prefix}_prec@{t}"] = float((d < t).mean())
    return out


def lidar_scores(pred: np.ndarray, gt: np.ndarray, sparse: np.ndarray, mesh: MeshDistance, taus=SURF_TAUS) -> dict:
    """Surface metrics of one upsampled scan, metres. pred (P,3), gt (G,3), sparse (N,3) float64.

    acc: d_acc(p) = min(distance to the GT mesh, NN distance to a GT point);
    comp: NN distance from each GT point to the pred; sf@tau = 2PR/(P+R) with
    P = frac(d_acc < tau), R = frac(comp < tau); new_*: the acc figures over the pred points
    further than NEW_EPS from every sparse input point.
    """
    d_pg = nn_dist(pred, gt)
    d_gp = nn_dist(gt, pred)
    out = {"n_pred": int(len(pred)), "ratio": float(len(pred) / len(sparse)), "cd": float(d_pg.mean() + d_gp.mean())}
    d_acc = np.minimum(mesh(pred), d_pg)
    out.update(_acc_stats(d_acc, "acc", taus))
    out["comp_mean"] = float(d_gp.mean())
    for t in taus:
        p, r = out[f"acc_prec@{t}"], float((d_gp < t).mean())
        out[f"comp_rec@{t}"] = r
        out[f"sf@{t}"] = 0.0 if p + r == 0 else 2 * p * r / (p + r)
    new = nn_dist(pred, sparse) > NEW_EPS
    out["new_n"] = int(new.sum())
    out["new_frac"] = float(new.mean())
    out.update(_acc_stats(d_acc[new], "new_acc", taus))
    return out
