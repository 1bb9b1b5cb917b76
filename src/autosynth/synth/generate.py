"""D_syn(P) generation: shape ``i`` from its own seeded stream, in one or several processes."""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import pickle
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass

import numpy as np
import trimesh

from .. import seeding
from ..errors import InputError
from ..geometry.compose import UNIONS
from ..geometry.primitives import install_primitives, user_primitive_entries
from ..policy import Policy, SearchSpace
from .mesh import build_mesh
from .points import sample_points
from .spec import require_policy, sample_shape_spec


@dataclass
class SynthData:
    """Generated shapes: points (N, P, 3) float32, normals (N, P, 3) float32 or None, specs (N JSON strings)."""

    points: np.ndarray
    normals: np.ndarray | None
    specs: list[str]


def _generate_range(policy: Policy, start: int, stop: int, points: int, seed: int, space: SearchSpace | None,
                    normals: bool, union: str):
    P = np.empty((stop - start, points, 3), dtype=np.float32)
    N = np.empty((stop - start, points, 3), dtype=np.float32) if normals else None
    specs = []
    for k, i in enumerate(range(start, stop)):
        r = seeding.rng(seed, i)
        spec = sample_shape_spec(policy, r, space)
        if normals:
            P[k], N[k] = sample_points(spec, points, r, normals=True, union=union)
        else:
            P[k] = sample_points(spec, points, r, union=union)
        specs.append(json.dumps(spec, separators=(",", ":")))
    return start, P, N, specs


def _pool(workers: int, space: SearchSpace | None) -> ProcessPoolExecutor:
    """Worker processes (forkserver where available, else spawn); primitives a user
    registered in this process are re-registered in each worker."""
    methods = mp.get_all_start_methods()
    if "forkserver" in methods:
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["autosynth.synth"])
    else:
        ctx = mp.get_context("spawn")
    entries = user_primitive_entries((space or SearchSpace.default()).primitives)
    if entries:
        try:
            pickle.dumps(entries)
        except (pickle.PicklingError, AttributeError, TypeError) as e:
            raise InputError(
                f"user primitives {[e_[0] for e_ in entries]} cannot be sent to worker processes ({e}); "
                "define make_mesh/sdf as module-level functions or use workers=1") from None
    return ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=install_primitives,
                               initargs=(entries,))


def generate_dataset(policy: Policy, num_shapes: int, points: int, seed: int,
                     workers: int = 1, space: SearchSpace | None = None, normals: bool = False,
                     union: str = "fast", progress: bool = False) -> SynthData:
    """Generate D_syn(P): ``num_shapes`` shapes of ``points`` points each.

    Shape ``i`` uses its own stream ``autosynth.seeding.rng(seed, i)`` (spec, then
    points), so the arrays are byte-identical for any ``workers``.

    Args:
        policy: the policy, a `Policy` (parsed where it enters; see `synth.spec.require_policy`).
        workers: processes (1 = in this process).
        progress: show a rich progress bar.
    """
    require_policy(policy)
    num_shapes, points, workers = int(num_shapes), int(points), int(workers)
    if num_shapes < 1:
        raise InputError(f"number of shapes must be >= 1, got {num_shapes}")
    if points < 1:
        raise InputError(f"points per shape must be >= 1, got {points}")
    if workers < 1:
        raise InputError(f"workers must be >= 1, got {workers}")
    if int(seed) < 0:
        raise InputError(f"seed must be >= 0, got {seed}")
    if union not in UNIONS:
        raise InputError(f"unknown union {union!r}; valid: {', '.join(UNIONS)}")
    P = np.empty((num_shapes, points, 3), dtype=np.float32)
    N = np.empty((num_shapes, points, 3), dtype=np.float32) if normals else None
    specs: list[str] = [""] * num_shapes
    chunk = max(1, min(64, math.ceil(num_shapes / (workers * 8))))
    ranges = [(a, min(a + chunk, num_shapes)) for a in range(0, num_shapes, chunk)]

    def store(res) -> int:
        start, p, nrm, sp = res
        P[start:start + len(p)] = p
        if normals:
            N[start:start + len(p)] = nrm
        specs[start:start + len(p)] = sp
        return len(p)

    bar = _progress(progress, num_shapes)
    with bar as (advance):
        if workers == 1:
            for a, b in ranges:
                advance(store(_generate_range(policy, a, b, points, seed, space, normals, union)))
        else:
            with _pool(workers, space) as ex:
                futs = [ex.submit(_generate_range, policy, a, b, points, seed, space, normals, union) for a, b in ranges]
                for f in as_completed(futs):
                    advance(store(f.result()))
    return SynthData(points=P, normals=N, specs=specs)


class _progress:
    """Context manager yielding ``advance(k)``; a rich bar when enabled."""

    def __init__(self, enabled: bool, total: int):
        self.enabled, self.total, self._p = enabled, total, None

    def __enter__(self):
        if not self.enabled:
            return lambda k: None
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self._p = Progress(TextColumn("shapes"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                           transient=False)
        self._p.__enter__()
        task = self._p.add_task("shapes", total=self.total)
        return lambda k: self._p.advance(task, k)

    def __exit__(self, *exc):
        if self._p is not None:
            self._p.__exit__(*exc)
        return False


def generate_points(policy: Policy, num_shapes: int, points: int, seed: int,
                    workers: int = 1, space: SearchSpace | None = None, normals: bool = False,
                    union: str = "fast", progress: bool = False):
    """D_syn(P) as arrays: ``(N, P, 3) float32`` points, or ``(points, normals)`` when ``normals``.

    Byte-identical for any ``workers`` (see `generate_dataset`).
    """
    d = generate_dataset(policy, num_shapes, points, seed, workers=workers, space=space, normals=normals,
                         union=union, progress=progress)
    return (d.points, d.normals) if normals else d.points


def generate_meshes(policy: Policy, num_shapes: int, seed: int,
                    space: SearchSpace | None = None, union: str = "fast") -> Iterator[trimesh.Trimesh]:
    """Meshes of the shapes of D_syn(P) with the same ``seed``: mesh ``i`` is shape ``i``.

    Yields normalised `trimesh.Trimesh` objects (spec in ``metadata["autosynth_spec"]``).
    """
    require_policy(policy)
    for i in range(int(num_shapes)):
        yield build_mesh(sample_shape_spec(policy, seeding.rng(seed, i), space), union=union)

