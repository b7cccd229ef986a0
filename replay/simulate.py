"""Simulated drive: a spinning LiDAR ray-cast into a procedural street (the embedded default).

The sensor is an HDL-64E by default; replay/sensors.py `SENSORS` holds the profiles of other
spinning LiDARs (HDL-32E, VLP-16, OS1-64, OS1-128, and the VLP-32C's non-uniform beam spacing),
`sensor_profile(name)`.

The street mesh is `pipeline.synthetic.shapes.street_scene(seed)`, a pure function of the seed, so a
benchmark can rebuild it (`drive_from_meta`) or read `scene.ply`, and score exact
point-to-surface distances (`surface_distance`).

World frame (that of pipeline.synthetic.shapes.street_scene): x along the street, y left, z up, road top
at z = -1.73 m, so the sensor (1.73 m above the road, like KITTI's Velodyne) drives along the
x axis through x = 0, centred on the drive. Scans are in the sensor frame, like KITTI.
`write_drive` stores a drive in KITTI raw layout (pykitti.raw reads it) plus `sim.json` (seed,
sensor, exact poses) and `scene.ply`.
"""

from __future__ import annotations

import datetime as dt
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d

from pipeline.errors import InputError
from pipeline.synthetic.shapes import street_scene
from replay.sensors import (  # noqa: F401  (the simulator's sensors)
    DRIVE_FRAMES,
    DRIVE_SEED,
    Sensor,
    _hdl64_elevations,
    sensor_profile,
)

# --- scene ----------------------------------------------------------------------------------


def street_mesh(seed: int, length: float = 100.0) -> o3d.geometry.TriangleMesh:
    """The street for a seed covering a drive of `length` metres centred on x = 0, with 30 m of
    margin each way (pipeline.synthetic.shapes.street_scene; a pure function of the seed).

    Building it (marching cubes of every car, pole and tree) takes 14-20 s on a 2-core CPU, the
    whole cost of a full-resolution simulated drive's first scan (each later scan is a ~0.1 s ray
    cast). So the exact mesh (float64 vertices, triangles) is cached on disk after the first
    build: under $SAPCU_CACHE, else $XDG_CACHE_HOME/sapcu or ~/.cache/sapcu, keyed by seed,
    length and a hash of the generator's source; SAPCU_CACHE=off disables it.
    """
    half = max(30.0, length / 2 + 30.0)
    path = _mesh_cache(int(seed), half)
    if path is not None and path.is_file():
        try:
            with np.load(path) as z:
                mesh = o3d.geometry.TriangleMesh(
                    o3d.utility.Vector3dVector(z["vertices"]), o3d.utility.Vector3iVector(z["triangles"])
                )
            return mesh
        except (OSError, ValueError, KeyError):
            pass  # a broken cache file: rebuild it
    mesh = street_scene(int(seed), half_length=half)
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
            np.savez(tmp, vertices=np.asarray(mesh.vertices), triangles=np.asarray(mesh.triangles))
            tmp.replace(path)
        except OSError:
            pass  # read-only home: no cache, still correct
    return mesh


def _mesh_cache(seed: int, half_length: float) -> Path | None:
    root = os.environ.get("SAPCU_CACHE", "")
    if root.lower() in ("off", "0", "none"):
        return None
    import hashlib

    import pipeline.synthetic.shapes

    src = hashlib.sha1(Path(pipeline.synthetic.shapes.__file__).read_bytes()).hexdigest()[:12]
    base = Path(root) if root else Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "sapcu"
    return base / f"street_{seed}_{half_length:.3f}_{src}.npz"


class Raycaster:
    """One open3d RaycastingScene over a mesh; scans and exact distances share it."""

    def __init__(self, mesh: o3d.geometry.TriangleMesh):
        self.mesh = mesh
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(t_hit (R,) metres, inf on a miss; normals (R, 3)) for rays origins + t * dirs."""
        rays = np.concatenate([np.broadcast_to(origins, dirs.shape), dirs], 1).astype(np.float32)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        return ans["t_hit"].numpy(), ans["primitive_normals"].numpy()

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) float32 unsigned distance (metres) of world points (N, 3) to the mesh surface."""
        q = o3d.core.Tensor(np.ascontiguousarray(points[:, :3], dtype=np.float32))
        return self.scene.compute_distance(q).numpy()


# --- drive ------------------------------------------------------------------------------------


@dataclass
class Drive:
    """A simulated drive: frames are generated on demand, deterministically from the seed."""

    n_frames: int = DRIVE_FRAMES
    seed: int = DRIVE_SEED
    sensor: Sensor = field(default_factory=Sensor)
    start_ns: int = 1_317_376_800_000_000_000  # 2011-09-30 10:00:00 UTC, KITTI-era clock
    lane_y: float = 0.0  # the scene puts the sensor's lane at y = 0

    def __post_init__(self):
        if self.n_frames < 1:
            raise InputError(f"a simulated drive needs at least 1 frame, got {self.n_frames}")
        self._caster: Raycaster | None = None
        self._dirs = self.sensor.directions()

    @property
    def caster(self) -> Raycaster:
        if self._caster is None:
            self._caster = Raycaster(street_mesh(self.seed, self.length))
        return self._caster

    @property
    def length(self) -> float:
        return self.n_frames * self.sensor.speed / self.sensor.rate_hz

    def stamp_ns(self, i: int) -> int:
        return self.start_ns + int(round(i * 1e9 / self.sensor.rate_hz))

    def pose(self, i: int) -> np.ndarray:
        """(4, 4) float64 T_world_velo of frame i (straight drive along +x centred on x = 0)."""
        T = np.eye(4)
        step = self.sensor.speed / self.sensor.rate_hz
        T[:3, 3] = (i * step - (self.n_frames - 1) * step / 2, self.lane_y, 0.0)
        return T

    def scan(self, i: int) -> np.ndarray:
        """(N, 4) float32 scan of frame i in the sensor frame: x, y, z metres, reflectance 0..1,
        laser by laser (top laser first), each in firing order."""
        return self.sweep(i)[0]

    def sweep(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(scan (N, 4) float32 as `scan`, laser (N,) int64: each point's laser, 0 = the top one)."""
        s = self.sensor
        rng = np.random.default_rng([self.seed, i])
        origin = self.pose(i)[:3, 3].astype(np.float32)
        t, normals = self.caster.cast(origin[None, :], self._dirs)
        r = t + rng.normal(0.0, s.range_noise, t.shape).astype(np.float32)
        keep = np.isfinite(t) & (r >= s.min_range) & (r <= s.max_range) & (rng.random(t.shape) >= s.dropout)
        d, r, n = self._dirs[keep], r[keep], normals[keep]
        cos_inc = np.abs((d * n).sum(1))
        # Reflectance falls with incidence and range, like KITTI's 0..1 values; a little speckle.
        refl = 0.15 + 0.6 * cos_inc * np.exp(-r / 80.0) + rng.normal(0, 0.03, r.shape)
        pts = np.concatenate([d * r[:, None], np.clip(refl, 0, 1)[:, None]], 1)
        laser = np.flatnonzero(keep) // (len(self._dirs) // len(s.elevations_deg))
        return pts.astype(np.float32), laser

    def meta(self) -> dict:
        return {
            "seed": self.seed,
            "n_frames": self.n_frames,
            "sensor": asdict(self.sensor),
            "start_ns": self.start_ns,
            "lane_y": self.lane_y,
            "scene": "pipeline.synthetic.shapes.street_scene",
            "poses_T_world_velo": [self.pose(i)[:3].ravel().tolist() for i in range(self.n_frames)],
        }


def column_major(pts: np.ndarray, laser: np.ndarray, azimuth_step_deg: float) -> np.ndarray:
    """Indices of a laser-by-laser scan (pts (N, >=3) metres, laser (N,)) in nuScenes' order:
    firing column by firing column (azimuth, columns azimuth_step_deg degrees apart), the lasers
    of a column together, top laser first."""
    col = np.round((np.degrees(np.arctan2(pts[:, 1], pts[:, 0])) % 360.0) / azimuth_step_deg).astype(np.int64)
    return np.lexsort((laser, col))


def drive_from_meta(meta: dict) -> Drive:
    """Rebuild the Drive (and so its scene) from a sim.json dict."""
    sensor = Sensor(**{**meta["sensor"], "fov_deg": tuple(meta["sensor"]["fov_deg"])})
    return Drive(
        n_frames=meta["n_frames"], seed=meta["seed"], sensor=sensor, start_ns=meta["start_ns"], lane_y=meta["lane_y"]
    )


# --- KITTI raw layout -----------------------------------------------------------------------

# Identity-like calibration in KITTI's file format: enough for pykitti.raw to load.
_CALIB_VELO_TO_CAM = "calib_time: 01-Jan-2011 00:00:00\nR: 0 -1 0 0 0 -1 1 0 0\nT: 0 -0.08 -0.27\n"
_CALIB_IMU_TO_VELO = "calib_time: 01-Jan-2011 00:00:00\nR: 1 0 0 0 1 0 0 0 1\nT: -0.81 0.32 -0.8\n"
_P = "7.215e+02 0 6.095e+02 {tx} 0 7.215e+02 1.728e+02 0 0 0 1 0"


def _calib_cam_to_cam() -> str:
    lines = ["calib_time: 01-Jan-2011 00:00:00", "corner_dist: 9.950000e-02"]
    for c, tx in zip(range(4), (0.0, -3.875e02, 4.485e01, -3.395e02)):
        lines += [
            f"S_0{c}: 1.392e+03 5.12e+02",
            f"K_0{c}: 9.8e+02 0 6.9e+02 0 9.7e+02 2.4e+02 0 0 1",
            f"D_0{c}: 0 0 0 0 0",
            f"R_0{c}: 1 0 0 0 1 0 0 0 1",
            f"T_0{c}: {tx / 721.5:.6f} 0 0",
            f"S_rect_0{c}: 1.242e+03 3.75e+02",
            f"R_rect_0{c}: 1 0 0 0 1 0 0 0 1",
            f"P_rect_0{c}: " + _P.format(tx=f"{tx:.4e}"),
        ]
    return "\n".join(lines) + "\n"


def _kitti_time(ns: int) -> str:
    t = dt.datetime.fromtimestamp(ns // 1_000_000_000, dt.UTC)
    return t.strftime("%Y-%m-%d %H:%M:%S") + f".{ns % 1_000_000_000:09d}"


def _oxts_line(T: np.ndarray) -> str:
    # Inverse of pykitti's Mercator pose: lat/lon/alt near Karlsruhe that map to T's translation.
    lat0, er = 49.0, 6378137.0
    scale = np.cos(np.radians(lat0))
    ty0 = scale * er * np.log(np.tan(np.radians(90.0 + lat0) / 2))
    x, y, z = T[:3, 3]
    lon = np.degrees(x / (scale * er))
    lat = np.degrees(2 * np.arctan(np.exp((ty0 + y) / (scale * er)))) - 90.0
    vals = [lat, lon, z, 0, 0, 0] + [0.0] * 17 + [0.05, 0.05, 4, 10, 5, 5, 5]
    return " ".join(f"{v:.12g}" for v in vals)


def drive_dir(root: str | os.PathLike, date: str, drive: str) -> Path:
    return Path(root) / date / f"{date}_drive_{drive}_sync"


def write_drive(drive: Drive, root: str | os.PathLike, date: str | None = None, drive_id: str = "0001") -> Path:
    """Write every frame in KITTI raw layout under root; returns the drive folder.

    <root>/<date>/calib_{velo_to_cam,imu_to_velo,cam_to_cam}.txt
    <root>/<date>/<date>_drive_<id>_sync/velodyne_points/{data/%010d.bin, timestamps.txt}
    <root>/<date>/<date>_drive_<id>_sync/oxts/{data/%010d.txt, timestamps.txt}   (pykitti needs it)
    plus sim.json (seed, sensor, exact poses) and scene.ply (the ray-cast mesh) in the drive folder.
    """
    date = date or dt.datetime.fromtimestamp(drive.start_ns // 10**9, dt.UTC).strftime("%Y_%m_%d")
    ddir = drive_dir(root, date, drive_id)
    if ddir.exists() and any(ddir.iterdir()):
        raise InputError(f"{ddir} already holds a drive; choose another --write-drive folder")
    velo, oxts = ddir / "velodyne_points" / "data", ddir / "oxts" / "data"
    velo.mkdir(parents=True, exist_ok=True)
    oxts.mkdir(parents=True, exist_ok=True)
    calib = ddir.parent
    (calib / "calib_velo_to_cam.txt").write_text(_CALIB_VELO_TO_CAM)
    (calib / "calib_imu_to_velo.txt").write_text(_CALIB_IMU_TO_VELO)
    (calib / "calib_cam_to_cam.txt").write_text(_calib_cam_to_cam())
    stamps = []
    for i in range(drive.n_frames):
        drive.scan(i).tofile(velo / f"{i:010d}.bin")
        (oxts / f"{i:010d}.txt").write_text(_oxts_line(drive.pose(i)) + "\n")
        stamps.append(_kitti_time(drive.stamp_ns(i)))
    text = "\n".join(stamps) + "\n"
    (ddir / "velodyne_points" / "timestamps.txt").write_text(text)
    (ddir / "oxts" / "timestamps.txt").write_text(text)
    (ddir / "sim.json").write_text(json.dumps(drive.meta(), indent=1))
    o3d.io.write_triangle_mesh(str(ddir / "scene.ply"), drive.caster.mesh)
    return ddir


def load_meta(drive_folder: str | os.PathLike) -> dict:
    p = Path(drive_folder) / "sim.json"
    if not p.is_file():
        raise InputError(f"{drive_folder} is not a simulated drive (no sim.json)")
    return json.loads(p.read_text())


def surface_distance(
    drive_folder: str | os.PathLike, i: int, points: np.ndarray, caster: Raycaster | None = None
) -> np.ndarray:
    """(N,) metres from sensor-frame points (N, >=3) of frame i to the scene's true surface."""
    meta = load_meta(drive_folder)
    if caster is None:
        ply = Path(drive_folder) / "scene.ply"
        caster = Raycaster(o3d.io.read_triangle_mesh(str(ply))) if ply.is_file() else drive_from_meta(meta).caster
    T = np.vstack([np.asarray(meta["poses_T_world_velo"][i]).reshape(3, 4), [0, 0, 0, 1]])
    world = points[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    return caster.distance(world.astype(np.float32))
