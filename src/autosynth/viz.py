"""PNG figures: shape galleries (matplotlib, headless Agg backend).

`gallery` draws a grid of shapes, point clouds as depth-coloured scatter plots and
meshes as shaded images ray-cast with Open3D, all in the same normalised frame (unit
sphere, seen from the same elevated viewpoint) so shapes can be compared by eye.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .io import atomic_path


def _mpl():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _draw_points(ax, pts: np.ndarray, max_points: int) -> None:
    pts = np.asarray(pts, dtype=float)
    if len(pts) > max_points:  # deterministic thinning
        pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(int)]
    # colour by depth towards the viewer so the 3D form reads on paper
    elev, azim = np.radians(ax.elev), np.radians(ax.azim)
    view = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    depth = pts @ view
    order = np.argsort(depth)
    ax.scatter(pts[order, 0], pts[order, 1], pts[order, 2], c=depth[order], cmap="viridis", s=2.0,
               depthshade=False, linewidths=0, vmin=-1, vmax=1)


def _view_frame(elev_deg: float = 22.0, azim_deg: float = -60.0) -> np.ndarray:
    """Rows: image right, image up, towards the viewer (matplotlib's 3D view convention)."""
    elev, azim = np.radians(elev_deg), np.radians(azim_deg)
    view = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    right = np.cross(np.array([0.0, 0.0, 1.0]), view)
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(view, right), view])


def render_mesh(mesh, size: int = 220, extent: float = 1.1) -> np.ndarray:
    """Shaded orthographic image of a mesh by Open3D ray casting (a real z-buffer).

    The camera looks at the origin from the gallery's viewpoint; the image spans
    ``[-extent, extent]^2`` (unit-sphere shapes fit). Returns (size, size, 3) float RGB in
    [0, 1], white background; faces are lit two-sided (interior surfaces of a fast union
    are visible only through cuts).
    """
    from ._o3d import o3d  # lazy: loads open3d

    R = _view_frame()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces, dtype=np.uint32))
    g = np.linspace(extent, -extent, size)
    yy, xx = np.meshgrid(g, -g, indexing="ij")
    origins = xx[..., None] * R[0] + yy[..., None] * R[1] + 3.0 * R[2]
    rays = np.concatenate([origins, np.broadcast_to(-R[2], origins.shape)], axis=-1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    hit = np.isfinite(ans["t_hit"].numpy())
    nrm = ans["primitive_normals"].numpy()
    light = 0.55 * R[2] + 0.45 * R[1] + 0.3 * R[0]
    light /= np.linalg.norm(light)
    shade = 0.25 + 0.75 * np.abs(nrm @ light)
    img = np.ones((size, size, 3))
    base = np.array([0.35, 0.55, 0.85])
    img[hit] = np.clip(shade[hit][:, None] * base[None], 0, 1)
    return img


def _draw_mesh(ax, mesh) -> None:
    ax.imshow(render_mesh(mesh), interpolation="bilinear")


def gallery(points_or_meshes: Sequence, out_png: str | os.PathLike, title: str | None = None,
            ncols: int | None = None, labels: Sequence[str] | None = None, max_points: int = 2048,
            cell_inches: float = 2.2) -> Path:
    """Render a grid of shapes to a PNG (written atomically).

    Args:
        points_or_meshes: a sequence of (P, 3) arrays (or a (N, P, 3) array) and/or
            `trimesh.Trimesh` objects, in a normalised frame (unit sphere).
        out_png: output path.
        title: figure title.
        ncols: columns (default: about square).
        labels: one caption per shape.
    """

    items = list(points_or_meshes)
    if not items:
        raise ValueError("gallery needs at least one shape")
    n = len(items)
    ncols = ncols or max(1, math.ceil(math.sqrt(n)))
    nrows = math.ceil(n / ncols)
    plt = _mpl()
    width = cell_inches * ncols
    if title:  # room for the title on narrow grids
        width = max(width, 0.075 * len(title) + 0.5)
    fig = plt.figure(figsize=(width, cell_inches * nrows + (0.4 if title else 0)), dpi=110)
    for i, it in enumerate(items):
        if hasattr(it, "faces"):
            ax = fig.add_subplot(nrows, ncols, i + 1)
            _draw_mesh(ax, it)
        else:
            ax = fig.add_subplot(nrows, ncols, i + 1, projection="3d")
            ax.view_init(elev=22, azim=-60)
            _draw_points(ax, it, max_points)
            for setter in (ax.set_xlim, ax.set_ylim, ax.set_zlim):
                setter(-1, 1)
            ax.set_box_aspect((1, 1, 1), zoom=1.35)
        ax.set_axis_off()
        if labels is not None and i < len(labels):
            ax.set_title(str(labels[i]), fontsize=7, pad=0)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.92 if title else 1, wspace=0, hspace=0.05)
    with atomic_path(out_png, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return Path(out_png)


def learning_curve(history: Sequence[dict], out_png: str | os.PathLike, title: str | None = None) -> Path:
    """R@10deg against training step: held-out D_syn pairs, and (when measured) the BOP-format
    validation scenes (``scenes_R@10deg``), from a training run's validation ``history``."""
    plt = _mpl()
    steps = [int(h["step"]) for h in history]
    fig, ax = plt.subplots(figsize=(5.2, 3.4), dpi=110)
    ax.plot(steps, [h.get("R@10deg") for h in history], "o-", label="held-out training-data pairs")
    if any("scenes_R@10deg" in h for h in history):
        ax.plot(steps, [h.get("scenes_R@10deg") for h in history], "s-", label="validation scenes (other objects)")
    ax.set_xlabel("training step")
    ax.set_ylabel("R@10deg")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    out = Path(out_png)
    fig.savefig(out)
    plt.close(fig)
    return out
