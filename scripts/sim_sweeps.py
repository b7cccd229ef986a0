"""Simulated sweeps of a sensor profile written as nuScenes `.pcd.bin` files (x, y, z,
intensity 0-255, ring; float32, column by column as nuScenes stores them): training data for
adapting the scan model to a sensor (`sapcu train-scan --scans DIR`), from streets other than
the one `sapcu bench lidar --sensor` scores (street seed 0).

    python scripts/sim_sweeps.py --sensor vlp16 --out runs/vlp16_sweeps      # 8 streets x 3 sweeps
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from replay.sensors import DRIVE_SEED, SENSORS, sensor_profile
from replay.simulate import Drive, column_major


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sensor", required=True, choices=sorted(SENSORS))
    ap.add_argument("--out", required=True, help="folder for the .pcd.bin files")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(101, 109)), help="street seeds")
    ap.add_argument("--frames", type=int, nargs="+", default=[0, 7, 14], help="frames of each street")
    args = ap.parse_args(argv)
    if DRIVE_SEED in args.seeds:
        print(f"sim_sweeps: street seed {DRIVE_SEED} is the one bench lidar --sensor scores", file=sys.stderr)
        return 2
    sensor = sensor_profile(args.sensor)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for seed in args.seeds:
        drive = Drive(n_frames=max(args.frames) + 1, seed=seed, sensor=sensor)
        for i in args.frames:
            scan, laser = drive.sweep(i)
            o = column_major(scan, laser, sensor.azimuth_step_deg)
            rows = np.column_stack([scan[o, :3], scan[o, 3] * 255.0, laser[o]]).astype("<f4")
            rows.tofile(out / f"street{seed}_{i:03d}.pcd.bin")
    print(f"wrote {len(args.seeds) * len(args.frames)} sweeps of {args.sensor} to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
