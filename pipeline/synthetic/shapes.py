"""Procedural shape library for the pretext tasks (paper 3.2), in place of ShapeNet.

Shapes are signed distance functions (negative inside) composed in numpy, meshed with marching
cubes and normalised into the unit-cube frame the inference normalises clouds into (centre at
the bbox centre, max extent 1, so inside [-0.5, 0.5]^3). Families: primitives, CSG, smooth
blobs, higher genus, thin plates/rods, CAD-like parts and LiDAR things (ground with curbs,
facades with recessed windows, cars, poles, trees, foliage). `street_scene` builds a street in
metres from the same builders (box-made things as exact boxes, the rest meshed per object).

Every random choice goes through a numpy Generator: the same seed gives identical vertices.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
from skimage.measure import marching_cubes

from pipeline.errors import InputError

log = logging.getLogger(__name__)

# Bump when a builder changes, so on-disk caches of an older library are not reused.
LIBRARY_VERSION = 2
MESH_SUFFIXES = (".off", ".obj", ".ply", ".stl")

SdfFn = Callable[[np.ndarray], np.ndarray]


# ---------------------------------------------------------------------------------------------
# SDF algebra
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Shape:
    """A signed distance function sdf((N, 3) -> (N,)) with a bounding box lo, hi (3,) enclosing
    its zero set. Distances need only be exact near the surface for meshing (bounds, not exact,
    after smooth unions and displacement)."""

    sdf: SdfFn
    lo: np.ndarray
    hi: np.ndarray

    def __or__(self, other: Shape) -> Shape:
        return Shape(
            lambda p: np.minimum(self.sdf(p), other.sdf(p)),
            np.minimum(self.lo, other.lo),
            np.maximum(self.hi, other.hi),
        )

    def __and__(self, other: Shape) -> Shape:
        return Shape(
            lambda p: np.maximum(self.sdf(p), other.sdf(p)),
            np.maximum(self.lo, other.lo),
            np.minimum(self.hi, other.hi),
        )

    def __sub__(self, other: Shape) -> Shape:
        return Shape(lambda p: np.maximum(self.sdf(p), -other.sdf(p)), self.lo, self.hi)

    def translate(self, t) -> Shape:
        t = np.asarray(t, np.float64)
        return Shape(lambda p: self.sdf(p - t), self.lo + t, self.hi + t)

    def rotate(self, rot: np.ndarray) -> Shape:
        """Rotate by the 3x3 matrix rot (x -> rot @ x)."""
        rot = np.asarray(rot, np.float64)
        corners = _box_corners(self.lo, self.hi) @ rot.T
        return Shape(lambda p: self.sdf(p @ rot), corners.min(0), corners.max(0))

    def scale(self, s: float) -> Shape:
        return Shape(lambda p: self.sdf(p / s) * s, self.lo * s, self.hi * s)

    def displace(self, field: SdfFn, amplitude: float) -> Shape:
        """Add a displacement field bounded by |field| <= amplitude (bumps, bark, foliage)."""
        pad = abs(amplitude)
        return Shape(lambda p: self.sdf(p) + field(p), self.lo - pad, self.hi + pad)


def union(*shapes: Shape) -> Shape:
    out = shapes[0]
    for s in shapes[1:]:
        out = out | s
    return out


def smooth_union(shapes: list[Shape], k: float) -> Shape:
    """Polynomial smooth-min union (blend radius k): blobs without creases."""

    def sdf(p):
        d = shapes[0].sdf(p)
        for s in shapes[1:]:
            e = s.sdf(p)
            h = np.clip(0.5 + 0.5 * (e - d) / k, 0.0, 1.0)
            d = e * (1 - h) + d * h - k * h * (1 - h)
        return d

    lo = np.min([s.lo for s in shapes], 0) - k
    hi = np.max([s.hi for s in shapes], 0) + k
    return Shape(sdf, lo, hi)


def _box_corners(lo, hi) -> np.ndarray:
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    sel = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], bool)
    return np.where(sel, hi, lo)


def _norm(x: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("ni,ni->n", x, x))


# Primitives, centred at the origin (exact SDFs after Quilez unless noted). Lengths are halves.


def sphere(r: float) -> Shape:
    return Shape(lambda p: _norm(p) - r, np.full(3, -r), np.full(3, r))


def box(half) -> Shape:
    h = np.asarray(half, np.float64)

    def sdf(p):
        q = np.abs(p) - h
        return _norm(np.maximum(q, 0.0)) + np.minimum(q.max(1), 0.0)

    return Shape(sdf, -h, h)


def rounded_box(half, r: float) -> Shape:
    h = np.asarray(half, np.float64)
    inner = box(np.maximum(h - r, 1e-6))
    return Shape(lambda p: inner.sdf(p) - r, -h, h)


def cylinder(r: float, half_h: float) -> Shape:
    """Capped cylinder along z."""

    def sdf(p):
        d = np.stack([np.hypot(p[:, 0], p[:, 1]) - r, np.abs(p[:, 2]) - half_h], 1)
        return np.minimum(d.max(1), 0.0) + _norm(np.maximum(d, 0.0))

    return Shape(sdf, np.array([-r, -r, -half_h]), np.array([r, r, half_h]))


def capsule(a, b, r: float) -> Shape:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ba = b - a

    def sdf(p):
        pa = p - a
        h = np.clip(pa @ ba / max(ba @ ba, 1e-12), 0.0, 1.0)
        return _norm(pa - h[:, None] * ba) - r

    return Shape(sdf, np.minimum(a, b) - r, np.maximum(a, b) + r)


def cone(r_bottom: float, r_top: float, half_h: float) -> Shape:
    """Capped cone (frustum) along z, radius r_bottom at z = -half_h, r_top at +half_h."""
    k1 = np.array([r_top, half_h])
    k2 = np.array([r_top - r_bottom, 2 * half_h])

    def sdf(p):
        qx, qy = np.hypot(p[:, 0], p[:, 1]), p[:, 2]
        cax = qx - np.minimum(qx, np.where(qy < 0, r_bottom, r_top))
        cay = np.abs(qy) - half_h
        t = np.clip(((k1[0] - qx) * k2[0] + (k1[1] - qy) * k2[1]) / (k2 @ k2), 0.0, 1.0)
        cbx, cby = qx - k1[0] + k2[0] * t, qy - k1[1] + k2[1] * t
        s = np.where((cbx < 0) & (cay < 0), -1.0, 1.0)
        return s * np.sqrt(np.minimum(cax**2 + cay**2, cbx**2 + cby**2))

    r = max(r_bottom, r_top)
    return Shape(sdf, np.array([-r, -r, -half_h]), np.array([r, r, half_h]))


def ellipsoid(radii) -> Shape:
    """Ellipsoid with semi-axes radii (approximate SDF, exact zero set)."""
    r = np.asarray(radii, np.float64)

    def sdf(p):
        k0 = _norm(p / r)
        k1 = np.maximum(_norm(p / r**2), 1e-12)
        return k0 * (k0 - 1.0) / k1

    return Shape(sdf, -r, r)


def torus(big_r: float, small_r: float) -> Shape:
    """Torus in the xy plane."""

    def sdf(p):
        return np.hypot(np.hypot(p[:, 0], p[:, 1]) - big_r, p[:, 2]) - small_r

    e = big_r + small_r
    return Shape(sdf, np.array([-e, -e, -small_r]), np.array([e, e, small_r]))


def halfspace(normal, offset: float = 0.0) -> Shape:
    """{x : normal . x <= offset}; unbounded, so only for intersecting with a bounded shape."""
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    return Shape(lambda p: p @ n - offset, np.full(3, -1e9), np.full(3, 1e9))


def boxes_shape(boxes: np.ndarray) -> Shape:
    """Union of axis-aligned boxes (B, 2, 3) [lo, hi] as one SDF (vectorised over boxes)."""
    boxes = np.asarray(boxes, np.float64)
    centre = boxes.mean(1)
    half = (boxes[:, 1] - boxes[:, 0]) / 2

    def sdf(p):
        out = np.full(len(p), np.inf)
        for c, h in zip(centre, half):  # per box, vectorised over points
            q = np.abs(p - c) - h
            out = np.minimum(out, _norm(np.maximum(q, 0.0)) + np.minimum(q.max(1), 0.0))
        return out

    return Shape(sdf, boxes[:, 0].min(0), boxes[:, 1].max(0))


def bumps(rng: np.random.Generator, amplitude: float, frequency: float, waves: int = 10) -> SdfFn:
    """Smooth noise: a sum of random plane waves, |value| <= amplitude."""
    dirs = rng.normal(size=(waves, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    k = dirs * (frequency * rng.uniform(0.6, 1.4, waves))[:, None]
    phase = rng.uniform(0, 2 * np.pi, waves)
    amp = rng.uniform(0.5, 1.0, waves)
    amp *= amplitude / amp.sum()
    return lambda p: np.sin(p @ k.T + phase) @ amp


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform random rotation (3, 3) from a normalised Gaussian quaternion."""
    w, x, y, z = (q := rng.normal(size=4)) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_axis(axis: str, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


# ---------------------------------------------------------------------------------------------
# Meshing
# ---------------------------------------------------------------------------------------------


def mesh_shape(
    shape: Shape, resolution: int = 96, voxel: float | None = None, chunk: int = 1 << 20
) -> o3d.geometry.TriangleMesh:
    """Marching-cubes mesh of shape's zero set in the shape's own units, cleaned.

    The grid has `resolution` cells along the longest bbox side (or side `voxel`), padded by
    two cells so the surface never touches the grid border: the mesh comes out closed.
    Raises ValueError if the zero set is empty at this resolution.
    """
    lo, hi = np.asarray(shape.lo, np.float64), np.asarray(shape.hi, np.float64)
    v = float(voxel) if voxel else float((hi - lo).max()) / resolution
    origin = lo - 2 * v
    counts = np.ceil((hi - lo) / v).astype(int) + 5
    axes = [origin[i] + v * np.arange(counts[i]) for i in range(3)]
    # float32 halves the cost of the SDF arithmetic; marching cubes interpolates in float32 anyway.
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    values = np.concatenate([shape.sdf(grid[i : i + chunk]) for i in range(0, len(grid), chunk)])
    vol = values.reshape(counts)
    if not (vol.min() < 0 < vol.max()):
        raise ValueError("shape has no surface at this resolution")
    # skimage's default winding with sdf < 0 inside gives outward-facing triangles (tested).
    verts, faces, _, _ = marching_cubes(vol.astype(np.float32), 0.0, spacing=(v, v, v))
    return clean_mesh(verts.astype(np.float64) + origin, faces)


def clean_mesh(vertices: np.ndarray, triangles: np.ndarray) -> o3d.geometry.TriangleMesh:
    """TriangleMesh without duplicated vertices/triangles, degenerate or unreferenced parts."""
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(triangles, np.int32)),
    )
    mesh.remove_duplicated_vertices()
    mesh.remove_degenerate_triangles()
    mesh.remove_duplicated_triangles()
    mesh.remove_unreferenced_vertices()
    return mesh


def normalise_mesh(mesh: o3d.geometry.TriangleMesh) -> o3d.geometry.TriangleMesh:
    """In place: centre at the bbox centre, scale to max extent 1 (inside [-0.5, 0.5]^3)."""
    v = np.asarray(mesh.vertices)
    lo, hi = v.min(0), v.max(0)
    extent = float((hi - lo).max())
    if not np.isfinite(extent) or extent <= 0:
        raise ValueError("mesh has zero extent")
    mesh.vertices = o3d.utility.Vector3dVector((v - (lo + hi) / 2) / extent)
    return mesh


def boxes_mesh(boxes: np.ndarray) -> o3d.geometry.TriangleMesh:
    """Exact closed mesh of axis-aligned boxes (B, 2, 3) [lo, hi]: 8 vertices, 12 triangles each.

    Overlapping boxes are kept as separate closed shells (fine for ray casting: a ray meets the
    outer surface first), so flat street parts cost 12 triangles instead of thousands."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 2, 3)
    unit = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0)
    tv, tt = np.asarray(unit.vertices), np.asarray(unit.triangles)
    verts = boxes[:, None, 0] + tv[None] * (boxes[:, None, 1] - boxes[:, None, 0])
    tris = tt[None] + (8 * np.arange(len(boxes)))[:, None, None]
    return o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(verts.reshape(-1, 3)),
        o3d.utility.Vector3iVector(tris.reshape(-1, 3).astype(np.int32)),
    )


def merge_meshes(meshes: list[o3d.geometry.TriangleMesh]) -> o3d.geometry.TriangleMesh:
    verts, tris, offset = [], [], 0
    for m in meshes:
        v, t = np.asarray(m.vertices), np.asarray(m.triangles)
        verts.append(v)
        tris.append(t + offset)
        offset += len(v)
    return o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.concatenate(verts)),
        o3d.utility.Vector3iVector(np.concatenate(tris).astype(np.int32)),
    )


def transform_mesh(
    mesh: o3d.geometry.TriangleMesh, rot: np.ndarray | None = None, shift=None
) -> o3d.geometry.TriangleMesh:
    """In place: x -> rot @ x + shift."""
    v = np.asarray(mesh.vertices)
    if rot is not None:
        v = v @ np.asarray(rot).T
    if shift is not None:
        v = v + np.asarray(shift, np.float64)
    mesh.vertices = o3d.utility.Vector3dVector(v)
    return mesh


# ---------------------------------------------------------------------------------------------
# Things shared by the library and the street (metres, base at z = 0, centred in x, y)
# ---------------------------------------------------------------------------------------------


def ground_boxes(
    x0: float,
    x1: float,
    road_y: tuple[float, float],
    sidewalk: float,
    curb_h: float,
    z_road: float,
    curb_w: float = 0.2,
    left: bool = True,
    right: bool = True,
    slab: float = 0.3,
) -> np.ndarray:
    """Road slab (top at z_road) between road_y, with a raised curb stone and a sidewalk of
    width `sidewalk` (top z_road + curb_h) on each chosen side. Boxes (B, 2, 3) in metres."""
    y0, y1 = road_y
    zb = z_road - slab
    out = [[[x0, y0, zb], [x1, y1, z_road]]]
    zs = z_road + curb_h
    if left:
        out += [[[x0, y1, zb], [x1, y1 + sidewalk, zs]], [[x0, y1, zb], [x1, y1 + curb_w, zs + 0.02]]]
    if right:
        out += [[[x0, y0 - sidewalk, zb], [x1, y0, zs]], [[x0, y0 - curb_w, zb], [x1, y0, zs + 0.02]]]
    return np.asarray(out, np.float64)


def facade_boxes(
    rng: np.random.Generator, length: float, height: float, depth: float, recess: float | None = None
) -> np.ndarray:
    """A building block whose facade (plane y = 0, facing -y, x in [0, length], z in [0, height])
    has a grid of windows recessed by `recess` metres; the block extends to y = depth.

    Built from boxes: the back block at y >= recess plus, in front of it, full-length bands
    between window rows and piers between windows. Boxes (B, 2, 3) in metres."""
    recess = float(rng.uniform(0.12, 0.3)) if recess is None else recess
    floor_h = rng.uniform(2.8, 3.6)
    win_w, win_h = rng.uniform(0.8, 1.6), rng.uniform(1.1, 1.8)
    pitch = win_w + rng.uniform(0.7, 2.0)
    sill = rng.uniform(0.7, 1.0)
    n_cols = max(int((length - 0.6) // pitch), 1)
    n_rows = max(int((height - 0.4) // floor_h), 1)
    margin = (length - n_cols * pitch) / 2
    wx0 = margin + (pitch - win_w) / 2 + pitch * np.arange(n_cols)
    wz0 = sill + floor_h * np.arange(n_rows)
    keep = wz0 + win_h < height - 0.2
    wz0 = wz0[keep]
    out = [[[0.0, recess, 0.0], [length, depth, height]]]
    # Horizontal bands: below the first row, between rows, above the last.
    z_edges = np.concatenate([[0.0], np.stack([wz0, wz0 + win_h], 1).ravel(), [height]]).reshape(-1, 2)
    out += [[[0.0, 0.0, a], [length, recess, b]] for a, b in z_edges if b > a]
    # Piers between windows, per window row.
    x_edges = np.concatenate([[0.0], np.stack([wx0, wx0 + win_w], 1).ravel(), [length]]).reshape(-1, 2)
    out += [[[a, 0.0, z], [b, recess, z + win_h]] for z in wz0 for a, b in x_edges if b > a]
    return np.asarray(out, np.float64)


def car_shape(rng: np.random.Generator) -> Shape:
    """Car-like body + cabin + four wheels, metres, length along x, wheels on z = 0."""
    kind = rng.choice(["sedan", "hatch", "van"])
    length = {"sedan": rng.uniform(4.2, 4.9), "hatch": rng.uniform(3.6, 4.3), "van": rng.uniform(4.6, 5.4)}[kind]
    width = rng.uniform(1.65, 1.95)
    rw = rng.uniform(0.3, 0.37)
    body_h = rng.uniform(0.55, 0.75) if kind != "van" else rng.uniform(1.3, 1.6)
    z_body = rw * 0.75
    body = rounded_box([length / 2, width / 2, body_h / 2], 0.12).translate([0, 0, z_body + body_h / 2])
    parts = [body]
    if kind != "van":
        cab_l = length * rng.uniform(0.42, 0.55)
        cab_h = rng.uniform(0.45, 0.6)
        cab_x = -length * rng.uniform(0.0, 0.12) if kind == "sedan" else -length * rng.uniform(0.08, 0.2)
        z0 = z_body + body_h - 0.05
        cab = rounded_box([cab_l / 2 + 0.3, width * 0.44, cab_h / 2], 0.08).translate([cab_x, 0, z0 + cab_h / 2])
        # Sloped windscreen and rear window: cut the cabin by two tilted half-spaces.
        front = halfspace([np.sin(0.9), 0, np.cos(0.9)]).translate([cab_x + cab_l / 2, 0, z0])
        rear = halfspace([-np.sin(0.7), 0, np.cos(0.7)]).translate([cab_x - cab_l / 2, 0, z0])
        parts.append(cab & front & rear)
    wheel = cylinder(rw, 0.11).rotate(rot_axis("x", np.pi / 2))
    ax = length / 2 - rng.uniform(0.7, 0.95)
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(wheel.translate([sx * ax, sy * (width / 2 - 0.1), rw]))
    return union(*parts)


def pole_shape(rng: np.random.Generator) -> Shape:
    """Street pole (plain, lamp, sign or traffic light), metres, base at z = 0."""
    h = rng.uniform(3.5, 8.0)
    r = rng.uniform(0.05, 0.12)
    parts = [cylinder(r, h / 2 + 0.1).translate([0, 0, h / 2 - 0.1])]
    kind = rng.choice(["plain", "lamp", "sign", "light"])
    if kind == "lamp":
        arm = rng.uniform(1.0, 2.0)
        parts.append(capsule([0, 0, h], [0, -arm, h + 0.3], r * 0.7))
        parts.append(rounded_box([0.25, 0.15, 0.08], 0.03).translate([0, -arm, h + 0.25]))
    elif kind == "sign":
        w = rng.uniform(0.5, 0.9)
        parts.append(box([0.03, w / 2, w / 2]).translate([r + 0.04, 0, h - w / 2 - 0.1]))
    elif kind == "light":
        parts.append(rounded_box([0.18, 0.18, 0.5], 0.04).translate([r + 0.2, 0, h - 0.6]))
    return union(*parts)


def crown_shape(rng: np.random.Generator, radius: float) -> Shape:
    """Bumpy foliage: a smooth union of a few spheres displaced by plane-wave noise."""
    n = int(rng.integers(1, 5))
    blobs = [sphere(radius * rng.uniform(0.6, 1.0)).translate(rng.normal(0, 0.35 * radius, 3)) for _ in range(n)]
    amp = radius * rng.uniform(0.06, 0.15)
    return smooth_union(blobs, 0.3 * radius).displace(bumps(rng, amp, rng.uniform(4, 9) / radius), amp)


def tree_shape(rng: np.random.Generator) -> Shape:
    """Trunk + bumpy crown, metres, base at z = 0."""
    trunk_h = rng.uniform(1.8, 4.0)
    trunk_r = rng.uniform(0.1, 0.25)
    crown_r = rng.uniform(1.2, 2.6)
    trunk = cone(trunk_r * 1.15, trunk_r * 0.8, trunk_h / 2 + 0.1).translate([0, 0, trunk_h / 2 - 0.1])
    crown = crown_shape(rng, crown_r).translate([0, 0, trunk_h + 0.7 * crown_r])
    return trunk | crown


# ---------------------------------------------------------------------------------------------
# Families (unit-ish sizes; the mesh is normalised afterwards)
# ---------------------------------------------------------------------------------------------


def _primitive(rng: np.random.Generator) -> Shape:
    u = lambda a, b, n=None: rng.uniform(a, b, n)
    kind = rng.integers(8)
    if kind == 0:
        return sphere(0.5)
    if kind == 1:
        return box(u(0.15, 0.5, 3))
    if kind == 2:
        h = u(0.15, 0.5, 3)
        return rounded_box(h, u(0.2, 0.8) * h.min())
    if kind == 3:
        return cylinder(u(0.1, 0.5), u(0.1, 0.5))
    if kind == 4:
        return capsule([0, 0, -u(0.1, 0.4)], [0, 0, u(0.1, 0.4)], u(0.08, 0.3))
    if kind == 5:
        return cone(u(0.15, 0.5), u(0.0, 0.3), u(0.15, 0.5))
    if kind == 6:
        return ellipsoid(u(0.12, 0.5, 3))
    return torus(u(0.25, 0.45), u(0.05, 0.2))


def fam_primitive(rng):
    return _primitive(rng)


def fam_csg(rng):
    a = _primitive(rng)
    b = _primitive(rng).rotate(random_rotation(rng)).scale(rng.uniform(0.4, 0.9))
    b = b.translate(rng.normal(0, 0.2, 3))
    op = rng.integers(3)
    out = a | b if op == 0 else (a - b if op == 1 else a & b)
    if rng.random() < 0.5:
        c = _primitive(rng).scale(rng.uniform(0.3, 0.6)).translate(rng.normal(0, 0.25, 3))
        out = out - c if rng.random() < 0.5 else out | c
    return out


def fam_blob(rng):
    n = int(rng.integers(3, 9))
    parts = []
    for _ in range(n):
        p = (
            ellipsoid(rng.uniform(0.1, 0.3, 3)).rotate(random_rotation(rng))
            if rng.random() < 0.5
            else sphere(rng.uniform(0.1, 0.3))
        )
        parts.append(p.translate(rng.normal(0, 0.2, 3)))
    return smooth_union(parts, rng.uniform(0.05, 0.15))


def fam_genus(rng):
    kind = rng.integers(3)
    if kind == 0:  # plate with holes
        half = np.array([rng.uniform(0.3, 0.5), rng.uniform(0.2, 0.5), rng.uniform(0.04, 0.1)])
        plate = rounded_box(half, 0.02)
        n = int(rng.integers(2, 7))
        r = rng.uniform(0.04, 0.1)
        # Hole centres on a jittered grid: holes never merge into one.
        gx, gy = np.meshgrid(np.linspace(-1, 1, 3), np.linspace(-1, 1, 3))
        cells = np.stack([gx.ravel(), gy.ravel()], 1)[rng.permutation(9)[:n]]
        for c in cells:
            xy = c * (half[:2] - r - 0.05) * 0.8
            plate = plate - cylinder(r, 1.0).translate([xy[0], xy[1], 0])
        return plate
    if kind == 1:  # chain of tori, alternately rotated by 90 degrees
        n = int(rng.integers(2, 5))
        big, small = 0.3, rng.uniform(0.05, 0.09)
        links = [
            torus(big, small).rotate(rot_axis("x", np.pi / 2 * (i % 2))).translate([i * 1.3 * big, 0, 0])
            for i in range(n)
        ]
        return union(*links)
    n = int(rng.integers(2, 4))  # pretzel: overlapping tori in one plane (genus n)
    big, small = 0.3, rng.uniform(0.06, 0.11)
    return union(*[torus(big, small).translate([i * 1.6 * big, 0, 0]) for i in range(n)])


def fam_thin(rng):
    kind = rng.integers(3)
    if kind == 0:  # thin plate, maybe cut by a slot
        half = np.array([rng.uniform(0.3, 0.5), rng.uniform(0.15, 0.5), rng.uniform(0.02, 0.04)])
        plate = box(half)
        if rng.random() < 0.5:
            plate = plate - box([half[0] * 0.5, 0.04, 1.0]).translate([0, rng.uniform(-0.1, 0.1), 0])
        return plate
    if kind == 1:  # rods: a random stick frame of capsules
        pts = rng.uniform(-0.45, 0.45, (int(rng.integers(3, 6)), 3))
        r = rng.uniform(0.02, 0.045)
        return union(*[capsule(pts[i], pts[i + 1], r) for i in range(len(pts) - 1)])
    r = rng.uniform(0.2, 0.45)  # thin-walled tube / cup
    h = rng.uniform(0.2, 0.5)
    t = rng.uniform(0.025, 0.05)
    outer = cylinder(r, h)
    inner = cylinder(r - t, h + (1.0 if rng.random() < 0.5 else 0.0)).translate([0, 0, t])
    return outer - inner


def fam_cad(rng):
    kind = rng.integers(5)
    if kind == 0:  # block with drilled holes along random axes
        half = rng.uniform(0.2, 0.5, 3)
        part = box(half)
        for _ in range(int(rng.integers(1, 5))):
            axis = rng.integers(3)
            rot = [rot_axis("y", np.pi / 2), rot_axis("x", np.pi / 2), np.eye(3)][axis]
            r = rng.uniform(0.03, 0.35) * np.delete(half, axis).min()
            c = rng.uniform(-0.6, 0.6, 3) * half
            part = part - cylinder(r, 2.0).rotate(rot).translate(c)
        return part
    if kind == 1:  # L-bracket with holes
        t = rng.uniform(0.06, 0.12)
        a, b, w = rng.uniform(0.3, 0.5), rng.uniform(0.3, 0.5), rng.uniform(0.15, 0.4)
        part = box([a, w, t]).translate([a, 0, t]) | box([t, w, b]).translate([t, 0, b])
        if rng.random() < 0.7:
            part = part - cylinder(min(w, a) * 0.3, 1.0).translate([a * 1.2, 0, 0])
            part = part - cylinder(min(w, b) * 0.3, 1.0).rotate(rot_axis("y", np.pi / 2)).translate([0, 0, b * 1.2])
        return part
    if kind == 2:  # stepped block
        n = int(rng.integers(2, 5))
        part, z = None, 0.0
        for i in range(n):
            h = rng.uniform(0.08, 0.2)
            s = box([0.5 * (1 - i / (n + 1)), rng.uniform(0.2, 0.5) * (1 - i / (n + 1)) + 0.1, h / 2])
            s = s.translate([rng.uniform(-0.1, 0.1) * i, 0, z + h / 2])
            part = s if part is None else part | s
            z += h
        return part
    if kind == 3:  # chamfered box: cut the edges by a box rotated 45 degrees
        half = rng.uniform(0.2, 0.5, 3)
        c = rng.uniform(0.7, 0.9)
        cut = box([c * np.hypot(half[0], half[1])] * 2 + [1.0]).rotate(rot_axis("z", np.pi / 4))
        part = box(half) & cut
        if rng.random() < 0.5:
            cut2 = box([c * np.hypot(half[1], half[2])] * 2 + [1.0]).rotate(
                rot_axis("y", np.pi / 2) @ rot_axis("z", np.pi / 4)
            )
            part = part & cut2
        return part
    # hex nut / bolt head: hexagonal prism (three slabs) minus a bore
    r, h = rng.uniform(0.3, 0.5), rng.uniform(0.1, 0.3)
    hexa = box([r, 10, h])
    for k in (1, 2):
        hexa = hexa & box([r, 10, h]).rotate(rot_axis("z", k * np.pi / 3))
    hexa = hexa & box([2 * r, 2 * r, h])
    return hexa - cylinder(r * rng.uniform(0.3, 0.6), 2 * h)


def fam_lidar(rng):
    kind = rng.integers(6)
    if kind == 0:
        length = rng.uniform(3, 6)
        return boxes_shape(
            ground_boxes(
                0, length, (-rng.uniform(1.5, 3), 0.0), rng.uniform(1, 2.5), rng.uniform(0.1, 0.2), 0.0, right=False
            )
        )
    if kind == 1:
        return boxes_shape(facade_boxes(rng, rng.uniform(4, 9), rng.uniform(3.5, 7), rng.uniform(0.4, 1.0)))
    if kind == 2:
        return car_shape(rng)
    if kind == 3:
        # The pole's top few metres: a whole 8 m pole normalised would be thinner than the band.
        pole = pole_shape(rng)
        top = pole.hi[2]
        keep = box([3.0, 3.0, 1.25]).translate([0, 0, top - rng.uniform(0.5, 1.5)])
        return pole & keep
    if kind == 4:
        return tree_shape(rng)
    return crown_shape(rng, 1.0)


FAMILIES: dict[str, Callable[[np.random.Generator], Shape]] = {
    "primitive": fam_primitive,
    "csg": fam_csg,
    "blob": fam_blob,
    "genus": fam_genus,
    "thin": fam_thin,
    "cad": fam_cad,
    "lidar": fam_lidar,
}


def family_mesh(
    name: str, rng: np.random.Generator, resolution: int = 96, rotate: bool = True, tries: int = 8
) -> o3d.geometry.TriangleMesh:
    """A normalised mesh of family `name` with parameters drawn from rng (redrawn if empty)."""
    for _ in range(tries):
        shape = FAMILIES[name](rng)
        try:
            mesh = mesh_shape(shape, resolution)
        except ValueError:
            continue
        if len(mesh.triangles) < 100:
            continue
        if rotate:
            transform_mesh(mesh, random_rotation(rng))
        return normalise_mesh(mesh)
    raise RuntimeError(f"family {name} gave no surface in {tries} draws")


def random_shape(rng: np.random.Generator, resolution: int = 96, rotate: bool = True) -> o3d.geometry.TriangleMesh:
    """A random family's random shape, randomly rotated, normalised to the unit cube."""
    names = list(FAMILIES)
    return family_mesh(names[int(rng.integers(len(names)))], rng, resolution, rotate)


def shape_library(
    n: int, seed: int = 0, resolution: int = 96, cache_dir: str | Path | None = None
) -> list[o3d.geometry.TriangleMesh]:
    """n normalised random shapes; shape i depends only on (seed, i), so it is identical for a
    seed whatever n. With cache_dir, the meshes are kept in an .npz keyed by version, seed,
    count and resolution and reloaded instead of re-meshed."""
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"shapes_v{LIBRARY_VERSION}_seed{seed}_n{n}_res{resolution}.npz"
        if path.exists():
            return _load_cache(path)
    meshes = [random_shape(np.random.default_rng([seed, i]), resolution) for i in range(n)]
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        _save_cache(path, meshes)
    return meshes


def _save_cache(path: Path, meshes) -> None:
    verts = [np.asarray(m.vertices) for m in meshes]
    tris = [np.asarray(m.triangles) for m in meshes]
    tmp = path.with_suffix(".tmp.npz")
    np.savez(
        tmp,
        vertices=np.concatenate(verts),
        triangles=np.concatenate(tris),
        v_count=np.array([len(v) for v in verts]),
        t_count=np.array([len(t) for t in tris]),
    )
    tmp.replace(path)  # atomic: a killed run never leaves half a cache


def _load_cache(path: Path) -> list[o3d.geometry.TriangleMesh]:
    with np.load(path) as z:
        vs = np.split(z["vertices"], np.cumsum(z["v_count"])[:-1])
        ts = np.split(z["triangles"], np.cumsum(z["t_count"])[:-1])
    return [
        o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(t)) for v, t in zip(vs, ts)
    ]


def load_mesh_folder(path: str | Path) -> list[o3d.geometry.TriangleMesh]:
    """Every .off/.obj/.ply/.stl mesh in the folder (sorted by name), normalised like the
    library. Unreadable or empty files are skipped with a logged warning; InputError if the
    folder is missing or holds no readable mesh."""
    folder = Path(path)
    if not folder.is_dir():
        raise InputError(f"mesh folder {folder} does not exist or is not a folder")
    files = sorted(f for f in folder.iterdir() if f.is_file() and f.suffix.lower() in MESH_SUFFIXES)
    meshes, bad = [], []
    for f in files:
        try:
            meshes.append(read_mesh(f))
        except InputError as exc:
            log.warning("skipping %s", exc)
            bad.append(f.name)
    if not meshes:
        why = f" ({len(bad)} unreadable: {', '.join(bad[:3])})" if bad else ""
        raise InputError(f"no readable .off/.obj/.ply/.stl mesh in {folder}{why}")
    return meshes


def read_mesh(path: str | Path) -> o3d.geometry.TriangleMesh:
    """One mesh file, cleaned and normalised; InputError naming the file if it is unusable."""
    path = Path(path)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(str(path))
    v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    if len(t) == 0 or len(v) < 3:
        raise InputError(f"mesh file {path}: no triangles could be read")
    if not np.isfinite(v).all():
        raise InputError(f"mesh file {path}: non-finite vertex coordinates")
    if len(t) and (t.min() < 0 or t.max() >= len(v)):
        raise InputError(f"mesh file {path}: triangle indices out of range")
    mesh = clean_mesh(v, t)
    if len(mesh.triangles) == 0:
        raise InputError(f"mesh file {path}: only degenerate triangles")
    try:
        return normalise_mesh(mesh)
    except ValueError:
        raise InputError(f"mesh file {path}: zero extent") from None


# ---------------------------------------------------------------------------------------------
# Street scene (metres; x forward, y left, z up; sensor at the origin, 1.73 m above the road)
# ---------------------------------------------------------------------------------------------

SENSOR_HEIGHT = 1.73


def street_scene(seed: int, half_length: float = 60.0, voxel: float = 0.06) -> o3d.geometry.TriangleMesh:
    """A street for the LiDAR simulator, in metres, road top at z = -1.73 and the sensor's lane
    around y = 0: road with curbs and sidewalks, facades with recessed windows on both sides,
    parked cars, poles and trees, x in [-half_length, half_length]. Box-made parts are exact;
    cars, poles and trees are meshed per object at `voxel` metres (crowns at 1.5x)."""
    rng = np.random.default_rng(seed)
    x0, x1 = -half_length, half_length
    z_road = -SENSOR_HEIGHT
    centre = rng.uniform(-0.5, 0.5)  # sensor's lateral offset in its lane
    half_w = rng.uniform(4.0, 6.0)
    road = (centre - half_w, centre + half_w)
    sidewalk = rng.uniform(2.0, 4.0)
    curb_h = rng.uniform(0.1, 0.2)
    z_walk = z_road + curb_h
    boxes = [ground_boxes(x0, x1, road, sidewalk + 1.0, curb_h, z_road)]  # +1 m runs under the facades
    objects: list[o3d.geometry.TriangleMesh] = []

    for side in (1, -1):
        edge = road[1] if side > 0 else road[0]
        facade_y = edge + side * sidewalk
        # Buildings along x, with occasional alleys.
        x = x0 - rng.uniform(0, 10)
        while x < x1:
            length = rng.uniform(8, 25)
            depth = rng.uniform(6, 12)
            b = facade_boxes(rng, length, rng.uniform(6, 18), depth)
            b[:, :, 2] += z_walk
            b[:, 0, 2] = np.where(b[:, 0, 2] <= z_walk + 1e-9, z_road - 0.3, b[:, 0, 2])  # seal to the slab
            b[:, :, 0] += x
            if side < 0:  # mirror: facade faces +y
                b[:, :, 1] = -b[:, ::-1, 1].copy()
            b[:, :, 1] += facade_y
            boxes.append(b)
            x += length + (rng.uniform(2, 6) if rng.random() < 0.3 else 0.0)
        # Parked cars along the curb, inside the road.
        x = x0 + rng.uniform(0, 8)
        while x < x1 - 3:
            if rng.random() < 0.6:
                car = mesh_shape(car_shape(rng), voxel=voxel)
                v = np.asarray(car.vertices)
                half_wd = (v[:, 1].max() - v[:, 1].min()) / 2
                yaw = rng.normal(0, 0.04) + (np.pi if rng.random() < 0.5 else 0.0)
                y = edge - side * (half_wd + rng.uniform(0.15, 0.4))
                objects.append(transform_mesh(car, rot_axis("z", yaw), [x, y, z_road]))
                x += v[:, 0].max() - v[:, 0].min()
            x += rng.uniform(1.0, 6.0)
        # Poles near the curb and trees mid-sidewalk, at independent spacings.
        x = x0 + rng.uniform(0, 15)
        while x < x1:
            pole = mesh_shape(pole_shape(rng), voxel=voxel / 2)
            if side < 0:
                transform_mesh(pole, rot_axis("z", np.pi))
            objects.append(transform_mesh(pole, None, [x, edge + side * rng.uniform(0.4, 0.7), z_walk]))
            x += rng.uniform(12, 30)
        x = x0 + rng.uniform(0, 10)
        while x < x1:
            if rng.random() < 0.7:
                tree = mesh_shape(tree_shape(rng), voxel=voxel * 1.5)
                objects.append(transform_mesh(tree, None, [x, edge + side * sidewalk * rng.uniform(0.4, 0.6), z_walk]))
            x += rng.uniform(7, 16)
    return merge_meshes([boxes_mesh(np.concatenate(boxes))] + objects)
