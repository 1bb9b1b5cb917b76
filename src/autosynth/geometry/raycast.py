"""Batched depth rendering of one object model at many poses (for VSD).

One Open3D ``RaycastingScene`` holds the model in its own frame; rendering the model at
pose ``T_cam_from_model`` casts the camera rays transformed into the model frame
(origin ``-R^T t``, direction ``R^T d``). Rotation keeps the direction's length, and
camera directions have z = 1, so the hit distance *is* the camera z-depth. Only rays
inside the projection of the model's bounding box are cast, and the rays of all the
poses asked for at once go through a single ``cast_rays`` call.

Same camera convention as :mod:`autosynth.geometry.render` (OpenCV / BOP).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .render import Camera, projected_box


@dataclasses.dataclass
class DepthCrop:
    """Z-depth (metres) of the model over the pixel box ``[v0:v0+h, u0:u0+w]``; 0 = miss."""

    depth: np.ndarray
    u0: int
    v0: int

    def full(self, camera: Camera) -> np.ndarray:
        """The crop pasted into a full (H, W) float32 image."""
        out = np.zeros((camera.height, camera.width), dtype=np.float32)
        h, w = self.depth.shape
        out[self.v0:self.v0 + h, self.u0:self.u0 + w] = self.depth
        return out


class ModelRenderer:
    """Renders one mesh (vertices (V, 3) metres in the model frame, faces (F, 3))."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        from .._o3d import o3d  # lazy: loads open3d

        self._o3d = o3d
        v = np.ascontiguousarray(vertices, dtype=np.float32)
        f = np.ascontiguousarray(faces, dtype=np.uint32)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
        lo, hi = v.min(0).astype(np.float64), v.max(0).astype(np.float64)
        self.corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])

    def roi(self, T: np.ndarray, camera: Camera) -> tuple[int, int, int, int]:
        """Pixel box (u0, v0, u1, v1), exclusive end, covering the model's projection."""
        return projected_box(self.corners @ T[:3, :3].T + T[:3, 3], camera)

    def render(self, poses: np.ndarray, camera: Camera) -> list[DepthCrop]:
        """Depth crops of the model at each pose (P, 4, 4) ``T_cam_from_model``, one cast."""
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]
        boxes, chunks = [], []
        for T in poses:
            u0, v0, u1, v1 = self.roi(T, camera)
            boxes.append((u0, v0, u1, v1))
            if u1 <= u0 or v1 <= v0:
                continue
            u, v = np.meshgrid(np.arange(u0, u1), np.arange(v0, v1))
            d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones(u.shape)], axis=-1).reshape(-1, 3)
            R, t = T[:3, :3], T[:3, 3]
            origin = -R.T @ t
            dirs = d @ R  # (R^T d^T)^T
            chunks.append(np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], axis=1))
        if chunks:
            rays = np.concatenate(chunks).astype(np.float32)
            t_hit = self.scene.cast_rays(self._o3d.core.Tensor(rays))["t_hit"].numpy()
            t_hit = np.where(np.isfinite(t_hit), t_hit, 0.0).astype(np.float32)
        out, k = [], 0
        for u0, v0, u1, v1 in boxes:
            h, w = max(0, v1 - v0), max(0, u1 - u0)
            out.append(DepthCrop(t_hit[k:k + h * w].reshape(h, w) if h * w else np.zeros((h, w), np.float32), u0, v0))
            k += h * w
        return out


def union_box(a: DepthCrop, b: DepthCrop) -> tuple[int, int, int, int]:
    """Smallest pixel box (u0, v0, u1, v1) containing both crops."""
    ha, wa = a.depth.shape
    hb, wb = b.depth.shape
    return min(a.u0, b.u0), min(a.v0, b.v0), max(a.u0 + wa, b.u0 + wb), max(a.v0 + ha, b.v0 + hb)


def paste(crop: DepthCrop, box: tuple[int, int, int, int]) -> np.ndarray:
    """``crop`` placed in an image covering ``box`` (zeros elsewhere)."""
    u0, v0, u1, v1 = box
    out = np.zeros((v1 - v0, u1 - u0), dtype=np.float32)
    h, w = crop.depth.shape
    out[crop.v0 - v0:crop.v0 - v0 + h, crop.u0 - u0:crop.u0 - u0 + w] = crop.depth
    return out
