"""Small vectorised geometry kernels shared by the stages."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class UnitCube:
    """The normalisation frame: unit = (p - centre) / scale, so the cloud fits [-0.5, 0.5]^3."""

    centre: np.ndarray
    scale: float

    @staticmethod
    def fit(points: np.ndarray) -> UnitCube:
        lo, hi = points[:, :3].min(0), points[:, :3].max(0)
        return UnitCube(((lo + hi) / 2).astype(np.float64), float(max((hi - lo).max(), 1e-12)))

    def to_unit(self, p: np.ndarray, ref: np.ndarray | None = None) -> np.ndarray:
        """`ref` (unused here) is where p came from: frames made of several patches need it."""
        return ((p[:, :3] - self.centre) / self.scale).astype(np.float32)

    def from_unit(self, p: np.ndarray) -> np.ndarray:
        return p[:, :3].astype(np.float64) * self.scale + self.centre


def point_triangle_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Euclidean distance from points to triangles, elementwise over broadcast shapes (..., 3).

    Exact closest point on a triangle (Ericson, Real-Time Collision Detection 5.1.5), all
    Voronoi regions handled with masks instead of branches. Degenerate (collinear) triangles
    fall back to the nearest of their three edges.
    """
    p, a, b, c = np.broadcast_arrays(p, a, b, c)
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    bp = p - b
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    cp = p - c
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):  # degenerate triangles: masked below
        v = vb / denom
        w = vc / denom
        # Interior projection; edge closest points wherever the projection is outside.
        closest = a + v[..., None] * ab + w[..., None] * ac
    inside = (va >= 0) & (vb >= 0) & (vc >= 0) & (denom > 1e-30)
    edge_best = np.minimum(np.minimum(_segment_dist2(p, a, b), _segment_dist2(p, a, c)), _segment_dist2(p, b, c))
    inside_d2 = _dot(p - closest, p - closest)
    d2_all = np.where(inside, np.minimum(inside_d2, edge_best), edge_best)
    return np.sqrt(np.maximum(d2_all, 0.0))


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", x, y)


def _segment_dist2(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = _dot(p - a, ab) / np.maximum(_dot(ab, ab), 1e-30)
    t = np.clip(t, 0.0, 1.0)
    d = p - (a + t[..., None] * ab)
    return _dot(d, d)


def rotation_to_x(n: np.ndarray) -> np.ndarray:
    """Rotations W_r with W_r @ n = (1, 0, 0) for unit vectors n (S, 3) -> (S, 3, 3).

    Rodrigues' formula for the rotation about n x e_x; n close to -e_x (where that axis
    vanishes) gets the half turn about z.
    """
    import torch

    t = torch.as_tensor(n)
    ex = torch.zeros_like(t)
    ex[:, 0] = 1.0
    v = torch.cross(t, ex, dim=1)  # rotation axis * sin
    cos = t[:, 0]
    zero = torch.zeros_like(cos)
    vx = torch.stack(
        [
            torch.stack([zero, -v[:, 2], v[:, 1]], 1),
            torch.stack([v[:, 2], zero, -v[:, 0]], 1),
            torch.stack([-v[:, 1], v[:, 0], zero], 1),
        ],
        1,
    )
    eye = torch.eye(3, dtype=t.dtype, device=t.device).expand_as(vx)
    factor = (1.0 / (1.0 + cos).clamp_min(1e-8))[:, None, None]
    rot = eye + vx + vx @ vx * factor
    flip = cos < -1.0 + 1e-6
    if flip.any():
        half_turn = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=t.dtype, device=t.device))
        rot[flip] = half_turn
    return rot
