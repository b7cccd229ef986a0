"""Surface projection (paper 2.2): each seed c goes to c + n * d.

Two projectors share one interface, `project(seeds, cloud, tree, frame) -> (S, 3)`, all in the
unit-cube frame:
* `NeuralProjector`: the trained implicit networks f_n and f_d, batched through torch.
* `OracleProjector`: the exact closest point of an analytic surface, to test the geometry
  independently of learning.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.errors import InputError
from pipeline.method.common.geometry import rotation_to_x
from pipeline.method.common.neighbours import gather_neighbourhoods, knn
from pipeline.method.common.networks import ImplicitNet, NetSpec

DEFAULT_MODEL = Path(__file__).parents[2] / "models" / "sapcu_default.pt"


def resolve_device(device: str = "auto") -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {device!r} requested but CUDA is not available")
    return dev


class NeuralProjector:
    """f_n and f_d with their neighbourhood size k; runs on `device` in batches."""

    method = "paper"  # the object method it serves (pipeline.method.objects.upsample)

    def __init__(self, f_n: ImplicitNet, f_d: ImplicitNet, k: int, device: str = "auto", meta: dict | None = None):
        self.device = resolve_device(device)
        self.f_n = f_n.to(self.device).eval()
        self.f_d = f_d.to(self.device).eval()
        self.k = k
        self.meta = meta or {}

    def predict(self, x: torch.Tensor, scale: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, float, float]:
        """Neighbourhoods x (B, k, 3), scales (B,) -> unit directions (B, 3), distances (B,)
        in the cloud's units, and the seconds spent in f_n and in f_d."""
        t0 = time.perf_counter()
        n = F.normalize(self.f_n(x), dim=1)
        t1 = time.perf_counter()
        rot = rotation_to_x(n)  # W_r: n -> (1, 0, 0)
        d = self.f_d(torch.einsum("bij,bkj->bki", rot, x))[:, 0] * scale
        t2 = time.perf_counter()
        return n, d, t1 - t0, t2 - t1

    @torch.inference_mode()
    def project(self, seeds, cloud, tree, frame=None, batch_size=32768, timings=None, progress=False, k=0):
        out = np.empty_like(seeds, dtype=np.float32)
        k = k or self.k
        times = {"knn": 0.0, "f_n": 0.0, "f_d": 0.0}
        starts = range(0, len(seeds), batch_size)
        if progress:
            from tqdm import tqdm

            starts = tqdm(starts, desc="projecting", unit="batch", leave=False)
        for s in starts:  # batches of seeds, not single seeds
            c = seeds[s : s + batch_size]
            t0 = time.perf_counter()
            _, idx = knn(tree, c, k)
            x, scale = gather_neighbourhoods(cloud, c, idx)
            times["knn"] += time.perf_counter() - t0
            xt = torch.from_numpy(x).to(self.device, non_blocking=True)
            st = torch.from_numpy(scale).to(self.device)
            n, d, tn, td = self.predict(xt, st)
            times["f_n"] += tn
            times["f_d"] += td
            out[s : s + batch_size] = c + (n * d[:, None]).cpu().numpy()
        if timings is not None:
            for key, val in times.items():
                timings[key] = timings.get(key, 0.0) + val
        return out

    def save(self, path: str | Path, meta: dict | None = None) -> None:
        save_projector(path, self.f_n, self.f_d, self.k, {**self.meta, **(meta or {})})


def save_projector(path: str | Path, f_n: ImplicitNet, f_d: ImplicitNet, k: int, meta: dict | None = None) -> None:
    """Write the shippable model file (weights as CPU tensors, the spec, k, free-form meta)."""
    cpu = lambda sd: {name: t.detach().cpu() for name, t in sd.items()}  # noqa: E731
    torch.save(
        {
            "format": "sapcu-projector-1",
            "spec": f_n.spec.to_dict(),
            "k": k,
            "f_n": cpu(f_n.state_dict()),
            "f_d": cpu(f_d.state_dict()),
            "meta": meta or {},
        },
        path,
    )


def load_projector(path: str | Path | None = None, device: str = "auto") -> NeuralProjector:
    """The shipped model (pipeline/models/sapcu_default.pt) unless `path` names another."""
    path = Path(path) if path else DEFAULT_MODEL
    if not path.is_file():
        raise InputError(f"{path}: no model file (train one with `sapcu train`)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        spec = NetSpec(**ckpt["spec"])
        f_n, f_d = ImplicitNet(3, spec), ImplicitNet(1, spec)
        f_n.load_state_dict(ckpt["f_n"])
        f_d.load_state_dict(ckpt["f_d"])
    except Exception as exc:
        raise InputError(
            f"{path}: not a sapcu model ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"
        ) from None
    return NeuralProjector(f_n, f_d, int(ckpt["k"]), device=device, meta=ckpt.get("meta", {}))


class OracleProjector:
    """Exact projection onto an analytic surface given in the cloud's original frame."""

    method = "paper"

    def __init__(self, surface):
        self.surface = surface

    def project(self, seeds, cloud, tree, frame=None, batch_size=None, timings=None, progress=False, k=0):
        t0 = time.perf_counter()
        world = frame.from_unit(seeds) if frame is not None else seeds
        cp = self.surface.closest_point(world)
        out = frame.to_unit(cp, ref=seeds) if frame is not None else cp.astype(np.float32)
        if timings is not None:
            timings["oracle"] = timings.get("oracle", 0.0) + time.perf_counter() - t0
        return out
