"""Where an object upsampler's output misses the surface (issue 27): per-shape gaps, by geometry.

Reads the outputs `sapcu bench objects --out OUT` wrote (OUT/<method>_<rate>x/NAME.xyz) and
the PU-GAN dev data, and for each shape:

* the gaps as the benchmark scores them: each GT point's squared distance to the output and each
  output point's to the GT, both in their own unit sphere (docs/benchmarks.md "Objects"), x1e-3;
* how much of the shape's CD is the frame alone: CD with the output put in the GT's sphere
  instead of its own (the difference comes from the output's centroid and radius, i.e. from
  where its density is off, not from points off the surface);
* where the worst 1 % of GT-to-output gaps lie, against all GT points: on thin parts (wall
  thickness along the inward normal < 3 GT spacings, a ray cast on the mesh), at sharp edges
  and tips (surface variation of the 16 nearest GT points > 0.05), in sparse input patches
  (the 10 % of GT points farthest from their nearest input);
* a PNG per call: three views of each shape, GT points coloured by their gap (and by the
  output's density against the GT's, the cause of the frame's share).

    python scripts/object_gaps.py --pred out/bench_obj --methods sapcu midpoint --rate 4 \\
        --shapes m32 kitten casting --png out/gaps.png

Headless (matplotlib Agg). Diagnosis only: nothing here feeds the upsampler.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import open3d as o3d  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from pipeline.bench.metrics import unit_sphere  # noqa: E402
from pipeline.bench.objects import GT_DIRS, load_xyz  # noqa: E402

THIN = 3.0  # wall thickness below THIN GT spacings: a thin part
SHARP = 0.05  # surface variation above: a sharp edge, corner or tip
SPARSE = 0.9  # nearest input farther than this quantile of those distances: a sparse patch
WORST = 0.01  # the share of GT points that count as the worst gaps


def mesh_features(mesh_path: Path, gt: np.ndarray, inp: np.ndarray) -> dict[str, np.ndarray]:
    """Per GT point (M,): thickness (GT spacings), surface variation, in a sparse input patch."""
    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    q = o3d.core.Tensor(gt.astype(np.float32))
    cp = scene.compute_closest_points(q)
    n = cp["primitive_normals"].numpy().astype(np.float64)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    spacing = float(np.median(cKDTree(gt).query(gt, 2)[0][:, 1]))
    # the ray inwards (against the outward face normal) from just inside the surface
    start = gt - 1e-4 * n
    hit = scene.cast_rays(o3d.core.Tensor(np.hstack([start, -n]).astype(np.float32)))["t_hit"].numpy()
    thick = np.where(np.isfinite(hit), hit, np.inf) / spacing
    _, nb = cKDTree(gt).query(gt, 16)
    off = gt[nb] - gt[nb].mean(1, keepdims=True)
    ev = np.linalg.eigvalsh(np.einsum("mki,mkj->mij", off, off))
    variation = ev[:, 0] / np.maximum(ev.sum(1), 1e-30)
    d_in = cKDTree(inp).query(gt)[0]
    return dict(thick=thick, variation=variation, sparse=d_in > np.quantile(d_in, SPARSE))


def shape_gaps(pred: np.ndarray, gt: np.ndarray) -> dict:
    """The benchmark's gaps (x1e-3, squared, own unit spheres) and the frame's share of CD."""
    p, g = unit_sphere(pred), unit_sphere(gt)
    d_gp = cKDTree(p).query(g)[0] ** 2 * 1e3
    d_pg = cKDTree(g).query(p)[0] ** 2 * 1e3
    gc = gt.mean(0)
    gr = np.linalg.norm(gt - gc, axis=1).max()
    pg = (pred - gc) / gr  # the output in the GT's sphere
    cd_gt_frame = (cKDTree(g).query(pg)[0] ** 2).mean() * 1e3 + (cKDTree(pg).query(g)[0] ** 2).mean() * 1e3
    return dict(
        d_gp=d_gp,
        CD=float(d_gp.mean() + d_pg.mean()),
        HD=float(d_gp.max() + d_pg.max()),
        CD_gt_frame=float(cd_gt_frame),
        centroid_shift=float(np.linalg.norm(pred.mean(0) - gc) / gr * 1e3),
        radius_ratio=float(np.linalg.norm(pred - pred.mean(0), axis=1).max() / gr),
    )


def density_ratio(pred: np.ndarray, gt: np.ndarray, radius_spacings: float = 8.0) -> np.ndarray:
    """(M,) output points / GT points within radius_spacings GT spacings of each GT point,
    scaled by the counts (1 = the GT's density)."""
    gtree = cKDTree(gt)
    rho = radius_spacings * float(np.median(gtree.query(gt, 2)[0][:, 1]))
    ng = gtree.query_ball_point(gt, rho, return_length=True)
    npd = cKDTree(pred).query_ball_point(gt, rho, return_length=True)
    return npd / np.maximum(ng, 1) * len(gt) / len(pred)


def where_worst(gap: np.ndarray, feat: dict[str, np.ndarray]) -> dict[str, tuple[float, float]]:
    """Share of the worst WORST of GT points, and of all GT points, on thin / sharp / sparse."""
    worst = gap >= np.quantile(gap, 1 - WORST)
    masks = dict(thin=feat["thick"] < THIN, sharp=feat["variation"] > SHARP, sparse=feat["sparse"])
    return {k: (float(m[worst].mean()), float(m.mean())) for k, m in masks.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pred", required=True, help="the --out folder of `sapcu bench objects`")
    ap.add_argument("--methods", nargs="+", default=["sapcu", "midpoint"])
    ap.add_argument("--rate", type=int, default=4, choices=sorted(GT_DIRS))
    ap.add_argument("--shapes", nargs="+", required=True)
    ap.add_argument("--data", required=True, help="folder holding pugan/ (the benchmark data)")
    ap.add_argument("--png", default=None, help="write the gap pictures here")
    a = ap.parse_args()
    root = Path(a.data) / "pugan"
    rows = []
    for s in a.shapes:
        gt = load_xyz(root / GT_DIRS[a.rate] / f"{s}.xyz")
        inp = load_xyz(root / "input_2048" / f"{s}.xyz")
        feat = mesh_features(root / "meshes" / f"{s}.off", gt, inp)
        for m in a.methods:
            pred = load_xyz(Path(a.pred) / f"{m}_{a.rate}x" / f"{s}.xyz")
            r = shape_gaps(pred, gt)
            w = where_worst(r["d_gp"], feat)
            print(
                f"{s:8s} {m:9s} CD {r['CD']:.3f} (in the GT's sphere {r['CD_gt_frame']:.3f}) HD {r['HD']:.3f} "
                f"centroid off {r['centroid_shift']:.1f}e-3 radius x{r['radius_ratio']:.4f} | worst 1 % gaps: "
                + " ".join(f"{k} {v[0]:.0%} (all {v[1]:.0%})" for k, v in w.items())
            )
            rows.append((s, m, pred, gt, r))
    if a.png:
        draw(rows, a.png)
        print(f"wrote {a.png}")


def draw(rows, png: str) -> None:
    """Per (shape, method): GT coloured by its gap (x1e-3) in 2 views, and by the density ratio."""
    fig = plt.figure(figsize=(15, 4.2 * len(rows)))
    for i, (s, m, pred, gt, r) in enumerate(rows):
        gap = r["d_gp"]
        dens = density_ratio(pred, gt)
        top = np.quantile(gap, 0.995)
        for j, (ax_a, ax_b, col, title) in enumerate(
            [(0, 1, "gap", "front"), (2, 1, "gap", "side"), (0, 1, "dens", "front")]
        ):
            ax = fig.add_subplot(len(rows), 3, 3 * i + j + 1)
            depth = gt[:, 3 - ax_a - ax_b]
            o = np.argsort(depth if col == "dens" else gap)  # largest gaps drawn last (on top)
            if col == "gap":
                sc = ax.scatter(gt[o, ax_a], gt[o, ax_b], c=gap[o], s=2 + 30 * (gap[o] > top), cmap="magma_r", vmin=0)
                ax.set_title(f"{s} {m}: GT-to-output gap (x1e-3), {title}; CD {r['CD']:.3f} HD {r['HD']:.2f}")
            else:
                sc = ax.scatter(gt[o, ax_a], gt[o, ax_b], c=dens[o], s=2, cmap="coolwarm", vmin=0.7, vmax=1.3)
                ax.set_title(f"{s} {m}: output / GT density; centroid off {r['centroid_shift']:.1f}e-3")
            ax.set_aspect("equal")
            ax.axis("off")
            plt.colorbar(sc, ax=ax, shrink=0.8)
    plt.tight_layout()
    Path(png).resolve().parent.mkdir(parents=True, exist_ok=True)
    plt.savefig(png, dpi=60)
    plt.close(fig)


if __name__ == "__main__":
    main()
