"""Torch map-style datasets of registration pairs made on the fly, deterministic per
``(seed, split, index)``: `PairDataset` (rendered from meshes, `make.make_pair`) and
`BopPairDataset` (instances of a BOP split, `bop_items.load_bop_items`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ... import seeding
from ...errors import InputError
from ..resampling import resample_pair
from .bop_items import BopItem
from .make import Pair, PairConfig, make_pair


class _PairStream:
    """A map-style dataset of pairs made on the fly: subclasses define ``pair(i)``.

    Items are dicts of tensors: ``source`` (N,3) float32, ``target`` (M,3) float32,
    ``pose`` (4,4) float64, ``scale`` () float64.
    """

    length: int

    def _init_stream(self, sources: Sequence, what: str, cfg: PairConfig, seed: int, split: str,
                     length: int) -> list:
        """Common state: the pair config, the (seed, split) stream and the exposed length;
        returns ``sources`` as a list, refusing an empty one."""
        if len(sources) == 0:
            raise InputError(f"no {what} to make registration pairs from")
        self.cfg = cfg
        self.seed = int(seed)
        self.split = split
        self.length = int(length)
        return list(sources)

    def __len__(self) -> int:
        return self.length

    def pair(self, i: int) -> Pair:  # pragma: no cover - abstract
        raise NotImplementedError

    def __getitem__(self, i: int) -> dict[str, Any]:
        import torch

        p = self.pair(i)
        item = {
            "source": torch.from_numpy(p.source),
            "target": torch.from_numpy(p.target),
            "pose": torch.from_numpy(p.pose),
            "scale": torch.tensor(p.info["scale"], dtype=torch.float64),
        }
        if p.features is not None:  # features: fpfh_dense (made beside the pair, in the worker)
            item["source_features"] = torch.from_numpy(p.features[0])
            item["target_features"] = torch.from_numpy(p.features[1])
        return item


class PairDataset(_PairStream):
    """Pairs made on the fly, deterministic per ``(seed, split, index)``.

    Pair ``i`` uses mesh ``i % len(meshes)`` and the generator ``seeding.rng(seed,
    split, i)``, so it is identical whichever DataLoader worker makes it. ``length``
    is the number of distinct indices exposed (the training loop asks for fresh
    indices at every step).
    """

    def __init__(self, meshes: Sequence, cfg: PairConfig, seed: int, split: str = "train", length: int = 10**9,
                 features=None):
        self.meshes = self._init_stream(meshes, "meshes", cfg, seed, split, length)
        self.features = features

    def pair(self, i: int) -> Pair:
        m = int(i) % len(self.meshes)
        return make_pair(self.meshes[m], seeding.rng(self.seed, self.split, int(i)), self.cfg, mesh_index=m,
                         features=self.features)


class BopPairDataset(_PairStream):
    """Pairs from the instances of a BOP split, deterministic per ``(seed, split, index)``.

    Pair ``i`` is instance ``i % len(items)``: its model points and observed cloud
    resampled with `sampling.resample_pair` (the Registrar's test-time resampling) under a
    seed derived from ``(seed, split, i)``; the pose is the instance's ground truth.
    """

    def __init__(self, items: Sequence[BopItem], model_points: dict[int, np.ndarray], cfg: PairConfig, seed: int,
                 split: str = "train", length: int = 10**9, features=None):
        self.items = self._init_stream(items, "BOP instances", cfg, seed, split, length)
        self.model_points = dict(model_points)
        self.features = features
        self._model_fpfh: dict[int, Any] = {}  # obj_id -> dense FPFH table of its model (features only)

    def pair(self, i: int) -> Pair:
        it = self.items[int(i) % len(self.items)]
        src, tgt, radius = resample_pair(self.model_points[it.obj_id], it.observed, self.cfg.source_points,
                                         self.cfg.target_points, self.cfg.voxel,
                                         seed=seeding.derive_int(self.seed, self.split, int(i)))
        feats = None
        if self.features is not None:
            # the model, hence its radius and dense FPFH, is the same for every pair of an object
            if it.obj_id not in self._model_fpfh:
                self._model_fpfh[it.obj_id] = self.features.tables(self.model_points[it.obj_id], radius)
            feats = (self.features.read(self._model_fpfh[it.obj_id], src).astype(np.float32),
                     self.features.at(it.observed, tgt, radius).astype(np.float32))
        return Pair(source=src, target=tgt, pose=np.array(it.pose, dtype=np.float64),
                    info={"scale": float(radius), "visible": int(len(it.observed)), "mesh_index": int(it.obj_id),
                          "scene_id": it.scene_id, "im_id": it.im_id, "gt_id": it.gt_id}, features=feats)
