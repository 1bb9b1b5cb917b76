"""One interface for every registration method.

Convention: a method takes a *source* cloud (the object model, points sampled on its
whole surface) and a *target* cloud (what the sensor sees), both float arrays of shape
(N, 3) in metres, and returns ``T_target_from_source``: a 4x4 float64 homogeneous
matrix with ``target ~= R @ source + t``.

Methods are built by name through a registry, so the CLI, the evaluator and users'
own code share one path: ``get_method("icp")``, ``get_method("bpnet:runs/x")``,
``get_method("fgr", voxel=0.01)``. A spec ``NAME:ARG`` passes ``ARG`` (a checkpoint or
run folder for learned methods) as the factory's first argument.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..array_checks import check_shape
from ..errors import InputError


@dataclasses.dataclass
class RegistrationResult:
    """What every method returns.

    Attributes:
        pose: (4, 4) float64, ``T_target_from_source``.
        score: method-specific confidence, higher is better (fitness, inlier ratio, ...).
        seconds: wall time of the whole call.
        timings: named sub-timings in seconds (``features``, ``match``, ``refine``, ...).
        failed: True when the method could not produce a pose it trusts (too few
            correspondences, degenerate input); ``pose`` is then the identity or the
            best guess and must not be taken silently as an answer.
        info: free-form extra output (inlier count, iterations, ...), JSON-serialisable.
    """

    pose: np.ndarray
    score: float = 0.0
    seconds: float = 0.0
    timings: dict[str, float] = dataclasses.field(default_factory=dict)
    failed: bool = False
    info: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        self.pose = np.asarray(self.pose, dtype=np.float64)
        check_shape(self.pose, "4 4", "pose")

    @classmethod
    def timed(cls, timer: Timer, *, pose: np.ndarray, score: float = 0.0, failed: bool = False,
              info: dict[str, Any] | None = None) -> RegistrationResult:
        """A result whose ``seconds`` and ``timings`` come from ``timer`` (the whole call so far)."""
        return cls(pose=pose, score=score, seconds=timer.total(), timings=timer.timings, failed=failed, info=info or {})

    @classmethod
    def failure(cls, timer: Timer, info: dict[str, Any]) -> RegistrationResult:
        """No pose found: identity, score 0, ``failed``; ``info`` says why."""
        return cls.timed(timer, pose=np.eye(4), failed=True, info=info)

    def to_dict(self) -> dict[str, Any]:
        return {
            "pose": self.pose.tolist(),
            "score": float(self.score),
            "seconds": float(self.seconds),
            "timings": {k: float(v) for k, v in self.timings.items()},
            "failed": bool(self.failed),
            "info": self.info,
        }


@runtime_checkable
class Registrar(Protocol):
    """A registration method: ``register(source, target) -> RegistrationResult``."""

    name: str

    def register(self, source: np.ndarray, target: np.ndarray) -> RegistrationResult: ...


def check_cloud(points: Any, what: str, min_points: int = 3) -> np.ndarray:
    """Validate a point cloud argument: (N, 3), finite, at least ``min_points`` points.

    Returns it as a C-contiguous float64 array. Raises `InputError` saying what is wrong
    (`ShapeError` for a wrong shape).
    """
    arr = np.asarray(points)
    check_shape(arr, "N 3", what)
    if not np.issubdtype(arr.dtype, np.number):
        raise InputError(f"{what} must be numeric, got dtype {arr.dtype}")
    if arr.shape[0] < min_points:
        raise InputError(f"{what} has {arr.shape[0]} points, at least {min_points} needed")
    if not np.all(np.isfinite(arr)):
        bad = int((~np.isfinite(arr)).any(axis=1).sum())
        raise InputError(f"{what} has {bad} points with NaN or infinite coordinates")
    return np.ascontiguousarray(arr, dtype=np.float64)


class Timer:
    """Accumulates named timings: ``with timer("match"): ...``; ``timer.total()``."""

    def __init__(self) -> None:
        self.timings: dict[str, float] = {}
        self._t0 = time.perf_counter()

    def __call__(self, name: str) -> _Section:
        return _Section(self, name)

    def total(self) -> float:
        return time.perf_counter() - self._t0


class _Section:
    def __init__(self, timer: Timer, name: str) -> None:
        self.timer, self.name = timer, name

    def __enter__(self) -> None:
        self.t0 = time.perf_counter()

    def __exit__(self, *exc: Any) -> None:
        self.timer.timings[self.name] = self.timer.timings.get(self.name, 0.0) + (
            time.perf_counter() - self.t0
        )


_REGISTRY: dict[str, Callable[..., Registrar]] = {}
_LAZY: dict[str, str] = {}


def register_method(name: str) -> Callable[[Callable[..., Registrar]], Callable[..., Registrar]]:
    """Decorator registering a factory ``(arg: str | None = None, **kwargs) -> Registrar``."""

    def deco(factory: Callable[..., Registrar]) -> Callable[..., Registrar]:
        _REGISTRY[name] = factory
        return factory

    return deco


def dataclass_from_kwargs(cls: type, kwargs: dict[str, Any], what: str, exclude: tuple[str, ...] = ()) -> Any:
    """``cls(**kwargs)`` for a dataclass, refusing names that are not its fields.

    An unknown name is an `InputError` "unknown {what}(s) NAMES; valid: FIELDS" (``what``
    e.g. ``"ppf parameter"``, ``"registration.pairs key"``); the fields in ``exclude``
    are not settable this way.
    """
    fields = {f.name for f in dataclasses.fields(cls)} - set(exclude)
    bad = sorted(set(kwargs) - fields)
    if bad:
        raise InputError(f"unknown {what}(s) {', '.join(bad)}; valid: {', '.join(sorted(fields))}")
    return cls(**kwargs)


def params_factory(cls: type, name: str, arg: str | None, kwargs: dict[str, Any]) -> Any:
    """The registry factory of a dataclass method that takes no ``:ARG``: `dataclass_from_kwargs`
    with the method's parameters (the ``name`` field is not a parameter)."""
    if arg:
        raise InputError(f"{name} takes no argument after ':', got {arg!r}")
    return dataclass_from_kwargs(cls, kwargs, f"{name} parameter", exclude=("name",))


def register_lazy(name: str, module: str) -> None:
    """Declare that importing ``module`` registers method ``name`` (imported on first use)."""
    _LAZY[name] = module


def available_methods() -> list[str]:
    return sorted(set(_REGISTRY) | set(_LAZY))


def get_method(spec: str, **kwargs: Any) -> Registrar:
    """Build a method from ``NAME`` or ``NAME:ARG`` (see module docstring)."""
    name, _, arg = spec.partition(":")
    if name not in _REGISTRY and name in _LAZY:
        import importlib

        importlib.import_module(_LAZY[name])
    if name not in _REGISTRY:
        raise InputError(f"unknown registration method {name!r}; valid: {', '.join(available_methods())}")
    factory = _REGISTRY[name]
    return factory(arg or None, **kwargs) if arg else factory(**kwargs)


# Built-in methods, imported when first asked for.
_BUILTIN = {
    "icp": "autosynth.registration.baselines.classical",
    "fgr": "autosynth.registration.baselines.classical",
    "ransac": "autosynth.registration.baselines.classical",
    "teaser": "autosynth.registration.baselines.teaser",
    "super4pcs": "autosynth.registration.baselines.super4pcs",
    "ppf": "autosynth.registration.baselines.ppf",
    "ppf-opencv": "autosynth.registration.baselines.ppf_opencv",  # optional extra `opencv`
    "bpnet": "autosynth.registration.learned.bpnet",
    "idam": "autosynth.registration.learned.idam",
}
for _name, _module in _BUILTIN.items():
    register_lazy(_name, _module)
