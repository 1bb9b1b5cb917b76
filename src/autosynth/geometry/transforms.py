"""The affine primitive transform of the paper's equation 2.

    T(x) = alpha * R * Shear * Stretch * x - t,   Shear = Sx Sy Sz,   Stretch = Ax Ay Az

Convention: points are rows, ``x`` (n, 3) in the primitive's unit frame, so
``T(x) = x @ M.T - t`` with the 3x3 linear part ``M = alpha R Sx Sy Sz Ax Ay Az``.
The matrices, for shear factors ``(sx, sy, sz)`` and stretch factors ``(ax, ay, az)``::

    Sx = [[1, sx, 0],      Sy = [[1, 0,  0],      Sz = [[1,  0, 0],
          [0, 1,  0],            [0, 1, sy],            [0,  1, 0],
          [0, 0,  1]]            [0, 0,  1]]            [sz, 0, 1]]

    (Sx shifts x in proportion to y, Sy shifts y in proportion to z, Sz shifts z in
    proportion to x; each has determinant 1)

    Ax = diag(ax, 1, 1),   Ay = diag(1, ay, 1),   Az = diag(1, 1, az)

``R`` is the rotation of the rotation vector ``rotvec`` (axis * angle, radians;
Rodrigues' formula), ``alpha > 0`` a scalar and ``t`` (3,) the translation, which is
*subtracted* as in the paper. ``det M = alpha^3 ax ay az > 0``, so orientation (and
mesh winding) is preserved.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def rotation_matrix(rotvec: np.ndarray) -> np.ndarray:
    """3x3 rotation for a rotation vector (axis * angle in radians), by Rodrigues' formula

    ``R = cos(a) I + sin(a) [k]_x + (1 - cos(a)) k k^T`` (written out element by element).
    """
    x, y, z = (float(v) for v in np.asarray(rotvec, dtype=float).reshape(3))
    theta = math.sqrt(x * x + y * y + z * z)
    if theta < 1e-15:
        return np.eye(3)
    x, y, z = x / theta, y / theta, z / theta
    c, s = math.cos(theta), math.sin(theta)
    C = 1.0 - c
    return np.array([
        [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
        [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
        [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
    ])


def linear_part(alpha: float, rotvec, shear, stretch) -> np.ndarray:
    """``alpha R(rotvec) Sx Sy Sz diag(stretch)`` (3x3), written out for speed.

    ``Sx Sy Sz = [[1, sx, sx sy], [0, 1, sy], [0, 0, 1]] @ Sz`` expanded:
    ``[[1 + sz sx sy, sx, sx sy], [sy sz, 1, sy], [sz, 0, 1]]``.
    """
    sx, sy, sz = shear
    S = np.array([[1.0 + sx * sy * sz, sx, sx * sy], [sy * sz, 1.0, sy], [sz, 0.0, 1.0]])
    return (float(alpha) * rotation_matrix(rotvec)) @ (S * np.asarray(stretch, dtype=float)[None, :])


@dataclass(frozen=True)
class Transform:
    """Parameters of equation 2 (see module docstring for the exact matrices).

    Attributes:
        alpha: overall scale (> 0).
        rotvec: (3,) rotation vector, radians.
        shear: (3,) shear factors (sx, sy, sz).
        stretch: (3,) stretch factors (ax, ay, az), > 0.
        translation: (3,) vector t (subtracted).
    """

    alpha: float = 1.0
    rotvec: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shear: tuple[float, float, float] = (0.0, 0.0, 0.0)
    stretch: tuple[float, float, float] = (1.0, 1.0, 1.0)
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def linear(self) -> np.ndarray:
        """3x3 ``M = alpha R Shear Stretch``."""
        return linear_part(self.alpha, self.rotvec, self.shear, self.stretch)

    @property
    def t(self) -> np.ndarray:
        return np.asarray(self.translation, dtype=float).reshape(3)

    @property
    def matrix(self) -> np.ndarray:
        """4x4 homogeneous matrix of T: ``[[M, -t], [0, 1]]``."""
        out = np.eye(4)
        out[:3, :3] = self.linear
        out[:3, 3] = -self.t
        return out

    def apply(self, x: np.ndarray) -> np.ndarray:
        """``T(x)`` for points (n, 3) -> (n, 3)."""
        return np.asarray(x, dtype=float) @ self.linear.T - self.t

    def inverse_apply(self, y: np.ndarray) -> np.ndarray:
        """``T^-1(y) = M^-1 (y + t)`` for points (n, 3) -> (n, 3)."""
        return np.linalg.solve(self.linear, (np.asarray(y, dtype=float) + self.t).T).T

    def to_dict(self) -> dict:
        return {
            "alpha": float(self.alpha),
            "rotvec": [float(v) for v in self.rotvec],
            "shear": [float(v) for v in self.shear],
            "stretch": [float(v) for v in self.stretch],
            "translation": [float(v) for v in self.translation],
        }

    @classmethod
    def from_dict(cls, d: dict) -> Transform:
        return cls(
            alpha=float(d["alpha"]),
            rotvec=tuple(float(v) for v in d["rotvec"]),
            shear=tuple(float(v) for v in d["shear"]),
            stretch=tuple(float(v) for v in d["stretch"]),
            translation=tuple(float(v) for v in d["translation"]),
        )


def transform_plane(M: np.ndarray, t: np.ndarray, normal: np.ndarray, offset: float,
                    Minv: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Map the half-space ``{u : normal . u <= offset}`` through ``x = M u - t``.

    Returns the world half-space ``(n_w, o_w)`` with unit ``n_w``: ``{x : n_w . x <= o_w}``.
    ``Minv`` (the inverse of M), when known, saves a solve.
    """
    n = np.asarray(normal, dtype=float)
    g = np.linalg.solve(M.T, n) if Minv is None else Minv.T @ n  # M^-T n
    ng = float(np.linalg.norm(g))
    return g / ng, (float(offset) - float(g @ t)) / ng
