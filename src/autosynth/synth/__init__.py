"""Synthetic datasets D_syn(P): policy -> shape specs -> meshes / point clouds -> HDF5.

Two steps, as in Kornia's augmentations: `sample_shape_spec` *draws* every random
parameter of one shape from an explicit generator into a JSON-serialisable spec; then
`build_mesh` / `sample_points` *apply* it deterministically, so any shape can be
replayed from its spec (datasets store the specs of all their shapes).

A spec::

    {"version": 1,
     "primitives": [{"type": "cone", "alpha": 1.1, "rotvec": [3], "shear": [3],
                     "stretch": [3], "translation": [3],
                     "truncation": null | {"normal": [3], "offset": d}}, ...]}

Each primitive is the unit primitive (`autosynth.geometry.primitives`), optionally
truncated by the plane ``{u : normal . u <= offset}`` *in its unit frame* (``normal`` a
unit vector, ``offset = d ~ U[truncation_depth]``: the plane passes at depth d from
the primitive's centre and the part holding the centre is kept), then moved by
equation 2 (`autosynth.geometry.transforms.Transform`). The shape is the union of its
primitives, centred and scaled into the unit sphere (bounding-box centre of the
vertices of the truncated primitives, largest distance -> 1).

Union semantics (``union=``): ``"fast"`` (default) is the paper's merge of vertices
and faces, so the surfaces of overlapping primitives that lie inside another primitive
are kept and sampled (as in the paper's datasets); ``"boolean"`` is the true union
(manifold3d), whose surface is only the outer boundary.

Point path: with ``union="fast"``, `sample_points` never builds a mesh. It samples
the cached unit meshes under their affine maps (exact area weights), drops what the
cutting plane removes, and fills the cap by inside tests of the primitive's exact SDF
on a rectangle of the cutting plane (rejection sampling); pieces are drawn in
proportion to area, so the points are area-uniform on the same surface the mesh path
builds (`sample_points_mesh`). With ``union="boolean"`` the mesh path is used.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator, Mapping
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from .. import seeding
from ..errors import InputError
from ..geometry.compose import UNIONS, truncate_mesh
from ..geometry.compose import union as union_meshes
from ..geometry.primitives import get_primitive
from ..geometry.sampling import normalize_unit_sphere
from ..geometry.transforms import Transform, transform_plane
from ..policy import Policy, SearchSpace, as_policy

SPEC_VERSION = 1
DATASET_FORMAT = "autosynth.dsyn/1"


# ------------------------------------------------------------------ shape specs
def _unit_vector(rng: np.random.Generator) -> np.ndarray:
    while True:
        v = rng.normal(size=3)
        n = float(np.linalg.norm(v))
        if n > 1e-9:
            return v / n


def sample_shape_spec(policy: Policy | Mapping[str, int] | str, rng: np.random.Generator,
                      space: SearchSpace | None = None) -> dict[str, Any]:
    """Draw one shape's spec from ``policy`` (see module docstring and `autosynth.policy`).

    Args:
        policy: the policy (or anything `autosynth.policy.as_policy` accepts).
        rng: the generator every parameter is drawn from.
        space: label -> magnitude table; the built-in one when None.
    Returns:
        a JSON-serialisable dict.
    """
    policy = as_policy(policy)
    space = space or SearchSpace.default()
    mag = space.magnitudes(policy)
    m = int(rng.integers(1, int(round(mag["num_primitives"])) + 1))
    prims = []
    lo, hi = space.truncation_depth
    for _ in range(m):
        kind = space.primitives[int(rng.integers(len(space.primitives)))]
        axis = _unit_vector(rng)
        angle = float(rng.uniform(0.0, mag["rotation"]))
        t = rng.uniform(-mag["translation"], mag["translation"], size=3)
        alpha = math.exp(float(rng.uniform(-mag["scale"], mag["scale"])))
        shear = [float(rng.uniform(-mag[f"shear_{a}"], mag[f"shear_{a}"])) for a in "xyz"]
        stretch = [math.exp(float(rng.uniform(-mag[f"stretch_{a}"], mag[f"stretch_{a}"]))) for a in "xyz"]
        trunc = None
        if rng.random() < mag["truncation"]:
            trunc = {"normal": [float(v) for v in _unit_vector(rng)], "offset": float(rng.uniform(lo, hi))}
        prims.append({
            "type": kind,
            "alpha": alpha,
            "rotvec": [float(v) for v in axis * angle],
            "shear": shear,
            "stretch": stretch,
            "translation": [float(v) for v in t],
            "truncation": trunc,
        })
    return {"version": SPEC_VERSION, "primitives": prims}


def _check_spec(spec: Mapping[str, Any] | str) -> dict[str, Any]:
    if isinstance(spec, str):
        try:
            spec = json.loads(spec)
        except json.JSONDecodeError as e:
            raise InputError(f"malformed shape spec: {e}") from None
    if not isinstance(spec, Mapping) or not isinstance(spec.get("primitives"), list) or not spec["primitives"]:
        raise InputError("shape spec must be an object with a non-empty 'primitives' list")
    if spec.get("version", SPEC_VERSION) != SPEC_VERSION:
        raise InputError(f"shape spec version {spec.get('version')} not supported (expected {SPEC_VERSION})")
    for p in spec["primitives"]:
        try:
            get_primitive(p["type"])
            tr = Transform.from_dict(p)
            vals = [tr.alpha, *tr.rotvec, *tr.shear, *tr.stretch, *tr.translation]
            if p.get("truncation") is not None:
                vals += [*map(float, p["truncation"]["normal"]), float(p["truncation"]["offset"])]
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"malformed primitive in shape spec ({type(e).__name__}: {e})") from None
        if not all(math.isfinite(v) for v in vals) or tr.alpha <= 0 or min(tr.stretch) <= 0:
            raise InputError("shape spec has non-finite values or non-positive scale/stretch")
    return dict(spec)


# ------------------------------------------------------------------- mesh path
def build_mesh(spec: Mapping[str, Any] | str, union: str = "fast", normalize: bool = True) -> trimesh.Trimesh:
    """The mesh of a spec: truncate (capped), transform (eq. 2), union, normalise.

    Deterministic: the same spec always gives the same mesh. The spec is stored in
    ``mesh.metadata["autosynth_spec"]``.

    Args:
        spec: a shape spec (dict or JSON text).
        union: ``"fast"`` (merge, the paper's) or ``"boolean"`` (manifold3d).
        normalize: centre and scale into the unit sphere.
    """
    spec = _check_spec(spec)
    if union not in UNIONS:
        raise InputError(f"unknown union {union!r}; valid: {', '.join(UNIONS)}")
    parts = []
    for p in spec["primitives"]:
        mesh = get_primitive(p["type"]).mesh
        tr = p.get("truncation")
        mesh = truncate_mesh(mesh, np.asarray(tr["normal"]), tr["offset"]) if tr else mesh.copy()
        if len(mesh.faces) == 0:
            continue
        mesh.apply_transform(Transform.from_dict(p).matrix)
        parts.append(mesh)
    if not parts:
        raise InputError("shape spec yields an empty shape (every primitive cut away)")
    out = union_meshes(parts, union)
    if normalize:
        used = np.unique(out.faces)
        c, s = normalize_unit_sphere(out.vertices[used])
        out.apply_translation(-c)
        out.apply_scale(1.0 / s)
    out.metadata["autosynth_spec"] = json.dumps(spec)
    return out


def sample_points_mesh(spec: Mapping[str, Any] | str, n: int, rng: np.random.Generator, union: str = "fast",
                       normals: bool = False):
    """Reference path: build the mesh, then ``trimesh.sample.sample_surface`` it.

    Returns ``(n, 3) float32`` points, or ``(points, normals)`` when ``normals``.
    """
    mesh = build_mesh(spec, union=union)
    pts, fid = trimesh.sample.sample_surface(mesh, int(n), seed=rng)
    pts = np.asarray(pts, dtype=np.float32)
    if normals:
        return pts, np.asarray(mesh.face_normals[fid], dtype=np.float32)
    return pts


# ------------------------------------------------------------------ point path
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
    c, sc = normalize_unit_sphere(np.concatenate(norm_pts, axis=0))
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
                  union: str = "fast", _trusted: bool = False):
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
    if not _trusted:
        spec = _check_spec(spec)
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


# ----------------------------------------------------------------- generation
@dataclass
class SynthData:
    """Generated shapes: points (N, P, 3) float32, normals (N, P, 3) float32 or None, specs (N JSON strings)."""

    points: np.ndarray
    normals: np.ndarray | None
    specs: list[str]


def _generate_range(policy: Policy, start: int, stop: int, points: int, seed: int, space: SearchSpace | None,
                    normals: bool, union: str):
    P = np.empty((stop - start, points, 3), dtype=np.float32)
    N = np.empty((stop - start, points, 3), dtype=np.float32) if normals else None
    specs = []
    for k, i in enumerate(range(start, stop)):
        r = seeding.rng(seed, i)
        spec = sample_shape_spec(policy, r, space)
        if normals:
            P[k], N[k] = sample_points(spec, points, r, normals=True, union=union, _trusted=True)
        else:
            P[k] = sample_points(spec, points, r, union=union, _trusted=True)
        specs.append(json.dumps(spec, separators=(",", ":")))
    return start, P, N, specs


def _pool(workers: int, space: SearchSpace | None) -> ProcessPoolExecutor:
    """Worker processes (forkserver where available, else spawn); primitives a user
    registered in this process are re-registered in each worker."""
    import multiprocessing as mp
    import pickle

    from ..geometry.primitives import install_primitives, user_primitive_entries

    methods = mp.get_all_start_methods()
    if "forkserver" in methods:
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["autosynth.synth"])
    else:
        ctx = mp.get_context("spawn")
    entries = user_primitive_entries((space or SearchSpace.default()).primitives)
    if entries:
        try:
            pickle.dumps(entries)
        except (pickle.PicklingError, AttributeError, TypeError) as e:
            raise InputError(
                f"user primitives {[e_[0] for e_ in entries]} cannot be sent to worker processes ({e}); "
                "define make_mesh/sdf as module-level functions or use workers=1") from None
    return ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=install_primitives,
                               initargs=(entries,))


def generate_dataset(policy: Policy | Mapping[str, int] | str, num_shapes: int, points: int, seed: int,
                     workers: int = 1, space: SearchSpace | None = None, normals: bool = False,
                     union: str = "fast", progress: bool = False) -> SynthData:
    """Generate D_syn(P): ``num_shapes`` shapes of ``points`` points each.

    Shape ``i`` uses its own stream ``autosynth.seeding.rng(seed, i)`` (spec, then
    points), so the arrays are byte-identical for any ``workers``.

    Args:
        workers: processes (1 = in this process).
        progress: show a rich progress bar.
    """
    policy = as_policy(policy)
    num_shapes, points, workers = int(num_shapes), int(points), int(workers)
    if num_shapes < 1:
        raise InputError(f"number of shapes must be >= 1, got {num_shapes}")
    if points < 1:
        raise InputError(f"points per shape must be >= 1, got {points}")
    if workers < 1:
        raise InputError(f"workers must be >= 1, got {workers}")
    if int(seed) < 0:
        raise InputError(f"seed must be >= 0, got {seed}")
    if union not in UNIONS:
        raise InputError(f"unknown union {union!r}; valid: {', '.join(UNIONS)}")
    P = np.empty((num_shapes, points, 3), dtype=np.float32)
    N = np.empty((num_shapes, points, 3), dtype=np.float32) if normals else None
    specs: list[str] = [""] * num_shapes
    chunk = max(1, min(64, math.ceil(num_shapes / (workers * 8))))
    ranges = [(a, min(a + chunk, num_shapes)) for a in range(0, num_shapes, chunk)]

    def store(res) -> int:
        start, p, nrm, sp = res
        P[start:start + len(p)] = p
        if normals:
            N[start:start + len(p)] = nrm
        specs[start:start + len(p)] = sp
        return len(p)

    bar = _progress(progress, num_shapes)
    with bar as (advance):
        if workers == 1:
            for a, b in ranges:
                advance(store(_generate_range(policy, a, b, points, seed, space, normals, union)))
        else:
            with _pool(workers, space) as ex:
                futs = [ex.submit(_generate_range, policy, a, b, points, seed, space, normals, union) for a, b in ranges]
                for f in as_completed(futs):
                    advance(store(f.result()))
    return SynthData(points=P, normals=N, specs=specs)


class _progress:
    """Context manager yielding ``advance(k)``; a rich bar when enabled."""

    def __init__(self, enabled: bool, total: int):
        self.enabled, self.total, self._p = enabled, total, None

    def __enter__(self):
        if not self.enabled:
            return lambda k: None
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self._p = Progress(TextColumn("shapes"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                           transient=False)
        self._p.__enter__()
        task = self._p.add_task("shapes", total=self.total)
        return lambda k: self._p.advance(task, k)

    def __exit__(self, *exc):
        if self._p is not None:
            self._p.__exit__(*exc)
        return False


def generate_points(policy: Policy | Mapping[str, int] | str, num_shapes: int, points: int, seed: int,
                    workers: int = 1, space: SearchSpace | None = None, normals: bool = False,
                    union: str = "fast", progress: bool = False):
    """D_syn(P) as arrays: ``(N, P, 3) float32`` points, or ``(points, normals)`` when ``normals``.

    Byte-identical for any ``workers`` (see `generate_dataset`).
    """
    d = generate_dataset(policy, num_shapes, points, seed, workers=workers, space=space, normals=normals,
                         union=union, progress=progress)
    return (d.points, d.normals) if normals else d.points


def generate_meshes(policy: Policy | Mapping[str, int] | str, num_shapes: int, seed: int,
                    space: SearchSpace | None = None, union: str = "fast") -> Iterator[trimesh.Trimesh]:
    """Meshes of the shapes of D_syn(P) with the same ``seed``: mesh ``i`` is shape ``i``.

    Yields normalised `trimesh.Trimesh` objects (spec in ``metadata["autosynth_spec"]``).
    """
    policy = as_policy(policy)
    for i in range(int(num_shapes)):
        yield build_mesh(sample_shape_spec(policy, seeding.rng(seed, i), space), union=union)


# -------------------------------------------------------------------- HDF5 I/O
@dataclass
class Dataset:
    """A D_syn file: points (N, P, 3) float32, normals or None, specs (N JSON strings) or None, attrs."""

    points: np.ndarray
    normals: np.ndarray | None = None
    specs: list[str] | None = None
    attrs: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    def __len__(self) -> int:
        return len(self.points)

    def spec(self, i: int) -> dict[str, Any]:
        if self.specs is None:
            raise InputError("dataset stores no shape specs", self.path)
        return json.loads(self.specs[i])

    def mesh(self, i: int, union: str = "fast") -> trimesh.Trimesh:
        """Rebuild shape ``i``'s mesh from its stored spec."""
        return build_mesh(self.spec(i), union=union)

    @property
    def policy(self) -> Policy | None:
        p = self.attrs.get("policy")
        return Policy.from_dict(p) if isinstance(p, Mapping) else None


def _check_cloud_array(a: np.ndarray, name: str, path) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 1 or a.shape[1] < 1:
        raise InputError(f"'{name}' must have shape (N, P, 3) with N, P >= 1, found {a.shape}", path)
    if a.dtype != np.float32:
        raise InputError(f"'{name}' must be float32, found {a.dtype}", path)
    if not np.all(np.isfinite(a)):
        raise InputError(f"'{name}' holds non-finite values (NaN or inf)", path)
    return a


def write_dataset(path: str | os.PathLike, points: np.ndarray, normals: np.ndarray | None = None,
                  attrs: Mapping[str, Any] | None = None, specs: list[str] | None = None) -> Path:
    """Write a D_syn HDF5 file atomically.

    Layout: ``points`` (N, P, 3) float32, optional ``normals`` (N, P, 3) float32,
    optional ``specs`` (N,) UTF-8 JSON strings, file attributes: ``format``,
    ``autosynth_version``, ``provenance`` (JSON) and every entry of ``attrs`` as JSON text
    (policy, seed, config, ...).
    """
    import h5py

    from ..io import atomic_path, dumps_json, provenance

    pts = _check_cloud_array(points, "points", path)
    if normals is not None:
        nrm = _check_cloud_array(normals, "normals", path)
        if nrm.shape != pts.shape:
            raise InputError(f"normals shape {nrm.shape} differs from points shape {pts.shape}", path)
    if specs is not None and len(specs) != len(pts):
        raise InputError(f"{len(specs)} specs for {len(pts)} shapes", path)
    attrs = dict(attrs or {})
    with atomic_path(path, suffix=".h5.tmp") as tmp:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("points", data=pts)
            if normals is not None:
                f.create_dataset("normals", data=nrm)
            if specs is not None:
                f.create_dataset("specs", data=np.array(specs, dtype=object), dtype=h5py.string_dtype("utf-8"))
            f.attrs["format"] = DATASET_FORMAT
            from .. import __version__

            f.attrs["autosynth_version"] = __version__
            f.attrs["provenance"] = dumps_json(provenance(**{k: attrs[k] for k in ("policy", "seed", "union") if k in attrs}), None)
            for k, v in attrs.items():
                f.attrs[k] = dumps_json(v, None)
    return Path(path)


def read_dataset(path: str | os.PathLike) -> Dataset:
    """Read and validate a D_syn HDF5 file; `InputError` naming the file on any problem."""
    import h5py

    p = Path(path)
    if not p.exists():
        raise InputError("dataset file not found", p)
    if p.is_dir():
        raise InputError("dataset file expected, found a folder", p)
    if not h5py.is_hdf5(p):
        raise InputError("not an HDF5 file (corrupt or wrong format)", p)
    try:
        with h5py.File(p, "r") as f:
            if "points" not in f:
                raise InputError("HDF5 file has no 'points' dataset (not a D_syn file)", p)
            pts = _check_cloud_array(f["points"][()], "points", p)
            nrm = None
            if "normals" in f:
                nrm = _check_cloud_array(f["normals"][()], "normals", p)
                if nrm.shape != pts.shape:
                    raise InputError(f"normals shape {nrm.shape} differs from points shape {pts.shape}", p)
            specs = None
            if "specs" in f:
                raw = f["specs"][()]
                if raw.ndim != 1 or len(raw) != len(pts):
                    raise InputError(f"'specs' must hold one entry per shape ({len(pts)}), found shape {raw.shape}", p)
                specs = [s.decode("utf-8") if isinstance(s, bytes) else str(s) for s in raw]
            attrs: dict[str, Any] = {}
            for k, v in f.attrs.items():
                v = v.decode("utf-8") if isinstance(v, bytes) else v
                if isinstance(v, str):
                    try:
                        v = json.loads(v)
                    except json.JSONDecodeError:
                        pass
                elif isinstance(v, np.generic):
                    v = v.item()
                attrs[k] = v
    except OSError as e:
        raise InputError(f"cannot read HDF5 file: {e}", p) from None
    return Dataset(points=pts, normals=nrm, specs=specs, attrs=attrs, path=p)


def write_generated(path: str | os.PathLike, data: SynthData, policy: Policy, seed: int,
                    config: Mapping[str, Any] | None = None, space: SearchSpace | None = None,
                    union: str = "fast") -> Path:
    """Write generated data with its provenance attributes (policy, seed, config, space)."""
    attrs = {
        "policy": policy.to_dict(),
        "labels": str(policy),
        "seed": int(seed),
        "union": union,
        "space": (space or SearchSpace.default()).to_dict(),
        "config": dict(config or {}),
    }
    return write_dataset(path, data.points, data.normals, attrs=attrs, specs=data.specs)
