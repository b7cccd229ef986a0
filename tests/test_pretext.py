"""Pretext sampler (pipeline/training/pretext.py): clouds, seeds in the band and exact labels."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from pipeline.synthetic.shapes import family_mesh
from pipeline.training.pretext import (
    MODES,
    MeshScene,
    PretextSampler,
    ring_scan,
    sample_cloud,
    sample_seeds,
    seed_labels,
)

BAND, EPS = (0.011, 0.015), 0.005
HALF = np.array([0.3, 0.2, 0.25])  # test box half extents, centred at the origin


@pytest.fixture(scope="module")
def box_scene():
    mesh = o3d.geometry.TriangleMesh.create_box(*(2 * HALF)).translate(-HALF)
    return MeshScene.from_mesh(mesh)


@pytest.fixture(scope="module")
def sphere_scene():
    # Chord sagitta l^2 / (8 R) ~ 7e-6 at this tessellation: far below the 1e-4 bar.
    return MeshScene.from_mesh(o3d.geometry.TriangleMesh.create_sphere(0.5, resolution=300))


def box_closest(p):
    """Analytic closest point on the surface of the box |x| <= HALF, inside or out."""
    out = np.clip(p, -HALF, HALF)
    inside = np.all(np.abs(p) < HALF, 1)
    q = p[inside].copy()
    axis = (HALF - np.abs(q)).argmin(1)
    rows = np.arange(len(q))
    q[rows, axis] = np.sign(q[rows, axis]) * HALF[axis]
    out[inside] = q
    return out


def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)))


def test_box_labels_match_the_analytic_closest_point(box_scene):
    rng = np.random.default_rng(0)
    seeds = sample_seeds(box_scene, 3000, BAND, EPS, rng)
    q = box_closest(seeds)
    dist = np.linalg.norm(q - seeds, axis=1)
    truth = (q - seeds) / dist[:, None]
    # Pure closest point: exact everywhere, edges and corners included.
    d0, l0 = seed_labels(box_scene, seeds, radius=0.0)
    assert np.abs(l0 - dist).max() < 1e-4
    assert angle_deg(d0, truth).max() < 1.0
    # The paper's 5-point mean: exact wherever the 5 points stay on one face (q farther than
    # 2 radius from any edge); within that strip it leans towards the neighbour face, a little.
    radius = 0.002
    d5, l5 = seed_labels(box_scene, seeds, radius)
    assert np.abs(l5 - dist).max() < 1e-4
    err = angle_deg(d5, truth)
    from_edge = np.sort(HALF - np.abs(q), 1)[:, 1]
    away = from_edge > 2 * radius
    assert away.mean() > 0.9
    assert err[away].max() < 1.0
    assert err.max() < 10.0 and (err < 1.0).mean() > 0.97


def test_sphere_labels_match_the_analytic_answer(sphere_scene):
    rng = np.random.default_rng(1)
    seeds = sample_seeds(sphere_scene, 3000, BAND, EPS, rng)
    directions, distances = seed_labels(sphere_scene, seeds, radius=0.002)
    r = np.linalg.norm(seeds, axis=1)
    truth = -seeds / r[:, None] * np.sign(r - 0.5)[:, None]  # towards the sphere
    assert np.abs(distances - np.abs(r - 0.5)).max() < 1e-4
    assert angle_deg(directions, truth).max() < 1.0
    assert np.allclose(np.linalg.norm(directions, axis=1), 1.0, atol=1e-6)


def test_seeds_lie_in_the_band_on_both_sides(box_scene):
    seeds = sample_seeds(box_scene, 4000, BAND, EPS, np.random.default_rng(2))
    assert seeds.shape == (4000, 3)
    d = np.linalg.norm(box_closest(seeds) - seeds, axis=1)
    assert d.min() >= BAND[0] - EPS - 1e-6 and d.max() <= BAND[1] + EPS + 1e-6
    # Both the lower and upper parts of the band are used, and both sides of the surface.
    assert d.min() < BAND[0] - EPS + 1e-3 and d.max() > BAND[1] + EPS - 1e-3
    inside = np.all(np.abs(seeds) < HALF, 1).mean()
    assert 0.3 < inside < 0.7


@pytest.mark.parametrize("mode", MODES + ("mix",))
@pytest.mark.parametrize("n", [1024, 2048, 4096])
def test_cloud_counts_are_exact(sphere_scene, mode, n):
    cloud = sample_cloud(sphere_scene, n, np.random.default_rng(n), mode)
    assert cloud.shape == (n, 3) and cloud.dtype == np.float32 and np.isfinite(cloud).all()
    r = np.linalg.norm(cloud, axis=1)
    tol = 0.02 if mode in ("noise", "mix") else 1e-3  # noise sigma <= 0.5 % of the extent
    assert np.abs(r - 0.5).max() < tol


def _nn_direction_anisotropy(cloud):
    """Smallest eigenvalue of the mean outer product of unit nearest-neighbour vectors.
    About 1/3 for an isotropic cloud; near 0 when neighbours line up along rings."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(cloud).query(cloud, k=2)
    v = cloud[idx[:, 1]] - cloud
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return np.linalg.eigvalsh(v.T @ v / len(v))[0]


def test_ring_mode_is_anisotropic_with_ring_structure(sphere_scene):
    rng = np.random.default_rng(3)
    scan = ring_scan(sphere_scene, 2048, rng)
    assert scan.points.shape == (2048, 3)
    ray = scan.points - scan.origin
    elev = np.arcsin(ray @ scan.up / np.linalg.norm(ray, axis=1))
    # Every point lies on one of the few fixed elevation rings.
    assert np.abs(elev - scan.elevations[scan.ring]).max() < 1e-4
    assert len(np.unique(scan.ring)) <= len(scan.elevations) <= 40
    # Nearest neighbours run along the rings, not across: strongly anisotropic spacing.
    ring_cloud = sample_cloud(sphere_scene, 2048, np.random.default_rng(4), "ring").astype(np.float64)
    uniform = sample_cloud(sphere_scene, 2048, np.random.default_rng(4), "uniform").astype(np.float64)
    assert _nn_direction_anisotropy(ring_cloud) < 0.1 < 0.25 < _nn_direction_anisotropy(uniform)


@pytest.fixture(scope="module")
def sampler():
    meshes = [
        family_mesh(name, np.random.default_rng([9, i]), resolution=48)
        for i, name in enumerate(["blob", "cad", "lidar"])
    ]
    return PretextSampler(meshes), meshes


def test_batch_shapes_frames_and_labels_agree_with_the_mesh(sampler):
    smp, meshes = sampler
    b = smp.batch(np.random.default_rng(5), 6, seeds_per_cloud=16, n_points=(1024, 4096), mode="mix")
    n = b.clouds.shape[1]
    assert 1024 <= n <= 4096
    assert b.clouds.shape == (6, n, 3) and b.seeds.shape == (6, 16, 3)
    assert b.directions.shape == (6, 16, 3) and b.distances.shape == (6, 16)
    assert np.allclose(np.linalg.norm(b.directions, axis=2), 1.0, atol=1e-5)
    for i in range(6):
        cloud = b.clouds[i].astype(np.float64)
        lo, hi = cloud.min(0), cloud.max(0)
        assert (hi - lo).max() == pytest.approx(1.0, abs=1e-5)  # the inference's unit cube
        # Put the mesh into the batch's frame and check the labels there from scratch.
        v = np.asarray(meshes[b.mesh_index[i]].vertices)
        v = (v @ b.rotations[i].T - b.centres[i]) / b.scales[i]
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(v.astype(np.float32)),
            o3d.core.Tensor(np.asarray(meshes[b.mesh_index[i]].triangles).astype(np.uint32)),
        )
        seeds = o3d.core.Tensor(b.seeds[i])
        d = scene.compute_distance(seeds).numpy()
        assert np.abs(d - b.distances[i]).max() < 1e-4
        assert d.min() >= BAND[0] - EPS - 1e-4 and d.max() <= BAND[1] + EPS + 1e-4
        # Moving each seed by its label lands on the surface (up to the 5-point averaging).
        landed = o3d.core.Tensor((b.seeds[i] + b.directions[i] * b.distances[i][:, None]).astype(np.float32))
        assert np.median(scene.compute_distance(landed).numpy()) < 1e-3
        if b.modes[i] != "noise":
            assert scene.compute_distance(o3d.core.Tensor(b.clouds[i])).numpy().max() < 1e-4


def test_batches_are_reproducible_and_seeds_sit_near_the_cloud(sampler):
    smp, _ = sampler
    a = smp.batch(np.random.default_rng(7), 3, mode="ring")
    b = smp.batch(np.random.default_rng(7), 3, mode="ring")
    assert np.array_equal(a.clouds, b.clouds) and np.array_equal(a.directions, b.directions)
    from scipy.spatial import cKDTree

    for cloud, seeds in zip(a.clouds, a.seeds):
        gap = cKDTree(cloud).query(seeds)[0]
        # A ring scan sees one side: seeds must come from the seen part, near the points.
        assert gap.max() < 0.2
