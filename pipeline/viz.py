"""Headless PNG rendering of point clouds (matplotlib, Agg): input beside output.

Shared by the demo, the viewer node and the benchmarks, so every picture looks the same.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _colour(points: np.ndarray, by: str) -> np.ndarray:
    if by == "reflectance" and points.shape[1] > 3:
        return points[:, 3]
    return points[:, 2]


def save_side_by_side(
    left: np.ndarray,
    right: np.ndarray,
    path: str | Path,
    titles: tuple[str, str] = ("input", "output"),
    view: str = "perspective",
    colour_by: str = "height",
    extent: float | None = None,
    point_size: float | None = None,
) -> Path:
    """Write a PNG with two panels per view. left/right (N, 3|4); view "perspective", "bev"
    (bird's-eye, x up), or "both" (2 x 2). extent (metres) crops a bird's-eye view around the
    origin; None fits the data. point_size None scales the dots with 1 / sqrt(N)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    views = ["bev", "perspective"] if view == "both" else [view]
    fig = plt.figure(figsize=(12, 5.5 * len(views)))
    clouds = [np.asarray(left), np.asarray(right)]
    for row, v in enumerate(views):
        for col, (pts, title) in enumerate(zip(clouds, titles)):
            idx = 1 + row * 2 + col
            c = _colour(pts, colour_by) if len(pts) else None
            size = point_size or float(np.clip(150 / np.sqrt(max(len(pts), 1)), 0.2, 4))
            if v == "bev":
                ax = fig.add_subplot(len(views), 2, idx)
                ax.scatter(pts[:, 1], pts[:, 0], c=c, s=size, cmap="viridis", linewidths=0)
                ax.set_aspect("equal")
                if extent:
                    ax.set_xlim(extent, -extent)
                    ax.set_ylim(-extent, extent)
                else:
                    ax.invert_xaxis()
                ax.set_xlabel("y (left)")
                ax.set_ylabel("x (forward)")
            else:
                ax = fig.add_subplot(len(views), 2, idx, projection="3d")
                ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=c, s=size, cmap="viridis", linewidths=0)
                ax.set_box_aspect(np.ptp(pts[:, :3], axis=0).clip(1e-6) if len(pts) else (1, 1, 1))
                ax.view_init(elev=25, azim=-60)
                ax.set_axis_off()
            ax.set_title(f"{title}" + (f" ({v})" if len(views) > 1 else ""))
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
