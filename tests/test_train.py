"""Training: a short run lowers the losses, the model file round-trips, training resumes."""

import csv

import numpy as np
import pytest
import torch

from pipeline.method.common.config import ObjectConfig
from pipeline.method.common.projector import load_projector
from pipeline.training.train import TrainConfig, train


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("train")
    cfg = TrainConfig(
        out=str(out),
        steps=80,
        batch=256,
        lr=2e-3,
        shapes=4,
        clouds=48,
        seeds_per_cloud=32,
        log_every=10,
        ckpt_every=40,
        threads=1,
        device="cpu",
    )
    model = train(cfg, progress=False)
    return cfg, out, model


def _rows(path):
    with open(path) as fh:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(fh)]


@pytest.mark.slow
def test_short_run_lowers_the_loss(run):
    _, out, _ = run
    rows = _rows(out / "loss.csv")
    assert [r["step"] for r in rows] == list(range(10, 81, 10))
    first, last = rows[0], rows[-1]
    assert last["loss_n"] < 0.8 * first["loss_n"]
    assert last["loss_d"] < 0.8 * first["loss_d"]
    assert (out / "loss.png").stat().st_size > 1000


def test_model_file_round_trips(run):
    _, out, model = run
    proj = load_projector(model, device="cpu")
    state = torch.load(out / "train.pt", weights_only=False)
    assert proj.meta["step"] == state["step"] == 80
    for name, tensor in state["f_n"].items():
        torch.testing.assert_close(proj.f_n.state_dict()[name], tensor)
    x = torch.randn(64, 32, 3)
    scale = torch.ones(64)
    n1, d1, _, _ = proj.predict(x, scale)
    n2, d2, _, _ = load_projector(model, device="cpu").predict(x, scale)
    torch.testing.assert_close(n1, n2)
    torch.testing.assert_close(d1, d2)
    assert torch.allclose(n1.norm(dim=1), torch.ones(64), atol=1e-5)


def test_resume_continues_from_the_checkpoint(run):
    cfg, out, _ = run
    more = TrainConfig(**{**cfg.__dict__, "steps": 100})
    train(more, resume=True, progress=False)
    rows = _rows(out / "loss.csv")
    assert rows[-1]["step"] == 100 and rows[-3]["step"] == 80  # appended, not restarted
    assert load_projector(out / "model.pt", device="cpu").meta["step"] == 100


def test_pool_is_cached_and_deterministic(run):
    cfg, out, _ = run
    from pipeline.training.train import build_pool

    a = build_pool(cfg, cache=None)
    b = build_pool(cfg, cache=out / "cache")  # written by the run, same seed
    np.testing.assert_array_equal(a.offsets, b.offsets)
    np.testing.assert_array_equal(a.distance, b.distance)


# ------------------------------------------------------------------ the graph method's networks
@pytest.mark.slow
def test_graph_training_from_the_cli_gives_a_working_model(tmp_path):
    """`sapcu train --method graph`: pretext clouds of procedural meshes, labelled by the meshes;
    the model file loads, differs from a fresh network, and upsamples to the exact count."""
    from pipeline.app import cli
    from pipeline.method.objects.net import ObjectNet, load_object_projector
    from pipeline.method.objects.upsample import upsample
    from pipeline.synthetic.surfaces import Sphere

    out = tmp_path / "graph"
    args = ["train", "--method", "graph", "--out", str(out), "--steps", "60", "--clouds", "10"]
    assert cli.main(args + ["--shapes", "3", "--seeds-per-cloud", "256", "--threads", "1"]) == 0
    rows = _rows(out / "loss.csv")
    assert [r["step"] for r in rows] == [1, 50, 60]
    assert all(np.isfinite(r["displacement"]) and r["displacement"] > 0 for r in rows)
    proj = load_object_projector(out / "model.pt")
    assert proj.meta["config"]["steps"] == 60 and "procedural" in proj.meta["data"]
    fresh = ObjectNet().state_dict()
    assert any(not torch.equal(fresh[k], v) for k, v in proj.net.state_dict().items())
    pts = Sphere().sample_poisson(512, seed=3)
    assert len(upsample(pts, ObjectConfig(rate=2.5), proj).points) == 1280


def test_graph_training_rejects_paper_only_options(tmp_path):
    from pipeline.app import cli

    assert cli.main(["train", "--method", "graph", "--resume", "--out", str(tmp_path)]) == 2
