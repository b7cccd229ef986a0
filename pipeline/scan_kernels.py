"""The scan networks' inference on the CPU as two fused numba kernels (issue 9).

Why numba: f_n and f_d are narrow (29-32-32-3 and 29-32-32-2) and run on a million seeds a scan.
In torch each layer and each elementwise step is a separate pass over (S, 32) arrays, so the
work is memory-bound (measured on this 2-core CPU: ~1.3 s a full scan, 5 GMAC/s). Here each
seed goes through gather -> frame -> offsets -> f_n -> W_r -> f_d -> c + n d in registers and
L1, one pass over its inputs. torch (`pipeline.scan_net`) stays the reference, the training
path and the CUDA path; `tests/test_rangeimage.py` checks that both give the same points.

Both kernels assume the shipped shapes: 2 hidden layers per MLP (ScanNetSpec's defaults).
"""

from __future__ import annotations

import numpy as np
from numba import config, njit, prange

# OpenMP (libgomp, a declared system dependency): numba's TBB layer needs a newer TBB than the
# one open3d brings, and its default search warns about that on every first parallel call.
config.THREADING_LAYER = "omp"

CHUNK = 2048          # seeds (or points) per parallel work item; scratch arrays are per chunk


@njit(inline="always", fastmath=True)
def _dense(x, W, b, out, relu):
    """out = W x + b (ReLU if relu), W (out, in): one dot product in a register per output."""
    for o in range(W.shape[0]):
        acc = b[o]
        for i in range(W.shape[1]):
            acc += W[o, i] * x[i]
        out[o] = max(acc, 0.0) if relu else acc


@njit(inline="always", fastmath=True)
def _mlp2(x, W1, b1, W2, b2, W3, b3, h1, h2, out):
    """out = W3 relu(W2 relu(W1 x + b1) + b2) + b3, in the scratch rows h1, h2."""
    _dense(x, W1, b1, h1, True)
    _dense(h1, W2, b2, h2, True)
    _dense(h2, W3, b3, out, False)


@njit(inline="always", fastmath=True)
def _ray_frame(p, fr):
    """fr (3, 3) rows e_r, e_az, e_up at point p (as pipeline.scan_net.ray_frame)."""
    nr = max(np.sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2]), 1e-12)
    fr[0, 0], fr[0, 1], fr[0, 2] = p[0] / nr, p[1] / nr, p[2] / nr
    na = max(np.sqrt(p[0] * p[0] + p[1] * p[1]), 1e-12)
    fr[1, 0], fr[1, 1], fr[1, 2] = -p[1] / na, p[0] / na, 0.0
    fr[2, 0] = fr[0, 1] * fr[1, 2] - fr[0, 2] * fr[1, 1]
    fr[2, 1] = fr[0, 2] * fr[1, 0] - fr[0, 0] * fr[1, 2]
    fr[2, 2] = fr[0, 0] * fr[1, 1] - fr[0, 1] * fr[1, 0]


@njit(parallel=True, fastmath=True, cache=True)
def encode_points(xyz, nb, W1, b1, W2, b2, Wo, bo):
    """Descriptors (N, F) of points xyz (N, 3) from their neighbours nb (N, K) (PointEncoder)."""
    n, k = nb.shape
    h = W2.shape[0]
    out = np.empty((n, Wo.shape[0]), np.float32)
    for c in prange((n + CHUNK - 1) // CHUNK):
        fr = np.empty((3, 3), np.float32)
        off = np.empty((k, 4), np.float32)
        h1 = np.empty(W1.shape[0], np.float32)
        h2 = np.empty(h, np.float32)
        pool = np.empty(2 * h, np.float32)
        for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
            p = xyz[i]
            _ray_frame(p, fr)
            ss = 0.0
            for j in range(k):
                q = xyz[nb[i, j]]
                d0, d1, d2 = q[0] - p[0], q[1] - p[1], q[2] - p[2]
                for a in range(3):
                    off[j, a] = fr[a, 0] * d0 + fr[a, 1] * d1 + fr[a, 2] * d2
                ss += off[j, 0] ** 2 + off[j, 1] ** 2 + off[j, 2] ** 2
            scale = max(np.sqrt(ss / k), 1e-6)
            for o in range(h):
                pool[o] = -np.inf
                pool[h + o] = 0.0
            for j in range(k):
                for a in range(3):
                    off[j, a] /= scale
                off[j, 3] = np.sqrt(off[j, 0] ** 2 + off[j, 1] ** 2 + off[j, 2] ** 2)
                _dense(off[j], W1, b1, h1, True)
                _dense(h1, W2, b2, h2, True)
                for o in range(h):
                    pool[o] = max(pool[o], h2[o])
                    pool[h + o] += h2[o] / k
            _dense(pool, Wo, bo, out[i], False)
    return out


@njit(parallel=True, fastmath=True, cache=True)
def project_seeds(xyz, feats, tri, bary, n_w, d_w):
    """Projected points (S, 3) and expected residual errors (S,) of seeds on triangles tri (S, 3) with
    weights bary (S, 3) (ScanNet.heads plus the seed inputs). n_w / d_w: the f_n / f_d layers
    (W1, b1, W2, b2, W3, b3)."""
    S = tri.shape[0]
    F = feats.shape[1]
    out = np.empty((S, 3), np.float32)
    error = np.empty(S, np.float32)
    nW1, nb1, nW2, nb2, nW3, nb3 = n_w
    dW1, db1, dW2, db2, dW3, db3 = d_w
    for c in prange((S + CHUNK - 1) // CHUNK):
        fr = np.empty((3, 3), np.float32)
        off = np.empty((3, 3), np.float32)
        x = np.empty(F + 13, np.float32)
        h1 = np.empty(nW1.shape[0], np.float32)
        h2 = np.empty(nW2.shape[0], np.float32)
        nv = np.empty(3, np.float32)
        dv = np.empty(2, np.float32)
        order = np.empty(3, np.int64)
        seed = np.empty(3, np.float32)
        for s_i in range(c * CHUNK, min(S, (c + 1) * CHUNK)):
            # corners by weight, largest first (a 3-element sort, stable like torch's)
            order[0], order[1], order[2] = 0, 1, 2
            for a in range(2):
                for b in range(2 - a):
                    if bary[s_i, order[b]] < bary[s_i, order[b + 1]]:
                        order[b], order[b + 1] = order[b + 1], order[b]
            seed[0], seed[1], seed[2] = 0.0, 0.0, 0.0
            for v in range(3):
                w = bary[s_i, v]
                for a in range(3):
                    seed[a] += w * xyz[tri[s_i, v], a]
            _ray_frame(seed, fr)
            ss = 0.0
            for v in range(3):
                q = xyz[tri[s_i, order[v]]]
                d0, d1, d2 = q[0] - seed[0], q[1] - seed[1], q[2] - seed[2]
                for a in range(3):
                    off[v, a] = fr[a, 0] * d0 + fr[a, 1] * d1 + fr[a, 2] * d2
                    ss += off[v, a] ** 2
            s = max(np.sqrt(ss / 3), 1e-6)
            for f in range(F):
                acc = 0.0
                for v in range(3):
                    acc += bary[s_i, order[v]] * feats[tri[s_i, order[v]], f]
                x[f] = acc
            for v in range(3):
                for a in range(3):
                    off[v, a] /= s
                    x[F + 3 * v + a] = off[v, a]
                x[F + 9 + v] = bary[s_i, order[v]]
            x[F + 12] = np.log(s)
            _mlp2(x, nW1, nb1, nW2, nb2, nW3, nb3, h1, h2, nv)
            nn = max(np.sqrt(nv[0] ** 2 + nv[1] ** 2 + nv[2] ** 2), 1e-12)
            n0, n1, n2 = nv[0] / nn, nv[1] / nn, nv[2] / nn
            # W_r rows (n, b1, b2): Duff et al.'s basis, as pipeline.scan_net.normal_frame
            sign = 1.0 if n2 >= 0 else -1.0
            aa = -1.0 / (sign + n2)
            bb = n0 * n1 * aa
            r1 = (1.0 + sign * n0 * n0 * aa, sign * bb, -sign * n0)
            r2 = (bb, sign + n1 * n1 * aa, -n1)
            for v in range(3):
                o0, o1, o2 = off[v, 0], off[v, 1], off[v, 2]
                x[F + 3 * v] = n0 * o0 + n1 * o1 + n2 * o2
                x[F + 3 * v + 1] = r1[0] * o0 + r1[1] * o1 + r1[2] * o2
                x[F + 3 * v + 2] = r2[0] * o0 + r2[1] * o1 + r2[2] * o2
            _mlp2(x, dW1, db1, dW2, db2, dW3, db3, h1, h2, dv)
            d = dv[0]
            for a in range(3):
                step = (n0 * fr[0, a] + n1 * fr[1, a] + n2 * fr[2, a]) * d * s
                out[s_i, a] = seed[a] + step
            error[s_i] = dv[1]
    return out, error


def layers(seq) -> tuple:
    """(W1, b1, W2, b2, W3, b3) float32 arrays (W as (out, in)) of an f_n / f_d module: an MLP of
    2 hidden layers and the output layer."""
    import torch

    lin = [m for m in seq.modules() if isinstance(m, torch.nn.Linear)]
    if len(lin) != 3:
        raise ValueError(f"the numba kernels take 2 hidden layers, this head has {len(lin) - 1}")
    out = []
    for m in lin:
        out += [np.ascontiguousarray(m.weight.detach().cpu().numpy(), np.float32),
                np.ascontiguousarray(m.bias.detach().cpu().numpy(), np.float32)]
    return tuple(out)


@njit(parallel=True, fastmath=True, cache=True)
def triangle_keep(xyz, rng, az, el, T, along, ring_step, gap_factor, gap_metres, sin_graze, sin_graze_ground,
                  cos_ground):
    """(K,) bool: the surface tests of pipeline.scan_seeds.surface_triangles, one pass per triangle.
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
    """Seeds of pipeline.scan_seeds.triangle_seeds: ranks first[t] .. per[t] - 1 of triangle t's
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
