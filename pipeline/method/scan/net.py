"""f_n and f_d for scans, "encode once, query many" (issue 9).

The paper's networks read each seed's raw k-neighbourhood: ~0.5 MFLOP per seed per network,
~60 us per seed on this CPU, 40 s for a full scan. Here the work is split:

* `PointEncoder`, once per scan: each input point reads its 8 range-image neighbours
  (`pipeline.method.scan.rangeimage.range_neighbours`), in its own ray frame and in units of its own spacing,
  through a small PointNet, to a 16-d descriptor of the local surface.
* `f_n` / `f_d`, once per seed: the seed reads its triangle's three input points: their offsets
  (in the seed's ray frame, in units of s = RMS offset), their barycentric weights and the
  weighted mean of their descriptors, through 2-layer heads. f_n gives the direction n; f_d reads
  the offsets rotated by W_r (n -> (1, 0, 0)) as in the paper and gives the distance d / s.
  ~8 kFLOP (4k multiply-adds) per seed for both.

The projected point is c + n * d (paper 2.2). f_d also estimates how far that point still is
from the surface; the outlier test (2.3) drops the seeds it is least sure of.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from pipeline.errors import InputError
from pipeline.method.common.networks import in_frame, load_model_file, mlp, normal_frame
from pipeline.method.scan.rangeimage import RangeImage

SCAN_MODEL = Path(__file__).parents[2] / "models" / "sapcu_scan.pt"
FORMAT = "sapcu-scan-projector-1"


@dataclass
class ScanNetSpec:
    # Width 48 (issue 11), on the held-out half of the dev scans (F@0.1 / new points off, beams;
    # random): 32 wide 0.657 / 4.2 cm; 0.831 / 1.7 cm -- 48: 0.667 / 3.9 cm; 0.833 / 1.5 cm --
    # 64: 0.667 / 4.0 cm; 0.835 / 1.5 cm. 48 costs ~2x 32's encode + f_n+f_d seconds, 64 ~3.5x
    # (full scan 0.51-0.56 s vs 0.84-1.06 s in all, the FOV target 0.15 s missed at 64).
    point_widths: list[int] = field(default_factory=lambda: [48, 48])  # per-neighbour MLP
    feature: int = 16  # descriptor per input point
    head: list[int] = field(default_factory=lambda: [48, 48])  # f_n / f_d hidden layers

    def to_dict(self) -> dict:
        return asdict(self)


class PointEncoder(nn.Module):
    """(N, K, 3) neighbour offsets (ray frame, / spacing) -> (N, feature): MLP, max || mean pool."""

    def __init__(self, spec: ScanNetSpec):
        super().__init__()
        self.mlp = mlp([4] + spec.point_widths)
        self.out = nn.Linear(2 * spec.point_widths[-1], spec.feature)

    def forward(self, off: torch.Tensor) -> torch.Tensor:
        f = self.mlp(torch.cat([off, off.norm(dim=-1, keepdim=True)], -1))
        return self.out(torch.cat([f.amax(1), f.mean(1)], -1))


class ScanNet(nn.Module):
    """The encoder and both heads. Head input: descriptor (F) + 3 offsets (9) + bary (3) + log s (1)."""

    def __init__(self, spec: ScanNetSpec | None = None):
        super().__init__()
        self.spec = spec or ScanNetSpec()
        width = self.spec.feature + 13
        self.encoder = PointEncoder(self.spec)
        self.f_n = nn.Sequential(mlp([width] + self.spec.head), nn.Linear(self.spec.head[-1], 3))
        # f_d's second output: the expected distance of the projected point from the surface
        # (units of s), the confidence the outlier test reads.
        self.f_d = nn.Sequential(mlp([width] + self.spec.head), nn.Linear(self.spec.head[-1], 2))

    def heads(self, feat, off, bary, log_s):
        """feat (S, F), off (S, 3, 3) seed-frame offsets / s, bary (S, 3), log_s (S,) ->
        n (S, 3) unit, seed frame; d (S,) and the expected residual error err (S,), units of s."""
        flat = lambda o: torch.cat([feat, o.reshape(len(o), 9), bary, log_s[:, None]], 1)  # noqa: E731
        n = F.normalize(self.f_n(flat(off)), dim=1)
        w_r = normal_frame(n.detach() if self.training else n)  # W_r: n -> (1, 0, 0)
        out = self.f_d(flat(in_frame(off, w_r)))
        return n, out[:, 0], out[:, 1]


def ray_frame(xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The sensor's frame at points (M, 3): e_r along the ray, e_az the azimuth tangent,
    e_up = e_r x e_az, each (M, 3). No trigonometry: it runs over a million seeds."""
    e_r = F.normalize(xyz, dim=1)
    e_az = F.normalize(torch.stack([-xyz[:, 1], xyz[:, 0], torch.zeros_like(xyz[:, 0])], 1), dim=1)
    return e_r, e_az, torch.cross(e_r, e_az, dim=1)


def point_inputs(xyz: torch.Tensor, nb: torch.Tensor) -> torch.Tensor:
    """(N, 8, 3) offsets of every input point's range-image neighbours nb (N, 8), in its ray
    frame, in units of its own spacing (RMS neighbour offset)."""
    off = in_frame(xyz[nb] - xyz[:, None], ray_frame(xyz))
    scale = off.square().sum(-1).mean(-1).sqrt().clamp_min(1e-6)
    return off / scale[:, None, None]


def seed_inputs(corners: torch.Tensor, seed: torch.Tensor, bary: torch.Tensor):
    """What a seed's heads read, from its triangle's corners (S, 3, 3) metres, the seed (S, 3) and
    its barycentric weights (S, 3): the corner order (S, 3) by weight (largest first), the sorted
    weights (S, 3), offsets corner - seed in the seed's ray frame / s (S, 3, 3), s (S,) metres,
    and the ray frame (three (S, 3) axes)."""
    bary, order = bary.sort(dim=1, descending=True)
    corners = torch.take_along_dim(corners, order[:, :, None], 1)
    frame = ray_frame(seed)
    off = in_frame(corners - seed[:, None], frame)
    s = off.square().sum(-1).mean(-1).sqrt().clamp_min(1e-6)
    return order, bary, off / s[:, None, None], s, frame


class SeedProjector(Protocol):
    """What the range-image path (`pipeline.method.scan.upsample.upsample_rangeimage`) asks of a projector:
    `ScanProjector` (the networks), `OracleScanProjector` (exact, for tests) and
    `pipeline.method.scan.baselines.RangeInterpolation` (seeds left on their triangles) all have this shape."""

    def encode(self, img: RangeImage) -> Any:
        """Whatever project() reads of every input point, made once per scan."""

    def project(
        self,
        img: RangeImage,
        feats: Any,
        tri: np.ndarray,
        seed_xyz: np.ndarray,
        bary: np.ndarray,
        batch_size: int = ...,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Seeds (S, 3) metres on triangles tri (S, 3) with weights bary (S, 3) -> their surface
        points (S, 3) float32 metres and expected remaining distance to the surface (S,) metres."""


class ScanProjector:
    """Projects a scan's seeds onto its surface with a ScanNet, on `device`.

    backend "auto": the fused numba kernels (pipeline.method.scan.kernels) on the CPU, torch on CUDA;
    "torch": torch everywhere (the reference; training uses the same modules)."""

    def __init__(self, net: ScanNet, device: str = "auto", meta: dict | None = None, backend: str = "auto"):
        from pipeline.method.common.projector import resolve_device

        if backend not in ("auto", "torch"):
            raise InputError(f"backend must be 'auto' or 'torch', got {backend!r}")
        self.device = resolve_device(device)
        self.net = net.to(self.device).eval()
        self.meta = meta or {}
        self.backend = "numba" if backend == "auto" and self.device.type == "cpu" else "torch"
        if self.backend == "numba":
            from pipeline.method.scan import kernels as scan_kernels

            enc, F = self.net.encoder, self.net.spec.feature
            try:
                self._enc_w = scan_kernels.layers(nn.Sequential(enc.mlp, enc.out))
                self._n_w, n_desc = scan_kernels.head_layers(self.net.f_n, F)
                self._d_w, d_desc = scan_kernels.head_layers(self.net.f_d, F)
                self._desc_rows = np.ascontiguousarray(np.hstack([n_desc, d_desc]))  # (F, 2 H)
            except ValueError:  # another architecture than the kernels': torch serves it
                self.backend = "torch"

    def encode(self, img: RangeImage):
        """What the seeds read of every input point, once per scan: descriptors (N, feature) as a
        device tensor on torch; on the numba backend those descriptors already through both
        heads' first-layer descriptor rows, (N, 2 H) numpy."""
        nb = img.neighbours
        if self.backend == "numba":
            from pipeline.method.scan import kernels as scan_kernels

            with scan_kernels.one_blas_thread():
                return scan_kernels.encode_points(img.xyz32, nb, *self._enc_w, self._desc_rows)
        with torch.inference_mode():
            xyz = torch.from_numpy(img.xyz32).to(self.device)
            return self.net.encoder(point_inputs(xyz, torch.from_numpy(nb).to(self.device)))

    def project(
        self, img: RangeImage, feats, tri: np.ndarray, seed_xyz: np.ndarray, bary: np.ndarray, batch_size: int = 131072
    ) -> tuple[np.ndarray, np.ndarray]:
        """Seeds (S, 3) metres on triangles tri (S, 3) with weights bary (S, 3), the scan's
        descriptors `feats` (from encode) -> projected points (S, 3) float32 and f_d's estimate of
        their remaining distance from the surface, (S,) float32 metres (the outlier test's input)."""
        if self.backend == "numba":
            from pipeline.method.scan import kernels as scan_kernels

            with scan_kernels.one_blas_thread():
                return scan_kernels.project_seeds(
                    img.xyz32, feats, tri, np.ascontiguousarray(bary, np.float32), self._n_w, self._d_w
                )
        return self._project_torch(img, feats, tri, bary, batch_size)

    @torch.inference_mode()
    def _project_torch(self, img, feats, tri, bary, batch_size):
        xyz = torch.from_numpy(img.xyz32).to(self.device)
        out = torch.empty((len(tri), 3), dtype=torch.float32)
        error = torch.empty(len(tri), dtype=torch.float32)
        tri_t, bary_t = torch.from_numpy(tri), torch.from_numpy(np.ascontiguousarray(bary, np.float32))
        for a in range(0, len(tri), batch_size):  # batches of seeds = range-image tiles
            sl = slice(a, a + batch_size)
            tri_b, bary_b = tri_t[sl].to(self.device), bary_t[sl].to(self.device)
            corners = xyz[tri_b]
            seed_b = (corners * bary_b[:, :, None]).sum(1)
            order, b, off, s, frame = seed_inputs(corners, seed_b, bary_b)
            verts = torch.take_along_dim(tri_b, order, 1)
            feat = (feats[verts] * b[:, :, None]).sum(1)
            n, d, err = self.net.heads(feat, off, b, s.log())
            n_world = sum(n[:, j : j + 1] * frame[j] for j in range(3))  # seed frame -> sensor frame
            out[sl] = (seed_b + n_world * (d * s)[:, None]).cpu()
            error[sl] = (err * s).cpu()  # units of s -> metres
        return out.numpy(), error.numpy()

    def save(self, path: str | Path, meta: dict | None = None) -> None:
        sd = {k: t.detach().cpu() for k, t in self.net.state_dict().items()}
        torch.save(
            {"format": FORMAT, "spec": self.net.spec.to_dict(), "net": sd, "meta": {**self.meta, **(meta or {})}}, path
        )


def load_scan_net(path: str | Path | None = None, device: str = "auto", backend: str = "auto") -> ScanProjector:
    """The encode-once scan networks of the shipped model (pipeline/models/sapcu_scan.pt) unless `path`
    names another; what a scan config reads is pipeline.method.scan.upsample.load_scan_projector."""
    path = Path(path) if path else SCAN_MODEL
    if not path.is_file():
        raise InputError(f"{path}: no scan model file (train one with `sapcu train-scan`)")
    net, meta = load_model_file(path, FORMAT, lambda spec: ScanNet(ScanNetSpec(**spec)), "scan model")
    return ScanProjector(net, device=device, meta=meta, backend=backend)


class OracleScanProjector:
    """The scan path's projector interface with the exact closest point of an analytic surface
    (sensor frame) instead of the networks: tests the seeding and merge stages apart from learning."""

    def __init__(self, surface):
        self.surface = surface

    def encode(self, img):
        return None

    def project(self, img, feats, tri, seed_xyz, bary, batch_size=0):
        cp = self.surface.closest_point(np.asarray(seed_xyz, np.float64)).astype(np.float32)
        return cp, np.zeros(len(cp), np.float32)  # exact: no residual error
