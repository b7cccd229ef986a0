"""The scan path's numba kernels (issue 9): the networks' inference on the CPU (encode_points,
project_seeds), and the per-point / per-seed geometry of the stages around them (zipper
triangles, range-image neighbours, triangle tests, seed filling, grid seeds, output assembly),
each one parallel pass where numpy would make several passes over (N, 3) arrays.

Why numba: f_n and f_d are narrow (29-48-48-3 and 29-48-48-2) and run on a million seeds a scan.
In torch each layer and each elementwise step is a separate pass over (S, 32) arrays, so the
work is memory-bound (measured on this 2-core CPU: ~1.3 s a full scan, 5 GMAC/s). Here a block of
B seeds goes through gather -> frame -> offsets -> f_n -> W_r -> f_d -> c + n d in L1: the
per-seed geometry in scalar loops, every layer as one (B, in) @ (in, out) BLAS product (numba's
np.dot, ~65 GMAC/s here against ~13 for a dot product per seed and output). torch
(`pipeline.method.scan.net`) stays the reference, the training path and the CUDA path;
`tests/test_rangeimage.py` checks that both give the same points.

The two network kernels assume the shipped shapes: 2 hidden layers per MLP (ScanNetSpec's
defaults).
"""

from __future__ import annotations

import contextlib
import functools

import numpy as np
from numba import config, get_num_threads, njit, prange, set_num_threads

from pipeline.method.common import kernel_cache

kernel_cache.ensure()  # before the kernels are defined: where their cache is (read-only installs)

# OpenMP (libgomp, a declared system dependency): numba's TBB layer needs a newer TBB than the
# one open3d brings, and its default search warns about that on every first parallel call.
config.THREADING_LAYER = "omp"

SEED_BLOCK = 128  # seeds per block: rows of each layer's matrix product
POINT_BLOCK = 16  # input points per encoder block (x 8 neighbours = 128 rows)
ZERO = np.float32(0.0)  # ReLU's floor: a float32 literal keeps the loops in float32
PARALLEL_MIN_ITEMS = 1_000_000  # points / triangles / seeds below which a geometry kernel runs on one thread


@contextlib.contextmanager
def threads_for(items: int):
    """A context in which the kernels run on one thread when `items` (what the stage loops over:
    points, triangles, seeds) is below PARALLEL_MIN_ITEMS, else on all of numba's threads.
    A parallel region pays for waking its other threads, and on a loaded 2-core machine that
    outweighs a few milliseconds of work: a FOV scan's geometry stages (19k points, 212k seeds)
    measured 2-6x faster on one thread there (docs/benchmarks.md). The network kernels, tens of
    milliseconds a scan, keep all threads."""
    before = get_num_threads()
    if items < PARALLEL_MIN_ITEMS:
        set_num_threads(1)
    try:
        yield
    finally:
        set_num_threads(before)


def one_blas_thread():
    """A context in which BLAS runs on the calling thread only. Call the kernels inside it:
    numba's np.dot calls OpenBLAS, which runs a product above 262k multiply-adds (one 128-row
    block through a 64-wide layer) on threads of its own, and inside prange's threads that
    oversubscribes the cores (measured on a width-64 model: 2-20x slower, varying run to run)."""
    return _blas_controller().limit(limits=1, user_api="blas")


@functools.cache
def _blas_controller():
    """One ThreadpoolController for the process: `threadpool_limits` looks up the loaded
    libraries on every call (1.6 ms here, twice a scan), a controller once (0.03 ms a call after).
    Made after scipy's BLAS is loaded, the one numba's np.dot calls (scipy.linalg.cython_blas)."""
    import scipy.linalg.cython_blas  # noqa: F401
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


@njit(inline="always", fastmath=True)
def _add_bias_relu(h, b, m, relu=True):
    """h[:m] += b (then ReLU), h (B, out)."""
    for r in range(m):
        for o in range(h.shape[1]):
            v = h[r, o] + b[o]
            h[r, o] = max(v, ZERO) if relu else v


@njit(inline="always", fastmath=True)
def _ray_frame(p, fr):
    """fr (3, 3) rows e_r, e_az, e_up at point p (as pipeline.method.scan.net.ray_frame)."""
    nr = max(np.sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2]), 1e-12)
    fr[0, 0], fr[0, 1], fr[0, 2] = p[0] / nr, p[1] / nr, p[2] / nr
    na = max(np.sqrt(p[0] * p[0] + p[1] * p[1]), 1e-12)
    fr[1, 0], fr[1, 1], fr[1, 2] = -p[1] / na, p[0] / na, 0.0
    fr[2, 0] = fr[0, 1] * fr[1, 2] - fr[0, 2] * fr[1, 1]
    fr[2, 1] = fr[0, 2] * fr[1, 0] - fr[0, 0] * fr[1, 2]
    fr[2, 2] = fr[0, 0] * fr[1, 1] - fr[0, 1] * fr[1, 0]


@njit(parallel=True, fastmath=True, cache=True)
def encode_points(xyz, nb, W1, b1, W2, b2, Wo, bo, post):
    """Descriptors (N, F) of points xyz (N, 3) from their neighbours nb (N, K) (PointEncoder),
    times post (F, C): (N, C). Weights as `layers` gives them: W (in, out). post is what the
    seeds read of each point: both heads' descriptor rows of layer 1 (`head_layers`), so that
    this product is made once per point, not once per seed (an identity gives the descriptors)."""
    n, k = nb.shape
    h = W2.shape[1]
    out = np.empty((n, post.shape[1]), np.float32)
    rows = POINT_BLOCK * k
    for blk in prange((n + POINT_BLOCK - 1) // POINT_BLOCK):
        fr = np.empty((3, 3), np.float32)
        x = np.zeros((rows, 4), np.float32)  # per neighbour: offset (ray frame, / spacing), |offset|
        h1 = np.empty((rows, W1.shape[1]), np.float32)
        h2 = np.empty((rows, h), np.float32)
        pool = np.empty((POINT_BLOCK, 2 * h), np.float32)
        res = np.empty((POINT_BLOCK, Wo.shape[1]), np.float32)
        cols = np.empty((POINT_BLOCK, post.shape[1]), np.float32)
        p0 = blk * POINT_BLOCK
        m = min(POINT_BLOCK, n - p0)
        for l in range(m):
            p = xyz[p0 + l]
            _ray_frame(p, fr)
            ss = 0.0
            for j in range(k):
                q = xyz[nb[p0 + l, j]]
                d0, d1, d2 = q[0] - p[0], q[1] - p[1], q[2] - p[2]
                r = l * k + j
                for a in range(3):
                    x[r, a] = fr[a, 0] * d0 + fr[a, 1] * d1 + fr[a, 2] * d2
                ss += x[r, 0] ** 2 + x[r, 1] ** 2 + x[r, 2] ** 2
            scale = max(np.sqrt(ss / k), 1e-6)
            for r in range(l * k, (l + 1) * k):
                for a in range(3):
                    x[r, a] /= scale
                x[r, 3] = np.sqrt(x[r, 0] ** 2 + x[r, 1] ** 2 + x[r, 2] ** 2)
        np.dot(x, W1, h1)
        _add_bias_relu(h1, b1, m * k)
        np.dot(h1, W2, h2)
        # max || mean over the K neighbours of relu(h2 + b2), row by row (contiguous features)
        for l in range(m):
            for j in range(k):
                r = l * k + j
                for o in range(h):
                    v = max(h2[r, o] + b2[o], ZERO)
                    pool[l, o] = v if j == 0 else max(pool[l, o], v)
                    pool[l, h + o] = v if j == 0 else pool[l, h + o] + v
            for o in range(h):
                pool[l, h + o] /= k
        np.dot(pool, Wo, res)
        _add_bias_relu(res, bo, m, False)
        np.dot(res, post, cols)
        out[p0 : p0 + m] = cols[:m]
    return out


@njit(inline="always", fastmath=True)
def _first_layer(x, W1, pre, col, tri, bary, s0, m, b1, h1):
    """h1 = relu(x W1 + sum_v bary_v pre[corner_v, col:col + H] + b1): layer 1 of a head, whose
    descriptor rows were applied per input point (encode_points' post) and are mixed here."""
    np.dot(x, W1, h1)
    for r in range(m):
        w0, w1, w2 = bary[s0 + r, 0], bary[s0 + r, 1], bary[s0 + r, 2]
        p0, p1, p2 = pre[tri[s0 + r, 0]], pre[tri[s0 + r, 1]], pre[tri[s0 + r, 2]]
        for o in range(h1.shape[1]):
            v = h1[r, o] + b1[o] + w0 * p0[col + o] + w1 * p1[col + o] + w2 * p2[col + o]
            h1[r, o] = max(v, ZERO)


@njit(inline="always", fastmath=True)
def _seed_input(xyz, tri, bary, s_i, r, seed, fr, off, x, scale):
    """Row r of a block's f_n input for seed s_i: its corners' offsets from the seed (largest
    weight first) in the seed's ray frame fr[r] / their RMS s, the sorted weights and log s;
    seed[r] = the seed (metres), scale[r] = s. off (3, 3) is scratch."""
    # corners by weight, largest first (a 3-element sort, stable like torch's)
    o0, o1, o2 = 0, 1, 2
    if bary[s_i, o0] < bary[s_i, o1]:
        o0, o1 = o1, o0
    if bary[s_i, o1] < bary[s_i, o2]:
        o1, o2 = o2, o1
    if bary[s_i, o0] < bary[s_i, o1]:
        o0, o1 = o1, o0
    for a in range(3):
        seed[r, a] = (
            bary[s_i, 0] * xyz[tri[s_i, 0], a] + bary[s_i, 1] * xyz[tri[s_i, 1], a] + bary[s_i, 2] * xyz[tri[s_i, 2], a]
        )
    _ray_frame(seed[r], fr[r])
    ss = ZERO
    for v, ov in enumerate((o0, o1, o2)):
        q = xyz[tri[s_i, ov]]
        d0, d1, d2 = q[0] - seed[r, 0], q[1] - seed[r, 1], q[2] - seed[r, 2]
        for a in range(3):
            off[v, a] = fr[r, a, 0] * d0 + fr[r, a, 1] * d1 + fr[r, a, 2] * d2
            ss += off[v, a] ** 2
        x[r, 9 + v] = bary[s_i, ov]
    s = max(np.sqrt(ss / np.float32(3.0)), np.float32(1e-6))  # float32 sqrt and log: cheaper
    scale[r] = s
    inv = np.float32(1.0) / s
    for v in range(3):
        for a in range(3):
            x[r, 3 * v + a] = off[v, a] * inv
    x[r, 12] = np.log(s)


@njit(inline="always", fastmath=True)
def _rotate_by_normal(nv, nb3, x, r):
    """f_n's output row r (+ bias nb3) normalised in place to n, and row r's three corner
    offsets of x rotated by W_r (rows n, b1, b2: n -> (1, 0, 0)), f_d's input."""
    n0, n1, n2 = nv[r, 0] + nb3[0], nv[r, 1] + nb3[1], nv[r, 2] + nb3[2]
    nn = max(np.sqrt(n0 * n0 + n1 * n1 + n2 * n2), 1e-12)
    n0, n1, n2 = n0 / nn, n1 / nn, n2 / nn
    nv[r, 0], nv[r, 1], nv[r, 2] = n0, n1, n2
    # W_r rows (n, b1, b2): Duff et al.'s basis, as pipeline.method.scan.net.normal_frame
    sign = 1.0 if n2 >= 0 else -1.0
    aa = -1.0 / (sign + n2)
    bb = n0 * n1 * aa
    r10, r11, r12 = 1.0 + sign * n0 * n0 * aa, sign * bb, -sign * n0
    r20, r21, r22 = bb, sign + n1 * n1 * aa, -n1
    for v in range(3):
        p0, p1, p2 = x[r, 3 * v], x[r, 3 * v + 1], x[r, 3 * v + 2]
        x[r, 3 * v] = n0 * p0 + n1 * p1 + n2 * p2
        x[r, 3 * v + 1] = r10 * p0 + r11 * p1 + r12 * p2
        x[r, 3 * v + 2] = r20 * p0 + r21 * p1 + r22 * p2


@njit(parallel=True, fastmath=True, cache=True)
def project_seeds(xyz, pre, tri, bary, n_w, d_w):
    """Projected points (S, 3) and expected residual errors (S,) metres of seeds on triangles
    tri (S, 3) with weights bary (S, 3) (ScanNet.heads plus the seed inputs). pre (N, 2H): encode_points of the
    scan with post = both heads' descriptor rows (f_n's H columns, then f_d's); n_w / d_w: the f_n / f_d layers as `head_layers` gives them."""
    S = tri.shape[0]
    nW1, nb1, nW2, nb2, nW3, nb3 = n_w
    dW1, db1, dW2, db2, dW3, db3 = d_w
    H = nW1.shape[1]
    out = np.empty((S, 3), np.float32)
    error = np.empty(S, np.float32)
    for blk in prange((S + SEED_BLOCK - 1) // SEED_BLOCK):
        x = np.zeros((SEED_BLOCK, 13), np.float32)  # offsets (9), sorted bary (3), log s
        h1 = np.empty((SEED_BLOCK, H), np.float32)
        h2 = np.empty((SEED_BLOCK, nW2.shape[1]), np.float32)
        nv = np.empty((SEED_BLOCK, 3), np.float32)
        dv = np.empty((SEED_BLOCK, 2), np.float32)
        fr = np.empty((SEED_BLOCK, 3, 3), np.float32)
        seed = np.empty((SEED_BLOCK, 3), np.float32)
        scale = np.empty(SEED_BLOCK, np.float32)
        off = np.empty((3, 3), np.float32)
        s0 = blk * SEED_BLOCK
        m = min(SEED_BLOCK, S - s0)
        for r in range(m):
            _seed_input(xyz, tri, bary, s0 + r, r, seed, fr, off, x, scale)
        # f_n (the descriptor is a bary-weighted mean, so its layer-1 term is too)
        _first_layer(x, nW1, pre, 0, tri, bary, s0, m, nb1, h1)
        np.dot(h1, nW2, h2)
        _add_bias_relu(h2, nb2, m)
        np.dot(h2, nW3, nv)
        for r in range(m):
            _rotate_by_normal(nv, nb3, x, r)
        # f_d on the offsets rotated by W_r
        _first_layer(x, dW1, pre, H, tri, bary, s0, m, db1, h1)
        np.dot(h1, dW2, h2)
        _add_bias_relu(h2, db2, m)
        np.dot(h2, dW3, dv)
        for r in range(m):
            s_i = s0 + r
            step = (dv[r, 0] + db3[0]) * scale[r]
            for a in range(3):
                out[s_i, a] = (
                    seed[r, a] + (nv[r, 0] * fr[r, 0, a] + nv[r, 1] * fr[r, 1, a] + nv[r, 2] * fr[r, 2, a]) * step
                )
            error[s_i] = (dv[r, 1] + db3[1]) * scale[r]  # units of s -> metres
    return out, error


def layers(seq) -> tuple:
    """(W1, b1, W2, b2, W3, b3) float32 arrays, W as (in, out), of an MLP of 2 hidden layers and
    its output layer (an f_n / f_d head, or the encoder's MLP and output layer)."""
    import torch

    lin = [m for m in seq.modules() if isinstance(m, torch.nn.Linear)]
    if len(lin) != 3:
        raise ValueError(f"the numba kernels take 2 hidden layers, this head has {len(lin) - 1}")
    out = []
    for m in lin:
        out += [
            np.ascontiguousarray(m.weight.detach().cpu().numpy().T, np.float32),
            np.ascontiguousarray(m.bias.detach().cpu().numpy(), np.float32),
        ]
    return tuple(out)


def head_layers(seq, feature: int) -> tuple[tuple, np.ndarray]:
    """A head's `layers` with layer 1 split: (layers without the descriptor rows of W1, those rows
    (feature, H)). The descriptor part is applied once per input point, not once per seed."""
    W1, *rest = layers(seq)
    return (np.ascontiguousarray(W1[feature:]), *rest), np.ascontiguousarray(W1[:feature])


@njit(parallel=True, fastmath=True, cache=True)
def triangle_keep(
    xyz, rng, az, el, T, along, ring_step, gap_factor, gap_metres, sin_graze, sin_graze_ground, cos_ground
):
    """(K,) bool: the surface tests of pipeline.method.scan.seeds.surface_triangles, one pass per triangle.
    along (K,) the along-ring azimuth step of the triangle's rings, ring_step the typical
    elevation step between rings (rad); sin_* the sines of the grazing limits."""
    K = T.shape[0]
    keep = np.empty(K, np.bool_)
    for t in prange(K):
        i, j, k = T[t, 0], T[t, 1], T[t, 2]
        ri, rj, rk = max(rng[i], 1e-9), max(rng[j], 1e-9), max(rng[k], 1e-9)
        r_mean = (ri + rj + rk) / 3
        # extents in azimuth (wrapped) and elevation
        a0 = az[i]
        da1 = (az[j] - a0 + np.pi) % (2 * np.pi) - np.pi
        da2 = (az[k] - a0 + np.pi) % (2 * np.pi) - np.pi
        az_ext = max(0.0, da1, da2) - min(0.0, da1, da2)
        el_ext = max(el[i], el[j], el[k]) - min(el[i], el[j], el[k])
        ok = az_ext <= max(gap_factor * along[t], gap_metres / r_mean) and el_ext <= gap_factor * ring_step
        e1 = (xyz[j, 0] - xyz[i, 0], xyz[j, 1] - xyz[i, 1], xyz[j, 2] - xyz[i, 2])
        e2 = (xyz[k, 0] - xyz[i, 0], xyz[k, 1] - xyz[i, 1], xyz[k, 2] - xyz[i, 2])
        n0 = e1[1] * e2[2] - e1[2] * e2[1]
        n1 = e1[2] * e2[0] - e1[0] * e2[2]
        n2 = e1[0] * e2[1] - e1[1] * e2[0]
        nl = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        if nl <= 0 or not ok:
            keep[t] = False
            continue
        n0, n1, n2 = n0 / nl, n1 / nl, n2 / nl
        g = 1.0
        for v, r in ((i, ri), (j, rj), (k, rk)):
            g = min(g, abs(n0 * xyz[v, 0] + n1 * xyz[v, 1] + n2 * xyz[v, 2]) / r)
        limit = sin_graze_ground if abs(n2) >= cos_ground else sin_graze
        keep[t] = g >= limit
    return keep


@njit(parallel=True, fastmath=True, cache=True)
def fill_seeds(xyz, T, first, per, start, shift, u, unit, r2a, r2b):
    """Seeds of pipeline.method.scan.seeds.triangle_seeds: ranks first[t] .. per[t] - 1 of triangle t's
    sequence, written from start[t]: tri (S,), corners (S, 3) int64, bary (S, 3), key (S,),
    xyz (S, 3) float32; key = (rank + u) / unit[t]."""
    n = per - first
    S = start[-1] + n[-1] if len(per) else 0
    corners = np.empty((S, 3), np.int64)
    tri = np.empty(S, np.int64)
    bary = np.empty((S, 3), np.float32)
    key = np.empty(S, np.float32)
    out = np.empty((S, 3), np.float32)
    for t in prange(len(per)):
        for j in range(first[t], per[t]):
            s = start[t] + j - first[t]
            a = (shift[t, 0] + j * r2a) % 1.0
            b = (shift[t, 1] + j * r2b) % 1.0
            if a + b > 1:
                a, b = 1 - a, 1 - b
            w = (1 - a - b, a, b)
            tri[s] = t
            for v in range(3):
                corners[s, v] = T[t, v]
                bary[s, v] = w[v]
            for c in range(3):
                out[s, c] = w[0] * xyz[T[t, 0], c] + w[1] * xyz[T[t, 1], c] + w[2] * xyz[T[t, 2], c]
            key[s] = (j + u[t]) / max(unit[t], 1e-12)
    return tri, corners, bary, key, out


@njit(inline="always", fastmath=True)
def _ray_plane(A, B, C, u0, u1, u2):
    """(range, hit) where the ray (u0, u1, u2) unit from the sensor meets the plane of the
    points A, B, C (3,): no hit for a degenerate triangle or a ray parallel to it."""
    e10, e11, e12 = B[0] - A[0], B[1] - A[1], B[2] - A[2]
    e20, e21, e22 = C[0] - A[0], C[1] - A[1], C[2] - A[2]
    n0, n1, n2 = e11 * e22 - e12 * e21, e12 * e20 - e10 * e22, e10 * e21 - e11 * e20
    den = n0 * u0 + n1 * u1 + n2 * u2
    if abs(den) <= 1e-12 * max(np.sqrt(n0 * n0 + n1 * n1 + n2 * n2), 1e-300):
        return 0.0, False
    return (n0 * A[0] + n1 * A[1] + n2 * A[2]) / den, True


@njit(inline="always", fastmath=True)
def _bary_on_ray(A, B, C, u0, u1, u2):
    """Barycentric weights on triangle A, B, C of the point where the ray meets its plane,
    clamped into the triangle; (1, 0, 0) for a degenerate triangle or a parallel ray."""
    rho, hit = _ray_plane(A, B, C, u0, u1, u2)
    if not hit:
        return 1.0, 0.0, 0.0
    v00, v01, v02 = B[0] - A[0], B[1] - A[1], B[2] - A[2]
    v10, v11, v12 = C[0] - A[0], C[1] - A[1], C[2] - A[2]
    v20, v21, v22 = rho * u0 - A[0], rho * u1 - A[1], rho * u2 - A[2]
    d00 = v00 * v00 + v01 * v01 + v02 * v02
    d01 = v00 * v10 + v01 * v11 + v02 * v12
    d11 = v10 * v10 + v11 * v11 + v12 * v12
    d20 = v20 * v00 + v21 * v01 + v22 * v02
    d21 = v20 * v10 + v21 * v11 + v22 * v12
    det = d00 * d11 - d01 * d01
    if det <= 1e-12:
        return 1.0, 0.0, 0.0
    wb, wc = (d11 * d20 - d01 * d21) / det, (d00 * d21 - d01 * d20) / det
    wa = max(1.0 - wb - wc, 0.0)
    wb, wc = max(wb, 0.0), max(wc, 0.0)
    total = wa + wb + wc
    if total <= 0:
        return 1.0, 0.0, 0.0
    return wa / total, wb / total, wc / total


@njit(parallel=True, fastmath=True, cache=True)
def grid_fill(xyz, rng, az, el0, gap, pts, other, present, back, back_present, copy_all, beams, max_change):
    """The seeds of pipeline.method.scan.grid._spawn, beams per point pts[m] (M,), point-major:
    virtual beam b at elevation el0[m] + (b + 1) / (beams + 1) gap[m] (rad) and azimuth az[pts[m]];
    on the chord of (pts[m], other[m]) where present[m], else a hole: on the plane of
    (pts[m], back[m]) if back_present[m] and within max_change x of p's range, else (and
    wherever copy_all[m]) at p's range. Returns tri (S, 3) int64, bary (S, 3) float32, ray,
    start (S, 3) float64, hole, copied (S,) bool (copied: a hole without a usable plane)."""
    M = len(pts)
    S = M * beams
    tri = np.empty((S, 3), np.int64)
    bary = np.empty((S, 3), np.float32)
    ray = np.empty((S, 3))
    start = np.empty((S, 3))
    hole = np.empty(S, np.bool_)
    copied = np.empty(S, np.bool_)
    for m in prange(M):
        p, a, b = pts[m], other[m, 0], other[m, 1]
        ca, sa = np.cos(az[p]), np.sin(az[p])
        for k in range(beams):
            s = m * beams + k
            e = el0[m] + (k + 1) / (beams + 1) * gap[m]
            u0, u1, u2 = np.cos(e) * ca, np.cos(e) * sa, np.sin(e)
            ray[s, 0], ray[s, 1], ray[s, 2] = u0, u1, u2
            tri[s, 0], tri[s, 1], tri[s, 2] = p, a, b
            if present[m]:
                w0, w1, w2 = _bary_on_ray(xyz[p], xyz[a], xyz[b], u0, u1, u2)
                for c in range(3):
                    start[s, c] = w0 * xyz[p, c] + w1 * xyz[a, c] + w2 * xyz[b, c]
                bary[s, 0], bary[s, 1], bary[s, 2] = w0, w1, w2
                hole[s], copied[s] = False, False
                continue
            bary[s, 0], bary[s, 1], bary[s, 2] = 1.0, 0.0, 0.0
            own = rng[p]
            rho, ok = _ray_plane(xyz[p], xyz[back[m, 0]], xyz[back[m, 1]], u0, u1, u2)
            ok = ok and back_present[m] and own / max_change < rho < own * max_change
            use = rho if ok and not copy_all[m] else own
            start[s, 0], start[s, 1], start[s, 2] = u0 * use, u1 * use, u2 * use
            hole[s], copied[s] = True, not ok and not copy_all[m]
    return tri, bary, ray, start, hole, copied


@njit(parallel=True, cache=True)
def zipper_triangles(order, az, start, pairs, offset):
    """The zipper triangles of pipeline.method.scan.rangeimage.candidate_triangles, every strip at once:
    strip q lies between rings pairs[q] and pairs[q] + 1, whose points are order[start[k] :
    start[k + 1]] sorted by azimuth az (rad, [0, 2 pi)), both closed circles; it fills rows
    offset[q] : offset[q + 1] of the (T, 3) int64 result. Each step advances the ring whose next
    point comes first (ring k on ties) and emits (current of k, newly reached point or current of
    k + 1, ...) as the sorted-events form of the zipper did."""
    T = np.empty((offset[-1], 3), np.int64)
    for q in prange(len(pairs)):
        a0, b0 = start[pairs[q]], start[pairs[q] + 1]
        na, nb = b0 - a0, start[pairs[q] + 2] - b0
        i, j, t = 0, 0, offset[q]
        while i < na or j < nb:
            ea = (az[a0 + i + 1] if i + 1 < na else az[a0] + 2 * np.pi) if i < na else np.inf
            eb = (az[b0 + j + 1] if j + 1 < nb else az[b0] + 2 * np.pi) if j < nb else np.inf
            cur_a, cur_b = order[a0 + i % na], order[b0 + j % nb]
            if ea <= eb:
                T[t, 0], T[t, 1], T[t, 2] = cur_a, order[a0 + (i + 1) % na], cur_b
                i += 1
            else:
                T[t, 0], T[t, 1], T[t, 2] = cur_a, order[b0 + (j + 1) % nb], cur_b
                j += 1
            t += 1
    return T


@njit(parallel=True, cache=True)
def range_neighbours(order, ring, azimuth, start):
    """(N, 8) int64 range-image neighbours (pipeline.method.scan.rangeimage.range_neighbours): for each
    point, the points 2 and 1 before and 1 and 2 after it along its ring (clamped at the ring's
    ends), then the two azimuth-nearest points (the ones just before and at its azimuth, clamped)
    of the ring above and of the ring below, the point itself where that ring is absent or empty.
    order (N,): the points sorted by (ring, azimuth); start (R + 1,): where each ring begins in it."""
    n = len(order)
    count = len(start) - 1
    az_s = azimuth[order]
    nb = np.empty((n, 8), np.int64)
    for q in prange(n):
        p = order[q]
        r = ring[p]
        lo, hi = start[r], start[r + 1] - 1
        for c, d in enumerate((-2, -1, 1, 2)):
            nb[p, c] = order[min(max(q + d, lo), hi)]
        for side in range(2):
            other = r - 1 if side == 0 else r + 1
            if other < 0 or other >= count or start[other + 1] <= start[other]:
                nb[p, 4 + 2 * side] = p
                nb[p, 5 + 2 * side] = p
                continue
            olo, ohi = start[other], start[other + 1] - 1
            j = olo + np.searchsorted(az_s[olo : ohi + 1], azimuth[p])
            nb[p, 4 + 2 * side] = order[min(max(j - 1, olo), ohi)]
            nb[p, 5 + 2 * side] = order[min(max(j, olo), ohi)]
    return nb


@njit(parallel=True, cache=True)
def assemble(pts, projected, chosen, corners, bary):
    """(n + M, 4) float32 output: the input pts (n, 4) (x, y, z, reflectance), then the M chosen
    seeds' projections projected[chosen] (S, 3) with the barycentric reflectance of their
    triangle's corners (S, 3) (weights bary (S, 3)), in one pass."""
    n, m = len(pts), len(chosen)
    out = np.empty((n + m, 4), np.float32)
    for i in prange(n):
        for c in range(4):
            out[i, c] = pts[i, c]
    for k in prange(m):
        s = chosen[k]
        for c in range(3):
            out[n + k, c] = projected[s, c]
        out[n + k, 3] = (
            bary[s, 0] * pts[corners[s, 0], 3] + bary[s, 1] * pts[corners[s, 1], 3] + bary[s, 2] * pts[corners[s, 2], 3]
        )
    return out


@njit(fastmath=True, cache=True)
def _column_pair(col, C, wrap):
    """The two columns around fractional column col of a C-column image (wrapping for 360
    degrees, else clamped) and the weight of the second."""
    jf = np.floor(col)
    wc = min(max(col - jf, 0.0), 1.0)
    j0, j1 = int(jf), int(jf) + 1
    if wrap:
        return j0 % C, j1 % C, wc
    return min(max(j0, 0), C - 1), min(max(j1, 0), C - 1), wc


@njit(fastmath=True, cache=True)
def _context_place(x, y, z, el_img, logr, valid, width, col0, wrap):
    """One ray's place in a scan-context image (pipeline.method.scan.context.ContextImage):
    (fractional row, fractional column, chord log range / 10 m, 1 if the chord had a return).

    The column comes from the azimuth (pixel j's centre at j). The row from the elevation
    between the two rings' own elevations at that column (el_img (R, C) rad, each pixel's,
    lerped between the two columns): KITTI's rings wander +-0.7 deg along azimuth, more than
    the gap between rings, so one elevation per ring would misplace a ray by rings. The chord:
    the range where the ray meets the segment between the two rings' returns in its vertical
    plane (what the zipper triangles interpolate), else the one ring's range, lerped over the
    columns."""
    R, C = el_img.shape
    two_pi = 2.0 * np.pi
    h = np.sqrt(x * x + y * y)
    el = np.arctan2(z, h)
    col = (np.arctan2(y, x) % two_pi) * (width / two_pi) - col0
    col = col % width
    if not wrap and col > (width + C) / 2:
        col -= width  # before the crop's first column
    col -= 0.5
    j0, j1, wc = _column_pair(col, C, wrap)
    # rows: the last ring at or above the ray (descending elevations, binary search)
    e_first = el_img[0, j0] * (1.0 - wc) + el_img[0, j1] * wc
    e_last = el_img[R - 1, j0] * (1.0 - wc) + el_img[R - 1, j1] * wc
    if R == 1:
        return 0.0, col, logr[0, j0] * (1.0 - wc) + logr[0, j1] * wc, 1.0
    if el >= e_first:
        lo = -1
    elif el < e_last:
        lo = R - 1
    else:
        lo, hi = 0, R - 1
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if el_img[mid, j0] * (1.0 - wc) + el_img[mid, j1] * wc >= el:
                lo = mid
            else:
                hi = mid
    a, b = max(lo, 0), min(lo + 1, R - 1)
    ea = el_img[a, j0] * (1.0 - wc) + el_img[a, j1] * wc
    eb = el_img[b, j0] * (1.0 - wc) + el_img[b, j1] * wc
    if lo == -1:  # above the top ring, one of its gaps per row
        row = -(el - ea) / max(ea - el_img[1, j0] * (1.0 - wc) - el_img[1, j1] * wc, 1e-6)
    elif lo == R - 1:  # below the bottom ring
        row = R - 1 + (ea - el) / max(el_img[R - 2, j0] * (1.0 - wc) + el_img[R - 2, j1] * wc - ea, 1e-6)
    else:
        row = lo + min(max((ea - el) / max(ea - eb, 1e-9), 0.0), 1.0)
    ce, se = np.cos(el), np.sin(el)
    total, weight = 0.0, 0.0
    for j, w in ((j0, 1.0 - wc), (j1, wc)):
        va, vb = valid[a, j] and lo >= 0, valid[b, j] and lo < R - 1
        if va and vb:
            ra, rb = np.exp(logr[a, j]), np.exp(logr[b, j])
            pax, pay = ra * np.cos(el_img[a, j]), ra * np.sin(el_img[a, j])
            dx, dy = rb * np.cos(el_img[b, j]) - pax, rb * np.sin(el_img[b, j]) - pay
            den = ce * dy - se * dx
            r = (pax * dy - pay * dx) / den if abs(den) > 1e-12 else 0.0
            lr = np.log(r) if r > 0.0 and r < 4.0 * max(ra, rb) else (logr[a, j] + logr[b, j]) / 2
        elif va or vb or valid[a, j] or valid[b, j]:
            k = a if valid[a, j] and (va or not vb) else b
            lr = logr[k, j]
        else:
            continue
        total += w * lr
        weight += w
    if weight > 0.0:
        return row, col, total / weight, 1.0
    return row, col, 0.0, 0.0


@njit(parallel=True, cache=True)
def context_places(rays, el_img, logr, valid, width, col0, wrap):
    """_context_place of every ray (S, 3) -> row, column, chord log range (S,) float32 and has
    (S,) bool (a return in the four pixels around it)."""
    S = rays.shape[0]
    row, col, base = np.empty(S, np.float32), np.empty(S, np.float32), np.empty(S, np.float32)
    has = np.empty(S, np.bool_)
    for i in prange(S):
        r, c, b, h = _context_place(
            np.float64(rays[i, 0]),
            np.float64(rays[i, 1]),
            np.float64(rays[i, 2]),
            el_img,
            logr,
            valid,
            width,
            col0,
            wrap,
        )
        row[i], col[i], base[i], has[i] = r, c, b, h > 0.0
    return row, col, base, has


@njit(parallel=True, fastmath=True, cache=True)
def context_query(seeds, el_img, logr, valid, width, col0, wrap, grid, sub_rows):
    """The scene-context model's answer at every seed (pipeline.method.scan.context, one pass):
    seeds (S, 3) float32 metres; the image (ContextImage: el_img, logr (R, C), valid, azimuth bins
    of width over 360 deg from col0, wrap for 360 deg); grid (G, C, 3) float32 sub-row grid
    (log range residual over the chord, return log-odds, log error / m).
    -> (S, 3) float32 points on the seeds' rays at the predicted range, (S,) float32 expected
    error, metres (inf where no return is expected). The arithmetic of ContextNet.lookup
    (tests/test_scan_context.py checks both agree)."""
    S, G, C = seeds.shape[0], grid.shape[0], grid.shape[1]
    out = np.empty((S, 3), np.float32)
    err = np.empty(S, np.float32)
    for i in prange(S):
        x, y, z = np.float64(seeds[i, 0]), np.float64(seeds[i, 1]), np.float64(seeds[i, 2])
        row, col, base, _ = _context_place(x, y, z, el_img, logr, valid, width, col0, wrap)
        u = (row + 1.0) * sub_rows - 0.5
        s0 = min(max(np.floor(u), 0.0), G - 2.0)
        wu = min(max(u - s0, 0.0), 1.0)
        j0, j1, wc = _column_pair(col, C, wrap)
        a = int(s0)
        v = np.zeros(3)
        for k in range(3):
            t = grid[a, j0, k] * (1.0 - wc) + grid[a, j1, k] * wc
            b = grid[a + 1, j0, k] * (1.0 - wc) + grid[a + 1, j1, k] * wc
            v[k] = t * (1.0 - wu) + b * wu
        scale = np.exp(base + v[0] + np.log(10.0)) / max(np.sqrt(x * x + y * y + z * z), 1e-9)
        out[i, 0], out[i, 1], out[i, 2] = x * scale, y * scale, z * scale
        err[i] = np.exp(v[2]) if v[1] >= 0.0 else np.inf
    return out, err
