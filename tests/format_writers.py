"""Scan files written byte for byte as their published layouts say, with numpy alone (not with
the product's readers), for the format tests.

* nuScenes LIDAR_TOP `.pcd.bin`: 5 little-endian float32 a point, x, y, z, intensity 0-255,
  ring index, stored column by column (nuscenes-devkit LidarPointCloud.from_file reads
  np.fromfile(dtype=float32).reshape(-1, 5));
* PCD v0.7 as PCL's pcl::PCDWriter writes it: the header lines in PCL's order, then `DATA ascii`
  (one line a point, fields separated by a space) or `DATA binary` (the points' fields packed,
  no padding, little-endian);
* sensor_msgs/PointCloud2 of the ROS 2 Velodyne driver (velodyne_pointcloud PointXYZIRT):
  x, y, z, intensity FLOAT32 at 0, 4, 8, 12, ring UINT16 at 16, time FLOAT32 at 18, point_step 22;
  and of the ROS 2 Ouster driver (ouster-ros ouster_ros::Point, organised, point_step 48).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from replay.simulate import Drive, column_major  # noqa: F401  (column_major: the format tests')


def velodyne_ring(laser: np.ndarray, beams: int) -> np.ndarray:
    """The ring a Velodyne driver gives laser (0 = the top one): it counts from the bottom beam."""
    return beams - 1 - laser


def simulated_sweep(sensor, seed: int = 5, frame: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(scan (N, 4) float32 laser by laser, laser (N,) int64) of a simulated drive's frame."""
    return Drive(n_frames=3, seed=seed, sensor=sensor).sweep(frame)


def write_nuscenes(path: Path, xyz: np.ndarray, intensity_255: np.ndarray, ring: np.ndarray) -> None:
    """A nuScenes .pcd.bin: x, y, z, intensity (0-255), ring, float32 little-endian, as given."""
    np.column_stack([xyz, intensity_255, ring]).astype("<f4").tofile(path)


PCD_TYPES = {"f4": ("F", 4), "f8": ("F", 8), "u1": ("U", 1), "u2": ("U", 2), "u4": ("U", 4), "i2": ("I", 2)}


def pcd_header(names, dtypes, width: int, height: int, data: str) -> bytes:
    """PCL's PCD v0.7 header (pcl::PCDWriter::generateHeader's lines and order)."""
    types = [PCD_TYPES[np.dtype(t).str[1:]] for t in dtypes]
    lines = [
        "# .PCD v0.7 - Point Cloud Data file format",
        "VERSION 0.7",
        "FIELDS " + " ".join(names),
        "SIZE " + " ".join(str(s) for _, s in types),
        "TYPE " + " ".join(t for t, _ in types),
        "COUNT " + " ".join("1" for _ in names),
        f"WIDTH {width}",
        f"HEIGHT {height}",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {width * height}",
        f"DATA {data}",
    ]
    return ("\n".join(lines) + "\n").encode("ascii")


def write_pcd(path: Path, columns: dict[str, np.ndarray], data: str = "binary", height: int = 1) -> None:
    """A PCD file of named columns (name -> (N,) array, its dtype the field's type), ascii or
    binary, organised with `height` rows when > 1 (N = height * width, row-major)."""
    names = list(columns)
    n = len(columns[names[0]])
    rec = np.zeros(n, dtype=[(k, np.asarray(v).dtype.newbyteorder("<")) for k, v in columns.items()])
    for k, v in columns.items():
        rec[k] = v
    head = pcd_header(names, [rec.dtype[k] for k in names], n // height, height, data)
    if data == "binary":
        body = rec.tobytes()
    else:
        body = b"".join(
            (" ".join(_ascii(rec[k][i]) for k in names) + "\n").encode("ascii") for i in range(n)
        )  # a test-sized file: a loop is fine here
    Path(path).write_bytes(head + body)


def _ascii(v) -> str:
    return repr(float(v)) if np.issubdtype(type(v), np.floating) else str(int(v))


VELODYNE_PC2 = (("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("ring", 16, 4), ("time", 18, 7))
VELODYNE_STEP = 22
# ouster-ros (ROS 2) os_point.h ouster_ros::Point, EIGEN_ALIGN16: x, y, z FLOAT32 and 4 bytes of
# padding, intensity FLOAT32 (signal photons), t UINT32 (ns into the sweep), reflectivity, ring,
# ambient UINT16, range UINT32 (mm); point_step 48. The cloud is organised: one row a beam.
OUSTER_PC2 = (
    ("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7), ("t", 20, 6),
    ("reflectivity", 24, 4), ("ring", 26, 4), ("ambient", 28, 4), ("range", 32, 6),
)  # fmt: skip
OUSTER_STEP = 48
_PC2_NP = {4: "<u2", 6: "<u4", 7: "<f4"}  # PointField datatypes used above -> numpy


def pc2_data(layout, step: int, columns: dict[str, np.ndarray]) -> bytes:
    """A PointCloud2's data: columns (name -> (N,)) packed at the layout's offsets and types
    ((name, offset, datatype) rows), point_step bytes a point, zeros in the padding."""
    n = len(next(iter(columns.values())))
    names = [k for k, _, _ in layout]
    rec = np.zeros(n, dtype={"names": names, "formats": [_PC2_NP[d] for _, _, d in layout],
                             "offsets": [o for _, o, _ in layout], "itemsize": step})  # fmt: skip
    for k in names:
        rec[k] = columns.get(k, 0)
    return rec.tobytes()


def velodyne_pc2_data(xyz: np.ndarray, intensity: np.ndarray, ring: np.ndarray, time_s: np.ndarray) -> bytes:
    """The data of a Velodyne driver's PointCloud2 (VELODYNE_PC2 layout, point_step 22)."""
    cols = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "intensity": intensity, "ring": ring, "time": time_s}
    return pc2_data(VELODYNE_PC2, VELODYNE_STEP, cols)


def write_pc2_bag(path: Path, clouds, layout=VELODYNE_PC2, step: int = VELODYNE_STEP, height: int = 1,
                  topic: str = "/velodyne_points") -> None:  # fmt: skip
    """A rosbag2 (MCAP) bag of PointCloud2 messages of one layout ((name, offset, datatype)
    rows, point_step `step`), `height` rows each; clouds: [(stamp_ns, data bytes)]."""
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.enums import StoragePlugin
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection(topic, "sensor_msgs/msg/PointCloud2", typestore=ts)
        for stamp, data in clouds:
            width = len(data) // step // height
            msg = T["sensor_msgs/msg/PointCloud2"](
                header=T["std_msgs/msg/Header"](
                    stamp=T["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9),
                    frame_id="lidar",
                ),
                height=height,
                width=width,
                fields=[T["sensor_msgs/msg/PointField"](name=k, offset=o, datatype=d, count=1) for k, o, d in layout],
                is_bigendian=False,
                point_step=step,
                row_step=step * width,
                data=np.frombuffer(data, np.uint8),
                is_dense=False,
            )
            w.write(conn, stamp, ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
