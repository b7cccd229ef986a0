"""The implicit network: one module serves both f_n (out 3, a direction) and f_d (out 1, a distance).

Input: a seed's k neighbours relative to the seed, scale-normalised, (B, k, 3) float32
(see `pipeline.method.common.neighbours.gather_neighbourhoods`). Two encoders:

* "pointnet" (default): a shared per-neighbour MLP, then max- and mean-pooling. It is what makes
  projection cheap: about 0.3 MFLOP per seed per network instead of the ~480 MFLOP of DGCNN over
  100 neighbours, so a 2048 -> 8192 shape projects in well under a second on a 2-core CPU.
* "dgcnn": the paper's architecture (section 3.1): DGCNN EdgeConv encoder to a 2048-d vector,
  then FC 1024-512-128 with BatchNorm + ReLU. Selectable; far slower.

Pooling is symmetric, so the same weights accept any k at inference.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import nn


@dataclass
class NetSpec:
    encoder: str = "pointnet"  # "pointnet" | "dgcnn"
    widths: list[int] = field(default_factory=lambda: [64, 128])  # per-neighbour MLP (pointnet)
    head: list[int] = field(default_factory=lambda: [128, 64])  # FC layers before the output
    graph_k: int = 20  # EdgeConv neighbours (dgcnn)

    @staticmethod
    def paper() -> NetSpec:
        return NetSpec(encoder="dgcnn", widths=[64, 64, 128, 256], head=[1024, 512, 128])

    def to_dict(self) -> dict:
        return asdict(self)


def mlp(sizes: list[int], norm: bool = False) -> nn.Sequential:
    """Linear (+ BatchNorm) + ReLU per consecutive pair of sizes: the hidden layers of every
    network here (the paper's, the scan and the object networks)."""
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers.append(nn.Linear(a, b))
        if norm:
            layers.append(nn.BatchNorm1d(b))
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def in_frame(v: torch.Tensor, frame) -> torch.Tensor:
    """Coordinates (M, K, 3) of vectors v (M, K, 3) in per-row frames (three (M, 3) axes)."""
    return torch.stack([(v * e[:, None]).sum(-1) for e in frame], -1)


def normal_frame(n: torch.Tensor):
    """W_r of the paper as three (S, 3) rows (n, b1, b2): a rotation taking unit n to (1, 0, 0)
    (Duff et al. 2017's branchless orthonormal basis; cheaper than Rodrigues per seed)."""
    sign = torch.where(n[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    b1 = torch.stack([1.0 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], 1)
    b2 = torch.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], 1)
    return n, b1, b2


def model_format(path) -> str | None:
    """The "format" a sapcu model file declares, or None when it is no readable model file
    (load_model_file then says what is wrong with it)."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True).get("format")
    except Exception:
        return None


def load_model_file(path, fmt: str, build, what: str):
    """(net, meta) from a model file of format `fmt`: build(spec dict) makes the network, whose
    weights the file then fills. A missing file, another format or weights that do not fit are
    one InputError naming `what` (e.g. "scan model"); the file's own error text, first line."""
    from pathlib import Path

    from pipeline.errors import InputError

    path = Path(path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        if ckpt.get("format") != fmt:
            raise ValueError(f"format {ckpt.get('format')!r}, expected {fmt!r}")
        net = build(ckpt["spec"])
        net.load_state_dict(ckpt["net"])
    except Exception as exc:
        raise InputError(
            f"{path}: not a sapcu {what} ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"
        ) from None
    return net, ckpt.get("meta", {})


class PointNetEncoder(nn.Module):
    """(B, k, 3) -> (B, 2 * widths[-1]): per-neighbour MLP on (x, y, z, |p|), max || mean pool."""

    def __init__(self, widths: list[int]):
        super().__init__()
        self.mlp = mlp([4] + list(widths), norm=False)
        self.out_dim = 2 * widths[-1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.cat([x, x.norm(dim=-1, keepdim=True)], dim=-1)
        f = self.mlp(x)
        return torch.cat([f.amax(dim=1), f.mean(dim=1)], dim=-1)


class DGCNNEncoder(nn.Module):
    """The paper's encoder: EdgeConv layers over a kNN graph of the neighbours, to 2048-d."""

    def __init__(self, widths: list[int], graph_k: int, emb: int = 1024):
        super().__init__()
        self.k = graph_k
        self.convs = nn.ModuleList()
        last = 3
        for w in widths:
            self.convs.append(
                nn.Sequential(nn.Conv2d(2 * last, w, 1, bias=False), nn.BatchNorm2d(w), nn.LeakyReLU(0.2))
            )
            last = w
        self.embed = nn.Sequential(nn.Conv1d(sum(widths), emb, 1, bias=False), nn.BatchNorm1d(emb), nn.LeakyReLU(0.2))
        self.out_dim = 2 * emb

    def _edge_features(self, x: torch.Tensor) -> torch.Tensor:  # x (B, C, k)
        k = min(self.k, x.shape[2])
        idx = torch.cdist(x.transpose(1, 2), x.transpose(1, 2)).topk(k, largest=False).indices  # (B, k, g)
        nb = torch.gather(
            x.unsqueeze(2).expand(-1, -1, x.shape[2], -1), 3, idx.unsqueeze(1).expand(-1, x.shape[1], -1, -1)
        )
        centre = x.unsqueeze(3).expand_as(nb)
        return torch.cat([nb - centre, centre], dim=1)  # (B, 2C, k, g)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.transpose(1, 2)  # (B, 3, k)
        feats = []
        for conv in self.convs:
            x = conv(self._edge_features(x)).amax(dim=-1)
            feats.append(x)
        f = self.embed(torch.cat(feats, dim=1))
        return torch.cat([f.amax(dim=2), f.mean(dim=2)], dim=1)


class ImplicitNet(nn.Module):
    """f_n (out_dim=3) or f_d (out_dim=1): neighbourhood (B, k, 3) -> (B, out_dim)."""

    def __init__(self, out_dim: int, spec: NetSpec | None = None):
        super().__init__()
        self.spec = spec or NetSpec()
        if self.spec.encoder == "pointnet":
            self.encoder = PointNetEncoder(self.spec.widths)
        elif self.spec.encoder == "dgcnn":
            self.encoder = DGCNNEncoder(self.spec.widths, self.spec.graph_k)
        else:
            raise ValueError(f"unknown encoder {self.spec.encoder!r}")
        self.head = mlp([self.encoder.out_dim] + list(self.spec.head), norm=True)
        self.out = nn.Linear(self.spec.head[-1], out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.head(self.encoder(x)))
