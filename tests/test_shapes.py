"""Procedural shape library, mesh folders and the street scene (pipeline/synthetic/shapes.py)."""

from __future__ import annotations

import logging

import numpy as np
import open3d as o3d
import pytest

from pipeline.errors import InputError
from pipeline.synthetic.shapes import FAMILIES, family_mesh, load_mesh_folder, shape_library, street_scene


def edges_shared_by_two(mesh) -> float:
    """Fraction of undirected edges used by exactly two triangles (1.0 = closed 2-manifold)."""
    t = np.asarray(mesh.triangles)
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), 1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return float((counts == 2).mean())


def signed_volume(mesh) -> float:
    v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


def same_mesh(a, b) -> bool:
    return np.array_equal(np.asarray(a.vertices), np.asarray(b.vertices)) and np.array_equal(
        np.asarray(a.triangles), np.asarray(b.triangles)
    )


def test_library_is_deterministic_per_seed():
    a = shape_library(3, seed=11, resolution=40)
    b = shape_library(3, seed=11, resolution=40)
    assert all(same_mesh(x, y) for x, y in zip(a, b))
    # Shape i depends on (seed, i) only, not on how many are asked for.
    assert same_mesh(shape_library(1, seed=11, resolution=40)[0], a[0])
    c = shape_library(3, seed=12, resolution=40)
    assert not any(same_mesh(x, y) for x, y in zip(a, c))


@pytest.mark.parametrize("name", list(FAMILIES))
def test_every_family_gives_a_closed_normalised_mesh(name):
    for draw in range(3):
        mesh = family_mesh(name, np.random.default_rng([5, draw]), resolution=48)
        v = np.asarray(mesh.vertices)
        assert len(mesh.triangles) > 100
        lo, hi = v.min(0), v.max(0)
        assert np.all(lo >= -0.5 - 1e-9) and np.all(hi <= 0.5 + 1e-9)
        assert (hi - lo).max() == pytest.approx(1.0, abs=1e-9)
        assert np.allclose((lo + hi) / 2, 0.0, atol=1e-9)
        assert edges_shared_by_two(mesh) > 0.999
        assert signed_volume(mesh) > 0  # outward-facing triangles


def test_library_cache_round_trips(tmp_path):
    first = shape_library(2, seed=3, resolution=40, cache_dir=tmp_path)
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1 and "seed3" in files[0].name and "n2" in files[0].name
    again = shape_library(2, seed=3, resolution=40, cache_dir=tmp_path)
    assert all(same_mesh(x, y) for x, y in zip(first, again))


def _write_user_meshes(folder):
    sphere = o3d.geometry.TriangleMesh.create_sphere(2.0, resolution=20).translate([10, 0, 0])
    box = o3d.geometry.TriangleMesh.create_box(3.0, 1.0, 0.5)
    torus = o3d.geometry.TriangleMesh.create_torus(1.0, 0.3)
    cone = o3d.geometry.TriangleMesh.create_cone(0.5, 2.0)
    cone.compute_triangle_normals()  # STL stores face normals
    for name, mesh in [("a.off", sphere), ("b.obj", box), ("c.ply", torus), ("d.stl", cone)]:
        assert o3d.io.write_triangle_mesh(str(folder / name), mesh)


def test_load_mesh_folder_reads_every_format_and_skips_bad_files(tmp_path, caplog):
    _write_user_meshes(tmp_path)
    (tmp_path / "broken.obj").write_text("this is not a mesh\n")
    (tmp_path / "notes.txt").write_text("ignored: not a mesh suffix\n")
    with caplog.at_level(logging.WARNING):
        meshes = load_mesh_folder(tmp_path)
    assert len(meshes) == 4
    for m in meshes:
        v = np.asarray(m.vertices)
        assert (v.max(0) - v.min(0)).max() == pytest.approx(1.0)
        assert np.allclose((v.max(0) + v.min(0)) / 2, 0.0)
    assert "broken.obj" in caplog.text


def test_load_mesh_folder_without_readable_mesh_is_an_input_error(tmp_path):
    (tmp_path / "broken.stl").write_bytes(b"\x00\x01garbage")
    with pytest.raises(InputError, match="broken.stl"):
        load_mesh_folder(tmp_path)
    with pytest.raises(InputError, match="does not exist"):
        load_mesh_folder(tmp_path / "missing")


def _cast(scene, origin, dirs):
    rays = np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], 1).astype(np.float32)
    return scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()


@pytest.mark.slow
def test_street_scene_is_a_metric_street_around_the_sensor():
    mesh = street_scene(4, half_length=25.0)
    assert same_mesh(mesh, street_scene(4, half_length=25.0))
    v = np.asarray(mesh.vertices)
    assert v[:, 0].min() <= -25 and v[:, 0].max() >= 25
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    origin = np.zeros(3)
    # Road 1.73 m below the sensor; nothing above it.
    t = _cast(scene, origin, np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]))
    assert t[0] == pytest.approx(1.73, abs=1e-4) and not np.isfinite(t[1])
    # Level rays sideways hit facades (or what stands before them) on both sides within 20 m.
    xs = np.linspace(-0.3, 0.3, 7)
    left = _cast(scene, origin, np.stack([xs, np.ones_like(xs), np.zeros_like(xs)], 1) / np.hypot(xs, 1)[:, None])
    right = _cast(scene, origin, np.stack([xs, -np.ones_like(xs), np.zeros_like(xs)], 1) / np.hypot(xs, 1)[:, None])
    assert np.isfinite(left).mean() > 0.5 and np.nanmax(np.where(np.isfinite(left), left, np.nan)) < 20
    assert np.isfinite(right).mean() > 0.5
    # The sensor is not inside anything: the mesh is closed shells, so inside would be odd crossings.
    assert (
        scene.count_intersections(o3d.core.Tensor(np.array([[0, 0, 0, 0.3, 0.2, 0.9]], np.float32))).numpy()[0] % 2 == 0
    )
    # Things stand on the ground: points above the road exist beside it (cars, poles, trees).
    above_road = v[(np.abs(v[:, 1]) < 8) & (v[:, 2] > -1.0)]
    assert len(above_road) > 1000
