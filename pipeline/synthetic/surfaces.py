"""Analytic surfaces with exact closest points: the oracle the geometry is tested against.

Every surface gives `closest_point(q)` for (Q, 3) queries, a fine open3d mesh for sampling, and
`distance(q)`. Used by `OracleProjector` in place of f_n / f_d, and by the synthetic-scan tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class Surface:
    def closest_point(self, q: np.ndarray) -> np.ndarray:  # (Q, 3) -> (Q, 3)
        raise NotImplementedError

    def distance(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, np.float64)
        return np.linalg.norm(q - self.closest_point(q), axis=1)

    def mesh(self):
        raise NotImplementedError

    def sample_poisson(self, n: int, seed: int = 0) -> np.ndarray:
        """Poisson-disk sample (n, 3) float64 of the surface (open3d, then snapped onto it exactly)."""
        import open3d as o3d

        o3d.utility.random.seed(seed)
        pcd = self.mesh().sample_points_poisson_disk(n, init_factor=5)
        return self.closest_point(np.asarray(pcd.points))


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(norm, 1e-300)


@dataclass
class Sphere(Surface):
    radius: float = 1.0
    centre: tuple = (0.0, 0.0, 0.0)

    def closest_point(self, q):
        c = np.asarray(self.centre, np.float64)
        return c + self.radius * _unit(np.asarray(q, np.float64) - c)

    def mesh(self):
        import open3d as o3d

        m = o3d.geometry.TriangleMesh.create_sphere(self.radius, resolution=120)
        return m.translate(self.centre)


@dataclass
class Torus(Surface):
    """Torus around the z axis: ring radius R, tube radius r."""

    R: float = 0.7
    r: float = 0.3

    def closest_point(self, q):
        q = np.asarray(q, np.float64)
        ring_dir = _unit(np.stack([q[:, 0], q[:, 1], np.zeros(len(q))], 1))
        ring = self.R * ring_dir
        return ring + self.r * _unit(q - ring)

    def mesh(self):
        import open3d as o3d

        return o3d.geometry.TriangleMesh.create_torus(self.R, self.r, radial_resolution=160, tubular_resolution=80)


@dataclass
class Box(Surface):
    """Axis-aligned box surface (sharp edges and corners) with half extents `half`."""

    half: tuple = (0.6, 0.4, 0.3)
    centre: tuple = (0.0, 0.0, 0.0)

    def closest_point(self, q):
        h = np.asarray(self.half, np.float64)
        c = np.asarray(self.centre, np.float64)
        p = np.asarray(q, np.float64) - c
        out = np.clip(p, -h, h)
        inside = (np.abs(p) <= h).all(axis=1)
        if inside.any():  # inside: push to the nearest face
            pi = p[inside]
            gap = h - np.abs(pi)
            axis = gap.argmin(axis=1)
            rows = np.arange(len(pi))
            proj = pi.copy()
            proj[rows, axis] = np.sign(pi[rows, axis] + 1e-300) * h[axis]
            out[inside] = proj
        return out + c

    def mesh(self):
        import open3d as o3d

        h = np.asarray(self.half)
        m = o3d.geometry.TriangleMesh.create_box(*(2 * h))
        m.translate(-h + np.asarray(self.centre))
        return m.subdivide_midpoint(3)


@dataclass
class Plane(Surface):
    """Bounded plane patch z = height over [x0, x1] x [y0, y1] (ground of a synthetic scan)."""

    height: float = 0.0
    x: tuple = (-10.0, 10.0)
    y: tuple = (-10.0, 10.0)

    def closest_point(self, q):
        q = np.asarray(q, np.float64)
        return np.stack([np.clip(q[:, 0], *self.x), np.clip(q[:, 1], *self.y), np.full(len(q), self.height)], 1)

    def mesh(self):
        import open3d as o3d

        v = np.array([[self.x[0], self.y[0]], [self.x[1], self.y[0]], [self.x[1], self.y[1]], [self.x[0], self.y[1]]])
        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(np.hstack([v, np.full((4, 1), self.height)])),
            o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]])),
        )
        return m.subdivide_midpoint(4)


@dataclass
class Cylinder(Surface):
    """Vertical cylinder side (a pole or trunk): axis through (cx, cy), z in [z0, z1]."""

    radius: float = 0.3
    cx: float = 0.0
    cy: float = 0.0
    z: tuple = (0.0, 3.0)

    def closest_point(self, q):
        q = np.asarray(q, np.float64)
        d = _unit(np.stack([q[:, 0] - self.cx, q[:, 1] - self.cy, np.zeros(len(q))], 1))
        xy = np.array([self.cx, self.cy, 0.0]) + self.radius * d
        return np.stack([xy[:, 0], xy[:, 1], np.clip(q[:, 2], *self.z)], 1)

    def mesh(self):
        import open3d as o3d

        m = o3d.geometry.TriangleMesh.create_cylinder(self.radius, self.z[1] - self.z[0], resolution=96, split=24)
        m.remove_vertices_by_mask(np.zeros(len(m.vertices), bool))
        return m.translate((self.cx, self.cy, (self.z[0] + self.z[1]) / 2))


@dataclass
class Union(Surface):
    """Several surfaces: the closest point is the nearest member's."""

    parts: tuple = ()

    def closest_point(self, q):
        q = np.asarray(q, np.float64)
        cands = np.stack([p.closest_point(q) for p in self.parts], 0)  # (P, Q, 3); P is tiny
        best = np.linalg.norm(cands - q[None], axis=2).argmin(axis=0)
        return cands[best, np.arange(len(q))]

    def mesh(self):
        import open3d as o3d

        m = o3d.geometry.TriangleMesh()
        for p in self.parts:
            m += p.mesh()
        return m
