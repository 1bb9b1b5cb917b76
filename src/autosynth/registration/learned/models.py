"""Learned registration networks: registry, Match-Normalised frames, checkpoints, Registrar.

A network is described by a `NetSpec` (how to build it from its config section, its
training loss, its pose prediction) registered under a name (``bpnet``, ``idam``;
users may register their own with `register_net`). Networks see clouds in the
*normalised* frame of Match Normalization (Dang et al. 2022): each cloud is centred on
its own centroid and both are divided by one scale taken from the source (the largest
absolute centred source coordinate), so the target is measured in the units of the
model. `normalise` / `denormalise_pose` convert between that frame and metres.

Checkpoints are plain ``torch.save`` dicts of tensors, numbers and strings, read back
with ``weights_only=True``: ``format``, ``version``, ``net``, ``net_config``,
``pair_config``, ``model`` (state dict), ``optimizer``, ``step``, ``best``,
``provenance`` (JSON text).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ... import seeding
from ...errors import InputError
from ...shapes import check_shape
from ..base import RegistrationResult, Timer, check_cloud
from ..baselines.features import icp
from ..sampling import resample_pair, voxel_downsample

CHECKPOINT_FORMAT = "autosynth-registration-checkpoint"
CHECKPOINT_VERSION = 1
#: file names inside a training run folder
BEST, LAST = "best.pt", "last.pt"


@dataclasses.dataclass(frozen=True)
class NetSpec:
    """How the training loop and the Registrar drive one network type.

    Attributes:
        name: registry name.
        build: ``(net_config: dict) -> torch.nn.Module``.
        defaults: default ``net_config`` (keys a preset may override).
        loss: ``(model, src, tgt, R, t, generator) -> (loss, stats: dict[str, float])`` on
            normalised (B,N,3)/(B,M,3) clouds and the ground-truth pose in that frame
            (``tgt ~= src @ R^T + t``), model in train mode.
        predict: ``(model, src, tgt) -> (R (B,3,3), t (B,3), confidence (B,))`` in the
            normalised frame, model in eval mode, no gradients needed.
    """

    name: str
    build: Callable[[dict], Any]
    defaults: dict
    loss: Callable[..., Any]
    predict: Callable[..., Any]


_NETS: dict[str, NetSpec] = {}
_NET_MODULES = {"bpnet": "autosynth.registration.learned.bpnet", "idam": "autosynth.registration.learned.idam"}


def register_net(spec: NetSpec) -> NetSpec:
    _NETS[spec.name] = spec
    return spec


def get_net(name: str) -> NetSpec:
    if name not in _NETS and name in _NET_MODULES:
        import importlib

        importlib.import_module(_NET_MODULES[name])
    if name not in _NETS:
        raise InputError(f"unknown registration network {name!r}; valid: {', '.join(sorted(set(_NETS) | set(_NET_MODULES)))}")
    return _NETS[name]


def net_config(name: str, section: dict | None) -> dict:
    """The network's defaults updated with ``section`` (unknown keys are an error)."""
    spec = get_net(name)
    cfg = dict(spec.defaults)
    for k, v in (section or {}).items():
        if k not in cfg:
            raise InputError(f"registration.{name}: unknown key {k!r}; valid: {', '.join(sorted(cfg))}")
        cfg[k] = v
    return cfg


# ------------------------------------------------------------------ normalisation
class Normalised(NamedTuple):
    """Clouds in the Match-Normalised frame and what undoes it.

    src: (B,N,3); tgt: (B,M,3); cs, ct: (B,3) centroids (input units); s: (B,) scale.
    """

    src: Any
    tgt: Any
    cs: Any
    ct: Any
    s: Any


def normalise(src, tgt, eps: float = 1e-9) -> Normalised:
    """Centre each cloud on its centroid, divide both by the source's max |coordinate|."""
    dims = check_shape(src, "B N 3", "src")
    check_shape(tgt, "B M 3", "tgt", dims)
    cs = src.mean(dim=1)
    ct = tgt.mean(dim=1)
    xs = src - cs[:, None]
    s = xs.abs().flatten(1).amax(dim=1).clamp_min(eps)
    return Normalised(xs / s[:, None, None], (tgt - ct[:, None]) / s[:, None, None], cs, ct, s)


def normalise_pose(R, t, n: Normalised):
    """Ground truth (R, t) in input units -> translation in the normalised frame."""
    return ((R @ n.cs[..., None]).squeeze(-1) + t - n.ct) / n.s[:, None]


def denormalise_pose(R, t_n, n: Normalised):
    """(R, t) in the normalised frame -> translation in input units."""
    return n.s[:, None] * t_n + n.ct - (R @ n.cs[..., None]).squeeze(-1)


def to_matrix(R, t) -> np.ndarray:
    """(B,3,3), (B,3) tensors -> (B,4,4) float64 NumPy."""
    dims = check_shape(R, "B 3 3", "R")
    check_shape(t, "B 3", "t", dims)
    R = R.detach().double().cpu().numpy()
    t = t.detach().double().cpu().numpy()
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, t
    return T


def predict_poses(spec: NetSpec, model, src, tgt, features=None) -> tuple[np.ndarray, np.ndarray]:
    """Batched poses (B,4,4) float64 in input units and confidences (B,) for metric clouds.

    ``features``: (source (B,N,F), target (B,M,F)) point features for networks that take
    them from outside (``features: fpfh_dense``), else None.
    """
    dims = check_shape(src, "B N 3", "src")
    check_shape(tgt, "B M 3", "tgt", dims)
    if features is not None:
        check_shape(features[0], "B N F", "source features", dims)
        check_shape(features[1], "B M F", "target features", dims)
    import torch

    with torch.no_grad():
        n = normalise(src, tgt)
        extra = {} if features is None else {"features": features}
        R, t_n, conf = spec.predict(model, n.src, n.tgt, **extra)
        t = denormalise_pose(R.to(n.s.dtype), t_n.to(n.s.dtype), n)
    return to_matrix(R, t), conf.detach().double().cpu().numpy()


#: how `_oriented_fpfh` computes the histograms: ``"numba"`` (`autosynth.geometry.fpfh.fpfh`,
#: the default) or ``"open3d"`` (``compute_fpfh_feature``, its reference: the same numbers
#: to ~1e-13, about three times slower; for benchmarks and tests)
FPFH_IMPL = "numba"


def _oriented_fpfh(pts: np.ndarray, r_n: float, r_f: float, centre: np.ndarray) -> np.ndarray:
    """(N, 33) float32 FPFH (Open3D's definition) of one cloud (N, 3), normals oriented away from ``centre``.

    Points with fewer than 4 neighbours in the normal ball take the normal of their 8
    nearest points (Open3D gives them a fixed (0, 0, 1), which no rotation moves), and
    every normal is flipped to point away from ``centre``, because the eigen-solver's
    sign is not rotation invariant. For a whole object that is the outward side; for a
    depth view the centroid lies behind the visible surface, so its normals also point
    outward (to the camera). Normals by Open3D's ``estimate_normals``; histograms by
    `autosynth.geometry.fpfh.fpfh` (hybrid search, radius ``r_f``, at most 100
    neighbours), which equals ``compute_fpfh_feature`` (`FPFH_IMPL` selects that one).
    """
    from scipy.spatial import cKDTree

    from ..._o3d import o3d
    from ...geometry.fpfh import fpfh

    pts = np.asarray(pts, dtype=np.float64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(r_n), max_nn=30))
    n = np.asarray(pcd.normals).copy()
    sparse = cKDTree(pts).query_ball_point(pts, float(r_n), return_length=True) < 4
    if sparse.any():
        knn = o3d.geometry.PointCloud(pcd.points)
        knn.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=8))
        n[sparse] = np.asarray(knn.normals)[sparse]
    n[np.einsum("ij,ij->i", n, pts - centre) < 0] *= -1.0
    if FPFH_IMPL == "numba":
        return fpfh(pts, n, float(r_f), 100).astype(np.float32)
    if FPFH_IMPL != "open3d":
        raise ValueError(f"FPFH_IMPL must be 'numba' or 'open3d', got {FPFH_IMPL!r}")
    pcd.normals = o3d.utility.Vector3dVector(n)
    f = o3d.pipelines.registration.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=float(r_f), max_nn=100))
    return np.asarray(f.data, dtype=np.float32).T


def fpfh_features(x, radii=(0.1, 0.2)) -> Any:
    """(B, N, 33) float32 FPFH descriptors (Open3D's) of clouds x (B, N, 3), no gradient.

    Invariant to rotations of x about its origin, so networks fed with them see the
    same input under any pose: neighbourhoods are radius balls and normals are oriented
    away from the origin (the clouds' centroid in the Match-Normalised frame), see
    `_oriented_fpfh`. ``radii`` = (normal radius, feature radius) in the units of x.
    """
    check_shape(x, "B N 3", "x")
    import torch

    pts = x.detach().cpu().double().numpy()
    out = np.stack([_oriented_fpfh(p, radii[0], radii[1], np.zeros(3)) for p in pts])
    return torch.from_numpy(out).to(x.device)


def dense_fpfh(dense: np.ndarray, points: np.ndarray, radius: float, radii=(0.12, 0.3)) -> np.ndarray:
    """(len(points), 33) float32 FPFH computed on the *dense* cloud, read at ``points``.

    The network sees a few hundred points, too sparse for stable normals and
    histograms; the classical RANSAC(FPFH) baseline computes them on a fine voxel grid.
    Here ``dense`` (D, 3) (metres: the model's surface samples, or the observed points) is
    thinned with a voxel of half the normal radius, FPFH is computed there
    (`_oriented_fpfh`, normals away from the dense cloud's centroid) and every point of
    ``points`` (P, 3) takes the descriptor of its nearest dense point. ``radii`` =
    (normal, feature) radius as fractions of ``radius`` (the object radius: 0.12 / 0.3
    are the RANSAC baseline's 0.06 / 0.15 of the diameter). Rotating both clouds changes
    the result only through the voxel grid's alignment, as for the baseline.
    """
    check_shape(points, "P 3", "points")
    return read_fpfh(dense_fpfh_table(dense, radius, radii), points)


def dense_fpfh_table(dense: np.ndarray, radius: float, radii=(0.12, 0.3)):
    """(kd-tree of the thinned dense cloud, its (T, 33) FPFH): the part of `dense_fpfh`
    that depends on the dense cloud only, for callers that read one cloud many times."""
    from scipy.spatial import cKDTree

    check_shape(dense, "D 3", "dense")
    r_n, r_f = float(radii[0]) * float(radius), float(radii[1]) * float(radius)
    dense = np.asarray(dense, dtype=np.float64)
    thin = voxel_downsample(dense, 0.5 * r_n)
    thin = thin if len(thin) >= 16 else dense
    return cKDTree(thin), _oriented_fpfh(thin, r_n, r_f, thin.mean(0))


def read_fpfh(table, points: np.ndarray) -> np.ndarray:
    """Descriptors of a `dense_fpfh_table` at ``points`` (P, 3): each its nearest dense point's."""
    tree, f = table
    return f[tree.query(np.asarray(points, dtype=np.float64))[1]]


@dataclasses.dataclass(frozen=True)
class DenseFeatures:
    """Per-pair dense FPFH for networks with ``features: fpfh_dense`` (`dense_fpfh` on both
    clouds; picklable, so DataLoader workers compute them beside the pair rendering)."""

    radii: tuple[float, float] = (0.12, 0.3)

    def __call__(self, source_dense, target_dense, source, target, radius: float):
        return (dense_fpfh(source_dense, source, radius, self.radii),
                dense_fpfh(target_dense, target, radius, self.radii))


def dense_features_for(net_cfg: dict) -> DenseFeatures | None:
    """The `DenseFeatures` a network config asks for (``features: fpfh_dense``), or None."""
    if net_cfg.get("features") != "fpfh_dense":
        return None
    r = net_cfg.get("fpfh_radius", (0.12, 0.3))
    return DenseFeatures((float(r[0]), float(r[1])))


def init_weights(model, seed: int):
    """``model`` with seeded initial weights: `autosynth.nn.surrogate.init_parameters` from
    the generator ``seeding.torch_generator(seed, "init")`` (no global RNG), so the same
    run seed gives the same initial network on any device."""
    from ...nn.surrogate import init_parameters

    return init_parameters(model, seeding.torch_generator(seed, "init"))


# --------------------------------------------------------------------- checkpoints
def save_checkpoint(path: str | os.PathLike, *, net: str, net_cfg: dict, pair_cfg: dict, model, optimizer=None,
                    step: int = 0, best: dict | None = None, extra: dict | None = None) -> Path:
    """Atomically write a checkpoint (see module docstring)."""
    import torch

    from ...io import atomic_path, dumps_json, provenance

    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "net": net,
        "net_config": json.loads(dumps_json(net_cfg)),
        "pair_config": json.loads(dumps_json(pair_cfg)),
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "step": int(step),
        "best": json.loads(dumps_json(best or {})),
        "extra": json.loads(dumps_json(extra or {})),
        "provenance": dumps_json(provenance(kind="registration_checkpoint", net=net)),
    }
    with atomic_path(path, suffix=".pt") as tmp:
        torch.save(ckpt, tmp)
    return Path(path)


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """A checkpoint file, or a training run folder (its ``best.pt``, else ``last.pt``)."""
    p = Path(path)
    if p.is_dir():
        for name in (BEST, LAST):
            if (p / name).is_file():
                return p / name
        raise InputError(f"training run folder has no {BEST} or {LAST}", p)
    if not p.is_file():
        raise InputError("checkpoint not found", p)
    return p


def read_checkpoint(path: str | os.PathLike) -> dict:
    """Load and validate a checkpoint with ``weights_only=True``; `InputError` if bad."""
    import pickle

    import torch

    p = resolve_checkpoint(path)
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - untrusted bytes make the unpickler raise anything (IndexError...)
        text = str(e)
        if isinstance(e, pickle.UnpicklingError) and "Unsupported global" in text:
            # torch's own text suggests weights_only=False, i.e. running the file's code: not our advice
            raise InputError("refused: the file contains objects other than tensors (unsafe to load)", p) from None
        if "WeightsUnpickler error:" in text:  # keep only the cause, not torch's advice around it
            text = text.split("WeightsUnpickler error:", 1)[1].strip()
        msg = text.splitlines()[0].strip() if text.strip() else type(e).__name__
        raise InputError(f"not a readable checkpoint (corrupt, truncated or not a torch file): {msg[:200]}", p) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"not an autosynth registration checkpoint (missing format tag {CHECKPOINT_FORMAT!r})", p)
    if int(ckpt.get("version", -1)) > CHECKPOINT_VERSION:
        raise InputError(f"checkpoint version {ckpt.get('version')} is newer than this autosynth ({CHECKPOINT_VERSION})", p)
    for k in ("net", "net_config", "pair_config", "model"):
        if k not in ckpt:
            raise InputError(f"checkpoint lacks {k!r}", p)
    ckpt["path"] = str(p)
    return ckpt


def load_network(path: str | os.PathLike, expect: str | None = None, device: str = "cpu"):
    """(spec, model in eval mode, checkpoint dict) from a checkpoint or run folder.

    ``expect`` names the network type the caller wants; a checkpoint of another type is
    an `InputError` saying which type it holds.
    """
    ckpt = read_checkpoint(path)
    name = ckpt["net"]
    if expect is not None and name != expect:
        raise InputError(f"checkpoint holds a {name!r} network, not {expect!r} (use --method {name}:... or the right file)", ckpt["path"])
    spec = get_net(name)
    cfg = net_config(name, ckpt["net_config"])
    model = spec.build(cfg)
    try:
        model.load_state_dict(ckpt["model"], strict=True)
    except RuntimeError as e:
        raise InputError(f"checkpoint weights do not fit a {name} network with its stored config: {str(e).splitlines()[0][:200]}", ckpt["path"]) from None
    model.to(device).eval()
    return spec, model, ckpt


# ---------------------------------------------------------------------- Registrar
class LearnedRegistrar:
    """`Registrar` over a trained network: ``register(source, target)`` for any point counts.

    Input clouds (metres, any frame) are resampled deterministically to the sizes the
    network was trained with (`resample_pair`), normalised, registered, and the pose
    is returned in the input's metric frame. ``refine`` adds point-to-point ICP
    (Open3D) on the input clouds (thinned with half the network's voxel when they are
    much denser than the network's sizes) with a correspondence distance of
    ``icp_distance`` times the source radius.
    """

    min_points = 8

    def __init__(self, spec: NetSpec, model, ckpt: dict, device: str = "cpu", refine: bool | None = None,
                 icp_distance: float | None = None):
        self.spec, self.model, self.ckpt, self.device = spec, model, ckpt, device
        self.name = spec.name
        cfg = ckpt.get("net_config", {})
        pc = ckpt.get("pair_config", {})
        self.n_src = int(pc.get("source_points", 1024))
        self.n_tgt = int(pc.get("target_points", 768))
        self.voxel = float(pc.get("voxel", 0.035))
        self.refine = bool(cfg.get("icp_refine", False)) if refine is None else bool(refine)
        self.icp_distance = float(cfg.get("icp_distance", 0.1)) if icp_distance is None else float(icp_distance)
        self.dense = dense_features_for(cfg)  # features: fpfh_dense reads FPFH off the input clouds

    def register(self, source: np.ndarray, target: np.ndarray) -> RegistrationResult:
        import torch

        timer = Timer()
        src = check_cloud(source, "source", self.min_points)
        tgt = check_cloud(target, "target", self.min_points)
        with timer("resample"):
            s, t, radius = resample_pair(src, tgt, self.n_src, self.n_tgt, self.voxel)
        if not radius > 0:
            raise InputError("source points all coincide: no shape to register")
        feats = None
        if self.dense is not None:
            with timer("features"):
                fs, ft = self.dense(src, tgt, s, t, radius)
                feats = (torch.from_numpy(fs)[None].to(self.device), torch.from_numpy(ft)[None].to(self.device))
        with timer("network"):
            st = torch.from_numpy(s)[None].to(self.device)
            tt = torch.from_numpy(t)[None].to(self.device)
            poses, conf = predict_poses(self.spec, self.model, st, tt, feats)
        pose = poses[0]
        failed = not np.all(np.isfinite(pose))
        if failed:
            pose = np.eye(4)
        info: dict[str, Any] = {"confidence": float(conf[0]), "points": [self.n_src, self.n_tgt]}
        if self.refine and not failed:
            with timer("refine"):
                # on the input clouds (voxel-thinned to the network's density when denser), not
                # on the network's subsample: the refinement is what sets the final accuracy
                v = self.voxel * radius
                s_f = voxel_downsample(src, 0.5 * v) if v > 0 and len(src) > 4 * self.n_src else src
                t_f = voxel_downsample(tgt, 0.5 * v) if v > 0 and len(tgt) > 4 * self.n_tgt else tgt
                pose = icp(s_f, t_f, pose, self.icp_distance * radius).pose
        return RegistrationResult.timed(timer, pose=pose, score=float(conf[0]), failed=failed or float(conf[0]) <= 0.0, info=info)


def load_registrar(arg: str | os.PathLike | None, expect: str | None = None, device: str = "auto", **kw) -> LearnedRegistrar:
    """Registrar factory behind ``get_method("bpnet:RUN")``: a checkpoint file or run folder."""
    from ...device import pick_device

    if arg is None:
        raise InputError(f"method {expect or 'learned'} needs a checkpoint: use {expect or 'NET'}:RUN_FOLDER or {expect or 'NET'}:FILE.pt")
    dev = pick_device(device)
    spec, model, ckpt = load_network(arg, expect=expect, device=dev)
    return LearnedRegistrar(spec, model, ckpt, device=dev, **kw)


def load_model(path: str | os.PathLike, **kw) -> LearnedRegistrar:
    """Registrar for whatever network type the checkpoint (or run folder) holds."""
    return load_registrar(path, expect=None, **kw)
