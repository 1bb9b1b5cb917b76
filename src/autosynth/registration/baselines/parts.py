"""Shared parts of the global registration baselines, parsed and checked in one place.

As Open3D composes a registration from parts (estimation, correspondence checkers,
convergence criteria), each baseline here is composed of:

* a `Verification`: how its best pose is accepted, from the object ``diameter`` (metres;
  None = measured on the source) and the score below which the result is
  ``failed=True`` (key ``min_score``; ``min_lcp`` for Super4PCS);
* a `Refinement`: the Open3D ICP that refines its pose hypotheses, on or off (key
  ``icp``; ``refine`` for the Open3D classical methods), its distance (``icp_ratio`` x
  diameter; ``refine_distance`` x voxel), iteration limit (``icp_iterations``) and
  point-to-plane or point-to-point (``refine_method``).

A method keeps its configuration keys as flat dataclass fields (``--set
eval.ppf.min_score=0.4``) and builds its parts from them, so every such key is checked
here, with one message naming the key and the problem. Also here: the number check
`as_float`, the choice check `check_choice`, the opening checks of a (source, target)
pair (`checked_pair`) and the pick of the pose hypothesis that explains most of the
target (`most_explained`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from ...errors import InputError
from ..base import RegistrationResult, Timer, check_cloud
from .icp import IcpResult, icp
from .measure import degenerate_pair, diameter, explained_fraction

#: ICP error metrics (``refine_method``).
ICP_STYLES = ("point_to_plane", "point_to_point")


def as_float(name: str, value, low: float = 0.0, low_open: bool = True, high: float | None = None) -> float:
    """Validate a numeric parameter; raise `InputError` naming it."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"parameter {name} must be a number, got {value!r}") from None
    if not np.isfinite(v) or (v <= low if low_open else v < low) or (high is not None and v > high):
        rng = f"{'(' if low_open else '['}{low}, {high if high is not None else 'inf'}]"
        raise InputError(f"parameter {name} must be in {rng}, got {value!r}")
    return v


def check_choice(key: str, value, choices: Sequence[str]):
    """``value`` when it is one of ``choices``; else `InputError` naming ``key``."""
    if value not in choices:
        raise InputError(f"{key} must be {', '.join(choices[:-1])} or {choices[-1]}, got {value!r}")
    return value


def check_count(key: str, value, low: int = 1) -> int:
    """``int(value)`` when it is at least ``low``; else `InputError` naming ``key``."""
    if int(value) < low:
        raise InputError(f"{key} must be >= {low}, got {value!r}")
    return int(value)


@dataclasses.dataclass(frozen=True)
class Verification:
    """How a global method accepts its best pose (see the module docstring).

    Attributes:
        diameter: object diameter in metres, or None to measure it on each source.
        min_score: score (explained fraction, LCP) below which the result is failed.
    """

    diameter: float | None = None
    min_score: float = 0.6

    @classmethod
    def parse(cls, method: str, diameter: float | None, min_score: float, score_key: str = "min_score") -> Verification:
        """Checked parts from the keys ``{method}.diameter`` (None or > 0) and
        ``{method}.{score_key}`` (in [0, 1])."""
        d = None if diameter is None else as_float(f"{method}.diameter", diameter)
        return cls(d, as_float(f"{method}.{score_key}", min_score, low=0.0, low_open=False, high=1.0))

    def object_diameter(self, source: np.ndarray) -> float:
        """The configured diameter, else the largest pairwise distance of ``source`` (N, 3)."""
        return self.diameter or diameter(source)

    def result(self, timer: Timer, T: np.ndarray, explained: float, info: dict) -> RegistrationResult:
        """The `RegistrationResult` of a global method whose best pose ``T`` explains the
        fraction ``explained`` of the target: failed (with a ``reason``) below ``min_score``."""
        info["explained"] = explained
        failed = explained < self.min_score
        if failed:
            info["reason"] = f"refined pose explains {explained:.3f} of the target, min_score {self.min_score}"
        return RegistrationResult.timed(timer, pose=T, score=explained, failed=failed, info=info)


@dataclasses.dataclass(frozen=True)
class Refinement:
    """The ICP refinement of a global method's pose hypotheses (see the module docstring).

    Attributes:
        enabled: run it at all.
        ratio: correspondence distance as a fraction of the method's length scale (the
            diameter, or the voxel for the classical methods); None where the method sets
            the distance itself.
        iterations: ICP iteration limit.
        point_to_plane: point-to-plane (the target needs normals) or point-to-point.
    """

    enabled: bool = True
    ratio: float | None = None
    iterations: int = 30
    point_to_plane: bool = True

    @classmethod
    def parse(cls, method: str, enabled: bool, ratio: float | None = None, iterations: int = 30,
              style: str = "point_to_plane", ratio_key: str = "icp_ratio") -> Refinement:
        """Checked parts from the keys ``{method}.{ratio_key}`` (None or > 0),
        ``{method}.icp_iterations`` (>= 1) and ``{method}.refine_method`` (`ICP_STYLES`)."""
        r = None if ratio is None else as_float(f"{method}.{ratio_key}", ratio)
        n = check_count(f"{method}.icp_iterations", iterations)
        plane = check_choice(f"{method}.refine_method", style, ICP_STYLES) == "point_to_plane"
        return cls(bool(enabled), r, n, plane)

    def run(self, source, target, init: np.ndarray, max_distance: float) -> IcpResult:
        """`icp` of ``source`` onto ``target`` from ``init`` within ``max_distance`` metres."""
        return icp(source, target, init, max_distance, self.iterations, point_to_plane=self.point_to_plane)


@dataclasses.dataclass
class Composed:
    """The configuration keys of a global method made of a `Verification` and a
    `Refinement`, declared once: ``diameter`` and ``min_score`` (verification), ``icp`` and
    ``icp_ratio`` (refinement; with the method's ``icp_iterations`` when it has one).

    A method dataclass derives from it (redeclaring a key only to change its default) and
    gets, after ``__post_init__``, the checked parts ``verification`` and ``refinement``;
    messages name ``{name}.{key}`` with the method's ``name``.
    """

    diameter: float | None = None
    min_score: float = 0.6
    icp: bool = True
    icp_ratio: float = 0.03

    def __post_init__(self) -> None:
        name = self.name  # a field of the method dataclass
        self.verification = Verification.parse(name, self.diameter, self.min_score)
        self.refinement = Refinement.parse(name, self.icp, self.icp_ratio, getattr(self, "icp_iterations", 30))


def checked_pair(method: str, source, target, min_points: int = 3) -> tuple[np.ndarray, np.ndarray, str | None]:
    """``(source, target, why)``: both clouds checked by `check_cloud` (named ``"{method}
    source"`` / ``"{method} target"``, at least ``min_points`` points) and why the pair has no
    unique pose (`degenerate_pair`, None when it has one)."""
    src = check_cloud(source, f"{method} source", min_points=min_points)
    tgt = check_cloud(target, f"{method} target", min_points=min_points)
    return src, tgt, degenerate_pair(src, tgt)


def most_explained(poses: Sequence[np.ndarray], source: np.ndarray, target: np.ndarray, tol: float,
                   margin: float = 0.0) -> tuple[int, float]:
    """``(index, explained)`` of the pose (4, 4) that explains most of ``target`` (M, 3)
    (`explained_fraction` of ``source`` (N, 3) within ``tol`` metres); a later pose wins only
    by more than ``margin``. ``poses`` must not be empty."""
    best_k, best = -1, -np.inf
    for k, T in enumerate(poses):
        explained = explained_fraction(T, source, target, tol)
        if best_k < 0 or explained > best + margin:
            best_k, best = k, explained
    return best_k, best
