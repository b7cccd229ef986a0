"""Fixtures the tests share: ../shared (or a skip), the CLI run as a real process (to
completion, or started and always reaped), the projector model, a fake PU-GAN split on disk,
and distances to a triangle mesh.

The helpers behind them stay importable from tests/ (stream_helpers, data_helpers,
format_writers) for the classes and builders a test calls with its own arguments.

Markers (pyproject.toml): `slow` for tests that start processes or sockets, or take more than
a few seconds. `pytest -m "not slow"` runs the quick ones; plain `pytest` (scripts/test.sh,
.ci/run) runs everything.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"  # ../shared: dev data and reference scorers, absent on a fresh machine


def run_cli(*args, timeout: float = 600, cwd: Path = REPO, env: dict | None = None) -> subprocess.CompletedProcess:
    """`python -m pipeline.app.cli ARGS` to completion (str() of each argument), stdout and stderr
    captured as text, one thread for the numeric libraries."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "pipeline.app.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
        env=env,
    )


@pytest.fixture(scope="session")
def shared() -> Path:
    """../shared (dev KITTI scans, PU-GAN, reference scorers); the test skips without it."""
    if not (SHARED / "data").is_dir():
        pytest.skip("no ../shared/data (dev data absent on this machine)")
    return SHARED


@pytest.fixture(scope="session")
def cli():
    """run_cli: the CLI as a real process, to completion."""
    return run_cli


@pytest.fixture
def spawn():
    """Start `sapcu ARGS` in the background (stream_helpers.sapcu: output captured, text); every
    process still running when the test ends is killed and reaped, pass or fail."""
    from stream_helpers import sapcu

    procs = []

    def start(*args, **kw):
        p = sapcu(*map(str, args), **kw)
        procs.append(p)
        return p

    yield start
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.communicate(timeout=30)


@pytest.fixture(scope="module")
def model():
    """The projector model the node tests use ('' = the shipped one); skips when there is none."""
    from stream_helpers import require_model

    return require_model()


@pytest.fixture(scope="module")
def fake_pugan(tmp_path_factory) -> Path:
    """A --data dir holding pugan/ with one shape 'ball' (data_helpers.write_fake_pugan)."""
    from data_helpers import write_fake_pugan

    return write_fake_pugan(tmp_path_factory.mktemp("data"))


def _mesh_distance(mesh, points: np.ndarray, rho: float = 0.3) -> tuple[np.ndarray, float]:
    """Unsigned distance (Q,) of points (Q, 3) to an open3d TriangleMesh (open3d's raycasting
    scene), and the mesh's chord-sag bound edge_max**2 / (8 * rho): how far its triangles may
    stand off the smooth surface through their vertices, rho its smallest curvature radius
    (0.3: the torus tube, the tightest of the tests' shapes; inf for flat faces). Same units as
    the mesh."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    d = scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy().astype(np.float64)
    v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    edges = np.concatenate([v[t[:, 0]] - v[t[:, 1]], v[t[:, 1]] - v[t[:, 2]], v[t[:, 2]] - v[t[:, 0]]])
    return d, np.linalg.norm(edges, axis=1).max() ** 2 / (8 * rho)


@pytest.fixture(scope="session")
def mesh_distance():
    """f(mesh, points, rho=0.3) -> (distances (Q,), sag bound): points against a triangle mesh, an
    expectation independent of the analytic surfaces' closest_point (which the oracle
    projectors use)."""
    return _mesh_distance
