"""CPU kernels of the object graph path (`pipeline.method.objects.net`): per-seed geometry in scalar
numba loops (no per-seed Python); the network layers stay torch products over all seeds.

`rotate_by_normal` is `common.networks.normal_frame` + `in_frame` as one pass; inference through it
equals `ObjectNet.heads` to float32 rounding (tested).
"""

from __future__ import annotations

import heapq

import numba
import numpy as np

from pipeline.method.common import kernel_cache

kernel_cache.ensure()  # before the kernels are defined: where their cache is (read-only installs)


@numba.njit(cache=True)
def seed_neighbours(points, nb, anchors, seeds, k):
    """The k nearest inputs of each seed among its two anchor points and their graph
    neighbours: points (n, 3), nb (n, K) int64, anchors (S, 2) int64 (the edge's or triangle's
    first two corners), seeds (S, 3) -> (S, k) int64, nearest first (ties: the lower index)."""
    S, K = len(seeds), nb.shape[1]
    out = np.empty((S, k), np.int64)
    m = 2 * K + 2
    cand = np.empty(m, np.int64)
    dist = np.empty(m)
    for s in range(S):
        a, b = anchors[s, 0], anchors[s, 1]
        cand[0], cand[1] = a, b
        for j in range(K):
            cand[2 + j] = nb[a, j]
            cand[2 + K + j] = nb[b, j]
        for j in range(m):
            d = 0.0
            for c in range(3):
                t = points[cand[j], c] - seeds[s, c]
                d += t * t
            dist[j] = d
        got = 0
        while got < k:
            best, bj = np.inf, -1
            for j in range(m):
                if dist[j] < best or (dist[j] == best and bj >= 0 and cand[j] < cand[bj]):
                    best, bj = dist[j], j
            if bj < 0:  # fewer distinct candidates than k: repeat the nearest
                out[s, got] = out[s, 0]
                got += 1
                continue
            pick = cand[bj]
            for j in range(m):  # drop every copy of the picked point
                if cand[j] == pick:
                    dist[j] = np.inf
            out[s, got] = pick
            got += 1
    return out


@numba.njit(cache=True)
def seed_frames(points, normals, idx, seeds):
    """Seed frame and what the heads read (see net.seed_inputs): points (n, 3), normals
    (n, 3) canonical, idx (S, k) the seed's nearest inputs, seeds (S, 3) -> offsets (S, k, 3)
    float32 (seed frame / s), normals (S, k, 3) float32 (seed frame), s (S,), frame (S, 3, 3)
    rows e1, e2, e3."""
    S, k = idx.shape
    off_f = np.empty((S, k, 3), np.float32)
    nrm_f = np.empty((S, k, 3), np.float32)
    scale = np.empty(S)
    frame = np.empty((S, 3, 3))
    off = np.empty((k, 3))
    nrm = np.empty((k, 3))
    e3 = np.empty(3)
    t = np.empty(3)
    e2 = np.empty(3)
    for s in range(S):
        mu = np.zeros(3)
        e3[:] = 0.0
        ss = 0.0
        for j in range(k):
            p = idx[s, j]
            for c in range(3):
                off[j, c] = points[p, c] - seeds[s, c]
                nrm[j, c] = normals[p, c]
                mu[c] += off[j, c] / k
                ss += off[j, c] * off[j, c]
            dot0 = nrm[j, 0] * normals[idx[s, 0], 0] + nrm[j, 1] * normals[idx[s, 0], 1]
            dot0 += nrm[j, 2] * normals[idx[s, 0], 2]
            sg = -1.0 if dot0 < 0 else 1.0
            for c in range(3):
                e3[c] += sg * nrm[j, c]
        ln = np.sqrt(e3[0] ** 2 + e3[1] ** 2 + e3[2] ** 2)
        ln = max(ln, 1e-12)
        for c in range(3):
            e3[c] /= ln
        if mu[0] * e3[0] + mu[1] * e3[1] + mu[2] * e3[2] < 0:
            for c in range(3):
                e3[c] = -e3[c]
        dd = off[0, 0] * e3[0] + off[0, 1] * e3[1] + off[0, 2] * e3[2]
        for c in range(3):
            t[c] = off[0, c] - dd * e3[c]
        tn = np.sqrt(t[0] ** 2 + t[1] ** 2 + t[2] ** 2)
        if tn > 1e-9:
            for c in range(3):
                t[c] /= tn
        else:  # the helper axis least along e3, crossed with e3
            ax = 0
            for c in range(1, 3):
                if abs(e3[c]) < abs(e3[ax]):
                    ax = c
            h = np.zeros(3)
            h[ax] = 1.0
            t[0] = e3[1] * h[2] - e3[2] * h[1]
            t[1] = e3[2] * h[0] - e3[0] * h[2]
            t[2] = e3[0] * h[1] - e3[1] * h[0]
            tn = np.sqrt(t[0] ** 2 + t[1] ** 2 + t[2] ** 2)
            for c in range(3):
                t[c] /= tn
        e2[0] = e3[1] * t[2] - e3[2] * t[1]
        e2[1] = e3[2] * t[0] - e3[0] * t[2]
        e2[2] = e3[0] * t[1] - e3[1] * t[0]
        sc = max(np.sqrt(ss / k), 1e-12)
        scale[s] = sc
        for c in range(3):
            frame[s, 0, c] = t[c]
            frame[s, 1, c] = e2[c]
            frame[s, 2, c] = e3[c]
        for j in range(k):
            for r in range(3):
                ro = 0.0
                rn = 0.0
                for c in range(3):
                    ro += off[j, c] * frame[s, r, c]
                    rn += nrm[j, c] * frame[s, r, c]
                off_f[s, j, r] = ro / sc
                nrm_f[s, j, r] = rn
    return off_f, nrm_f, scale, frame


@numba.njit(cache=True)
def rotate_by_normal(off, nrm, n):
    """W_r (net: common.networks.normal_frame, n -> (1, 0, 0)) applied to off / nrm (S, k, 3)
    float32 for unit n (S, 3) -> the two rotated arrays (S, k, 3) float32."""
    S, k = off.shape[0], off.shape[1]
    ro = np.empty_like(off)
    rn = np.empty_like(nrm)
    for s in range(S):
        nx, ny, nz = n[s, 0], n[s, 1], n[s, 2]
        sign = 1.0 if nz >= 0 else -1.0
        a = -1.0 / (sign + nz)
        b = nx * ny * a
        b1x, b1y, b1z = 1.0 + sign * nx * nx * a, sign * b, -sign * nx
        b2x, b2y, b2z = b, sign + ny * ny * a, -ny
        for j in range(k):
            x, y, z = off[s, j, 0], off[s, j, 1], off[s, j, 2]
            ro[s, j, 0] = x * nx + y * ny + z * nz
            ro[s, j, 1] = x * b1x + y * b1y + z * b1z
            ro[s, j, 2] = x * b2x + y * b2y + z * b2z
            x, y, z = nrm[s, j, 0], nrm[s, j, 1], nrm[s, j, 2]
            rn[s, j, 0] = x * nx + y * ny + z * nz
            rn[s, j, 1] = x * b1x + y * b1y + z * b1z
            rn[s, j, 2] = x * b2x + y * b2y + z * b2z
    return ro, rn


@numba.njit(cache=True)
def eliminate_graph(nb, dist, n_out, r_max, r_min, alpha, bias):
    """Weighted sample elimination (Yuksel 2015) of M points down to n_out, given each point's
    neighbours within 2 r_max: nb (M, K) int64 (M = none) and their distances dist (M, K). A
    point's weight is the sum over its neighbours of (1 - max(d, r_min) / (2 r_max))^alpha; the
    point of the largest weight x bias (M,) (> 0; all 1: Yuksel's order) is removed and its
    neighbours' weights lowered (a lazy max-heap; weights only fall) until n_out remain.
    Returns the kept indices (n_out,) int64, ascending."""
    m, k = nb.shape
    if n_out >= m:
        return np.arange(m)
    two_r = 2.0 * r_max
    wgt = np.zeros((m, k))
    weight = np.zeros(m)
    for i in range(m):
        for a in range(k):
            if nb[i, a] < m and dist[i, a] < two_r:
                w = (1.0 - max(dist[i, a], r_min) / two_r) ** alpha
                wgt[i, a] = w
                weight[i] += w
    heap = [(-weight[i] * bias[i], i) for i in range(m)]
    heapq.heapify(heap)
    alive = np.ones(m, np.bool_)
    left = m
    while left > n_out and len(heap) > 0:
        w, i = heapq.heappop(heap)
        if not alive[i] or -w != weight[i] * bias[i]:
            continue  # removed already, or a stale entry
        alive[i] = False
        left -= 1
        for a in range(k):
            j = nb[i, a]
            if j < m and alive[j] and wgt[i, a] > 0:
                weight[j] -= wgt[i, a]
                heapq.heappush(heap, (-weight[j] * bias[j], j))
    return np.nonzero(alive)[0]


@numba.njit(cache=True)
def drop_across(points, normals, nb, dist, tau, parallel):
    """Set dist to inf (in place) for each neighbour pair (i, j = nb[i, a]) of points (M, 3)
    with unit normals (M, 3) (sign free) that are near parallel (|n_i . n_j| > parallel: not a
    crease) and whose offset d leaves both tangent planes by more than tau of its length
    (|n . d| > tau |d|): on a part thinner than the elimination radius the points of the far
    side are not neighbours, so the part is not thinned as if its two sides were one."""
    m, k = nb.shape
    for i in range(m):
        for a in range(k):
            j = nb[i, a]
            if j >= m or not np.isfinite(dist[i, a]):
                continue
            di = 0.0
            dj = 0.0
            nn = 0.0
            for c in range(3):
                t = points[j, c] - points[i, c]
                di += normals[i, c] * t
                dj += normals[j, c] * t
                nn += normals[i, c] * normals[j, c]
            lim = tau * dist[i, a]
            if abs(nn) > parallel and abs(di) > lim and abs(dj) > lim:
                dist[i, a] = np.inf


@numba.njit(cache=True)
def _lower_bound(a, x):
    """First index i with a[i] >= x in the ascending array a."""
    lo, hi = 0, len(a)
    while lo < hi:
        mid = (lo + hi) >> 1
        if a[mid] < x:
            lo = mid + 1
        else:
            hi = mid
    return lo


@numba.njit(cache=True)
def radius_neighbours(points, radius, k):
    """The (up to) k nearest neighbours of each point (M, 3) within `radius`, in no order:
    (M, k) int64 (M = none) and distances (M, k) float64 (inf = none), from a uniform grid of
    side `radius` (cells sorted by packed key; the points visited in that order, one binary
    search per row of 3 cells per occupied cell, the sorted points contiguous)."""
    m = len(points)
    lo = np.empty(3)
    for c in range(3):
        lo[c] = points[:, c].min() - radius
    cells = np.empty((m, 3), np.int64)
    keys = np.empty(m, np.int64)
    for i in range(m):
        for c in range(3):  # >= 1: (min - lo) / radius can round below 1, and cell - 1 must not wrap
            cells[i, c] = max(int((points[i, c] - lo[c]) / radius), 1)
        keys[i] = (cells[i, 0] << 42) | (cells[i, 1] << 21) | cells[i, 2]
    order = np.argsort(keys)
    sk = keys[order]
    sp = np.empty((m, 3))
    for a in range(m):
        for c in range(3):
            sp[a, c] = points[order[a], c]
    nb = np.full((m, k), m, np.int64)
    dist = np.full((m, k), np.inf)
    r2 = radius * radius
    first = np.empty(9, np.int64)
    stop = np.empty(9, np.int64)
    for a0 in range(m):
        i = order[a0]
        if a0 == 0 or sk[a0] != sk[a0 - 1]:  # a new cell: its 9 rows' ranges in the sorted keys
            r = 0
            for dx in range(-1, 2):
                for dy in range(-1, 2):
                    base = ((cells[i, 0] + dx) << 42) | ((cells[i, 1] + dy) << 21)
                    first[r] = _lower_bound(sk, base | (cells[i, 2] - 1))
                    stop[r] = _lower_bound(sk, (base | (cells[i, 2] + 1)) + 1)
                    r += 1
        cnt = 0
        worst = 0
        for r in range(9):
            for a in range(first[r], stop[r]):
                if a == a0:
                    continue
                d = 0.0
                for c in range(3):
                    t = sp[a0, c] - sp[a, c]
                    d += t * t
                if d >= r2:
                    continue
                d = np.sqrt(d)
                j = order[a]
                if cnt < k:
                    nb[i, cnt] = j
                    dist[i, cnt] = d
                    cnt += 1
                    if cnt == k:
                        worst = 0
                        for b in range(1, k):
                            if dist[i, b] > dist[i, worst]:
                                worst = b
                elif d < dist[i, worst]:  # keep the k nearest
                    nb[i, worst] = j
                    dist[i, worst] = d
                    for b in range(k):
                        if dist[i, b] > dist[i, worst]:
                            worst = b
    return nb, dist


@numba.njit(cache=True)
def neighbour_covariances(points, nb):
    """Offsets' mean (n, 3) and covariance about it (n, 3, 3) of each point's neighbours
    nb (n, K) relative to the point, and its RMS neighbour distance h (n,) (>= 1e-12)."""
    n, k = nb.shape
    mu = np.zeros((n, 3))
    cov = np.zeros((n, 3, 3))
    h = np.empty(n)
    for i in range(n):
        ss = 0.0
        for j in range(k):
            for c in range(3):
                t = points[nb[i, j], c] - points[i, c]
                mu[i, c] += t
                ss += t * t
        for c in range(3):
            mu[i, c] /= k
        for j in range(k):
            for a in range(3):
                ta = points[nb[i, j], a] - points[i, a] - mu[i, a]
                for b in range(a, 3):
                    tb = points[nb[i, j], b] - points[i, b] - mu[i, b]
                    cov[i, a, b] += ta * tb
        for a in range(3):
            for b in range(a + 1, 3):
                cov[i, b, a] = cov[i, a, b]
        h[i] = max(np.sqrt(ss / k), 1e-12)
    return mu, cov, h


@numba.njit(cache=True)
def orient_frames(points, nb, mu, vec, h):
    """Canonical frames (n, 3, 3) (rows e1, e2, e3) from eigenvectors vec (n, 3, 3) (columns,
    ascending eigenvalues; see net.canonical_frames for the sign rules) and the
    neighbour offsets in them / h (n, K, 3) float32."""
    n, k = nb.shape
    frames = np.empty((n, 3, 3))
    local = np.empty((n, k, 3), np.float32)
    for i in range(n):
        e3 = vec[i, :, 0].copy()
        e1 = vec[i, :, 2].copy()
        if mu[i, 0] * e3[0] + mu[i, 1] * e3[1] + mu[i, 2] * e3[2] < 0:
            e3 = -e3
        m3 = 0.0
        for j in range(k):
            x = 0.0
            for c in range(3):
                x += (points[nb[i, j], c] - points[i, c] - mu[i, c]) * e1[c]
            m3 += x * x * x
        if m3 < 0:
            e1 = -e1
        frames[i, 0] = e1
        frames[i, 1, 0] = e3[1] * e1[2] - e3[2] * e1[1]
        frames[i, 1, 1] = e3[2] * e1[0] - e3[0] * e1[2]
        frames[i, 1, 2] = e3[0] * e1[1] - e3[1] * e1[0]
        frames[i, 2] = e3
        for j in range(k):
            for r in range(3):
                v = 0.0
                for c in range(3):
                    v += (points[nb[i, j], c] - points[i, c]) * frames[i, r, c]
                local[i, j, r] = v / h[i]
    return frames, local


@numba.njit(cache=True)
def eigh3(cov):
    """Eigenvectors (n, 3, 3) (columns, ascending eigenvalues) of symmetric 3 x 3 matrices
    cov (n, 3, 3) by cyclic Jacobi rotations (to 1e-15 relative off-diagonal; 5-8 sweeps):
    ~20x faster than numpy's batched LAPACK call on 2048 matrices. Signs are arbitrary, as
    LAPACK's (callers canonicalise them)."""
    n = len(cov)
    out = np.empty((n, 3, 3))
    a = np.empty((3, 3))
    v = np.empty((3, 3))
    for i in range(n):
        for r in range(3):
            for c in range(3):
                a[r, c] = cov[i, r, c]
                v[r, c] = 1.0 if r == c else 0.0
        scale = abs(a[0, 0]) + abs(a[1, 1]) + abs(a[2, 2]) + 1e-300
        for _sweep in range(50):
            off = abs(a[0, 1]) + abs(a[0, 2]) + abs(a[1, 2])
            if off <= 1e-15 * scale:
                break
            for p, q in ((0, 1), (0, 2), (1, 2)):
                if abs(a[p, q]) <= 1e-300:
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * a[p, q])
                t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + np.sqrt(theta * theta + 1.0))
                cs = 1.0 / np.sqrt(t * t + 1.0)
                sn = t * cs
                for k in range(3):  # A <- J^T A J
                    akp, akq = a[k, p], a[k, q]
                    a[k, p] = cs * akp - sn * akq
                    a[k, q] = sn * akp + cs * akq
                for k in range(3):
                    apk, aqk = a[p, k], a[q, k]
                    a[p, k] = cs * apk - sn * aqk
                    a[q, k] = sn * apk + cs * aqk
                for k in range(3):
                    vkp, vkq = v[k, p], v[k, q]
                    v[k, p] = cs * vkp - sn * vkq
                    v[k, q] = sn * vkp + cs * vkq
        # sort ascending by eigenvalue
        o0, o1, o2 = 0, 1, 2
        if a[o0, o0] > a[o1, o1]:
            o0, o1 = o1, o0
        if a[o1, o1] > a[o2, o2]:
            o1, o2 = o2, o1
        if a[o0, o0] > a[o1, o1]:
            o0, o1 = o1, o0
        for k in range(3):
            out[i, k, 0] = v[k, o0]
            out[i, k, 1] = v[k, o1]
            out[i, k, 2] = v[k, o2]
    return out


@numba.njit(cache=True)
def quadric_patches(inputs, nbk, h, x):
    """A height field z = c0 u^2 + c1 u v + c2 v^2 + c3 u + c4 v + c5 over each point x (M, 3)'s
    nearest inputs nbk (M, K) int64 (Gaussian weights of their distance, width 1.5 h (M,), the
    nearest input's spacing): centre mu (M, 3) (the weighted mean), frame (M, 3, 3) rows e1, e2,
    e3 (weighted PCA, e3 the normal) and c (M, 6), (u, v, z) in the frame / h."""
    m, k = nbk.shape
    mu = np.zeros((m, 3))
    cov = np.zeros((m, 3, 3))
    w = np.empty((m, k))
    for i in range(m):
        sw = 0.0
        for j in range(k):
            d = 0.0
            for c in range(3):
                t = inputs[nbk[i, j], c] - x[i, c]
                d += t * t
            w[i, j] = np.exp(-d / (1.5 * h[i]) ** 2)
            sw += w[i, j]
            for c in range(3):
                mu[i, c] += w[i, j] * inputs[nbk[i, j], c]
        for c in range(3):
            mu[i, c] /= sw
        for j in range(k):
            for a in range(3):
                ta = inputs[nbk[i, j], a] - mu[i, a]
                for b in range(3):
                    cov[i, a, b] += w[i, j] * ta * (inputs[nbk[i, j], b] - mu[i, b])
    vec = eigh3(cov)
    frame = np.empty((m, 3, 3))
    coef = np.zeros((m, 6))
    ata = np.empty((6, 6))
    atb = np.empty(6)
    row = np.empty(6)
    loc = np.empty(3)
    for i in range(m):
        for c in range(3):  # rows: largest, middle, smallest eigenvector
            frame[i, 0, c] = vec[i, c, 2]
            frame[i, 1, c] = vec[i, c, 1]
            frame[i, 2, c] = vec[i, c, 0]
        ata[:] = 0.0
        atb[:] = 0.0
        for j in range(k):
            wj = w[i, j]
            loc[:] = 0.0
            for r in range(3):
                for c in range(3):
                    loc[r] += (inputs[nbk[i, j], c] - mu[i, c]) * frame[i, r, c]
                loc[r] /= h[i]
            u, v = loc[0], loc[1]
            row[0], row[1], row[2], row[3], row[4], row[5] = u * u, u * v, v * v, u, v, 1.0
            for a in range(6):
                atb[a] += wj * row[a] * loc[2]
                for b in range(6):
                    ata[a, b] += wj * row[a] * row[b]
        for a in range(6):
            ata[a, a] += 1e-6
        _solve_spd(ata, atb, coef[i])
    return mu, frame, coef


@numba.njit(cache=True)
def _solve_spd(a, b, out):
    """out = a^-1 b for a symmetric positive definite n x n a (Cholesky; a and b are overwritten)."""
    n = len(b)
    for j in range(n):
        d = a[j, j]
        for q in range(j):
            d -= a[j, q] * a[j, q]
        d = np.sqrt(max(d, 1e-300))
        a[j, j] = d
        for r in range(j + 1, n):
            t = a[r, j]
            for q in range(j):
                t -= a[r, q] * a[j, q]
            a[r, j] = t / d
    for r in range(n):  # L y = b
        t = b[r]
        for q in range(r):
            t -= a[r, q] * b[q]
        b[r] = t / a[r, r]
    for r in range(n - 1, -1, -1):  # L^T x = y
        t = b[r]
        for q in range(r + 1, n):
            t -= a[q, r] * out[q]
        out[r] = t / a[r, r]


@numba.njit(cache=True)
def repel_tangent(x, nb, normals, movable, spacing, step):
    """One repulsion step (in place) of points x (M, 3) from those of their neighbours nb (M, K)
    int64 (M = none) now closer than spacing: each movable point moves by step x spacing x the
    sum of unit offsets from them weighted by (1 - d / spacing), less its component along its
    unit normal (M, 3). All moves are computed before any is applied."""
    m, k = nb.shape
    delta = np.zeros((m, 3))
    off = np.empty(3)
    for i in range(m):
        if not movable[i]:
            continue
        for a in range(k):
            j = nb[i, a]
            if j >= m:
                continue
            d = 0.0
            for c in range(3):
                off[c] = x[i, c] - x[j, c]
                d += off[c] * off[c]
            d = np.sqrt(d)
            if d >= spacing or d <= 0:
                continue
            wgt = (1.0 - d / spacing) / d
            for c in range(3):
                delta[i, c] += wgt * off[c]
        dn = 0.0
        for c in range(3):
            dn += delta[i, c] * normals[i, c]
        for c in range(3):
            delta[i, c] = step * spacing * (delta[i, c] - dn * normals[i, c])
    for i in range(m):
        for c in range(3):
            x[i, c] += delta[i, c]
