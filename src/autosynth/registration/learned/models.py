"""Learned registration: the `LearnedRegistrar` over a trained network, and the package's names.

The jobs live in modules of their own, and every name is also importable from here
(``models.<name>``, as the networks, the training loop and the tests use them):

* `registry`: `NetSpec`, `register_net`, `get_net`, `net_config` (``bpnet``, ``idam``;
  users may register their own networks);
* `frames`: the Match-Normalised frame the networks see (Dang et al. 2022: each cloud
  centred on its own centroid, both divided by one scale from the source):
  `normalise`, `normalise_pose`, `denormalise_pose`, `to_matrix`, `predict_poses`;
* `descriptors`: FPFH point descriptors (`fpfh_features`, `dense_fpfh`,
  `DenseFeatures`, ...; normals and histograms by `autosynth.geometry.fpfh`);
* `weights`: seeded initial weights (`init_weights`);
* `checkpoints`: checkpoint files (`save_checkpoint`, `read_checkpoint`,
  `load_network`, ...; format described there).
"""

from __future__ import annotations

import hashlib
import os
from collections import OrderedDict
from typing import Any

import numpy as np

from ...device import pick_device
from ...errors import InputError
from ..base import RegistrationResult, Timer, check_cloud
from ..baselines.features import icp
from ..resampling import resample_pair, voxel_downsample
from .checkpoints import (
    BEST,
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    LAST,
    load_network,
    read_checkpoint,
    resolve_checkpoint,
    save_checkpoint,
)
from .descriptors import DenseFeatures, check_scales, dense_features_for, dense_fpfh, dense_fpfh_table, fpfh_features, read_fpfh
from .frames import Normalised, denormalise_pose, normalise, normalise_pose, predict_poses, to_matrix
from .registry import NetSpec, get_net, net_config, register_net
from .weights import init_weights

__all__ = [
    "BEST", "CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "LAST", "DenseFeatures", "LearnedRegistrar", "NetSpec", "check_scales",
    "Normalised", "dense_features_for", "dense_fpfh", "dense_fpfh_table", "denormalise_pose", "fpfh_features",
    "get_net", "init_weights", "load_model", "load_network", "load_registrar", "net_config", "normalise",
    "normalise_pose", "predict_poses", "read_checkpoint", "read_fpfh", "register_net", "resolve_checkpoint",
    "save_checkpoint", "to_matrix",
]


# ---------------------------------------------------------------------- Registrar
class LearnedRegistrar:
    """`Registrar` over a trained network: ``register(source, target)`` for any point counts.

    Input clouds (metres, any frame) are resampled deterministically to the sizes the
    network was trained with (`resample_pair`), normalised, registered, and the pose
    is returned in the input's metric frame. ``refine`` adds point-to-point ICP
    (Open3D) on the input clouds (thinned with half the network's voxel when they are
    much denser than the network's sizes) with a correspondence distance of
    ``icp_distance`` times the source radius.

    What depends on the source cloud alone (its dense FPFH tables, its ICP thinning) is
    kept for the last ``SOURCE_CACHE`` distinct source clouds (by content): an evaluation
    registers every instance of an object from the same model points. The results are
    those of computing them again (the same functions on the same points).
    """

    min_points = 8
    #: source clouds whose per-source work is kept
    SOURCE_CACHE = 32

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
        self._sources: OrderedDict = OrderedDict()

    def _source_work(self, src: np.ndarray, radius: float) -> dict:
        """The cache entry of one source cloud at one radius (filled as the parts are needed)."""
        key = (hashlib.blake2b(np.ascontiguousarray(src).tobytes(), digest_size=16).digest(),
               src.shape, src.dtype.str, float(radius))
        entry = self._sources.get(key)
        if entry is None:
            entry = self._sources[key] = {}
            while len(self._sources) > self.SOURCE_CACHE:
                self._sources.popitem(last=False)
        else:
            self._sources.move_to_end(key)
        return entry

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
        work = self._source_work(src, radius) if self.dense is not None or self.refine else {}
        if self.dense is not None:
            with timer("features"):
                if "tables" not in work:  # on a copy: nothing kept may alias the caller's array
                    work["tables"] = self.dense.tables(np.array(src), radius)
                fs, ft = self.dense.read(work["tables"], s), self.dense.at(tgt, t, radius)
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
                if "icp_source" not in work:
                    work["icp_source"] = voxel_downsample(src, 0.5 * v) if v > 0 and len(src) > 4 * self.n_src else np.array(src)
                s_f = work["icp_source"]
                t_f = voxel_downsample(tgt, 0.5 * v) if v > 0 and len(tgt) > 4 * self.n_tgt else tgt
                pose = icp(s_f, t_f, pose, self.icp_distance * radius).pose
        return RegistrationResult.timed(timer, pose=pose, score=float(conf[0]), failed=failed or float(conf[0]) <= 0.0, info=info)


def load_registrar(arg: str | os.PathLike | None, expect: str | None = None, device: str = "auto", **kw) -> LearnedRegistrar:
    """Registrar factory behind ``get_method("bpnet:RUN")``: a checkpoint file or run folder."""
    if arg is None:
        raise InputError(f"method {expect or 'learned'} needs a checkpoint: use {expect or 'NET'}:RUN_FOLDER or {expect or 'NET'}:FILE.pt")
    dev = pick_device(device)
    spec, model, ckpt = load_network(arg, expect=expect, device=dev)
    return LearnedRegistrar(spec, model, ckpt, device=dev, **kw)


def load_model(path: str | os.PathLike, **kw) -> LearnedRegistrar:
    """Registrar for whatever network type the checkpoint (or run folder) holds."""
    return load_registrar(path, expect=None, **kw)
