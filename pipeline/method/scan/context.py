"""f_d with scene context (issue 23): a range model that sees tens of pixels of the range image
around every seed.

The per-seed heads of `pipeline.method.scan.net` read one triangle's corners: what lies between
two rings at an occlusion edge, behind a missing return or below the lowest ring is beyond them,
so their projection stays close to interpolation. Here the work is split as range-image
networks split it, on the sensor's own manifold:

* **encode, once per scan** (`ContextProjector.encode`): the scan's range image (`context_image`:
  one row per ring in elevation order, one column per along-ring step of the input, so a sparse
  input gives a coarse image; channels: return, log range, the row's elevation and its gaps to
  the neighbouring rows) through a dilated residual CNN (`ContextNet`; receptive field 25 rows x
  129 columns, circular in azimuth for a 360-degree scan). Its 1x1 head writes, for every pixel
  and `sub_rows` positions in the gap below its ring, the log range (a residual over the chord
  between the two rings' returns), the log-odds of a return and the log of the error it
  expects: a sub-row grid, (sub_rows (R + 1), C, 3).
* **query, once per seed** (`ContextProjector.project`): the seed's ray gives its place in that
  image (`ContextImage.places`: column from its azimuth, fractional row from its elevation
  between the two rings' own elevations at that column, and the chord's range there) and the
  grid is read there bilinearly (`ContextNet.lookup`; a numba pass on the CPU), so any seed of
  either seeding, any virtual beam and any rate costs a few gathers.

The new point is the seed moved along its ray n (the direction from the sensor: a seed of
either seeding lies on one) by the learned distance d = predicted range - seed range (paper 2.2
with n fixed to the ray); `error` is the expected distance (Laplace scale) and is infinite where
the model expects no return, so the outlier test (2.3, `ScanConfig.max_error`) drops those seeds.

Self-supervised (`pipeline.training.context_train`): rows, points and azimuth blocks of raw
scans are dropped and the dropped returns and absences are the labels; no dense ground truth.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from pipeline.errors import InputError
from pipeline.method.common.networks import load_model_file
from pipeline.method.scan.rangeimage import RangeImage

CONTEXT_MODEL = Path(__file__).parents[2] / "models" / "sapcu_context.pt"
FORMAT = "sapcu-scan-context-3"  # 3: native columns, the chord over ring holes
LOG_R0 = math.log(10.0)  # log ranges are stored relative to 10 m
EL_SCALE, GAP_SCALE = 5.0, 20.0  # elevation / ring gaps (rad) scaled to ~unit inputs
IN_CHANNELS = 5
MIN_COLUMNS = 16


@dataclass
class ContextSpec:
    channels: int = 32
    # (rows, columns) dilation of each residual 3x3 block: receptive field 25 x 129 pixels
    dilations: list = field(default_factory=lambda: [[1, 1], [1, 2], [2, 4], [2, 8], [4, 16], [1, 32], [1, 1]])
    head: int = 64  # hidden 1x1 layer of the output head
    sub_rows: int = 8  # outputs per pixel and gap between rings (the query interpolates them)
    # The range residual is residual_scale x the head's output: the chord is right to a few cm
    # on most surfaces, and at scale 1 the optimiser's noise alone moved every range ~1 %.
    residual_scale: float = 0.1

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class ContextImage:
    """A scan as the CNN reads it. Rows: rings by descending elevation; columns: azimuth bins of
    2 pi / width rad, cropped to the occupied arc (`col0` the first bin, `wrap` for 360 degrees).

    logr (R, C) float32 log(range / 10 m), 0 where empty; valid (R, C) bool; el (R, C) float32
    each pixel's elevation, rad (its return's; where empty, lerped along the ring); chord_logr /
    chord_valid (R, C): logr lerped along each ring over the holes the zipper triangles would
    bridge (`fill_columns`), what the chord reads; row_el (R,)
    the rings' median elevations; row_of_ring (rings,) int64: the image row of each ring id of
    the RangeImage.
    """

    logr: np.ndarray
    valid: np.ndarray
    el: np.ndarray
    chord_logr: np.ndarray
    chord_valid: np.ndarray
    row_el: np.ndarray
    width: int
    col0: int
    wrap: bool
    row_of_ring: np.ndarray

    def channels(self) -> np.ndarray:
        """(IN_CHANNELS, R, C) float32 network input: return, log range, elevation and the
        elevation gaps to the rings above and below, per pixel."""
        e = self.el
        up = np.concatenate([e[:1] - e[1:2], e[:-1] - e[1:]]) if len(e) > 1 else np.zeros_like(e)
        down = np.concatenate([e[:-1] - e[1:], e[-2:-1] - e[-1:]]) if len(e) > 1 else np.zeros_like(e)
        parts = [self.valid.astype(np.float32), self.logr, e * EL_SCALE, up * GAP_SCALE, down * GAP_SCALE]
        return np.stack(parts).astype(np.float32)

    def places(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Where the rays through xyz (S, 3) metres meet the image: fractional row and column
        (S,) float32 (pixel (i, j)'s centre at (i, j)), the chord's log range / 10 m (S,) and
        whether the pixels around held a return (S,) bool (kernels._context_place)."""
        from pipeline.method.scan.kernels import context_places

        rays = np.ascontiguousarray(xyz, np.float32)
        return context_places(rays, self.el, self.chord_logr, self.chord_valid, self.width, self.col0, self.wrap)


def image_width(img: RangeImage) -> int:
    """Azimuth bins over 360 degrees at the sensor's own along-ring step, a multiple of 8: a
    random subset of a scan keeps some neighbouring returns, so a sparse input keeps the
    sensor's resolution and its holes, not a coarser image that blurs every range across several
    steps. The step: the median of the input's steps up to twice their 10th percentile (KITTI
    fires ~20 % of its steps at half its 0.18 deg: the percentile alone would double the image)."""
    ring, az = img.ring[img.order], img.azimuth[img.order]
    d = np.diff(az)[ring[1:] == ring[:-1]]
    d = d[d > 1e-5]
    step = float(np.median(d[d <= 2.05 * np.percentile(d, 10)])) if len(d) else 2 * np.pi / 64
    return int(max(MIN_COLUMNS, min(8192, 8 * round(2 * np.pi / step / 8))))


def fill_columns(img: RangeImage, width: int) -> int:
    """Holes along a ring the chord lerps over, pixels: what the zipper triangles bridge (8 x
    the input's median along-ring step, common.config.TriangleTests.gap_factor)."""
    from pipeline.method.scan.seeds import along_ring_step

    step = along_ring_step(img)
    step = float(np.median(step[step > 0])) if (step > 0).any() else 2 * np.pi / width
    return int(max(2, round(8 * step * width / (2 * np.pi))))


def context_image(img: RangeImage, width: int | None = None, margin: int = 8) -> ContextImage:
    """The range image of a scan `img` (rings -> rows by elevation, `image_width` columns unless
    width is given); where several points fall in one pixel the nearest is kept."""
    W = int(width or image_width(img))
    n_rings = int(img.ring.max()) + 1
    present = np.bincount(img.ring, minlength=n_rings) > 0
    rings = np.flatnonzero(present)
    rings = rings[np.argsort(-img.ring_elevation[rings], kind="stable")]
    row_of_ring = np.full(n_rings, -1, np.int64)
    row_of_ring[rings] = np.arange(len(rings))
    col = np.minimum((img.azimuth * (W / (2 * np.pi))).astype(np.int64), W - 1)
    occupied = np.bincount(col, minlength=W) > 0
    col0, n_cols, wrap = _occupied_arc(occupied, margin)
    local = (col - col0) % W
    R = len(rings)
    logr = np.zeros((R, n_cols), np.float32)
    valid = np.zeros((R, n_cols), bool)
    row = row_of_ring[img.ring]
    far_first = np.argsort(-img.range, kind="stable")  # the nearest point is written last and wins
    flat = row[far_first] * n_cols + local[far_first]
    logr.reshape(-1)[flat] = np.log(np.maximum(img.range[far_first], 1e-3)) - LOG_R0
    valid.reshape(-1)[flat] = True
    elev = np.zeros((R, n_cols), np.float32)
    elev.reshape(-1)[flat] = np.arctan2(img.xyz[far_first, 2], np.hypot(img.xyz[far_first, 0], img.xyz[far_first, 1]))
    _fill_along_rings(elev, valid, wrap)
    chord_logr, chord_valid = logr.copy(), valid.copy()
    _fill_along_rings(chord_logr, valid, wrap, chord_valid, fill_columns(img, W))
    # Strictly descending down every column, so a ray's rows are found by bisection, whatever a
    # stray ring of a few points says.
    eps = np.float32(1e-5) * np.arange(R, dtype=np.float32)[:, None]
    elev = np.minimum.accumulate(elev + eps, axis=0) - eps
    return ContextImage(
        logr,
        valid,
        elev,
        chord_logr,
        chord_valid,
        img.ring_elevation[rings].astype(np.float64),
        W,
        col0,
        wrap,
        row_of_ring,
    )


def _fill_along_rings(
    a: np.ndarray, valid: np.ndarray, wrap: bool, filled: np.ndarray | None = None, max_gap: int | None = None
) -> None:
    """Empty pixels of a (R, C) get their ring's value lerped between its returns either side
    (rings wander smoothly in elevation along azimuth; a surface's range runs on across missing
    returns); with max_gap only in holes of up to that many pixels, marked in filled (R, C)
    bool. One loop step per ring."""
    C = a.shape[1]
    cols = np.arange(C, dtype=np.float64)
    for i in range(len(a)):
        have = np.flatnonzero(valid[i])
        if len(have) == 0 or len(have) == C:
            continue
        a[i] = np.where(valid[i], a[i], np.interp(cols, have, a[i, have], period=C if wrap else None))
        if filled is not None:  # the hole's length: from the return before it to the one after
            nxt = np.searchsorted(have, cols)
            after = np.where(nxt < len(have), have[np.minimum(nxt, len(have) - 1)], have[0] + C if wrap else np.inf)
            before = np.where(nxt > 0, have[np.maximum(nxt - 1, 0)], have[-1] - C if wrap else -np.inf)
            filled[i] |= after - before - 1 <= max_gap


def _occupied_arc(occupied: np.ndarray, margin: int) -> tuple[int, int, bool]:
    """(first column, columns, wraps) of the arc holding every occupied bin of occupied (W,):
    the circle less its largest empty run (with `margin` bins each side), or the whole circle
    when that run is under 1/8 of it."""
    W = len(occupied)
    if not occupied.any():
        return 0, W, True
    shift = int(np.argmax(occupied))  # start the scan at an occupied bin: runs do not wrap
    occ = np.roll(occupied, -shift)
    idx = np.flatnonzero(occ)
    gaps = np.diff(np.r_[idx, idx[0] + W]) - 1  # empty bins after each occupied one
    g = int(np.argmax(gaps))
    if gaps[g] < W // 8:
        return 0, W, True
    first = (idx[(g + 1) % len(idx)] + shift - margin) % W
    n_cols = W - int(gaps[g]) + 2 * margin
    return int(first), int(n_cols), False


class ContextNet(nn.Module):
    """The encoder: image (1, IN_CHANNELS, R, C) -> for every pixel and each of `sub_rows`
    positions in the gap below its ring (and, for the top ring, above it) a range (a residual over
    the chord between the two rings), a return log-odds and an expected error; `lookup` reads them
    at any ray's position (bilinear over sub-rows x columns), so a query costs a few gathers."""

    def __init__(self, spec: ContextSpec | None = None):
        super().__init__()
        self.spec = spec or ContextSpec()
        C, K = self.spec.channels, self.spec.sub_rows
        self.inp = nn.Conv2d(IN_CHANNELS, C, 3)
        self.blocks = nn.ModuleList(nn.Conv2d(C, C, 3, dilation=tuple(d)) for d in self.spec.dilations)
        self.norms = nn.ModuleList(nn.GroupNorm(4, C) for _ in self.spec.dilations)
        self.head = nn.Sequential(nn.Conv2d(C, self.spec.head, 1), nn.ReLU(), nn.Conv2d(self.spec.head, 6 * K, 1))
        with torch.no_grad():  # an untrained model answers the chord: it learns corrections to it
            out = self.head[-1]
            out.weight.view(2, K, 3, -1)[:, :, 0].zero_()
            out.bias.view(2, K, 3)[:, :, 0].zero_()

    @staticmethod
    def _pad(x: torch.Tensor, dr: int, dc: int, wrap: bool) -> torch.Tensor:
        x = F.pad(x, (dc, dc, 0, 0), mode="circular") if wrap else F.pad(x, (dc, dc, 0, 0))
        return F.pad(x, (0, 0, dr, dr), mode="replicate")

    def forward(self, x: torch.Tensor, wrap: bool) -> torch.Tensor:
        """x (1, IN_CHANNELS, R, C) -> (K (R + 1), C, 3) sub-row grid: (log range residual over
        the chord, return log-odds, log expected error / m); sub-row g lies at fractional row
        -1 + (g + 0.5) / K (the first K above the top ring)."""
        h = F.relu(self.inp(self._pad(x, 1, 1, wrap)))
        for conv, norm in zip(self.blocks, self.norms):
            dr, dc = conv.dilation
            h = h + F.relu(norm(conv(self._pad(h, dr, dc, wrap))))
        K, (R, C) = self.spec.sub_rows, x.shape[-2:]
        out = self.head(h)[0].reshape(2, K, 3, R, C)  # (below | above, sub-row, value, R, C)
        below = out[0].permute(2, 0, 3, 1).reshape(R * K, C, 3)  # sub-row g below ring i: i K + g
        above = out[1][:, :, 0].permute(0, 2, 1)  # (K, C, 3): the top ring's gap above it
        grid = torch.cat([above, below])
        return torch.cat([grid[..., :1] * self.spec.residual_scale, grid[..., 1:]], -1)

    @staticmethod
    def lookup(grid: torch.Tensor, row: torch.Tensor, col: torch.Tensor, wrap: bool, sub_rows: int):
        """The grid's three values (S, 3) at fractional image positions row / col (S,)."""
        G, C, _ = grid.shape
        u = (row + 1) * sub_rows - 0.5
        s0 = u.floor().clamp(0, G - 2)
        wu = (u - s0).clamp(0.0, 1.0)[:, None]
        j0f = col.floor()
        wc = (col - j0f).clamp(0.0, 1.0)[:, None]
        j0, j1 = j0f.long(), j0f.long() + 1
        j0, j1 = (j0 % C, j1 % C) if wrap else (j0.clamp(0, C - 1), j1.clamp(0, C - 1))
        flat, a = grid.reshape(G * C, 3), s0.long() * C
        top = flat[a + j0] * (1 - wc) + flat[a + j1] * wc
        bottom = flat[a + C + j0] * (1 - wc) + flat[a + C + j1] * wc
        return top * (1 - wu) + bottom * wu


class ContextProjector:
    """The scan path's projector (`pipeline.method.scan.net.SeedProjector`) with a ContextNet:
    every seed goes along its ray to the predicted range. Torch on `device` (CUDA when present)."""

    sees_context = True  # the grid seeding sends it its hole seeds too

    def __init__(self, net: ContextNet, device: str = "auto", meta: dict | None = None):
        from pipeline.method.common.projector import resolve_device

        self.device = resolve_device(device)
        self.net = net.to(self.device).eval()
        self.meta = meta or {}
        self.sub_rows = self.net.spec.sub_rows

    def encode(self, img: RangeImage):
        """(ContextImage, sub-row grid), once per scan."""
        cim = context_image(img)
        with torch.inference_mode():
            return cim, self.net(torch.from_numpy(cim.channels()[None]).to(self.device), cim.wrap)

    def project(self, img, feats, tri, seed_xyz, bary, batch_size: int = 131072):
        """Seeds (S, 3) metres -> (S, 3) float32 points on the seeds' rays at the predicted range,
        and the expected error (S,) float32 metres (inf where no return is expected). One numba
        pass on the CPU (kernels.context_query), torch on CUDA."""
        cim, grid = feats
        seed_xyz = np.ascontiguousarray(seed_xyz, np.float32)
        if self.device.type == "cpu":
            from pipeline.method.scan.kernels import context_query

            g = np.ascontiguousarray(grid.numpy())
            return context_query(
                seed_xyz, cim.el, cim.chord_logr, cim.chord_valid, cim.width, cim.col0, cim.wrap, g, self.sub_rows
            )
        return self.project_torch(cim, grid, seed_xyz)

    def project_torch(self, cim: ContextImage, grid: torch.Tensor, seed_xyz: np.ndarray):
        """project() in torch (the reference, and the CUDA path)."""
        row, col, base, _ = cim.places(seed_xyz)
        with torch.inference_mode():
            r_t, c_t = torch.from_numpy(row).to(self.device), torch.from_numpy(col).to(self.device)
            v = ContextNet.lookup(grid, r_t, c_t, cim.wrap, self.sub_rows).cpu().numpy()
        rng_seed = np.linalg.norm(seed_xyz, axis=1)
        out = seed_xyz * (np.exp(base + v[:, 0] + LOG_R0) / np.maximum(rng_seed, 1e-9))[:, None]
        err = np.where(v[:, 1] >= 0, np.exp(v[:, 2]), np.inf).astype(np.float32)
        return out.astype(np.float32), err

    def save(self, path: str | Path, meta: dict | None = None) -> None:
        sd = {k: t.detach().cpu() for k, t in self.net.state_dict().items()}
        torch.save(
            {"format": FORMAT, "spec": self.net.spec.to_dict(), "net": sd, "meta": {**self.meta, **(meta or {})}}, path
        )


def load_context_projector(path: str | Path | None = None, device: str = "auto") -> ContextProjector:
    """The shipped context model (pipeline/models/sapcu_context.pt) unless `path` names another."""
    path = Path(path) if path else CONTEXT_MODEL
    if not path.is_file():
        raise InputError(f"{path}: no scan context model file (train one with `sapcu train-context`)")
    net, meta = load_model_file(
        path, FORMAT, lambda spec: ContextNet(ContextSpec(**{"residual_scale": 1.0, **spec})), "scan context model"
    )
    return ContextProjector(net, device=device, meta=meta)
