"""Shared helper of the benchmark tests: a one-shape PU-GAN-like split on disk."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_fake_pugan(root: Path, poisson: bool = False) -> Path:
    """root/pugan with one shape 'ball': a unit sphere mesh (meshes/ball.off), 2048 inputs and
    8192 GT points sampled on it (uniformly, or by Poisson disk); returns root (the --data dir)."""
    import open3d as o3d

    p = Path(root) / "pugan"
    for d in ("meshes", "input_2048", "gt_4x", "gt_16x"):
        (p / d).mkdir(parents=True)
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=30)
    o3d.io.write_triangle_mesh(str(p / "meshes" / "ball.off"), mesh)
    o3d.utility.random.seed(1)
    for d, n in (("input_2048", 2048), ("gt_4x", 8192)):
        pts = mesh.sample_points_poisson_disk(n) if poisson else mesh.sample_points_uniformly(n)
        np.savetxt(p / d / "ball.xyz", np.asarray(pts.points), fmt="%.6f")
    return Path(root)
