"""Start-up: run the upsampler once on a synthetic scan before the first frame, so that numba's
kernels are compiled (first run after an install) or loaded from the cache
(pipeline.method.common.kernel_cache) while nothing waits, and the first real scan pays neither.

The node and the scale-out worker call `warm_up` before they take input; `scripts/setup.sh` runs
`python -m node.startup` once, which fills the cache for the shipped configurations.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

from pipeline.method.common.config import ScanConfig

log = logging.getLogger("sapcu.startup")

BEAMS = 16  # synthetic scan: rings over the HDL-64E's elevations
AZIMUTH_STEP_DEG = 1.0


def warm_scan(beams: int = BEAMS, azimuth_step_deg: float = AZIMUTH_STEP_DEG) -> np.ndarray:
    """(N, 4) float32 x, y, z (m), reflectance: a spinning sensor 1.73 m above a flat road inside
    a round wall 12 m away (each ray's nearest hit), ring by ring like a real scan, read-only like
    a scan decoded from the wire (numba compiles a separate version for read-only arrays)."""
    el = np.radians(np.linspace(2.0, -24.9, beams))[:, None]
    az = np.radians(np.arange(0.0, 360.0, azimuth_step_deg))[None, :]
    d = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) + 0 * az), -1)
    d = d.reshape(-1, 3)
    horiz = np.hypot(d[:, 0], d[:, 1])
    t_wall = 12.0 / horiz
    t_road = np.where(d[:, 2] < 0, -1.73 / np.minimum(d[:, 2], -1e-9), np.inf)
    t = np.minimum(t_wall, t_road)
    pts = np.hstack([d * t[:, None], np.where(t_road < t_wall, 0.2, 0.6)[:, None]]).astype(np.float32)
    pts.setflags(write=False)
    return pts


def warm_up(upsample) -> float:
    """Run upsample (node.methods.make_upsampler's callable) on warm_scan(), once finding its
    rings and once with them given (a version-2 input's ring field); returns seconds. A scan
    the method refuses (InputError) still compiled what it reached: logged, not raised."""
    from pipeline.errors import InputError

    scan = warm_scan()
    rings = np.repeat(np.arange(BEAMS), len(scan) // BEAMS)  # beam of each point, top first
    t0 = time.perf_counter()
    for given in (None, rings):
        try:
            upsample(scan, given)
        except InputError as exc:
            log.warning("warm-up scan refused (%s): the first frame may compile what it missed", exc)
    return time.perf_counter() - t0


def process_age_s() -> float | None:
    """Seconds since this process started (Linux /proc), None where unknown."""
    try:
        fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
        uptime = float(Path("/proc/uptime").read_text().split()[0])
        return round(uptime - int(fields[19]) / os.sysconf("SC_CLK_TCK"), 3)
    except (OSError, ValueError, IndexError):
        return None


def main() -> int:
    """Fill the kernel cache for the shipped configurations (scripts/setup.sh); prints seconds."""
    from node.methods import make_upsampler
    from pipeline.errors import InputError
    from pipeline.method.common import kernel_cache

    where = kernel_cache.ensure() or "next to the sources (pipeline/method/scan/__pycache__, objects/__pycache__)"
    for seeding in ("rangeimage", "grid"):
        try:
            s = warm_up(make_upsampler("sapcu", ScanConfig(seeding=seeding)))
        except InputError as exc:  # e.g. no shipped model: nodes then warm up at their own start
            print(f"sapcu kernels not warmed: {exc}", file=sys.stderr)
            return 1
        print(f"sapcu kernels for --seeding {seeding}: ready in {s:.1f} s (cache: {where})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
