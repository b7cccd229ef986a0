"""Self-supervised training of the scan networks: decimation pretexts, labels from a mesh or from
the scan's own surface, a short run that lowers both losses and writes a loadable model."""

import csv

import numpy as np
import pytest

from pipeline.bench.lidar import build_gt_mesh
from pipeline.bench.metrics import MeshDistance
from pipeline.method.common.config import TriangleTests
from pipeline.method.scan.net import load_scan_net
from pipeline.method.scan.rangeimage import estimate_rings
from pipeline.synthetic.surfaces import Box, Plane, Union
from pipeline.training.scan_train import ScanTrainConfig, decimate, make_episode, train_scan
from replay.simulate import Raycaster, Sensor

SCENE = Union((Plane(-1.73, (-60, 60), (-60, 60)), Box((0.5, 30.0, 6.0), (15.0, 0.0, 1.27))))


@pytest.fixture(scope="module")
def full_scan():
    sensor = Sensor(elevations_deg=list(np.linspace(2.0, -24.9, 32)), azimuth_step_deg=0.5, fov_deg=(-90.0, 90.0))
    dirs = sensor.directions()
    t, _ = Raycaster(SCENE.mesh()).cast(np.zeros(3, np.float32), dirs)
    ok = np.isfinite(t) & (t > 2) & (t < 50)
    return (dirs[ok] * t[ok, None]).astype(np.float64)


@pytest.mark.parametrize("how, share", [("beams:4", 0.25), ("random:8", 0.125)])
def test_decimation_pretexts(full_scan, how, share):
    ring = estimate_rings(full_scan)
    keep = decimate(full_scan, how, np.random.default_rng(0), ring)
    assert np.all(np.diff(keep) > 0)  # scan order kept
    assert len(keep) == pytest.approx(share * len(full_scan), rel=0.15)
    if how.startswith("beams"):
        assert len(np.unique(ring[keep] % 4)) == 1  # whole rings, one phase


def test_the_scan_labels_itself(full_scan):
    """Labels from the full scan's own zipper surface: on a plane and a wall, seeds on the
    sparse chords are already on the surface, so their targets are ~0 (the wall's corner aside)."""
    V, T = build_gt_mesh(full_scan)
    ep = make_episode(V, np.zeros(3), MeshDistance(V, T), "beams:4", np.random.default_rng(1), 5000, TriangleTests())
    assert ep is not None and len(ep.verts) == 5000
    move = np.linalg.norm(ep.target, axis=1)  # in units of each seed's spacing
    assert np.median(move) < 0.01
    assert ep.point_off.shape[1:] == (8, 3) and np.isfinite(ep.off).all()


@pytest.mark.slow
def test_short_run_lowers_losses_and_writes_a_model(tmp_path):
    cfg = ScanTrainConfig(
        out=str(tmp_path / "run"),
        scenes=1,
        frames=1,
        decimations=("beams:4", "random:4"),
        seeds_per_episode=8000,
        steps=400,
        batch=1024,
    )
    model = train_scan(cfg, log=lambda s: None)
    rows = list(csv.DictReader(open(tmp_path / "run" / "loss.csv")))
    assert rows[0]["step"] == "1"  # the untrained networks' losses
    for key in ("displacement", "direction"):
        end = np.mean([float(r[key]) for r in rows[-2:]])
        assert end < 0.9 * float(rows[0][key])
    assert (tmp_path / "run" / "loss.png").stat().st_size > 1000
    proj = load_scan_net(model, device="cpu")
    assert proj.meta["config"]["steps"] == 400
