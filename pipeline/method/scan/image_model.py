"""The sensor-image model (issue 23): a scan's range image on a denser sensor's fixed grid, its
missing rows predicted by a CNN that sees tens of pixels around each one.

SAPCU's projection (paper 2.2) on the sensor's own manifold, as the range-image networks (ILN,
TULIP) read a scan: every pixel of a row the input does not cover is a seed on its ray, starting
at the range interpolated between the input rows above and below it (in inverse range: exact on a
flat ground), and the network gives the distance along the ray (f_d, a residual in log range
over that start) and the probability that the ray has a return at all. The output's exact count
floor(r n) - n is met on the pixels it expects to hold a return (`place_points`).

1. **The grid** (`SensorGrid`): rows at evenly spaced elevations from `down` to `up` degrees
   (row 0 the lowest), `cols` azimuth bins over 360 degrees; a point's pixel is its nearest row
   and its azimuth bin. The shipped model's grid is the HDL-64E's of KITTI (-24.8 .. +2 deg,
   64 x 1024), the range-image protocol's own (`bench rings16`).
2. **The image** (`scan_image`): the nearest return per pixel and where in its row it lies;
   the rows holding returns are the input's rows, the others the rows to fill (`input_rows`).
3. **The sensor's lasers** (`fit_lasers`, `laser_channels`): each laser's elevation and its
   height off the sensor's axis, fitted on the training's full-resolution scans and kept in
   the model; at each pixel's start range they tell how many lasers its row holds and where,
   so the start is lerped at the pixel's own laser and the new point placed on it.
4. **The network** (`ImageNet`): residual 3x3 blocks over the whole image, dilated up to 32
   columns (receptive field 81 rows, the whole image, x 265 columns), circular in azimuth;
   per pixel a log-range residual over the start and a return log-odds. Encode once per scan:
   every seed is a pixel.
5. **Self-supervised** (pipeline.training.image_train): raw scans binned into the grid, rows
   dropped; the dropped pixels' returns and absences are the labels. No dense ground truth.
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
from pipeline.method.scan.grid import GOLDEN

IMAGE_MODEL = Path(__file__).parents[2] / "models" / "sapcu_image.pt"
FORMAT = "sapcu-scan-image-1"
LOG_R0 = math.log(10.0)  # log ranges relative to 10 m
IN_CHANNELS = 11  # without the sensor's laser table; with one, LASER_CHANNELS more
LASER_CHANNELS = 3
MIN_ROW_SHARE = 0.02  # a row with returns in under this share of the occupied columns is not an input row
MAX_PER_PIXEL = 8  # new points per pixel to fill at most: past that the input already has the grid's rows


@dataclass(frozen=True)
class SensorGrid:
    """A spinning sensor's range image: `rows` beams evenly from `down` to `up` degrees of
    elevation (row 0 the lowest), `cols` azimuth bins of 360 / cols degrees from azimuth 0."""

    down: float = -24.8
    up: float = 2.0
    rows: int = 64
    cols: int = 1024

    def __post_init__(self):
        if not (self.up > self.down and self.rows >= 4 and self.cols >= 16):
            raise InputError(
                f"sensor grid {self.down} {self.up} {self.rows} {self.cols}: want DOWN < UP (deg), >= 4 rows, >= 16 columns"
            )

    @property
    def step(self) -> float:
        """Elevation between rows, rad."""
        return math.radians(self.up - self.down) / max(self.rows - 1, 1)

    def pixels(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """xyz (N, 3) metres -> row (N,) int64 (nearest row, may lie outside 0..rows-1),
        col (N,) int64 in 0..cols-1, range (N,) float64 metres."""
        xyz = np.asarray(xyz, np.float64)
        rng = np.linalg.norm(xyz, axis=1)
        el = np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1]))
        row = np.round((el - math.radians(self.down)) / self.step).astype(np.int64)
        az = np.arctan2(xyz[:, 1], xyz[:, 0]) % (2 * np.pi)
        col = np.minimum((az * (self.cols / (2 * np.pi))).astype(np.int64), self.cols - 1)
        return row, col, rng

    def rays(self, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """(M, 3) float64 unit rays at fractional rows / columns (M,) (pixel (i, j) spans
        columns j .. j + 1, its row's elevation at i)."""
        el = math.radians(self.down) + np.asarray(row, np.float64) * self.step
        az = np.asarray(col, np.float64) * (2 * np.pi / self.cols)
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)


def scan_image(xyz: np.ndarray, grid: SensorGrid) -> tuple[np.ndarray, np.ndarray]:
    """The range image of points xyz (N, 3) metres: (rows, cols) float32 the nearest return per
    pixel, 0 where there is none, and (rows, cols) float32 that return's elevation within its
    row, in rows (-0.5 .. 0.5; where a row's lasers sit tells which rows they skip). Points
    outside the grid's rows are left out."""
    row, col, rng = grid.pixels(xyz)
    xyz = np.asarray(xyz, np.float64)
    el = np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1]))
    offset = (el - math.radians(grid.down)) / grid.step - row
    inside = np.flatnonzero((row >= 0) & (row < grid.rows))
    inside = inside[np.argsort(-rng[inside], kind="stable")]  # the nearest is written last and wins
    flat = row[inside] * grid.cols + col[inside]
    img = np.zeros(grid.rows * grid.cols, np.float32)
    off = np.zeros(grid.rows * grid.cols, np.float32)
    img[flat], off[flat] = rng[inside], offset[inside]
    return img.reshape(grid.rows, grid.cols), off.reshape(grid.rows, grid.cols)


def input_rows(img: np.ndarray) -> np.ndarray:
    """(rows,) bool: the rows of a range image (rows, cols) the input covers, those with returns
    in at least MIN_ROW_SHARE of the columns any row has one in."""
    occupied = max(int((img > 0).any(0).sum()), 1)
    return (img > 0).sum(1) >= MIN_ROW_SHARE * occupied


def gaps(kept: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each row's place between the input rows kept (R,) bool: the input row at or below it a
    (R,) int64, the one at or above it b (R,) and its position t (R,) float32 from a (0) to b
    (1); below the lowest input row and above the highest, both that row and t = 0."""
    rows = np.arange(len(kept))
    krows = np.flatnonzero(kept)
    if len(krows) == 0:
        krows = np.array([0])
    a = krows[np.clip(np.searchsorted(krows, rows, side="right") - 1, 0, len(krows) - 1)]
    b = krows[np.clip(np.searchsorted(krows, rows, side="left"), 0, len(krows) - 1)]
    t = np.where(b > a, (rows - a) / np.maximum(b - a, 1), 0.0).astype(np.float32)
    return a, b, t


def network_input(
    img: np.ndarray, offset: np.ndarray, kept: np.ndarray, grid: SensorGrid | None = None, lasers=None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The CNN's input of a range image img (R, C) metres (its returns' offsets within their
    rows offset (R, C), `scan_image`) whose rows kept (R,) bool are the input's:
    (IN_CHANNELS (+ LASER_CHANNELS with a laser table lasers (K, 2) on grid, `laser_channels`),
    R, C) float32, the start's log range / 10 m (R, C) float32 and where it has one (R, C) bool.

    The start of a pixel between two input rows is the inverse range lerped between their
    pixels in its column (on a flat ground the ground), the one that has a return where the
    other has none; below the lowest and above the highest input row, that row's. With a laser
    table the lerp is taken at the elevation of the laser the pixel holds (its lowest, the one
    nearest on a ground), between the elevations the two input returns lie at, instead of at
    the rows' centres: a laser lies up to half a row off its row's centre, 0.45 m of range on a
    ground 15 m away. Channels: input row, return, log range, start, start present, row height,
    position in the gap, gap length, return in the input row below / above, offset within the
    row (then the laser channels)."""
    R, C = img.shape
    rows = np.arange(R)
    inp = np.where(kept[:, None], img, 0).astype(np.float32)
    a, b, t = gaps(kept)
    gap = np.maximum(b - a, 1)
    t = t[:, None]
    ra, rb = inp[a], inp[b]
    both = (ra > 0) & (rb > 0)
    near, far = np.where(t <= 0.5, ra, rb), np.where(t <= 0.5, rb, ra)

    def lerp_start(t_at: np.ndarray) -> np.ndarray:
        inv = (1 - t_at) / np.maximum(ra, 1e-3) + t_at / np.maximum(rb, 1e-3)
        return np.where(both & (inv > 0), 1 / np.maximum(inv, 1e-6), np.where(near > 0, near, far))

    start = lerp_start(t)
    has = start > 0
    extra = []
    if lasers is not None and len(lasers):
        extra = list(laser_channels(np.asarray(lasers, np.float64), grid, np.where(has, start, 0)))
        at = laser_row(extra)
        lo, hi = a[:, None] + offset[a], b[:, None] + offset[b]  # the input returns' elevations
        span = (b > a)[:, None] & (hi - lo > 0.5)
        start = np.where(span, lerp_start(np.clip((at - lo) / np.where(span, hi - lo, 1), -0.5, 1.5)), start)
    log_start = np.where(has, np.log(np.maximum(start, 1e-3)) - LOG_R0, 0).astype(np.float32)
    valid = inp > 0
    logr = np.where(valid, np.log(np.maximum(inp, 1e-3)) - LOG_R0, 0)
    ones = np.ones((1, C), np.float32)
    parts = [
        kept[:, None] * ones,
        valid,
        logr,
        log_start,
        has,
        (2 * rows / max(R - 1, 1) - 1)[:, None] * ones,
        t * ones,
        (gap / 8.0)[:, None] * ones,
        ra > 0,
        rb > 0,
        np.where(valid, offset, 0),
        *extra,
    ]
    return np.stack([np.asarray(p, np.float32) for p in parts]), log_start, has


def laser_row(channels: np.ndarray) -> np.ndarray:
    """(R, C) float64 the elevation, in rows, of each pixel's laser (its lowest one) from its
    laser channels (LASER_CHANNELS, R, C) (`laser_channels`); the row's centre where it holds none."""
    return np.arange(len(channels[0]))[:, None] + np.where(channels[0] > 0, channels[1], 0)


def fit_lasers(xyz: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """The sensor's laser table from one full-resolution scan, xyz (N, 3) metres with its rings
    (N,) (0 = top): (K, 2) float64, each laser's elevation far away (deg) and its vertical
    offset h (m), by least squares of tan(elevation) = tan(e) + h / horizontal range over its
    points beyond 2 m (rings with under 10 such points left out). A laser sits off the
    sensor's axis, so its points' elevation seen from the origin grows with h / range: KITTI's
    HDL-64E has h = 0.12-0.21 m, which moves a laser across one to four rows of a 0.43 deg grid
    between 20 m and 3 m; the fit leaves 0.002 deg."""
    xyz = np.asarray(xyz, np.float64)
    rxy = np.hypot(xyz[:, 0], xyz[:, 1])
    m = rxy > 2.0
    u, t, g = 1 / rxy[m], xyz[m, 2] / rxy[m], np.asarray(ring)[m]
    K = int(np.max(ring)) + 1
    n, su, suu, st, sut = (np.bincount(g, w, K) for w in (None, u, u * u, t, u * t))
    det = np.where(np.abs(n * suu - su * su) > 1e-12, n * suu - su * su, np.inf)
    h = (n * sut - su * st) / det
    a = (st - h * su) / np.maximum(n, 1)
    return np.c_[np.degrees(np.arctan(a)), h][n >= 10]  # a ring with fewer points tells nothing


def laser_channels(lasers: np.ndarray, grid: SensorGrid, start: np.ndarray) -> np.ndarray:
    """Where the sensor's lasers (K, 2) (`fit_lasers`) fall at each pixel's start range start
    (R, C) metres (0: none): (LASER_CHANNELS, R, C) float32, the number of lasers in the
    pixel's row / 2, the in-row offset of the lowest of them (rows, -0.5 .. 0.5) and the signed
    distance to the nearest laser (rows, within +-2); all 0 without a start. The image's pixel
    is a return of one of the lasers its row holds at that range, or none where it holds none."""
    R, C = start.shape
    el_row = np.radians(grid.down) + np.arange(R) * grid.step
    # In tan(elevation), to first order about the pixel's row: rows = (tan - tan_row) cos^2 / step.
    tan_row, scale = np.tan(el_row)[:, None], (np.cos(el_row) ** 2 / grid.step)[:, None]
    inv = np.where(start > 0, 1 / np.maximum(start * np.cos(el_row)[:, None], 1e-3), 0).astype(np.float32)
    base = ((-tan_row) * scale).astype(np.float32)
    scale = scale.astype(np.float32)
    count = np.zeros((R, C), np.float32)
    lowest = np.full((R, C), np.inf, np.float32)
    nearest = np.full((R, C), np.inf, np.float32)
    for e, h in lasers:  # K passes over the image: a laser is one formula, the pixels are the vector
        f = base + scale * np.float32(math.tan(math.radians(e))) + (scale * np.float32(h)) * inv
        inside = (f >= -0.5) & (f < 0.5)
        count += inside
        np.minimum(lowest, np.where(inside, f, np.inf), out=lowest)
        nearest = np.where(np.abs(f) < np.abs(nearest), f, nearest)
    has = start > 0
    return np.stack(
        [
            np.where(has, count / 2, 0),
            np.where(has & np.isfinite(lowest), lowest, 0),
            np.where(has, np.clip(nearest, -2, 2), 0),
        ]
    ).astype(np.float32)


@dataclass
class ImageSpec:
    channels: int = 32
    # (rows, columns) dilation of each residual block of two 3x3 convolutions
    dilations: list = field(default_factory=lambda: [[1, 1], [1, 2], [2, 4], [4, 8], [8, 16], [1, 32], [2, 2], [1, 1]])
    residual_scale: float = 0.1  # the start is right to a few cm on most surfaces
    # The denser sensor's laser table, [[elevation deg, vertical offset m], ...] top first
    # (`fit_lasers`, from the training's full-resolution scans); empty: no laser channels.
    lasers: list = field(default_factory=list)
    grid: list = field(default_factory=lambda: [-24.8, 2.0, 64, 1024])  # SensorGrid(down, up, rows, cols)

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def in_channels(self) -> int:
        return IN_CHANNELS + (LASER_CHANNELS if self.lasers else 0)

    @property
    def sensor_grid(self) -> SensorGrid:
        down, up, rows, cols = self.grid
        return SensorGrid(float(down), float(up), int(rows), int(cols))


class _Block(nn.Module):
    """x + conv(relu(conv(x))), 3x3 at dilation (rows, columns), circular in azimuth."""

    def __init__(self, c: int, dilation: tuple[int, int]):
        super().__init__()
        self.d = tuple(int(v) for v in dilation)
        self.c1, self.c2 = nn.Conv2d(c, c, 3, dilation=self.d), nn.Conv2d(c, c, 3, dilation=self.d)

    def _pad(self, x: torch.Tensor) -> torch.Tensor:
        dr, dc = self.d
        return F.pad(F.pad(x, (dc, dc, 0, 0), mode="circular"), (0, 0, dr, dr))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.c2(self._pad(F.relu(self.c1(self._pad(x)))))


class ImageNet(nn.Module):
    """(B, IN_CHANNELS, R, C) -> (B, 2, R, C): log-range residual over the start (x
    residual_scale) and return log-odds, per pixel. Columns: any width for a crop (circular
    padding then joins its ends; training crops see that seam too)."""

    def __init__(self, spec: ImageSpec | None = None):
        super().__init__()
        self.spec = spec or ImageSpec()
        c = self.spec.channels
        self.inp = nn.Conv2d(self.spec.in_channels, c, 1)
        self.blocks = nn.ModuleList(_Block(c, d) for d in self.spec.dilations)
        self.out = nn.Conv2d(c, 2, 1)
        nn.init.zeros_(self.out.weight)  # an untrained model answers the start, return p = 0.5
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.inp(x))
        for block in self.blocks:
            h = block(h)
        out = self.out(F.relu(h))
        return torch.cat([out[:, :1] * self.spec.residual_scale, out[:, 1:]], 1)


@dataclass
class ImagePrediction:
    """The model's answer for one scan on its grid: range (R, C) float32 metres along each
    pixel's ray, p (R, C) float32 probability of a return, fill (R, C) bool the pixels to fill
    (rows the input does not cover, columns it does); with a laser table its ray's elevation
    (R, C) float32 in rows, the pixel's laser's (else its row's centre)."""

    range: np.ndarray
    p: np.ndarray
    fill: np.ndarray
    kept: np.ndarray  # (R,) bool the input's rows
    at_row: np.ndarray | None = None


class ImageProjector:
    """Runs an ImageNet on a scan (torch on `device`, CUDA when present); `predict` gives the
    range and return probability of every pixel it should fill."""

    image_model = True  # pipeline.method.scan.upsample routes the grid seeding to upsample_image

    def __init__(self, net: ImageNet, device: str = "auto", meta: dict | None = None):
        from pipeline.method.common.projector import resolve_device

        self.device = resolve_device(device)
        self.net = net.to(self.device).eval()
        self.grid = net.spec.sensor_grid
        self.meta = meta or {}

    def predict(self, xyz: np.ndarray) -> ImagePrediction:
        """The prediction (ImagePrediction) for a scan's points xyz (N, 3) metres."""
        img, offset = scan_image(xyz, self.grid)
        kept = input_rows(img)
        x, log_start, _ = network_input(img, offset, kept, self.grid, self.net.spec.lasers)
        with torch.inference_mode():
            out = self.net(torch.from_numpy(x[None]).to(self.device))[0].float().cpu().numpy()
        rng = np.exp(log_start + out[0] + LOG_R0).astype(np.float32)
        p = (1 / (1 + np.exp(-out[1]))).astype(np.float32)
        cols = (img > 0).any(0)
        cols = cols | np.roll(cols, 1) | np.roll(cols, -1)  # the input's columns and one each side
        # The new point goes where the pixel's laser is, not to its row's centre.
        at_row = laser_row(x[IN_CHANNELS:]).astype(np.float32) if self.net.spec.lasers else None
        return ImagePrediction(rng, p, ~kept[:, None] & cols[None, :], kept, at_row)

    def save(self, path: str | Path, meta: dict | None = None) -> None:
        sd = {k: t.detach().cpu() for k, t in self.net.state_dict().items()}
        torch.save(
            {"format": FORMAT, "spec": self.net.spec.to_dict(), "net": sd, "meta": {**self.meta, **(meta or {})}}, path
        )


def with_lasers(net: ImageNet, lasers: np.ndarray) -> ImageNet:
    """net grown to read the laser channels of the table lasers (K, 2): a copy whose input
    weights for them are 0, so its network answers as net's until it is trained (the start
    it is given moves to each pixel's laser, `network_input`)."""
    grown = ImageNet(ImageSpec(**{**net.spec.to_dict(), "lasers": np.asarray(lasers, float).round(5).tolist()}))
    sd = net.state_dict()
    w = sd["inp.weight"]
    sd["inp.weight"] = torch.cat([w, w.new_zeros(w.shape[0], LASER_CHANNELS, *w.shape[2:])], 1)
    grown.load_state_dict(sd)
    return grown


def load_image_projector(path: str | Path | None = None, device: str = "auto") -> ImageProjector:
    """The shipped sensor-image model (pipeline/models/sapcu_image.pt) unless `path` names another."""
    path = Path(path) if path else IMAGE_MODEL
    if not path.is_file():
        raise InputError(f"{path}: no sensor-image model file (train one with `sapcu train-image`)")
    net, meta = load_model_file(path, FORMAT, lambda spec: ImageNet(ImageSpec(**spec)), "sensor-image model")
    return ImageProjector(net, device=device, meta=meta)


def place_points(pred: ImagePrediction, grid: SensorGrid, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The exact count: `count` new points on the pixels to fill, those the model expects to
    hold a return (p >= 0.5) first. With fewer such pixels than points each gets several, evenly
    spread across its azimuth bin (a denser sensor fires several times per bin: KITTI's HDL-64E
    ~2 per bin of 1024; at most MAX_PER_PIXEL, else one InputError); with more, the nearest the
    gap's middle first (a sparser fill keeps the rows between the input's), golden-ratio steps
    within a row. Each point lies at its pixel's range along its ray, at the elevation of the
    pixel's laser where the model has a laser table. Returns points (count, 3) float64 metres
    and their rows (count,) int64."""
    rows, cols = np.nonzero(pred.fill)
    if count <= 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    if count > MAX_PER_PIXEL * len(rows):
        raise InputError(
            f"scan: {count} new points for {len(rows)} pixels of the sensor image's rows the input lacks "
            f"({int(pred.kept.sum())} of its {len(pred.kept)} rows hold the input): the sensor-image model adds "
            "rows to a sparser scan; for this one use the scan networks (no --model)"
        )
    p = pred.p[rows, cols]
    key = np.abs(gaps(pred.kept)[2][rows] - 0.5) + (np.arange(len(rows)) * GOLDEN % 1.0) * 1e-3
    order = np.lexsort((key, p < 0.5))
    sure = int((p >= 0.5).sum())
    n_pix = min(count, sure) if sure else min(count, len(rows))
    pix = order[:n_pix]
    per = np.full(n_pix, count // n_pix, np.int64)
    per[: count % n_pix] += 1
    pix_of = np.repeat(pix, per)
    k = np.arange(count) - np.repeat(np.cumsum(per) - per, per)  # each point's index in its pixel
    frac = (k + 0.5) / np.repeat(per, per)
    r, c = rows[pix_of], cols[pix_of]
    el = r if pred.at_row is None else pred.at_row[r, c]
    xyz = grid.rays(el, c + frac) * pred.range[r, c][:, None].astype(np.float64)
    return xyz, r
