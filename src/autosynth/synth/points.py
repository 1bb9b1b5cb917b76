"""The point path: area-uniform surface points of a spec's shape without building a mesh.

With ``union="fast"``, `sample_points` samples the cached unit meshes under their
affine maps (exact area weights), drops what the cutting plane removes, and fills the
cap by inside tests of the primitive's exact SDF on a rectangle of the cutting plane
(rejection sampling); pieces are drawn in proportion to area, so the points are
area-uniform on the same surface the mesh path builds
(`autosynth.synth.mesh.sample_points_mesh`). With ``union="boolean"`` the mesh path is
used.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import InputError
from ..geometry.compose import UNIONS
from ..geometry.primitives import get_primitive
from ..geometry.surface_sampling import normalise_unit_sphere
from ..geometry.transforms import Transform, transform_plane
from .mesh import sample_points_mesh
from .spec import as_spec


class _TypeArrays:
    """Per-primitive-type face arrays for the point path (built once per type).

    ``F9`` (f, 9): corner A, edges B - A and C - A of each unit-frame face; ``X`` (f, 3):
    cross products (B - A) x (C - A); ``Q6`` (f, 6): the products of X's components
    ``(x0^2, x1^2, x2^2, 2 x0 x1, 2 x0 x2, 2 x1 x2)``, so that for any 3x3 ``G``
    symmetric, ``Q6 @ g6 = diag(X G X^T)`` (used for world areas with ``G = M^-1 M^-T``).
    """

    def __init__(self, name: str):
        prim = get_primitive(name)
        d = prim.data
        T = d.triangles
        self.prim = prim
        self.data = d
        self.F9 = np.ascontiguousarray(np.concatenate([T[:, 0], T[:, 1] - T[:, 0], T[:, 2] - T[:, 0]], axis=1))
        X = d.face_cross
        self.X = X
        self.Q6 = np.ascontiguousarray(np.stack([X[:, 0] ** 2, X[:, 1] ** 2, X[:, 2] ** 2, 2 * X[:, 0] * X[:, 1],
                                                 2 * X[:, 0] * X[:, 2], 2 * X[:, 1] * X[:, 2]], axis=1))


_TYPES: dict[str, _TypeArrays] = {}


def _type_arrays(name: str) -> _TypeArrays:
    ta = _TYPES.get(name)
    if ta is None or ta.prim is not get_primitive(name):
        ta = _TYPES[name] = _TypeArrays(name)
    return ta


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _plane_basis(n: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal basis of the plane with unit normal ``n``."""
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = _cross3(n, a)
    e1 /= np.sqrt(e1 @ e1)
    return np.stack([e1, _cross3(n, e1)])


@dataclass
class _Surface:
    """Surface of one primitive instance: faces drawn by world area (0 for faces the plane
    removes entirely), points mapped by ``x = u @ M.T - t``, kept where ``u . n <= o``."""

    ta: _TypeArrays
    cum: np.ndarray
    M: np.ndarray
    t: np.ndarray
    Minv: np.ndarray
    plane: tuple[np.ndarray, float] | None


@dataclass
class _Cap:
    """Cap of a cut primitive: the world rectangle ``origin + (lo + r * size) @ basis`` on the
    cutting plane; a point is on the cap when it is inside the primitive."""

    origin: np.ndarray
    basis: np.ndarray  # (2, 3)
    lo: np.ndarray
    size: np.ndarray
    normal: np.ndarray
    t: np.ndarray
    MinvT: np.ndarray
    inside: Any


def _plan(spec: dict[str, Any]) -> tuple[list, np.ndarray, np.ndarray, float]:
    """Sampling groups (surfaces then caps), their areas, and the normalisation (centre, scale)."""
    surfaces: list[_Surface] = []
    caps: list[_Cap] = []
    norm_pts = []
    for p in spec["primitives"]:
        ta = _type_arrays(p["type"])
        d = ta.data
        tr = Transform.from_dict(p)
        M, t = tr.linear, tr.t
        trunc = p.get("truncation")
        s = None
        if trunc:
            nl = np.asarray(trunc["normal"], dtype=float)
            nl = nl / np.sqrt(nl @ nl)
            off = float(trunc["offset"])
            s = d.vertices @ nl - off
            if s.min() >= 0:  # whole primitive cut away
                continue
            if s.max() <= 0:  # plane misses: nothing cut
                s = None
        Minv = np.linalg.inv(M)
        # world area of an affinely mapped face: |det M| |M^-T x| / 2, |M^-T x|^2 = x G x^T
        G = Minv @ Minv.T
        g6 = np.array([G[0, 0], G[1, 1], G[2, 2], G[0, 1], G[0, 2], G[1, 2]])
        det = float(tr.alpha) ** 3 * float(np.prod(tr.stretch))
        w = np.sqrt(np.maximum(ta.Q6 @ g6, 0.0)) * (0.5 * det)
        V = d.vertices
        if s is None:
            norm_pts.append(V @ M.T - t)
            surfaces.append(_Surface(ta, np.cumsum(w), M, t, Minv, None))
            continue
        w[s[d.faces].min(axis=1) > 0] = 0.0  # faces entirely beyond the plane
        surfaces.append(_Surface(ta, np.cumsum(w), M, t, Minv, (nl, off)))
        e = d.edges
        sa, sb = s[e[:, 0]], s[e[:, 1]]
        xing = (sa > 0) != (sb > 0)
        lam = (sa[xing] / (sa[xing] - sb[xing]))[:, None]
        cp = (V[e[xing, 0]] + lam * (V[e[xing, 1]] - V[e[xing, 0]])) @ M.T - t
        norm_pts += [V[s <= 0] @ M.T - t, cp]
        # cap rectangle around the section on the world plane, padded for curved
        # primitives (the analytic surface bulges beyond the inscribed tessellation)
        nw, ow = transform_plane(M, t, nl, off, Minv)
        basis = _plane_basis(nw)
        origin = nw * ow
        q = (cp - origin) @ basis.T
        lo, hi = q.min(axis=0), q.max(axis=0)
        pad = (0.0 if ta.prim.exact_mesh else 0.02 * float((hi - lo).max())) + 1e-9
        caps.append(_Cap(origin, basis, lo - pad, hi - lo + 2 * pad, nw, t, Minv.T, ta.prim.inside))
    if not surfaces:
        raise InputError("shape spec yields an empty shape (every primitive cut away)")
    groups = surfaces + caps
    areas = np.array([g.cum[-1] for g in surfaces] + [c.size[0] * c.size[1] for c in caps])
    c, sc = normalise_unit_sphere(np.concatenate(norm_pts, axis=0))
    return groups, areas, c, sc


def _draw_group(g, k: int, rng: np.random.Generator, normals: bool):
    """``k`` candidates of one group; returns the accepted world points and their normals."""
    r = rng.random((k, 2))
    if isinstance(g, _Cap):
        cp = g.origin + (g.lo + r * g.size) @ g.basis
        ok = g.inside((cp + g.t) @ g.MinvT)
        cp = cp[ok]
        return cp, (np.broadcast_to(g.normal, cp.shape) if normals else None)
    idx = np.minimum(np.searchsorted(g.cum, rng.random(k) * g.cum[-1], side="right"), len(g.cum) - 1)
    r = np.where((r[:, 0] + r[:, 1] > 1.0)[:, None], 1.0 - r, r)
    F = g.ta.F9.take(idx, axis=0)
    u = F[:, 0:3] + r[:, 0:1] * F[:, 3:6] + r[:, 1:2] * F[:, 6:9]
    if g.plane is not None:
        ok = u @ g.plane[0] <= g.plane[1]
        u, idx = u[ok], idx[ok]
    x = u @ g.M.T - g.t
    # world face normal of an affine map: M^-T x (rows: x @ M^-1); det M > 0
    return x, (g.ta.X.take(idx, axis=0) @ g.Minv if normals else None)


def sample_points(spec: Mapping[str, Any] | str, n: int, rng: np.random.Generator, normals: bool = False,
                  union: str = "fast"):
    """``n`` area-uniform surface points of a spec's (normalised) shape.

    Uses the mesh-free point path for ``union="fast"`` (see module docstring) and the
    mesh path for ``union="boolean"``. Whether normals are requested does not change
    the points drawn.

    Returns:
        (n, 3) float32 points in the unit sphere, or ``(points, normals)`` (unit outward
        normals of the sampled primitive surface or cap, (n, 3) float32) when ``normals``.
    """
    if union != "fast":
        if union not in UNIONS:
            raise InputError(f"unknown union {union!r}; valid: {', '.join(UNIONS)}")
        return sample_points_mesh(spec, n, rng, union=union, normals=normals)
    spec = as_spec(spec)  # checked unless it is a ShapeSpec already (one drawn by sample_shape_spec)
    n = int(n)
    groups, areas, centre, scale = _plan(spec)
    ncap = sum(isinstance(g, _Cap) for g in groups)
    total = float(areas.sum())
    # caps (rectangles) and partly cut faces reject candidates: over-draw so that one pass
    # nearly always suffices (a cap rectangle accepts about half or more of its candidates)
    batch = n if ncap == 0 else int(n * (1.0 + float(areas[-ncap:].sum()) / total) * 1.08) + 32
    out_p, out_n, have = [], [], 0
    for _ in range(1000):
        counts = rng.multinomial(batch, areas / total)
        for g, k in zip(groups, counts):
            if k:
                x, nr = _draw_group(g, int(k), rng, normals)
                out_p.append(x)
                out_n.append(nr)
                have += len(x)
        if have >= n:
            break
        batch = int((n - have) * 1.5) + 32
    else:
        raise RuntimeError("point sampling did not converge (degenerate shape)")
    # the accepted points are i.i.d. from the area measure but grouped by primitive:
    # a random subset of n in random order removes the grouping
    sel = rng.permutation(have)[:n]
    P = np.concatenate(out_p)[sel]
    pts = ((P - centre) * (1.0 / scale)).astype(np.float32)
    if normals:
        N = np.concatenate(out_n)[sel]
        N = N / np.linalg.norm(N, axis=1, keepdims=True)
        return pts, N.astype(np.float32)
    return pts

