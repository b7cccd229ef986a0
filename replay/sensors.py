"""Spinning-LiDAR sensor models for the simulator (replay/simulate.py): the Sensor and its profiles.

Kept apart from the simulator (no open3d here), so the CLI lists the profiles without loading it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import InputError


def _hdl64_elevations() -> list[float]:
    # Two blocks of 32 lasers like the HDL-64E: upper +2 .. -8.33 deg, lower -8.83 .. -24.9 deg.
    return list(np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.9, 32)]).round(4))


# VLP-32C's 32 lasers (degrees, its manual's table, sorted top first): 0.33 deg apart around the
# horizon, 1-7 deg apart above +2 and below -8: a non-uniform beam spacing.
_VLP32C = [15.0, 10.333, 7.0, 4.667, 3.333, 2.333, 1.667, 1.333, 1.0, 0.667, 0.333, 0.0, -0.333, -0.667]
_VLP32C += [-1.0, -1.333, -1.667, -2.0, -2.333, -2.667, -3.0, -3.333, -3.667, -4.0, -4.667, -5.333]
_VLP32C += [-6.148, -7.254, -8.843, -11.31, -15.639, -25.0]


def _uniform(top: float, bottom: float, beams: int) -> list[float]:
    return list(np.linspace(top, bottom, beams).round(4))


# Sensor profiles (`sapcu replay --sensor NAME`): elevations (degrees, top first) and the azimuth
# step between firings at 10 Hz, from the makers' data sheets.
SENSORS = {
    "hdl64e": {"elevations_deg": _hdl64_elevations(), "azimuth_step_deg": 0.1728},
    # HDL-32E as nuScenes runs it (20 Hz: 0.33 deg steps, ~35k points a sweep); 1.33 deg between beams
    "hdl32e": {"elevations_deg": _uniform(10.67, -30.67, 32), "azimuth_step_deg": 1 / 3, "rate_hz": 20.0},
    "vlp16": {"elevations_deg": _uniform(15.0, -15.0, 16), "azimuth_step_deg": 0.2},  # 2 deg apart
    "os1-64": {"elevations_deg": _uniform(16.6, -16.6, 64), "azimuth_step_deg": 360.0 / 1024},  # 1024 columns
    # OS1-128 (rev 6): 45 deg vertical field, 128 beams 0.35 deg apart, 1024 columns (~131k pixels)
    "os1-128": {"elevations_deg": _uniform(22.5, -22.5, 128), "azimuth_step_deg": 360.0 / 1024},
    "vlp32c": {"elevations_deg": _VLP32C, "azimuth_step_deg": 0.2},  # non-uniform beam spacing
}


DEFAULT_SENSOR = "hdl64e"  # the profile a plain Sensor() is
# The simulated drive's defaults (replay/simulate.py Drive, `sapcu replay --frames --seed`), here so
# the CLI reads them without loading the simulator (open3d):
DRIVE_FRAMES = 20
DRIVE_SEED = 0


def sensor_profile(name: str, **overrides) -> Sensor:
    """The Sensor of a profile name (SENSORS), with any other Sensor fields overridden."""
    if name not in SENSORS:
        raise InputError(f"unknown sensor {name!r}; use one of {', '.join(SENSORS)}")
    return Sensor(**{**SENSORS[name], **overrides})


@dataclass
class Sensor:
    """Spinning multi-beam LiDAR model; angles in degrees, lengths in metres."""

    elevations_deg: list[float] = field(default_factory=_hdl64_elevations)
    azimuth_step_deg: float = 0.1728  # HDL-64E at 10 Hz (0.08 deg at 5 Hz)
    fov_deg: tuple[float, float] = (-180.0, 180.0)  # azimuth window, atan2(y, x)
    rate_hz: float = 10.0
    min_range: float = 0.9
    max_range: float = 120.0
    range_noise: float = 0.02  # 1-sigma, metres
    dropout: float = 0.01  # probability a return is lost
    speed: float = 8.0  # car speed, m/s

    def directions(self) -> np.ndarray:
        """(B*A, 3) float32 unit ray directions, laser by laser (top laser first), like KITTI."""
        el = np.radians(np.asarray(self.elevations_deg, dtype=np.float64))[:, None]
        # Each laser sweeps azimuth counter-clockwise from straight ahead (atan2 angle 0 -> 180,
        # -180 -> 0), as KITTI's HDL-64E scans are ordered: rings then show as the backward
        # azimuth jumps that `pipeline.method.scan.rangeimage.estimate_rings` looks for.
        lo, hi = self.fov_deg
        sweep = np.arange(0.0, 360.0, self.azimuth_step_deg)
        signed = (sweep + 180.0) % 360.0 - 180.0
        inside = (signed >= lo) & (signed <= hi) if lo <= hi else (signed >= lo) | (signed <= hi)
        az = np.radians(sweep[inside])[None, :]
        d = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) + 0 * az), -1)
        return d.reshape(-1, 3).astype(np.float32)
