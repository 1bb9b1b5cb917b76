"""Depth rendering by CPU ray casting (Open3D RaycastingScene) and back-projection.

Camera convention (OpenCV, as BOP): x right, y down, z forward; a pixel ``(u, v)``
(column, row, integer) is the centre of that pixel and sees the ray through
``((u - cx) / fx, (v - cy) / fy, 1)`` in the camera frame. Depth is the z coordinate
in the camera frame, in the units of the meshes (metres inside the library), and
0 where no surface is hit. Poses are ``T_cam_from_obj`` (4x4): ``x_cam = R x_obj + t``.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import numpy as np

from ..errors import InputError


@dataclasses.dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics. ``K`` is 3x3 (fx, fy, cx, cy), image ``width`` x ``height`` pixels."""

    K: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise InputError(f"camera K must be a finite 3x3 matrix with fx, fy > 0, got {K.tolist()}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise InputError(f"image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @classmethod
    def from_fov(cls, width: int = 320, height: int = 320, fov_deg: float = 60.0) -> Camera:
        """Square pixels, principal point at the image centre, horizontal field of view."""
        f = 0.5 * width / np.tan(np.deg2rad(fov_deg) / 2)
        K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
        return cls(K, width, height)

    def ray_directions(self) -> np.ndarray:
        """(H, W, 3) float32 ray directions in the camera frame, with z = 1."""
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u, dtype=np.float64)], axis=-1)
        return d.astype(np.float32)


def _transform(vertices: np.ndarray, T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise InputError(f"pose must be 4x4, got {T.shape}")
    return vertices @ T[:3, :3].T + T[:3, 3]


def render_depth(
    meshes: Sequence, poses: Sequence[np.ndarray], camera: Camera, full_image: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast a scene of meshes placed at ``poses`` (``T_cam_from_obj``) into ``camera``.

    Only the rays of the pixels inside the bounding box of the projected geometry are cast
    (`projected_box`: no ray outside it can hit; a training view's object covers 10-40% of
    the image); ``full_image=True`` casts every pixel's ray, the reference form (the tests
    check that both give the same bytes).

    Args:
        meshes: trimesh.Trimesh objects (or anything with ``vertices`` and ``faces``).
        poses: one 4x4 ``T_cam_from_obj`` per mesh (same units as the mesh vertices).
        camera: intrinsics and image size.
        full_image: cast every pixel's ray.

    Returns:
        depth: (H, W) float32, z in the camera frame, 0 where nothing is hit.
        ids: (H, W) int32, index into ``meshes`` of the visible surface, -1 where none.
    """
    from .._o3d import o3d  # lazy: loads open3d

    if len(meshes) != len(poses):
        raise InputError(f"{len(meshes)} meshes but {len(poses)} poses")
    scene = o3d.t.geometry.RaycastingScene()
    geom_to_index: dict[int, int] = {}
    placed = []
    for i, (mesh, T) in enumerate(zip(meshes, poses)):
        v = _transform(np.asarray(mesh.vertices, dtype=np.float64), T).astype(np.float32)
        f = np.asarray(mesh.faces, dtype=np.uint32)
        if len(f) == 0:
            continue
        gid = scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
        geom_to_index[int(gid)] = i
        placed.append(v)
    h, w = camera.height, camera.width
    depth = np.zeros((h, w), dtype=np.float32)
    ids = np.full((h, w), -1, dtype=np.int32)
    u0, v0, u1, v1 = (0, 0, w, h) if full_image else projected_box(np.concatenate([np.zeros((0, 3)), *placed]), camera)
    if u1 <= u0 or v1 <= v0:  # nothing projects into the image
        return depth, ids
    rays = np.ascontiguousarray(_rays(camera)[v0:v1, u0:u1]).reshape(-1, 6)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy().reshape(v1 - v0, u1 - u0)
    gids = ans["geometry_ids"].numpy().reshape(v1 - v0, u1 - u0).astype(np.int64)
    hit = np.isfinite(t)
    depth[v0:v1, u0:u1] = np.where(hit, t, 0.0)  # direction z == 1, so t is depth
    invalid = o3d.t.geometry.RaycastingScene.INVALID_ID
    lut = np.full(max(geom_to_index, default=0) + 2, -1, dtype=np.int32)
    for g, i in geom_to_index.items():
        lut[g] = i
    ids[v0:v1, u0:u1] = np.where(hit & (gids != invalid), lut[np.clip(gids, 0, len(lut) - 1)], -1)
    return depth, ids


@functools.lru_cache(maxsize=8)
def _rays_cached(k: bytes, width: int, height: int) -> np.ndarray:
    cam = Camera(np.frombuffer(k, dtype=np.float64).reshape(3, 3), width, height)
    dirs = cam.ray_directions()
    rays = np.concatenate([np.zeros_like(dirs), dirs], axis=-1)
    rays.setflags(write=False)
    return rays


def _rays(camera: Camera) -> np.ndarray:
    """(H, W, 6) float32 rays (origin 0, `Camera.ray_directions`) of ``camera``, cached: every
    training view of a run uses the same camera."""
    return _rays_cached(camera.K.tobytes(), camera.width, camera.height)


def projected_box(points: np.ndarray, camera: Camera) -> tuple[int, int, int, int]:
    """Pixel box ``(u0, v0, u1, v1)`` (exclusive ends, clipped to the image, possibly empty)
    holding the projections of camera-frame ``points`` (N, 3) with a pixel of margin: no ray
    through a pixel centre outside it can hit a triangle with these vertices (its projection
    lies inside the vertices' bounding box). The whole image when a point lies at or behind
    the camera plane (z <= 1e-6: no bounded projection, e.g. a table plane)."""
    c = np.asarray(points, dtype=np.float64)
    if len(c) == 0:
        return 0, 0, 0, 0
    if np.any(c[:, 2] <= 1e-6):
        return 0, 0, camera.width, camera.height
    uv = c @ camera.K.T
    uv = uv[:, :2] / uv[:, 2:3]
    u0 = int(np.clip(np.floor(uv[:, 0].min()) - 1, 0, camera.width))
    v0 = int(np.clip(np.floor(uv[:, 1].min()) - 1, 0, camera.height))
    u1 = int(np.clip(np.ceil(uv[:, 0].max()) + 2, 0, camera.width))
    v1 = int(np.clip(np.ceil(uv[:, 1].max()) + 2, 0, camera.height))
    return u0, v0, max(u0, u1), max(v0, v1)


def backproject(depth: np.ndarray, camera: Camera, mask: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points (N, 3) float64 of the pixels with depth > 0 (and ``mask``).

    Row-major pixel order (v, then u), so the result is deterministic.
    """
    depth = np.asarray(depth)
    if depth.shape != (camera.height, camera.width):
        raise InputError(f"depth is {depth.shape}, camera is {camera.height}x{camera.width}")
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != depth.shape:
            raise InputError(f"mask is {mask.shape}, depth is {depth.shape}")
        valid &= mask
    v, u = np.nonzero(valid)
    z = depth[v, u].astype(np.float64)
    fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]
    return np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=1)


def project(points: np.ndarray, camera: Camera) -> np.ndarray:
    """Pixel coordinates (N, 2) float64 ``(u, v)`` of camera-frame points (N, 3), z > 0."""
    p = np.asarray(points, dtype=np.float64)
    uvw = p @ camera.K.T
    return uvw[:, :2] / uvw[:, 2:3]


def depth_to_dist(depth: np.ndarray, K: np.ndarray, offset: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Distance-to-camera-centre image from a z-depth image (0 stays 0).

    ``offset = (u0, v0)`` is the pixel of ``depth[0, 0]`` when ``depth`` is a crop.
    """
    h, w = depth.shape
    u = (np.arange(w) + offset[0] - K[0, 2]) / K[0, 0]
    v = (np.arange(h) + offset[1] - K[1, 2]) / K[1, 1]
    d = depth.astype(np.float64)
    return d * np.sqrt(1.0 + u[None, :] ** 2 + v[:, None] ** 2)
