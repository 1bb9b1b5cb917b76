"""The search space O and its policies (paper, section "Search Space").

A policy is eleven discrete labels, one per operation, each in 0..8. A label is a
*magnitude bound* (AutoAugment style): every primitive of every shape draws its own
parameters from the range the label selects, so one policy yields an unbounded,
diverse dataset. The label -> magnitude table lives in `SearchSpace` (built-in
default below, or loaded from YAML); `autosynth.synth.sample_shape_spec` interprets it:

=============== ======================= =========================================
operation        magnitude of label l    how a primitive draws its parameter
=============== ======================= =========================================
rotation         l * pi/8 (radians)      angle ~ U[0, mag] about a uniform axis
translation      0.1 * l                 t_i ~ U[-mag, mag], i = x, y, z
scale            0.1 * l                 log alpha ~ U[-mag, mag]
shear_x/y/z      0.1 * l                 shear factor ~ U[-mag, mag]
stretch_x/y/z    0.125 * l               log stretch factor ~ U[-mag, mag]
num_primitives   l + 1                   m ~ U{1, ..., mag}
truncation       l / 8                   cut with probability mag by a random plane
=============== ======================= =========================================

The whole space has ``9 ** 11 = 31,381,059,609`` policies.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .config import load_yaml
from .errors import InputError
from .geometry.primitives import available_primitives
from .io import read_json, write_json
from .paths import resolve_data_path

#: the eleven operations, in canonical order (also the order of ``--labels``)
OPS: tuple[str, ...] = (
    "rotation",
    "translation",
    "scale",
    "shear_x",
    "shear_y",
    "shear_z",
    "stretch_x",
    "stretch_y",
    "stretch_z",
    "num_primitives",
    "truncation",
)

NUM_LABELS = 9

#: built-in primitive set (names of `autosynth.geometry.primitives` registry entries)
DEFAULT_PRIMITIVES: tuple[str, ...] = (
    "sphere",
    "cuboid",
    "cone",
    "cylinder",
    "torus",
    "tetrahedron",
    "octahedron",
    "icosahedron",
    "dodecahedron",
)


def _default_table() -> dict[str, tuple[float, ...]]:
    L = range(NUM_LABELS)
    t: dict[str, tuple[float, ...]] = {
        "rotation": tuple(l * math.pi / 8 for l in L),
        "translation": tuple(round(0.1 * l, 10) for l in L),
        "scale": tuple(round(0.1 * l, 10) for l in L),
    }
    for ax in "xyz":
        t[f"shear_{ax}"] = tuple(round(0.1 * l, 10) for l in L)
    for ax in "xyz":
        t[f"stretch_{ax}"] = tuple(0.125 * l for l in L)
    t["num_primitives"] = tuple(float(l + 1) for l in L)
    t["truncation"] = tuple(l / 8 for l in L)
    return t


@dataclass(frozen=True)
class SearchSpace:
    """Label -> magnitude table for the eleven operations, plus the primitive set.

    Attributes:
        table: ``op -> 9 magnitudes`` (label l selects ``table[op][l]``); units as in the
            module docstring (radians for rotation, unit-primitive lengths for
            translation, natural-log units for scale and stretch, shear factors,
            a primitive count, a probability for truncation).
        primitives: names of the primitive types a shape draws from (uniformly).
        truncation_depth: ``(lo, hi)``; a cutting plane passes at distance
            ``d ~ U[lo, hi]`` from the unit primitive's centre (primitive frame).
    """

    table: Mapping[str, tuple[float, ...]] = field(default_factory=_default_table)
    primitives: tuple[str, ...] = DEFAULT_PRIMITIVES
    truncation_depth: tuple[float, float] = (0.0, 0.5)

    def __post_init__(self) -> None:
        _validate_table(dict(self.table), None)
        object.__setattr__(self, "table", {op: tuple(float(v) for v in self.table[op]) for op in OPS})
        if not self.primitives:
            raise InputError("search space needs at least one primitive")
        object.__setattr__(self, "primitives", tuple(str(p) for p in self.primitives))
        lo, hi = (float(v) for v in self.truncation_depth)
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
            raise InputError(f"truncation_depth must be 0 <= lo <= hi, got {self.truncation_depth}")
        object.__setattr__(self, "truncation_depth", (lo, hi))

    def __hash__(self) -> int:
        return hash((tuple(self.table[op] for op in OPS), self.primitives, self.truncation_depth))

    @property
    def size(self) -> int:
        """Number of policies, ``9 ** 11``."""
        return NUM_LABELS ** len(OPS)

    def magnitude(self, op: str, label: int) -> float:
        """Magnitude of ``label`` (0..8) for operation ``op``."""
        if op not in self.table:
            raise InputError(f"unknown operation {op!r}; valid operations: {', '.join(OPS)}")
        _check_label(op, label)
        return self.table[op][int(label)]

    def magnitudes(self, policy: Policy) -> dict[str, float]:
        """``op -> magnitude`` for every operation of ``policy``."""
        return {op: self.table[op][l] for op, l in zip(OPS, policy.labels)}

    def to_dict(self) -> dict[str, Any]:
        return {
            "ops": {op: list(self.table[op]) for op in OPS},
            "primitives": list(self.primitives),
            "truncation_depth": list(self.truncation_depth),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], path: str | os.PathLike | None = None) -> SearchSpace:
        if not isinstance(d, Mapping):
            raise InputError("search space must be a mapping", path)
        unknown = set(d) - {"ops", "primitives", "truncation_depth"}
        if unknown:
            raise InputError(
                f"unknown search-space keys {sorted(unknown)}; valid: ops, primitives, truncation_depth", path
            )
        table = dict(_default_table())
        ops = d.get("ops", {})
        if not isinstance(ops, Mapping):
            raise InputError("search space 'ops' must map operation names to 9 magnitudes", path)
        _validate_table(ops, path, partial=True)
        table.update({k: tuple(float(x) for x in v) for k, v in ops.items()})
        prims = tuple(d.get("primitives", DEFAULT_PRIMITIVES))
        bad = [p for p in prims if p not in available_primitives()]
        if bad:
            raise InputError(
                f"unknown primitives {bad}; registered: {', '.join(available_primitives())}", path
            )
        depth = d.get("truncation_depth", (0.0, 0.5))
        if not (isinstance(depth, Sequence) and len(depth) == 2):
            raise InputError(f"truncation_depth must be [lo, hi], got {depth!r}", path)
        try:
            return cls(table=table, primitives=prims, truncation_depth=tuple(depth))
        except InputError as e:
            raise InputError(str(e), path) from None

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> SearchSpace:
        """Load a table from YAML: ``{ops: {rotation: [9 values], ...}, primitives: [...],
        truncation_depth: [lo, hi]}``; operations left out keep the built-in values."""
        return cls.from_dict(load_yaml(path, "search-space file"), path)

    @classmethod
    def default(cls) -> SearchSpace:
        return _DEFAULT_SPACE


def _validate_table(table: Mapping[str, Any], path, partial: bool = False) -> None:
    unknown = [k for k in table if k not in OPS]
    if unknown:
        raise InputError(f"unknown operation {unknown[0]!r}; valid operations: {', '.join(OPS)}", path)
    if not partial:
        missing = [op for op in OPS if op not in table]
        if missing:
            raise InputError(f"search space lacks operations {missing}", path)
    for op, vals in table.items():
        if isinstance(vals, (str, bytes)) or not isinstance(vals, Iterable):
            raise InputError(f"operation {op!r}: expected a list of {NUM_LABELS} numbers", path)
        vals = list(vals)
        if len(vals) != NUM_LABELS:
            raise InputError(f"operation {op!r}: expected {NUM_LABELS} magnitudes, found {len(vals)}", path)
        try:
            arr = np.asarray(vals, dtype=float)
        except (TypeError, ValueError):
            raise InputError(f"operation {op!r}: magnitudes must be numbers, got {vals}", path) from None
        if not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise InputError(f"operation {op!r}: magnitudes must be finite and >= 0, got {vals}", path)
        if op == "num_primitives" and (np.any(arr < 1) or np.any(arr != np.round(arr))):
            raise InputError(f"num_primitives magnitudes must be integers >= 1, got {vals}", path)
        if op == "truncation" and np.any(arr > 1):
            raise InputError(f"truncation magnitudes are probabilities in [0, 1], got {vals}", path)


def _check_label(op: str, label: Any, path=None) -> int:
    if isinstance(label, bool) or not isinstance(label, (int, np.integer)):
        if isinstance(label, float) and label.is_integer():
            label = int(label)
        else:
            raise InputError(f"label for {op!r} must be an integer 0..{NUM_LABELS - 1}, got {label!r}", path)
    if not 0 <= int(label) < NUM_LABELS:
        raise InputError(f"label for {op!r} must be in 0..{NUM_LABELS - 1}, got {label}", path)
    return int(label)


_DEFAULT_SPACE = SearchSpace()


@dataclass(frozen=True)
class Policy:
    """Eleven labels (0..8), one per operation of `OPS`, in canonical order."""

    labels: tuple[int, ...]

    def __post_init__(self) -> None:
        labels = tuple(self.labels)
        if len(labels) != len(OPS):
            raise InputError(f"a policy has {len(OPS)} labels ({', '.join(OPS)}), got {len(labels)}")
        object.__setattr__(self, "labels", tuple(_check_label(op, l) for op, l in zip(OPS, labels)))

    # --- conversions -------------------------------------------------------------
    def to_dict(self) -> dict[str, int]:
        """``{op: label}`` in canonical order (the policy JSON format)."""
        return dict(zip(OPS, self.labels))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], path: str | os.PathLike | None = None) -> Policy:
        """From ``{op: label}``; a wrapper ``{"policy": {...}}`` (trial/best files) is accepted."""
        if isinstance(d, Mapping) and "policy" in d and isinstance(d["policy"], Mapping):
            d = d["policy"]
        if not isinstance(d, Mapping):
            raise InputError(f"policy must be a JSON object mapping operations to labels, got {type(d).__name__}", path)
        unknown = [k for k in d if k not in OPS]
        if unknown:
            raise InputError(f"unknown operation {unknown[0]!r}; valid operations: {', '.join(OPS)}", path)
        missing = [op for op in OPS if op not in d]
        if missing:
            raise InputError(f"policy lacks operations {missing}", path)
        try:
            return cls(tuple(_check_label(op, d[op], path) for op in OPS))
        except InputError as e:
            raise InputError(str(e), path) from None

    @classmethod
    def from_labels(cls, labels: str | Sequence[int]) -> Policy:
        """From ``"1,2,...,11 labels"`` or a sequence of ints."""
        if isinstance(labels, str):
            parts = [p.strip() for p in labels.split(",")]
            if len(parts) != len(OPS):
                raise InputError(f"--labels needs {len(OPS)} comma-separated labels ({', '.join(OPS)}), got {len(parts)}")
            vals = []
            for op, p in zip(OPS, parts):
                try:
                    vals.append(int(p))
                except ValueError:
                    raise InputError(f"label for {op!r} must be an integer 0..8, got {p!r}") from None
            labels = vals
        return cls(tuple(labels))

    @classmethod
    def load(cls, path: str | os.PathLike) -> Policy:
        return cls.from_dict(read_json(path, "policy file"), path)

    def save(self, path: str | os.PathLike) -> Path:
        return write_json(path, self.to_dict())

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    def __str__(self) -> str:
        return ",".join(str(l) for l in self.labels)

    # --- construction and search moves -------------------------------------------
    @classmethod
    def random(cls, rng: np.random.Generator) -> Policy:
        """A uniformly random policy (the paper's no-feedback baseline)."""
        return cls(tuple(int(x) for x in rng.integers(0, NUM_LABELS, size=len(OPS))))

    @classmethod
    def full_range(cls) -> Policy:
        """Every label at its largest value (the paper's full-range baseline)."""
        return cls((NUM_LABELS - 1,) * len(OPS))

    def mutate(self, rng: np.random.Generator) -> Policy:
        """Copy with exactly one operation (uniform) changed to a different label (uniform)."""
        i = int(rng.integers(len(OPS)))
        new = int(rng.integers(NUM_LABELS - 1))
        if new >= self.labels[i]:
            new += 1
        labels = list(self.labels)
        labels[i] = new
        return Policy(tuple(labels))

    def magnitudes(self, space: SearchSpace | None = None) -> dict[str, float]:
        return (space or _DEFAULT_SPACE).magnitudes(self)


def as_policy(p: Policy | Mapping[str, Any] | str | Sequence[int]) -> Policy:
    """Parse a policy where it enters (a fitness function's argument, a config or journal
    value): a `Policy`, a ``{op: label}`` dict, a ``"l1,...,l11"`` string or 11 ints.
    Everything past that boundary (`autosynth.synth`) takes the `Policy`."""
    if isinstance(p, Policy):
        return p
    if isinstance(p, Mapping):
        return Policy.from_dict(p)
    return Policy.from_labels(p)


def load_space(path: str | os.PathLike | None) -> SearchSpace:
    """The search space of a ``synth.space`` value (a YAML path, ``data:`` paths allowed),
    else the built-in one: the one place a search-space file is parsed."""
    return SearchSpace.from_yaml(resolve_data_path(path)) if path else SearchSpace.default()


def space_from_config(cfg: Mapping[str, Any]) -> SearchSpace:
    """The search space a config names (``synth.space``: a YAML path), else the built-in one."""
    return load_space((cfg.get("synth") or {}).get("space"))
