"""Synthetic registration pairs from a real object model, for the global-baseline tests,
benchmark and comparison script (one case builder shared by all three).

A case is ``(source, target, T)``: ``source`` (N, 3) points sampled on the model surface
(metres), ``target`` (M, 3) what a sensor would see of the model posed by ``T``
(``T_target_from_source``, 4x4), built in one of these ways:

* ``"full"``: an independent surface sample of the whole posed model;
* ``"cut"``: the same, keeping the ``overlap`` fraction of points on one side of a
  random plane (a partial overlap with an exact fraction);
* ``"render"``: a depth view ray-cast by `autosynth.geometry.render` (camera frame,
  camera at the origin looking down +z), so overlap is what the camera sees;
and optionally Gaussian noise (``noise`` x diameter per axis) and ``outliers`` (a
fraction of the final target replaced by points uniform in the posed bounding box).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
from scipy.spatial.transform import Rotation

from autosynth.eval.metrics import pose_errors
from autosynth.paths import shared_data_dir
from autosynth.registration.baselines import features as F
from autosynth.seeding import rng as make_rng

DEFAULT_MODEL = "bop_lmo/models/obj_000001.ply"  # LM-O ape: asymmetric, mm


@functools.lru_cache(maxsize=8)
def load_model_mesh(rel: str = DEFAULT_MODEL):
    """The BOP model ``rel`` (under the shared data folder) as a trimesh in metres."""
    import trimesh

    from autosynth.errors import InputError

    path = shared_data_dir() / rel
    if not path.is_file():
        raise InputError("model file not found", path)
    mesh = trimesh.load(path, force="mesh", process=False)
    mesh.apply_scale(1e-3)  # BOP models are in millimetres
    return mesh


@dataclasses.dataclass
class Case:
    """One synthetic pair: ``source`` (N, 3), ``target`` (M, 3), ``T`` (4, 4), ``diameter`` m."""

    source: np.ndarray
    target: np.ndarray
    T: np.ndarray
    diameter: float


def make_case(seed: int, kind: str = "full", source_points: int = 2000, target_points: int = 2000,
              overlap: float = 0.6, noise: float = 0.0, outliers: float = 0.0,
              model: str = DEFAULT_MODEL) -> Case:
    """Build a `Case` (see module docstring); everything is drawn from ``seed``."""
    import trimesh

    mesh = load_model_mesh(model)
    g = make_rng(seed, "global-case", kind)
    src = trimesh.sample.sample_surface(mesh, source_points, seed=int(g.integers(2**31)))[0]
    d = F.diameter(src)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(g.integers(2**31))).as_matrix()
    if kind == "render":
        from autosynth.geometry.render import Camera, backproject, render_depth

        T[:3, 3] = [g.uniform(-0.02, 0.02), g.uniform(-0.02, 0.02), g.uniform(0.35, 0.5)]
        cam = Camera.from_fov(240, 240, 30.0)
        depth, _ = render_depth([mesh], [T], cam)
        tgt = backproject(depth, cam)
        if len(tgt) > target_points:
            tgt = tgt[np.sort(g.choice(len(tgt), target_points, replace=False))]
    else:
        T[:3, 3] = g.uniform(-0.1, 0.1, size=3)
        pts = trimesh.sample.sample_surface(mesh, target_points, seed=int(g.integers(2**31)))[0]
        if kind == "cut":
            n = Rotation.random(random_state=int(g.integers(2**31))).apply([0.0, 0.0, 1.0])
            s = pts @ n
            pts = pts[s <= np.quantile(s, overlap)]
        elif kind != "full":
            raise ValueError(f"case kind must be full, cut or render, got {kind!r}")
        tgt = F.transform(pts, T)
    tgt = np.asarray(tgt, dtype=np.float64)
    if noise > 0:
        tgt = tgt + g.normal(scale=noise * d, size=tgt.shape)
    if outliers > 0:
        k = int(round(outliers * len(tgt)))
        lo, hi = tgt.min(axis=0), tgt.max(axis=0)
        idx = g.choice(len(tgt), k, replace=False)
        tgt[idx] = g.uniform(lo, hi, size=(k, 3))
    return Case(np.asarray(src, dtype=np.float64), tgt, T, d)


def success(T_est: np.ndarray, case: Case, max_deg: float = 2.0, max_rel_t: float = 0.01) -> bool:
    """The acceptance criterion: rotation < 2 deg and translation < 1% of the diameter."""
    r, t = pose_errors(T_est, case.T)
    return r < max_deg and t < max_rel_t * case.diameter


def make_correspondences(seed: int, n: int = 100, outlier_ratio: float = 0.0, noise: float = 0.005,
                         model: str = DEFAULT_MODEL):
    """Known-pose correspondences on a model (TEASER's benchmark setting).

    ``a`` (n, 3) points sampled on the model, ``b = R a + t + noise`` with Gaussian noise of
    norm ~ ``noise`` x diameter; the first ``round(outlier_ratio n)`` rows of ``b`` are
    replaced by points uniform in a cube of side d around ``t``.
    Returns ``(a, b, T, diameter)``.
    """
    import trimesh

    g = make_rng(seed, "teaser-corr", int(round(outlier_ratio * 100)))
    pts = trimesh.sample.sample_surface(load_model_mesh(model), 3000, seed=seed)[0]
    d = F.diameter(pts)
    a = pts[g.choice(len(pts), n, replace=False)]
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(g.integers(1 << 30))).as_matrix()
    T[:3, 3] = g.uniform(-0.1, 0.1, size=3)
    b = F.transform(a, T) + g.normal(scale=noise * d / np.sqrt(3), size=a.shape)
    k = int(round(outlier_ratio * n))
    b[:k] = T[:3, 3] + g.uniform(-d / 2, d / 2, size=(k, 3))
    return a, b, T, d
