"""Start-up (issue 25): the warm-up scan compiles every kernel the node's first frame needs, the
kernel cache works where the package folder is not writable, and the node reports when it is ready."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from stream_helpers import REPO, Background, endpoint, free_port, small_sensor

from msgs import sockets, wire
from node.node import NodeParams, UpsamplerNode, scan_array
from pipeline.method.common import kernel_cache
from pipeline.method.common.config import ScanConfig

pytest.importorskip("pipeline.method.scan.upsample")


def _kernels():
    """Every numba dispatcher of the kernel modules."""
    from numba.core.registry import CPUDispatcher

    from pipeline.method.objects import kernels as object_kernels
    from pipeline.method.scan import kernels as scan_kernels

    return {
        f"{m.__name__}.{k}": v
        for m in (scan_kernels, object_kernels)
        for k, v in vars(m).items()
        if isinstance(v, CPUDispatcher)
    }


@pytest.mark.parametrize(
    "fields", [("x", "y", "z", "intensity"), ("x", "y", "z"), ("x", "y", "z", "intensity", "ring")]
)
def test_after_the_warm_up_a_real_scan_compiles_no_kernel(model, fields):
    """The first frame from the wire (read-only, each layout, version 2's ring included) finds
    every kernel signature it needs compiled by node.startup.warm_up: nothing is compiled on
    the first frame."""
    from node.methods import make_upsampler
    from node.startup import warm_up
    from replay.simulate import Drive

    upsample = make_upsampler("sapcu", ScanConfig(rate=8.0), model=model)
    warm_up(upsample)
    before = {k: len(d.signatures) for k, d in _kernels().items()}
    sensor = small_sensor()
    pts = Drive(n_frames=1, seed=3, sensor=sensor).scan(0)
    if "ring" in fields:  # each point's beam, by its elevation
        el = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
        ring = np.abs(el[:, None] - np.asarray(sensor.elevations_deg)[None]).argmin(1)
        pts = np.column_stack([pts, ring]).astype(np.float32)
    pts = pts[:, : len(fields)]
    cloud = wire.check(
        [bytes(f) for f in wire.encode(wire.TOPIC_POINTS, pts, seq=0, stamp_ns=0, fields=fields)],
        scan=True,
    )
    assert cloud.version == (2 if "ring" in fields else 1)
    out, _ = upsample(scan_array(cloud), wire.ring_column(cloud.points, cloud.fields))
    assert len(out) > len(pts)
    after = {k: len(d.signatures) for k, d in _kernels().items()}
    assert after == before, {k: (before[k], after[k]) for k in after if after[k] != before[k]}
    assert sum(before.values()) >= 5  # the scan path's kernels were there to compare


def test_the_cache_moves_to_a_user_folder_when_the_package_folder_is_not_writable(tmp_path, monkeypatch):
    """A package whose __pycache__ cannot be written (here: a file in its place) caches in the
    first writable fallback; a fallback that cannot be made is passed over."""
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__pycache__").write_text("not a folder")
    (tmp_path / "blocked").write_text("a file: nothing can be made under it")
    good = tmp_path / "user" / "numba"
    assert kernel_cache.configure([pkg], [tmp_path / "blocked" / "numba", good]) == str(good)
    assert os.environ["NUMBA_CACHE_DIR"] == str(good) and good.is_dir()
    writable = tmp_path / "pkg2"
    writable.mkdir()
    monkeypatch.delenv("NUMBA_CACHE_DIR")
    assert kernel_cache.configure([writable], [good]) == ""  # numba's default: next to the source
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    assert kernel_cache.configure([pkg], [good]) == str(tmp_path / "mine")  # the user's choice stands


@pytest.mark.slow
def test_a_cache_seeded_from_the_package_loads_every_kernel_without_compiling(model, tmp_path):
    """What a read-only install does: the package's cache files (filled at set-up) copied into a
    user folder, where a fresh process loads each kernel the warm-up needs (0 cache misses)."""
    scan_dir = kernel_cache.METHOD_DIR / "scan"  # the kernels the warm-up compiles (objects': when first used)
    assert scan_dir in kernel_cache.KERNEL_DIRS
    if not list((scan_dir / "__pycache__").glob("kernels.*.nbi")):
        pytest.skip("no kernel cache in the package yet (scripts/setup.sh fills it)")
    assert kernel_cache.seed(scan_dir / "__pycache__", tmp_path, scan_dir) > 0
    assert kernel_cache.seed(scan_dir / "__pycache__", tmp_path, scan_dir) == 0  # already there: nothing copied again
    code = (
        "import json; from node.methods import make_upsampler; from node.startup import warm_up;"
        "from pipeline.method.common.config import ScanConfig; from pipeline.method.scan import kernels as s;"
        "from numba.core.registry import CPUDispatcher; "
        f"warm_up(make_upsampler('sapcu', ScanConfig(), model={model!r}));"
        "d = [v for v in vars(s).values() if isinstance(v, CPUDispatcher) and v.signatures];"
        "print(json.dumps([len(d), sum(sum(v.stats.cache_misses.values()) for v in d),"
        " sorted({str(v.stats.cache_path) for v in d})]))"
    )
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path), "PYTHONPATH": str(REPO)}
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    used, misses, paths = json.loads(res.stdout.splitlines()[-1])
    assert used >= 5 and misses == 0, (used, misses)
    assert all(p.startswith(str(tmp_path)) for p in paths), paths


@pytest.mark.slow
def test_the_node_reports_its_start_up_seconds_in_its_stats():
    p = NodeParams(
        input=endpoint(free_port()),
        output=endpoint(free_port()),
        stats_period=0.1,
        scan=ScanConfig(rate=4.0),
        method="midpoint",
    )
    sub = sockets.make_sub(p.output, [wire.TOPIC_STATS])
    stop = threading.Event()
    node = Background(UpsamplerNode(p).run, stop)
    try:
        stats, deadline = None, time.monotonic() + 30
        while stats is None and node.is_alive() and time.monotonic() < deadline:
            frames = sockets.recv_frames(sub, 100)
            if frames is not None:
                stats = wire.decode_stats(frames)[1]
    finally:
        stop.set()
        node.join(10)
        sub.close(0)
    assert node.error is None and stats is not None
    assert 0 <= stats["warmup_s"] < 5 and stats["ready_s"] >= stats["warmup_s"]
    assert np.isfinite(stats["ready_s"])
