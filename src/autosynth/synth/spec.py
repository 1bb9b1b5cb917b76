"""Shape specs: every random parameter of one shape, drawn from a policy.

Two steps, as in Kornia's augmentations: `sample_shape_spec` *draws* every random
parameter of one shape from an explicit generator into a JSON-serialisable spec; then
`autosynth.synth.mesh.build_mesh` / `autosynth.synth.points.sample_points` *apply* it
deterministically, so any shape can be replayed from its spec (datasets store the
specs of all their shapes).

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
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..errors import InputError
from ..geometry.primitives import get_primitive
from ..geometry.transforms import Transform
from ..io import DuplicateKeyError, loads_json
from ..policy import Policy, SearchSpace

SPEC_VERSION = 1


def _unit_vector(rng: np.random.Generator) -> np.ndarray:
    while True:
        v = rng.normal(size=3)
        n = float(np.linalg.norm(v))
        if n > 1e-9:
            return v / n


class ShapeSpec(dict):
    """A spec known to be well-formed: what `sample_shape_spec` draws and `check_spec`
    returns (a plain dict otherwise, JSON-serialisable as one). The samplers
    (`autosynth.synth.points.sample_points`, `autosynth.synth.mesh.build_mesh`) check
    any other spec first (`as_spec`); change a ShapeSpec's contents only through
    `check_spec`."""


def as_spec(spec: Mapping[str, Any] | str) -> ShapeSpec:
    """``spec`` itself when it is a `ShapeSpec`, else `check_spec` of it."""
    return spec if isinstance(spec, ShapeSpec) else check_spec(spec)


def require_policy(policy: Policy) -> Policy:
    """``policy``, which must be a parsed `Policy`: D_syn's generators take one, parsed once
    where it enters (``Policy.from_labels`` / ``from_dict`` / ``load``,
    `autosynth.policy.as_policy`); TypeError for anything else."""
    if not isinstance(policy, Policy):
        raise TypeError(f"expected a Policy, got {type(policy).__name__} (parse it with Policy.from_labels, "
                        "Policy.from_dict or autosynth.policy.as_policy)")
    return policy


def sample_shape_spec(policy: Policy, rng: np.random.Generator, space: SearchSpace | None = None) -> ShapeSpec:
    """Draw one shape's spec from ``policy`` (see module docstring and `autosynth.policy`).

    Args:
        policy: the policy, a `Policy` (see `require_policy`).
        rng: the generator every parameter is drawn from.
        space: label -> magnitude table; the built-in one when None.
    Returns:
        a JSON-serialisable dict (a `ShapeSpec`).
    """
    require_policy(policy)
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
    return ShapeSpec(version=SPEC_VERSION, primitives=prims)


def check_spec(spec: Mapping[str, Any] | str) -> ShapeSpec:
    """The spec (JSON text or a mapping) as a `ShapeSpec`; `InputError` saying what is malformed."""
    if isinstance(spec, str):
        try:
            spec = loads_json(spec)  # a key given twice is refused, as in every JSON read
        except (json.JSONDecodeError, DuplicateKeyError) as e:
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
    return ShapeSpec(spec)

