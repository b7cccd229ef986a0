"""Design checks for the object path on procedural shapes, never on the PU-GAN benchmark shapes.

Shapes: `pipeline.synthetic.shapes.shape_library(N, seed=777)` (the shipped model trains on seed 0),
each centred and scaled into its unit sphere like docs/benchmarks.md's meshes; three open3d
Poisson-disk draws each (input 2048, GT 8192 and 32768; init_factor 5, seeds 1 / 2 / 3), scored
with the benchmark's own metrics (`pipeline.bench.metrics.object_scores`, x1e-3).

    .venv/bin/python scripts/object_proxy.py --shapes 6 --methods oracle flat net midpoint

oracle: the graph method with exact closest points of the mesh (the seeds and thinning alone);
flat: the same seeds not projected; net: the shipped (or --model) networks; midpoint: the
baseline (4x4x at 16x). Prints CD / HD / P2F and seconds per shape for 4x and 16x.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import open3d as o3d

from pipeline.bench.metrics import MeshDistance, object_scores
from pipeline.method.common.config import ObjectConfig
from pipeline.method.objects.baselines import object_midpoint, object_midpoint_4x4x
from pipeline.method.objects.net import GraphProjector, OracleGraphProjector, load_object_projector
from pipeline.method.objects.upsample import upsample
from pipeline.synthetic.shapes import shape_library


class MeshSurface:
    """closest_point of a triangle mesh (open3d RaycastingScene), for OracleGraphProjector."""

    def __init__(self, v: np.ndarray, t: np.ndarray):
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(t.astype(np.uint32)))

    def closest_point(self, q: np.ndarray) -> np.ndarray:
        q = o3d.core.Tensor(np.asarray(q, np.float32))
        return self.scene.compute_closest_points(q)["points"].numpy().astype(np.float64)


class Flat(GraphProjector):
    def project_with_directions(self, g, seeds, anchors=None, frame=None, timings=None):
        return seeds.copy(), np.zeros(len(seeds)), np.zeros_like(seeds)


def proxy_set(n: int, seed: int = 777) -> list[dict]:
    out = []
    for mesh in shape_library(n, seed=seed):
        v = np.asarray(mesh.vertices)
        v = v - v.mean(0)
        v = v / np.linalg.norm(v, axis=1).max()
        mesh.vertices = o3d.utility.Vector3dVector(v)
        d = {"V": v, "T": np.asarray(mesh.triangles)}
        for name, count, s in (("in", 2048, 1), ("gt4", 8192, 2), ("gt16", 32768, 3)):
            o3d.utility.random.seed(s)
            d[name] = np.asarray(mesh.sample_points_poisson_disk(count, init_factor=5).points)
        out.append(d)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", type=int, default=6)
    ap.add_argument("--methods", nargs="+", default=["oracle", "flat", "net", "midpoint"])
    ap.add_argument("--model", default=None)
    args = ap.parse_args(argv)
    shapes = proxy_set(args.shapes)
    net = load_object_projector(args.model) if "net" in args.methods else None
    rows: dict[tuple[int, str], list] = {}
    for d in shapes:
        mesh = MeshDistance(d["V"], d["T"])
        for rate, gt in ((4, d["gt4"]), (16, d["gt16"])):
            for m in args.methods:
                t0 = time.perf_counter()
                if m == "midpoint":
                    pred = object_midpoint(d["in"], 4) if rate == 4 else object_midpoint_4x4x(d["in"], 16)
                else:
                    if m == "net":
                        p = net
                    elif m == "oracle":
                        p = OracleGraphProjector(MeshSurface(d["V"], d["T"]))
                    else:
                        p = Flat()
                    pred = upsample(d["in"].astype(np.float32), ObjectConfig(rate=rate), p).points.astype(np.float64)
                dt = time.perf_counter() - t0
                s, _ = object_scores(pred, gt, mesh)
                rows.setdefault((rate, m), []).append((s["CD"], s["HD"], s["P2F"], dt))
    print(f"{args.shapes} procedural shapes (seed 777), x1e-3")
    print("| rate | method | CD | HD | P2F | s/shape |\n|---|---|---|---|---|---|")
    for (rate, m), v in rows.items():
        cd, hd, p2f, dt = np.mean(v, axis=0)
        print(f"| {rate}x | {m} | {cd * 1e3:.3f} | {hd * 1e3:.3f} | {p2f * 1e3:.3f} | {dt:.2f} |")


if __name__ == "__main__":
    main()
