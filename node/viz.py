"""Headless PNG rendering of point clouds (matplotlib, Agg): input beside output.

The one place pictures are drawn: objects (`save_side_by_side`, the demo) and scans
(`save_scan_views`, the viewer node).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

COLORS = ("height", "reflectance")  # what save_scan_views colours points by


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


MAX_DRAWN = 150_000  # points drawn per panel: beyond that matplotlib only gets slower, not clearer


def _subset(points: np.ndarray, n: int = MAX_DRAWN) -> np.ndarray:
    if len(points) <= n:
        return points
    idx = np.random.default_rng(0).choice(len(points), n, replace=False)
    return points[idx]


def _perspective(points: np.ndarray, width: int = 800, height: int = 450):
    """Pixel coords (u, v) and depth of points seen by a chase camera 12 m behind, 6 m up."""
    eye, target = np.array([-12.0, 0.0, 6.0]), np.array([15.0, 0.0, -1.5])
    fwd = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    rel = points[:, :3] - eye
    z = rel @ fwd
    ok = z > 0.5
    f = 0.9 * width
    u = width / 2 + f * (rel[ok] @ right) / z[ok]
    v = height / 2 - f * (rel[ok] @ up) / z[ok]
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    order = np.argsort(-z[ok][inside])  # far first, near drawn on top
    return u[inside][order], v[inside][order], np.flatnonzero(ok)[inside][order]


def save_scan_views(path, panels: list[tuple[str, np.ndarray]], color: str = "height") -> None:
    """PNG of scans in metres: one column per (title, (N, 3|4) points) panel, bird's-eye
    (+-40 m) on top and a chase-camera perspective below, coloured by height or reflectance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(panels), figsize=(7 * len(panels), 9), squeeze=False)
    for col, (name, points) in enumerate(panels):
        pts = _subset(np.asarray(points))
        c_idx = 3 if color == "reflectance" and pts.shape[1] > 3 else 2
        vmin, vmax = (0.0, 1.0) if c_idx == 3 else (-2.0, 3.0)
        ax = axes[0, col]
        size = float(np.clip(15_000 / max(len(pts), 1), 0.05, 1.5))  # sparse inputs stay visible
        ax.scatter(
            pts[:, 0],
            pts[:, 1],
            c=pts[:, c_idx],
            s=size,
            cmap="viridis",
            vmin=vmin,
            vmax=vmax,
            linewidths=0,
            rasterized=True,
        )
        ax.set_xlim(-40, 40)
        ax.set_ylim(-40, 40)
        ax.set_aspect("equal")
        ax.set_title(f"{name} (bird's-eye, m)")
        u, v, idx = _perspective(pts)
        ax = axes[1, col]
        ax.scatter(
            u, v, c=pts[idx, c_idx], s=2 * size, cmap="viridis", vmin=vmin, vmax=vmax, linewidths=0, rasterized=True
        )
        ax.set_xlim(0, 800)
        ax.set_ylim(450, 0)
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(f"{name.split(':')[0]}: perspective, coloured by {color}")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
