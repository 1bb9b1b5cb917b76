"""D_syn files: HDF5 with the points, optional normals, the shape specs and provenance."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import trimesh

from .. import __version__
from ..array_checks import ShapeError, check_shape
from ..errors import InputError
from ..io import DuplicateKeyError, atomic_path, dumps_json, loads_json, provenance
from ..policy import Policy, SearchSpace
from .mesh import build_mesh

if TYPE_CHECKING:
    from .generate import SynthData

DATASET_FORMAT = "autosynth.dsyn/1"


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
        try:
            return loads_json(self.specs[i])
        except (json.JSONDecodeError, DuplicateKeyError) as e:
            raise InputError(f"malformed shape spec {i}: {e}", self.path) from None

    def mesh(self, i: int, union: str = "fast") -> trimesh.Trimesh:
        """Rebuild shape ``i``'s mesh from its stored spec."""
        return build_mesh(self.spec(i), union=union)

    @property
    def policy(self) -> Policy | None:
        p = self.attrs.get("policy")
        return Policy.from_dict(p) if isinstance(p, Mapping) else None


def _check_cloud_array(a: np.ndarray, name: str, path, dims: dict[str, int] | None = None) -> np.ndarray:
    """``a`` as an (N, P, 3) float32 array of finite values, N, P >= 1 (``dims``: sizes it must share)."""
    a = np.asarray(a)
    try:
        check_shape(a, "N P 3", f"'{name}'", dims)
    except ShapeError as e:
        raise ShapeError(str(e), path) from None
    if a.shape[0] < 1 or a.shape[1] < 1:
        raise ShapeError(f"'{name}' must hold N, P >= 1 shapes and points, found shape {a.shape}", path)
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

    dims: dict[str, int] = {}
    pts = _check_cloud_array(points, "points", path, dims)
    if normals is not None:
        nrm = _check_cloud_array(normals, "normals", path, dims)  # the same (N, P, 3) as the points
    if specs is not None and len(specs) != len(pts):
        raise InputError(f"{len(specs)} specs for {len(pts)} shapes", path)
    attrs = dict(attrs or {})
    try:
        with atomic_path(path, suffix=".h5.tmp") as tmp:
            with h5py.File(tmp, "w") as f:
                f.create_dataset("points", data=pts)
                if normals is not None:
                    f.create_dataset("normals", data=nrm)
                if specs is not None:
                    f.create_dataset("specs", data=np.array(specs, dtype=object), dtype=h5py.string_dtype("utf-8"))
                f.attrs["format"] = DATASET_FORMAT
                f.attrs["autosynth_version"] = __version__
                f.attrs["provenance"] = dumps_json(provenance(**{k: attrs[k] for k in ("policy", "seed", "union") if k in attrs}), None)
                for k, v in attrs.items():
                    f.attrs[k] = dumps_json(v, None)
    except (OSError, RuntimeError) as e:  # a full disk, a quota: HDF5's own text names only its temporary file
        raise OSError(f"cannot write the dataset file {path} ({_first_line(e)}); is the disk full?") from e
    return Path(path)


def _first_line(e: BaseException) -> str:
    text = str(e).strip() or type(e).__name__
    return text.splitlines()[0][:200]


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
            dims: dict[str, int] = {}
            pts = _check_cloud_array(f["points"][()], "points", p, dims)
            nrm = None
            if "normals" in f:
                nrm = _check_cloud_array(f["normals"][()], "normals", p, dims)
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
                        v = loads_json(v)
                    except DuplicateKeyError as e:
                        raise InputError(f"attribute {k!r}: {e}", p) from None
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
