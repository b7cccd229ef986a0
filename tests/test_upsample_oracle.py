"""The geometry of the method, proven with an oracle projector (exact closest points of
analytic surfaces) in place of the networks: seeds in the band, outputs on the surface,
exact counts for any rate, uniformity close to Poisson-disk sampling."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.method.common.config import ObjectConfig, UpsampleConfig
from pipeline.method.common.geometry import UnitCube
from pipeline.method.common.neighbours import build_tree
from pipeline.method.common.projector import OracleProjector
from pipeline.method.common.sampling import estimate_area, target_count
from pipeline.method.common.voxel_seeds import approximate_distance, choose_grid, sample_seeds
from pipeline.method.objects.upsample import upsample
from pipeline.synthetic.surfaces import Box, Sphere, Torus

SURFACES = {"sphere": Sphere(), "torus": Torus(), "box": Box()}
PAPER = UpsampleConfig(method="paper")  # these tests prove the paper's method (the reference)


@pytest.fixture(scope="module")
def inputs():
    return {name: s.sample_poisson(2048, seed=1) for name, s in SURFACES.items()}


def nn_cv(points):
    d = cKDTree(points).query(points, 2)[0][:, 1]
    return d.std() / d.mean()


@pytest.mark.parametrize("name", SURFACES)
def test_seeds_lie_in_the_band(inputs, name):
    cfg = PAPER
    frame = UnitCube.fit(inputs[name])
    cloud = frame.to_unit(inputs[name])
    tree = build_tree(cloud)
    voxel, band = choose_grid(estimate_area(cloud), 4 * len(cloud), cfg)
    seeds = sample_seeds(cloud, tree, voxel, band, cfg.tri_neighbours, cfg.jitter, 0)
    assert len(seeds) > 4 * len(cloud)
    approx = approximate_distance(seeds, cloud, tree, cfg.tri_neighbours)
    assert approx.min() >= band[0] - 1e-6 and approx.max() <= band[1] + 1e-6
    # The approximation is close to the true distance: it errs by the sag of the triangles
    # over the curved surface, a fraction of the input spacing.
    exact = SURFACES[name].distance(frame.from_unit(seeds)) / frame.scale
    spacing = np.mean(cKDTree(cloud).query(cloud, 2)[0][:, 1])
    tol = 0.1 * spacing
    inside = (exact > band[0] - tol) & (exact < band[1] + tol)
    if name == "box":
        # Near sharp edges the triangles chamfer the corner: some seeds are nearer or farther
        # than they look. Faces dominate.
        assert inside.mean() > 0.9
    else:
        assert inside.mean() > 0.98
        assert exact.min() > band[0] - 0.25 * spacing and exact.max() < band[1] + 0.25 * spacing
    # Seeds surround the whole surface: every input point has a seed near it.
    gap = cKDTree(seeds).query(cloud)[0]
    assert gap.max() < 2 * band[1] + voxel


@pytest.mark.parametrize("name", SURFACES)
def test_output_on_surface_exact_count_and_uniform(inputs, name, mesh_distance):
    surface = SURFACES[name]
    res = upsample(inputs[name], ObjectConfig(4, PAPER), OracleProjector(surface))
    assert res.points.shape == (8192, 3) and res.points.dtype == np.float32
    # every point on the shape's triangle mesh (an expectation independent of the oracle's
    # closest_point), within the mesh's chord sag (0 on the box's flat faces)
    dist, sag = mesh_distance(surface.mesh(), res.points, rho=np.inf if name == "box" else 0.3)
    assert dist.max() < sag + 1e-5
    reference = surface.sample_poisson(len(res.points), seed=5)
    assert nn_cv(res.points) < 1.5 * nn_cv(reference)
    # Coverage: no part of the surface is left without output nearby.
    assert cKDTree(res.points).query(reference)[0].max() < 4 * np.sqrt(
        surface.mesh().get_surface_area() / len(res.points)
    )


@pytest.mark.parametrize("rate", [1, 1.5, 2, 5.5, 8])
def test_exact_count_for_any_rate(rate, mesh_distance):
    surface = Torus()
    x = surface.sample_poisson(512, seed=2)
    res = upsample(x, ObjectConfig(rate, PAPER), OracleProjector(surface))
    assert len(res.points) == target_count(512, rate) == int(np.floor(rate * 512))
    dist, sag = mesh_distance(surface.mesh(), res.points)  # the torus's mesh, not the oracle's formula
    assert dist.max() < sag + 1e-5


def test_fps_thinning_gives_exact_count_on_surface(mesh_distance):
    surface = Sphere()
    x = surface.sample_poisson(512, seed=3)
    res = upsample(x, ObjectConfig(3.3, PAPER.replace(thinning="fps")), OracleProjector(surface))
    assert len(res.points) == int(np.floor(3.3 * 512))
    dist, sag = mesh_distance(surface.mesh(), res.points)
    assert dist.max() < sag + 1e-5


def test_too_few_seeds_refines_the_grid(mesh_distance):
    """A coarse grid that cannot give N points is refined until it can, never short."""
    surface = Sphere()
    x = surface.sample_poisson(256, seed=4)
    cfg = PAPER.replace(seed_ratio=0, voxel=0.02)  # ~15k seeds for 16384 points
    res = upsample(x, ObjectConfig(64, cfg), OracleProjector(surface))
    assert res.tries > 1 and res.voxel < 0.02
    assert len(res.points) == 64 * 256
    dist, sag = mesh_distance(surface.mesh(), res.points)
    assert dist.max() < sag + 1e-5


def test_deterministic_for_a_seed():
    surface = Box()
    x = surface.sample_poisson(512, seed=6)
    a = upsample(x, ObjectConfig(4, PAPER), OracleProjector(surface)).points
    b = upsample(x, ObjectConfig(4, PAPER), OracleProjector(surface)).points
    np.testing.assert_array_equal(a, b)
