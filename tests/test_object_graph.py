"""The object path's default method, "graph" (issue 9; pipeline/method/objects/net.py): geometry proven
with an oracle projector, exact counts for any rate, the CPU kernels against the torch
networks, bad input, the shipped model against no model, and the paper's method still there."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from pipeline.errors import InputError
from pipeline.method.common.config import ObjectConfig, UpsampleConfig
from pipeline.method.common.geometry import UnitCube
from pipeline.method.common.projector import OracleProjector
from pipeline.method.common.sampling import target_count
from pipeline.method.objects.kernels import seed_neighbours
from pipeline.method.objects.net import (
    K_SEED,
    GraphProjector,
    ObjectNet,
    ObjectProjector,
    OracleGraphProjector,
    build_graph,
    graph_seeds,
    load_object_projector,
    seed_inputs,
)
from pipeline.method.objects.upsample import upsample
from pipeline.synthetic.surfaces import Sphere, Torus


@pytest.fixture(scope="module")
def sphere():
    return Sphere().sample_poisson(2048, seed=1)


@pytest.fixture(scope="module")
def torus():
    return Torus().sample_poisson(2048, seed=2)


def _graph(points):
    return build_graph(UnitCube.fit(points).to_unit(points).astype(np.float64))


def _nn_cv(points):
    d = cKDTree(points).query(points, 2)[0][:, 1]
    return d.std() / d.mean()


class _Flat(GraphProjector):
    """No projection: the seeds as they are (what the networks must beat)."""

    def project_with_directions(self, g, seeds, anchors=None, frame=None, timings=None):
        return seeds.copy(), np.zeros(len(seeds)), np.zeros_like(seeds)


@pytest.mark.parametrize("rate", [1.0, 1.37, 2.2, 4.0, 5.5, 16.0])
def test_exact_count_on_surface_for_any_rate(torus, rate, mesh_distance):
    surface = Torus()
    res = upsample(torus, ObjectConfig(rate=rate), OracleGraphProjector(surface))
    assert res.points.shape == (target_count(len(torus), rate), 3)
    assert res.points.dtype == np.float32
    dist, sag = mesh_distance(surface.mesh(), res.points)  # the torus's mesh, not the oracle's formula
    assert dist.max() < sag + 1e-5
    assert len(np.unique(res.points, axis=0)) == len(res.points)


def test_oracle_output_is_nearly_as_even_as_poisson_disk(sphere):
    out = upsample(sphere, ObjectConfig(rate=4), OracleGraphProjector(Sphere())).points
    poisson = Sphere().sample_poisson(len(out), seed=5)
    assert _nn_cv(out) < 1.3 * _nn_cv(poisson)
    # and far more even than the candidates it was thinned from
    g = _graph(sphere)
    seeds, _ = graph_seeds(g, 4, 1.5, np.random.default_rng(0))
    assert _nn_cv(out) < 0.8 * _nn_cv(np.vstack([g.points, seeds]))


def test_seed_count_follows_the_rate(sphere):
    g = _graph(sphere)
    n = len(sphere)
    for rate in (1.5, 4, 16):
        seeds, anchors = graph_seeds(g, rate, 1.5, np.random.default_rng(0))
        assert len(seeds) == math.ceil(1.5 * (math.floor(rate * n) - n))
        assert anchors.shape == (len(seeds), 2)
        # every seed lies on or between its anchors' neighbourhood, never far from the inputs
        gap = g.tree.query(seeds)[0]
        assert gap.max() < 2.5 * g.h.max()


def test_seed_neighbours_are_the_nearest_inputs(torus):
    g = _graph(torus)
    seeds, anchors = graph_seeds(g, 8, 1.5, np.random.default_rng(0))
    idx = seed_neighbours(g.points, g.nb, anchors, seeds, K_SEED)
    d_kd = g.tree.query(seeds, K_SEED)[0]
    d = np.linalg.norm(g.points[idx] - seeds[:, None], axis=2)
    assert np.all(np.diff(d, axis=1) >= -1e-12)  # nearest first
    assert np.isclose(d, d_kd, rtol=0, atol=1e-12).all(1).mean() > 0.99
    assert (np.sort(idx, 1)[:, 1:] != np.sort(idx, 1)[:, :-1]).all()  # distinct


def test_seed_frames_are_rotations_that_reproduce_the_offsets(torus):
    g = _graph(torus)
    seeds, anchors = graph_seeds(g, 4, 1.5, np.random.default_rng(1))
    si = seed_inputs(g, seeds, anchors)
    f = si.frame
    assert np.allclose(np.einsum("sij,skj->sik", f, f), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(f), 1.0, atol=1e-9)
    back = np.einsum("ski,sij->skj", si.off.astype(np.float64), f) * si.s[:, None, None]
    assert np.allclose(back, g.points[si.idx] - seeds[:, None], atol=1e-5)
    # e3 points to the side the neighbours lie on
    assert (si.off[:, :, 2].mean(1) >= -1e-6).all()
    # the frame is seed_inputs' documented one, rebuilt here in numpy: e3 the mean of the
    # neighbours' normals signed like the nearest one's, flipped towards the mean offset; e1 the
    # tangent part of the offset to the nearest input; e2 = e3 x e1; s the RMS offset
    offs = g.points[si.idx] - seeds[:, None]
    nrm = g.frames[:, 2][si.idx]
    e3 = (nrm * np.sign(np.einsum("skc,sc->sk", nrm, nrm[:, 0]))[..., None]).sum(1)
    e3 /= np.linalg.norm(e3, axis=1, keepdims=True)
    e3 *= np.where(np.einsum("sc,sc->s", offs.mean(1), e3) < 0, -1.0, 1.0)[:, None]
    e1 = offs[:, 0] - np.einsum("sc,sc->s", offs[:, 0], e3)[:, None] * e3
    ok = np.linalg.norm(e1, axis=1) > 1e-6  # the nearest input not right above the seed
    assert ok.mean() > 0.99
    e1 = e1[ok] / np.linalg.norm(e1[ok], axis=1, keepdims=True)
    np.testing.assert_allclose(f[ok, 2], e3[ok], atol=1e-9)
    np.testing.assert_allclose(f[ok, 0], e1, atol=1e-6)
    np.testing.assert_allclose(f[ok, 1], np.cross(e3[ok], e1), atol=1e-6)
    np.testing.assert_allclose(si.s, np.sqrt((offs**2).sum(2).mean(1)), rtol=1e-9)


def test_cpu_kernels_equal_the_torch_heads(torus):
    torch.manual_seed(0)
    proj = ObjectProjector(ObjectNet())
    g = _graph(torus)
    seeds, anchors = graph_seeds(g, 4, 1.5, np.random.default_rng(0))
    out, err = proj.project(g, seeds, anchors)
    si = seed_inputs(g, seeds, anchors)
    with torch.no_grad():
        feats = proj.net.encoder(torch.from_numpy(g.point_off))
        n, d, e = proj.net.heads(feats[torch.from_numpy(si.idx)], torch.from_numpy(si.off), torch.from_numpy(si.nrm))
    move = np.einsum("si,sij->sj", n.numpy().astype(np.float64), si.frame) * (d.numpy() * si.s)[:, None]
    assert np.abs(move).max() > 0  # a random net moves the seeds
    assert np.allclose(out, seeds + move, atol=1e-6)
    assert np.allclose(err, np.abs(e.numpy()) * si.s / g.h[si.idx[:, 0]], atol=1e-6)


def test_shipped_model_moves_seeds_onto_the_surface(torus):
    """The learned projection against the same seeds left where they are (P2F of new points)."""
    proj = load_object_projector()
    g = _graph(torus)
    seeds, anchors = graph_seeds(g, 4, 1.5, np.random.default_rng(0))
    frame = UnitCube.fit(torus)
    out, err = proj.project(g, seeds, anchors)
    before = np.abs(Torus().distance(frame.from_unit(seeds))).mean()
    after = np.abs(Torus().distance(frame.from_unit(out))).mean()
    assert after < 0.5 * before
    # The expected error ranks the seeds: the quarter it trusts least is off the torus by more,
    # on average, than the quarter it trusts most (measured: 2.5x).
    actual = np.abs(Torus().distance(frame.from_unit(out)))
    lo, hi = np.quantile(err, [0.25, 0.75])
    assert np.isfinite(err).all() and actual[err >= hi].mean() > 1.5 * actual[err <= lo].mean()


def test_shipped_model_beats_no_projection_end_to_end(torus):
    net = upsample(torus, ObjectConfig(rate=4), load_object_projector()).points
    flat = upsample(torus, ObjectConfig(rate=4), _Flat()).points
    assert len(net) == len(flat) == 4 * len(torus)
    p2f_net = np.abs(Torus().distance(net.astype(np.float64))).mean()
    p2f_flat = np.abs(Torus().distance(flat.astype(np.float64))).mean()
    assert p2f_net < 0.6 * p2f_flat


def test_same_seed_same_output(sphere):
    proj = load_object_projector()
    a = upsample(sphere, ObjectConfig(3.5, UpsampleConfig(seed=3)), proj).points
    b = upsample(sphere, ObjectConfig(3.5, UpsampleConfig(seed=3)), proj).points
    assert np.array_equal(a, b)


def test_fps_thinning_also_exact(sphere):
    res = upsample(sphere, ObjectConfig(2.7, UpsampleConfig(thinning="fps")), OracleGraphProjector(Sphere()))
    assert len(res.points) == target_count(len(sphere), 2.7)


@pytest.mark.parametrize(
    "points, rate, needle",
    [
        (np.full((100, 3), np.nan), 4, "nan"),
        (np.zeros((0, 3)), 4, "empty"),
        (np.random.default_rng(0).normal(size=(5, 3)), 4, "at least"),
        (np.zeros((50, 3)), 4, "distinct"),
        (np.random.default_rng(0).normal(size=(100, 3)), 0.5, "rate"),
        (np.random.default_rng(0).normal(size=(100, 3)), float("nan"), "rate"),
    ],
)
def test_bad_input_is_a_clear_input_error(points, rate, needle):
    with pytest.raises(InputError, match=f"(?i){needle}"):
        upsample(points, ObjectConfig(rate=rate), OracleGraphProjector(Sphere()))


def test_nan_row_among_good_ones_is_rejected(sphere):
    bad = sphere.copy()
    bad[17, 1] = np.inf
    with pytest.raises(InputError, match="(?i)nan|inf"):
        upsample(bad, ObjectConfig(rate=4), OracleGraphProjector(Sphere()))


def test_method_and_projector_must_match(sphere):
    with pytest.raises(InputError, match="projector"):
        upsample(sphere, ObjectConfig(rate=4), OracleProjector(Sphere()))  # a paper projector, default method graph
    with pytest.raises(InputError, match="method"):
        upsample(sphere, ObjectConfig(4, UpsampleConfig(method="voxels")), OracleGraphProjector(Sphere()))


def test_paper_method_still_runs_as_the_reference(sphere, mesh_distance):
    res = upsample(sphere, ObjectConfig(2.5, UpsampleConfig(method="paper")), OracleProjector(Sphere()))
    assert len(res.points) == target_count(len(sphere), 2.5)
    assert res.voxel > 0  # the paper's voxel grid was used
    dist, sag = mesh_distance(Sphere().mesh(), res.points)
    assert dist.max() < sag + 1e-4


def test_graph_frames_equal_the_numpy_definition(torus):
    """build_graph's numba frames (Jacobi eigenvectors) are canonical_frames' (LAPACK)."""
    from pipeline.method.objects.net import canonical_frames

    g = _graph(torus)
    off = g.points[g.nb] - g.points[:, None]
    assert np.allclose(g.frames, canonical_frames(off), atol=1e-9)
    h = np.sqrt((off**2).sum(-1).mean(1))
    assert np.allclose(g.h, h)
    local = np.einsum("nkj,nij->nki", off, g.frames) / h[:, None, None]
    assert np.allclose(g.point_off, local, atol=1e-5)


@pytest.mark.slow
def test_bench_objects_runs_both_methods_and_the_default_beats_midpoint(tmp_path):
    """`sapcu bench objects` on a one-shape split (a sphere mesh, uniform samples): the default
    method and --method paper both give exact counts; the default has a lower CD and P2F than
    the midpoint baseline."""
    import json

    from data_helpers import write_fake_pugan

    from pipeline.app import cli

    write_fake_pugan(tmp_path, poisson=True)
    out = tmp_path / "res.json"
    args = ["bench", "objects", "--data", str(tmp_path), "--rates", "4", "--json", str(out)]
    assert cli.main(args + ["--methods", "sapcu", "sapcu_paper", "midpoint"]) == 0
    runs = json.loads(out.read_text())["runs"]
    assert all(runs[k]["mean"]["all_counts_ok"] for k in ("sapcu_4x", "sapcu_paper_4x", "midpoint_4x"))
    ours, mid = runs["sapcu_4x"]["mean"], runs["midpoint_4x"]["mean"]
    assert ours["CD"] < mid["CD"] and ours["P2F"] < mid["P2F"]
    assert "f_n+f_d" in runs["sapcu_4x"]["stage_seconds_per_shape"]


@pytest.mark.parametrize("method", ["graph", "paper"])
def test_cli_upsample_either_method_exact_count(tmp_path, sphere, method, capsys):
    from pipeline.app import cli

    src, dst = tmp_path / "in.xyz", tmp_path / "out.xyz"
    np.savetxt(src, sphere)
    args = ["upsample", str(src), "-r", "2.5", "-o", str(dst), "--oracle", "sphere", "--method", method]
    assert cli.main(args) == 0
    assert len(np.loadtxt(dst)) == 5120
    assert f"({method}:" in capsys.readouterr().out


def _plate_and_fin(rng, gap):
    """Candidates (3m, 3) on a 1 x 1 plate at z = 0 (x in [0, 1]) and a thin fin beside it: two
    1 x 1 sheets gap apart (x in [1, 2], z = 0 and z = gap), m uniform points per unit square,
    all with the normal +z. The fin has two sides, so per unit area it should get the plate's share."""
    m = 4000
    sheets = [(0.0, 0.0), (1.0, 0.0), (1.0, gap)]
    pts = np.vstack([np.c_[rng.uniform(x0, x0 + 1, m), rng.uniform(0, 1, m), np.full(m, z)] for x0, z in sheets])
    return pts, np.tile([0.0, 0.0, 1.0], (len(pts), 1))


def test_plane_test_keeps_a_thin_parts_two_sides_as_dense_as_one_sheet():
    from pipeline.method.objects.upsample import eliminate

    rng = np.random.default_rng(0)
    target, area = 3000, 3.0
    r = math.sqrt(0.8 * area / (2 * math.sqrt(3) * target))  # eliminate's radius
    pts, nrm = _plate_and_fin(rng, gap=r)

    def fin_share(tau):
        out = eliminate(pts, target, 0.8 * area, nrm, tau)
        assert len(out) == target
        return (out[:, 0] >= 1).sum() / 2 / (out[:, 0] < 1).sum()  # per fin side / plate

    assert fin_share(0.0) < 0.85  # the two sides thin each other: the fin comes out sparse
    assert 0.9 < fin_share(0.5) < 1.1
    # on one flat sheet every offset lies in the plane: the test drops nothing
    flat = pts[:4000]
    assert np.array_equal(eliminate(flat, 1000, 0.8, nrm[:4000], 0.5), eliminate(flat, 1000, 0.8))


def test_plane_agree_trusts_a_pca_normal_its_own_projection_confirms():
    """plane_normals: a projection's PCA normal counts where the inputs are flat, or (with
    plane_agree) where its f_n direction lies along it; a direction across it, or none, adds
    nothing. On a box, whose edges and corners the flatness gate leaves out."""
    from pipeline.method.objects.upsample import PLANAR, plane_normals
    from pipeline.synthetic.surfaces import Box

    x = Box(half=(0.3, 0.3, 0.3)).sample_poisson(2048, seed=1)
    g = build_graph(UnitCube.fit(x).to_unit(x).astype(np.float64))
    var = (g.point_off**2).mean(1)
    flat = var[:, 2] / var.sum(1) < PLANAR
    kept = g.points[~flat][:200] + 1e-4  # near inputs the gate does not trust
    assert len(kept) == 200
    near = g.tree.query(kept, 1)[1]
    assert not flat[near].any()
    pca = g.frames[near, 2]
    across = np.cross(pca, g.frames[near, 0])  # unit, perpendicular to the normal
    cfg = UpsampleConfig(with_input=False)
    assert not plane_normals(g, kept, pca, cfg).any()  # plane_agree 0: the gate alone
    on = plane_normals(g, kept, -pca, cfg.replace(plane_agree=0.95))  # sign free
    assert np.allclose(on, pca)
    assert not plane_normals(g, kept, across, cfg.replace(plane_agree=0.95)).any()
    assert not plane_normals(g, kept, np.zeros_like(pca), cfg.replace(plane_agree=0.95)).any()
    both = plane_normals(g, kept, pca, cfg.replace(with_input=True, plane_agree=0.95))
    assert both.shape == (len(g.points) + len(kept), 3)
    assert np.array_equal(np.abs(both[: len(g.points)]).sum(1) > 0, flat)  # inputs: the gate alone


def test_plane_agree_reaches_the_graph_methods_elimination(sphere):
    """The projector's directions reach the thinning: on a box (edges the flatness gate leaves
    out; the oracle's direction is the face normal) a loose agreement changes the output, a
    strict one does not (45 degrees off at an edge); on a sphere every input is flat: no change."""
    from pipeline.synthetic.surfaces import Box

    x = Box(half=(0.3, 0.3, 0.3)).sample_poisson(2048, seed=1)
    proj = OracleGraphProjector(Box(half=(0.3, 0.3, 0.3)))
    out = {a: upsample(x, ObjectConfig(4, UpsampleConfig(plane_agree=a)), proj).points for a in (0.0, 0.5, 0.98)}
    assert all(len(o) == 4 * len(x) for o in out.values())
    assert not np.array_equal(out[0.5], out[0.0])
    assert np.array_equal(out[0.98], out[0.0])
    proj = OracleGraphProjector(Sphere())
    a, b = (upsample(sphere, ObjectConfig(4, UpsampleConfig(plane_agree=t)), proj).points for t in (0.9, 0.0))
    assert np.array_equal(a, b)


def test_relax_closes_gaps_on_the_surface_and_keeps_the_inputs(sphere):
    """relax (issue 27, the default relax_steps / RELAX_RADIUS): with the exact projector the
    relaxed output is still on the sphere, every input point in it stays bit for bit, the other
    points moved, and it covers the sphere better: against a denser Poisson sample of it the
    Chamfer distance falls by more than 2 % and the worst gap by more than 10 % (radius 1, 5
    steps, the first default: 1.4 % and 5 %). Its nearest-neighbour spread is not the
    criterion: the wider radius packs some pairs closer while it fills the holes
    (docs/object_experiments.md)."""
    proj = OracleGraphProjector(Sphere())
    a = upsample(sphere, ObjectConfig(4, UpsampleConfig(relax_steps=0)), proj).points
    b = upsample(sphere, ObjectConfig(4), proj).points
    assert UpsampleConfig().relax_steps > 0
    assert a.shape == b.shape == (4 * len(sphere), 3) and b.dtype == np.float32
    assert np.abs(np.linalg.norm(b, axis=1) - 1).max() < 1e-5
    inputs = {tuple(p) for p in sphere.astype(np.float32)}
    is_input = np.array([tuple(p) in inputs for p in a])
    assert is_input.sum() > len(sphere) // 2
    assert np.array_equal(a[is_input], b[is_input])
    spacing = np.median(cKDTree(a).query(a, 2)[0][:, 1])
    assert np.median(np.linalg.norm(a - b, axis=1)[~is_input]) > 0.02 * spacing
    ref = Sphere().sample_poisson(8192, seed=7)

    def chamfer_and_gap(p):
        to_ref, to_out = cKDTree(ref).query(p)[0], cKDTree(p).query(ref)[0]
        return (to_ref**2).mean() + (to_out**2).mean(), to_out.max()

    (cd_a, gap_a), (cd_b, gap_b) = chamfer_and_gap(a), chamfer_and_gap(b)
    assert cd_b < 0.98 * cd_a  # 3.4 % (the first default: 1.4 %)
    assert gap_b < 0.9 * gap_a


def test_radius_neighbours_are_the_k_nearest_within_the_radius():
    """kernels.radius_neighbours against a KD-tree: per point the same set of the k nearest
    others closer than the radius (fewer where fewer are), the same distances, M = none; on a
    clustered cloud (many points per cell, some cells empty) and with k both binding and not."""
    from pipeline.method.objects.kernels import radius_neighbours

    rng = np.random.default_rng(5)
    x = np.vstack([rng.normal(c, 0.05, (300, 3)) for c in rng.uniform(-1, 1, (5, 3))])
    tree = cKDTree(x)
    for radius, k in ((0.02, 4), (0.05, 8), (0.2, 12)):
        nb, dist = radius_neighbours(x, radius, k)
        d, j = tree.query(x, k + 1, distance_upper_bound=radius)
        d, j = d[:, 1:], np.where(np.isinf(d[:, 1:]), len(x), j[:, 1:])
        assert np.array_equal(np.sort(nb, 1), np.sort(j, 1))
        assert np.allclose(np.sort(dist, 1), d)
        assert 0 < (nb < len(x)).sum(1).mean() < k or radius == 0.2


def test_quadric_patches_fit_a_quadric_surface_exactly():
    """kernels.quadric_patches on samples of z = 0.3 x^2 - 0.2 x y + 0.5 y^2: the fitted height
    field, evaluated at a query point's place in its frame, lands on the surface, far closer
    than its own linear part (a plane) does."""
    from pipeline.method.objects.kernels import quadric_patches

    rng = np.random.default_rng(3)
    xy = rng.uniform(-1, 1, (400, 2))  # spacing ~0.1
    surf = lambda u, v: 0.3 * u * u - 0.2 * u * v + 0.5 * v * v  # noqa: E731
    pts = np.c_[xy, surf(xy[:, 0], xy[:, 1])]
    q = np.c_[rng.uniform(-0.5, 0.5, (50, 2)), np.zeros(50)]
    q[:, 2] = surf(q[:, 0], q[:, 1])
    _, nbk = cKDTree(pts).query(q, 12)
    h = np.full(len(q), 0.05)
    mu, rows, c = quadric_patches(pts, np.ascontiguousarray(nbk, np.int64), h, q)
    u, v, z = np.einsum("mrc,mc->rm", rows, q - mu) / h
    fit = c[:, 0] * u * u + c[:, 1] * u * v + c[:, 2] * v * v + c[:, 3] * u + c[:, 4] * v + c[:, 5]
    plane = np.abs(z - c[:, 3] * u - c[:, 4] * v - c[:, 5]).max()  # its linear part misses by this...
    assert plane > 0.02
    assert np.abs(fit - z).max() < 0.15 * plane  # ... the fit by far less (a tilted quadric is one to 2nd order)
    assert np.allclose(np.abs(rows[:, 2, 2]), 1, atol=0.2)  # e3 about the surface's normal


def test_plane_tau_reaches_the_graph_methods_elimination(sphere):
    """A cube with a thin plate below it (0.008 thick): with the plane test the plate keeps more
    of the output; on a smooth shape thicker than the radius (a sphere) it changes nothing."""
    from pipeline.synthetic.surfaces import Box, Union

    shape = Union((Box(half=(0.3, 0.3, 0.3)), Box(half=(0.3, 0.3, 0.004), centre=(0.0, 0.0, -0.6))))
    x = shape.sample_poisson(2048, seed=1)
    proj = OracleGraphProjector(shape)

    def plate_share(tau):
        out = upsample(x, ObjectConfig(4, UpsampleConfig(plane_tau=tau)), proj).points
        assert len(out) == 4 * len(x)
        return (out[:, 2] < -0.45).mean()

    assert plate_share(0.5) > plate_share(0.0) + 0.01
    proj = OracleGraphProjector(Sphere())
    for with_input in (True, False):
        a, b = (
            upsample(sphere, ObjectConfig(4, UpsampleConfig(plane_tau=t, with_input=with_input)), proj).points
            for t in (0.5, 0.0)
        )
        assert np.array_equal(a, b)


def test_input_bias_orders_the_elimination_not_its_count():
    """kernels.eliminate_graph's bias: all ones is Yuksel's order bit for bit; 1.5 on a quarter
    of the candidates (the inputs' place in `thin`) keeps about half as many of them (measured
    259 of 1000 against 515), the count exact and the output still spread (nearest-neighbour
    minimum within 10 % of the plain order's)."""
    from pipeline.method.objects.upsample import eliminate

    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(0, 1, 4000), rng.uniform(0, 1, 4000), np.zeros(4000)]
    plain = eliminate(pts, 2000, 0.8)
    assert np.array_equal(plain, eliminate(pts, 2000, 0.8, bias=np.ones(4000)))
    bias = np.ones(4000)
    bias[:1000] = 1.5
    biased = eliminate(pts, 2000, 0.8, bias=bias)
    assert len(biased) == 2000
    first = cKDTree(pts[:1000])

    def kept_first(out):
        return int((first.query(out)[0] == 0).sum())

    assert kept_first(biased) < 0.6 * kept_first(plain)
    gap = [cKDTree(o).query(o, 2)[0][:, 1].min() for o in (plain, biased)]
    assert gap[1] > 0.9 * gap[0]
    with pytest.raises(ValueError, match="bias"):
        eliminate(pts, 2000, 0.8, bias=np.ones(10))


def test_input_bias_keeps_fewer_inputs_and_a_thin_plate_denser():
    """UpsampleConfig.input_bias reaches the graph method's thinning (issue 27, off by default):
    with the shipped model on a cube beside a plate 0.02 thick (thinner than the input spacing:
    the 2048 inputs give it 0.211 of the points for 0.262 of the area), 1.5 keeps fewer of the
    inputs and gives the plate more of the output than 1 (measured 0.214 against 0.207); a
    non-positive value is an InputError."""
    from pipeline.synthetic.surfaces import Box, Union

    shape = Union((Box(half=(0.3, 0.3, 0.3)), Box(half=(0.3, 0.3, 0.01), centre=(0.0, 0.0, -0.6))))
    x = shape.sample_poisson(2048, seed=1)
    proj = load_object_projector()
    assert UpsampleConfig().input_bias == 1.0
    out = {b: upsample(x, ObjectConfig(4, UpsampleConfig(input_bias=b)), proj).points for b in (1.0, 1.5)}
    assert all(len(o) == 4 * len(x) for o in out.values())
    inputs = cKDTree(x.astype(np.float32))
    kept = {b: int((inputs.query(o)[0] < 1e-7).sum()) for b, o in out.items()}
    assert kept[1.5] < 0.9 * kept[1.0]
    share = {b: (o[:, 2] < -0.45).mean() for b, o in out.items()}
    assert share[1.5] > share[1.0] + 0.004
    with pytest.raises(InputError, match="input_bias"):
        upsample(x, ObjectConfig(4, UpsampleConfig(input_bias=0.0)), proj)
