"""The training commands' configs, in one module without torch: the CLI reads their defaults
for its help when it builds the parser, and importing torch for that cost every `sapcu`
command 1.4 s. TrainConfig: the paper's per-seed networks (pipeline.training.train);
ObjectTrainConfig: the graph method's (pipeline.training.object_train); ScanTrainConfig: the scan
networks (pipeline.training.scan_train); ContextTrainConfig: the scene-context range model
(pipeline.training.context_train); ImageTrainConfig: the sensor-image model
(pipeline.training.image_train)."""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field


def _spec(module: str, name: str) -> dict:
    """The default network spec of pipeline.method.<module>.<name> as a dict (imports torch, so
    only when a config is made)."""
    return getattr(importlib.import_module(f"pipeline.method.{module}"), name)().to_dict()


@dataclass
class TrainConfig:
    """`sapcu train --method paper`: the paper's per-seed f_n / f_d (pipeline.training.train)."""

    out: str = "runs/train"
    steps: int = 20000
    batch: int = 1024  # seeds per step
    lr: float = 1e-4  # Adam (paper); cosine-decayed to lr/20 when cosine=True
    cosine: bool = True
    k_range: tuple[int, int] = (20, 40)  # neighbourhood sizes drawn per step (inference k=32)
    k_max: int = 48
    k_infer: int = 32  # neighbourhood size written into the model (paper: 100)
    shapes: int = 200  # procedural library size
    mesh_dir: str | None = None  # extra user meshes
    clouds: int = 4000  # pretext draws in the pool
    seeds_per_cloud: int = 64
    cloud_points: tuple[int, int] = (1024, 4096)  # sparse cloud sizes (paper: 2048)
    eps: float = 0.005  # band margin epsilon of paper 3.2
    direction_jitter_deg: float = 3.0  # noise on W_r's direction while training f_d
    spec: dict = field(default_factory=lambda: _spec("common.networks", "NetSpec"))
    seed: int = 0
    device: str = "auto"
    threads: int = 0
    log_every: int = 50
    ckpt_every: int = 1000


@dataclass
class ObjectTrainConfig:
    """`sapcu train` (graph): the default object networks (pipeline.training.object_train)."""

    out: str = "runs/object"
    steps: int = 6000
    clouds: int = 1200  # pretext clouds in the pool
    seeds_per_cloud: int = 768  # labelled seeds kept per cloud
    clouds_per_step: int = 4
    seeds_per_step: int = 2048
    shapes: int = 200  # procedural library size
    mesh_dir: str | None = None
    cloud_points: tuple[int, int] = (1024, 4096)
    oversample: float = 1.5  # as UpsampleConfig.graph_oversample
    lr: float = 2e-3  # Adam, cosine-decayed to 0
    spec: dict = field(default_factory=lambda: _spec("objects.net", "ObjectNetSpec"))
    seed: int = 0
    threads: int = 1


@dataclass
class ScanTrainConfig:
    """`sapcu train-scan`: the scan networks (pipeline.training.scan_train); ContextTrainConfig: the scene-context range model
    (pipeline.training.context_train)."""

    out: str = "runs/scan"
    scenes: int = 12  # procedural streets (seeds 1000.. so none is the demo's drive)
    frames: int = 3  # scans per street
    decimations: tuple = ("beams:8", "beams:4", "beams:2", "random:8", "random:4", "random:2")
    scans: tuple = ()  # full-resolution scans / datasets (pipeline.training.scan_sources): their own surface labels them
    scan_repeats: int = 4  # decimations per kind of each source (other phases / subsets), spread over its frames
    scan_frames: int = 8  # frames read per dataset, evenly spaced (0 = all)
    mix: float | None = None  # share of steps on scan episodes (None: every episode equally likely)
    init: str | None = None  # scan model to start from (fine-tuning); None = random init
    ckpt_every: int = 250  # steps between OUT/train.pt checkpoints
    seeds_per_episode: int = 40000
    min_range: float = 2.0
    max_range: float = 50.0
    steps: int = 4000
    batch: int = 4096  # seeds per step
    lr: float = 2e-3
    seed: int = 0
    threads: int = 0
    width: int = 48  # hidden units of every layer of the encoder and both heads (ScanNetSpec)


@dataclass
class ContextTrainConfig:
    """`sapcu train-context`: the scene-context range model (pipeline.training.context_train)."""

    out: str = "runs/ctx"
    scans: tuple = ()  # full-resolution scans / datasets (pipeline.training.scan_sources)
    scan_frames: int = 8  # frames read per dataset, evenly spaced (0 = all)
    scenes: int = 8  # simulated streets (seeds 1000..; none is the demo's drive)
    frames: int = 3  # scans per street
    mix: float = 0.7  # share of steps on real scans (when there are both)
    beams: tuple = (2, 3, 4, 5, 6, 7, 8)
    random: tuple = (2, 4, 8)
    beams_p: float = 0.65  # share of beams decimations (the rest random)
    bins_p: float = 0.0  # share of those on uniform elevation bins instead of rings
    # The bins' uniform image: its lowest and highest rows' elevations (deg), rows, columns. A
    # fixed grid, as a range-image protocol's: the HDL-64E's (KITTI's +2 / -24.8 deg, 64 x 1024).
    bins_image: tuple = (-24.8, 2.0, 64, 1024)
    block_p: float = 0.3
    arc_deg: tuple = (60.0, 180.0)  # azimuth crop of 360-degree scans
    full_p: float = 0.1  # share of 360-degree scans kept whole (circular padding)
    queries: int = 12000  # labelled rays per step
    steps: int = 4000
    lr: float = 2e-3
    absent_weight: float = 1.0  # weight of the return / no-return loss
    min_range: float = 2.0
    max_range: float = 50.0
    seed: int = 0
    threads: int = 1
    init: str | None = None
    spec: dict = field(default_factory=lambda: _spec("scan.context", "ContextSpec"))


@dataclass
class ImageTrainConfig:
    """`sapcu train-image`: the sensor-image model (pipeline.training.image_train)."""

    out: str = "runs/img"
    scans: tuple = ()  # full-resolution scans / datasets (pipeline.training.scan_sources)
    scan_frames: int = 8  # frames read per dataset, evenly spaced (0 = all)
    scenes: int = 2  # simulated streets (seeds 1000..; none is the demo's drive)
    frames: int = 1  # scans per street
    # The sensor image (the output's grid): lowest and highest rows' elevations (deg), rows,
    # columns; by default the HDL-64E's of KITTI, the range-image protocol's.
    grid: tuple = (-24.8, 2.0, 64, 1024)
    keep_every: int = 4  # one row in keep_every kept (16 -> 64 beams) ...
    other_p: float = 0.3  # ... or, on this share of the steps, one in k = 2..8
    phase_p: float = 0.5  # share of the steps keeping the lowest row (else any phase)
    crop: int = 256  # columns per training crop
    batch: int = 2  # crops per step
    steps: int = 2000  # the shipped model: 3 runs of 2000, each --init the last (pipeline/models/README.md)
    lr: float = 2e-3
    absent_weight: float = 3.0  # weight of the return / no-return loss against metres of range
    # Fit the sensor's laser table on the full-resolution scans and show the network where its
    # lasers fall (image_model.laser_channels); a fine-tune of a model without one grows it.
    lasers: bool = True
    min_range: float = 1.0
    max_range: float = 120.0
    seed: int = 0
    threads: int = 0
    init: str | None = None
    spec: dict = field(default_factory=lambda: _spec("scan.image_model", "ImageSpec"))
