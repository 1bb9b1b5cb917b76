"""HDF5 cache of registration pairs (the validation pairs of a training run)."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import InputError
from ...io import atomic_path, dumps_json, provenance
from .make import Pair


def write_pairs(path: str | os.PathLike, pairs: Iterable[Pair], attrs: dict[str, Any] | None = None) -> Path:
    """Cache pairs to HDF5 (datasets ``source`` (P,N,3), ``target`` (P,M,3), ``pose`` (P,4,4),
    ``scale`` (P,)) atomically, with ``attrs`` (JSON text) as provenance."""
    import h5py

    pairs = list(pairs)
    if not pairs:
        raise InputError("no pairs to write", path)
    with atomic_path(path, suffix=".h5") as tmp:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("source", data=np.stack([p.source for p in pairs]).astype(np.float32))
            f.create_dataset("target", data=np.stack([p.target for p in pairs]).astype(np.float32))
            f.create_dataset("pose", data=np.stack([p.pose for p in pairs]).astype(np.float64))
            f.create_dataset("scale", data=np.array([p.info.get("scale", 1.0) for p in pairs], dtype=np.float64))
            if all(p.features is not None for p in pairs):  # features: fpfh_dense
                f.create_dataset("source_features", data=np.stack([p.features[0] for p in pairs]).astype(np.float32))
                f.create_dataset("target_features", data=np.stack([p.features[1] for p in pairs]).astype(np.float32))
            f.attrs["provenance"] = dumps_json(provenance(kind="registration_pairs", **(attrs or {})))
    return Path(path)


def read_pairs(path: str | os.PathLike) -> list[Pair]:
    """Read pairs written by `write_pairs`, validating shapes, dtypes and finiteness."""
    import h5py

    p = Path(path)
    if not p.is_file():
        raise InputError("pairs file not found", p)
    try:
        with h5py.File(p, "r") as f:
            missing = [k for k in ("source", "target", "pose", "scale") if k not in f]
            if missing:
                raise InputError(f"pairs file lacks datasets {missing}", p)
            src, tgt, pose, scale = (np.asarray(f[k]) for k in ("source", "target", "pose", "scale"))
            feats = ((np.asarray(f["source_features"]), np.asarray(f["target_features"]))
                     if "source_features" in f and "target_features" in f else None)
    except OSError as e:
        raise InputError(f"not a readable HDF5 pairs file: {e}", p) from None
    P = len(src)
    if src.ndim != 3 or src.shape[2] != 3 or tgt.ndim != 3 or tgt.shape[2] != 3 or len(tgt) != P:
        raise InputError(f"pairs file: source {src.shape} / target {tgt.shape} must be (P, N, 3)", p)
    if pose.shape != (P, 4, 4) or scale.shape != (P,):
        raise InputError(f"pairs file: pose {pose.shape} must be ({P}, 4, 4), scale {scale.shape} ({P},)", p)
    for name, a in (("source", src), ("target", tgt), ("pose", pose), ("scale", scale)):
        if not np.issubdtype(a.dtype, np.floating) or not np.all(np.isfinite(a)):
            raise InputError(f"pairs file: {name} must be finite floats", p)
    if feats is not None:
        fs, ft = feats
        if fs.shape[:2] != src.shape[:2] or ft.shape[:2] != tgt.shape[:2] or fs.shape[2] != ft.shape[2] or not (
                np.all(np.isfinite(fs)) and np.all(np.isfinite(ft))):
            raise InputError(f"pairs file: features {fs.shape} / {ft.shape} must be finite (P, N, F) / (P, M, F) "
                             f"beside source {src.shape} / target {tgt.shape}", p)
    return [Pair(src[i].astype(np.float32), tgt[i].astype(np.float32), pose[i].astype(np.float64), {"scale": float(scale[i])},
                 None if feats is None else (feats[0][i].astype(np.float32), feats[1][i].astype(np.float32)))
            for i in range(P)]
