"""Rotations: the one random-rotation sampler and the geodesic rotation error.

Convention: 3x3 matrices act on column vectors (``x' = R @ x``); angles in degrees.
"""

from __future__ import annotations

import numpy as np


def random_rotations(count: int, rng: np.random.Generator, max_deg: float = 180.0) -> np.ndarray:
    """``count`` random rotations (count, 3, 3) float64 drawn from ``rng``.

    ``max_deg >= 180``: uniform (Haar) on SO(3), as the normalised quaternion of four
    standard normals (the same draws as ``scipy.spatial.transform.Rotation.random``).
    ``max_deg < 180``: a uniform axis and an angle uniform in [0, ``max_deg``] (not
    uniform on the cap of SO(3), which would favour large angles).
    """
    from scipy.spatial.transform import Rotation

    count = int(count)
    if max_deg >= 180.0:
        q = rng.standard_normal((count, 4))  # from_quat normalises, as Rotation.random does
        return Rotation.from_quat(q).as_matrix().reshape(count, 3, 3)
    axis = rng.standard_normal((count, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.deg2rad(rng.uniform(0.0, max_deg, size=count))
    return Rotation.from_rotvec(axis * angle[:, None]).as_matrix().reshape(count, 3, 3)


def random_rotation(rng: np.random.Generator, max_deg: float = 180.0) -> np.ndarray:
    """One rotation (3, 3) of `random_rotations` (the same draws as ``count=1``)."""
    return random_rotations(1, rng, max_deg)[0]


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Geodesic angle between rotations, degrees. Accepts (3, 3) or batched (..., 3, 3).

    Same value as BOP's ``arccos((tr(R_e R_g^T) - 1) / 2)``, computed as
    ``atan2(sin, cos)`` of the relative rotation so that small angles stay accurate
    (identical rotations give exactly 0).
    """
    R_est = np.asarray(R_est, dtype=np.float64)
    R_gt = np.asarray(R_gt, dtype=np.float64)
    D = R_est @ np.swapaxes(R_gt, -1, -2)
    cos = 0.5 * (np.trace(D, axis1=-2, axis2=-1) - 1.0)
    w = np.stack([D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0], D[..., 1, 0] - D[..., 0, 1]], axis=-1)
    sin = 0.5 * np.linalg.norm(w, axis=-1)
    return np.degrees(np.arctan2(sin, cos))
