"""BOP training items: annotated instances of a BOP split as registration pairs.

**Pairs from a BOP split** (``bop:ROOT/DATASET/SPLIT``, e.g. a training split written by
``autosynth render-bop --split train`` or a real ``train_real`` / ``train_primesense``
folder): `datasets.BopPairDataset`. Each annotated instance at least ``min_visib_fract`` visible
(``scene_gt_info.json``; instances without that file are kept) with at least
``min_visible`` observed points is one item: target = the measured depth inside its
visible mask back-projected with ``cam_K`` (`autosynth.bop.BopDataset.instance`, the
reader the evaluation uses), source = ``source_dense`` points sampled on the object model
(mm -> metres, the model's own frame), pose = the GT ``T_cam_from_model`` in metres. Both
clouds are resampled to ``source_points`` / ``target_points`` exactly as the Registrar
does at test time (`sampling.resample_pair`: voxel = ``voxel`` x object radius), with a
seed derived from ``(seed, split, index)``. Real objects keep their real size and pose:
``object_size``, ``image_fill``, ``max_rotation_deg``, ``noise_std`` and
``outlier_ratio`` do not apply.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from ...bop import BopDataset, check_bop_root
from ...errors import InputError
from ...paths import resolve_data_path
from .make import PairConfig

BOP_PREFIX = "bop:"


@dataclasses.dataclass(frozen=True)
class BopSplit:
    """A BOP split folder ``root/dataset/split``."""

    root: Path
    dataset: str
    split: str

    @property
    def path(self) -> Path:
        return self.root / self.dataset / self.split

    def __str__(self) -> str:
        return f"{BOP_PREFIX}{self.path}"


def _scene_folders(p: Path) -> list[Path]:
    return sorted(c for c in p.iterdir() if c.is_dir() and c.name.isdigit())


def is_bop_split(p: str | os.PathLike) -> bool:
    """Does folder ``p`` look like a BOP split (``../models/models_info.json`` and scene
    folders ``NNNNNN/`` holding ``scene_gt.json``)?"""
    p = Path(p)
    return (p.is_dir() and (p.parent / "models" / "models_info.json").is_file()
            and any((c / "scene_gt.json").is_file() for c in _scene_folders(p)))


def parse_bop_split(data: str | os.PathLike) -> BopSplit | None:
    """The BOP split named by ``data``, or None when ``data`` is other training data.

    ``bop:ROOT/DATASET/SPLIT`` (``bop:data:REL`` for the shared data folder) must name a
    BOP split: anything else is an `InputError` saying what is missing. A plain path is
    taken as a BOP split when it unambiguously is one (`is_bop_split`: a split folder
    holds no mesh files, only depth and masks).
    """

    s = str(data)
    if not s.startswith(BOP_PREFIX):
        p = Path(s)
        return BopSplit(p.parent.parent, p.parent.name, p.name) if is_bop_split(p) else None
    p = resolve_data_path(s[len(BOP_PREFIX):])
    what = "bop: training data must name a BOP split folder ROOT/DATASET/SPLIT"
    if not p.is_dir():
        raise InputError(f"{what}; this folder does not exist", p)
    if (p / "models" / "models_info.json").is_file():
        splits = sorted(c.name for c in p.iterdir() if c.is_dir() and not c.name.startswith(".")
                        and c.name not in ("models", "models_eval"))
        raise InputError(f"{what}; this is a BOP dataset folder, name one of its splits "
                         f"({', '.join(splits) or 'none found'}), e.g. bop:{p}/train", p)
    if not (p.parent / "models" / "models_info.json").is_file():
        raise InputError(f"{what}; {p.parent / 'models' / 'models_info.json'} (the dataset's object models) "
                         "is missing", p)
    scenes = _scene_folders(p)
    if not scenes:
        raise InputError(f"{what}; it holds no scene folders (NNNNNN/ with scene_gt.json, scene_camera.json, "
                         "depth/, mask_visib/)", p)
    for sc in scenes:
        for name in ("scene_gt.json", "scene_camera.json"):
            if not (sc / name).is_file():
                raise InputError(f"{what}; scene folder lacks {name}", sc)

    check_bop_root(p.parent.parent, p.parent.name, p.name)
    return BopSplit(p.parent.parent, p.parent.name, p.name)


@dataclasses.dataclass
class BopItem:
    """One annotated instance of a BOP split, kept in memory for pair making (metres)."""

    scene_id: int
    im_id: int
    gt_id: int
    obj_id: int
    observed: np.ndarray
    pose: np.ndarray
    visib_fract: float


def load_bop_items(split: BopSplit, cfg: PairConfig, seed: int, progress: bool = False):
    """(items, model points {obj_id: (source_dense, 3) metres}) of every usable instance.

    An instance is used when its ``visib_fract`` is at least ``cfg.min_visib_fract`` (or
    unknown: no ``scene_gt_info.json``) and at least ``cfg.min_visible`` observed points
    remain after `BopDataset.instance`'s depth-outlier cut; at most ``source_dense``
    observed points are kept (seeded subset).
    """

    ds = BopDataset(split.root, split.dataset, split.split, model_points=cfg.source_dense,
                    max_observed=cfg.source_dense, seed=seed, targets="all")
    todo = []
    for s in ds.scene_ids:
        for im, gts in sorted(ds.scene_gt(s).items()):
            todo += [(s, im, g) for g in gts if not (g.visib_fract < cfg.min_visib_fract)]  # nan = unknown: kept
    items: list[BopItem] = []
    from rich.console import Console
    from rich.progress import Progress

    with Progress(transient=True, disable=not progress, console=Console(stderr=True)) as bar:
        task = bar.add_task(f"reading {split.dataset}/{split.split}", total=len(todo))
        for s, im, g in todo:
            inst = ds.instance(s, im, g)
            if len(inst.observed) >= cfg.min_visible:
                items.append(BopItem(s, im, g.gt_id, g.obj_id, inst.observed, g.pose, g.visib_fract))
            bar.advance(task)
    if not items:
        raise InputError(f"no instance of this split is at least {cfg.min_visib_fract} visible with "
                         f"{cfg.min_visible} observed points (registration.pairs.min_visib_fract, min_visible)",
                         split.path)
    return items, {o: ds.model_points(o) for o in sorted({it.obj_id for it in items})}
