"""What every kind of fitness trial shares (the surrogate's, `autosynth.fitness`, and eq. 1's,
`autosynth.fitness_registration`): reading the ``fitness`` section (sizes, noise reduction,
schedule, the seed of a trial's streams), the trial's thread count and torch settings, the
tail of scores a fitness averages, and the one format of a trial's checkpoint with its reader.
Both trial modules import this one and neither imports the other at module level."""

from __future__ import annotations

import contextlib
import math
import multiprocessing
import os
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np

from .checkpoint_io import read_checkpoint_file
from .device import available_cores, set_threads
from .errors import InputError

#: the format tag of a fitness trial's checkpoint (`save_checkpoint`)
CHECKPOINT_FORMAT = "autosynth-fitness-checkpoint-1"


def _section(config: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    sec = config.get(name)
    if not isinstance(sec, Mapping):
        raise InputError(f"config has no {name!r} section (is it a preset of this version?)")
    return sec


def _pos_int(sec: Mapping[str, Any], key: str, where: str, minimum: int = 1) -> int:
    try:
        v = int(sec[key])
    except KeyError:
        raise InputError(f"config lacks {where}.{key}") from None
    except (TypeError, ValueError):
        raise InputError(f"{where}.{key} must be an integer, got {sec[key]!r}") from None
    if v < minimum:
        raise InputError(f"{where}.{key} must be >= {minimum}, got {v}")
    return v


def trial_threads(config: Mapping[str, Any]) -> int:
    """Torch threads a trial should use under ``config`` in this process (see module doc)."""
    want = config.get("threads", 0) or 0
    try:
        want = int(want)
    except (TypeError, ValueError):
        raise InputError(f"threads must be an integer (0 = automatic), got {want!r}") from None
    if want < 0:
        raise InputError(f"threads must be >= 0, got {want}")
    if want > 0:
        return want
    cores = available_cores()
    env = os.environ.get("AUTOSYNTH_PARALLEL_TRIALS", "")
    if env.strip():
        try:
            side_by_side = max(1, int(env))
        except ValueError:
            raise InputError(f"AUTOSYNTH_PARALLEL_TRIALS must be an integer, got {env!r}") from None
        return max(1, cores // side_by_side)
    if multiprocessing.parent_process() is not None:
        return 1
    return max(1, cores)


LR_SCHEDULES = ("constant", "cosine")


def lr_rate(schedule: str, lr: float, final: float, iterations: int) -> Callable[[int], float] | None:
    """The learning rate of step t (1-based) under ``schedule`` (see `train_surrogate`);
    None for "constant" (the optimiser's own rate is left alone)."""
    if schedule not in LR_SCHEDULES:
        raise InputError(f"fitness.lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {schedule!r}")
    if not 0.0 <= final <= 1.0:
        raise InputError(f"fitness.lr_final must be in [0, 1] (a fraction of fitness.lr), got {final}")
    if schedule == "constant":
        return None
    horizon = max(int(iterations), 1)
    return lambda t: lr * (final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * (t - 1) / horizon)))


def _legacy_array_globals() -> list:
    """What unpickling a plain float NumPy array needs (``_reconstruct``, ``ndarray``, the
    float dtypes): allowed in `load_checkpoint` for checkpoints written before D_syn was a tensor."""
    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # pragma: no cover - NumPy 1.x
        from numpy.core.multiarray import _reconstruct
    dtypes = [getattr(np.dtypes, n) for n in ("Float32DType", "Float64DType") if hasattr(np, "dtypes")]
    return [_reconstruct, np.ndarray, np.dtype, *dtypes]


def load_checkpoint(path, key: str) -> dict[str, Any]:
    """Read a checkpoint written by `save_checkpoint`; InputError naming the file if it
    is unreadable or belongs to another (policy, seed, config).

    Loaded with ``weights_only=True`` (tensors and plain containers only): a checkpoint
    may come from someone else's run folder, and a pickle that names any other callable
    is refused before anything in it runs."""
    path = os.fspath(path)
    # checkpoints of earlier versions hold D_syn as a NumPy float array: its reconstruction
    # (no code of the file's choosing) is allowed; anything else that is not a tensor is not
    ck = read_checkpoint_file(path, "fitness checkpoint", allow=_legacy_array_globals())
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path}: not a fitness checkpoint")
    if ck.get("key") != key:
        raise InputError(f"{path}: checkpoint of another policy, seed or config "
                         f"({ck.get('key')!r}, expected {key!r})")
    return ck


def tail_points(t: int, tail: int, every: int) -> list[int]:
    """t and up to ``tail`` - 1 iterations every ``every`` before it, none in the first half
    of a t-iteration trial: the score points a ``fitness.tail`` mean ending at t averages."""
    return [t - j * every for j in range(tail) if 2 * (t - j * every) >= t]


def _fitness_options(fit: Mapping[str, Any]) -> tuple[bool, float, int, int]:
    """(crn, ema, tail, tail_every) of a fitness section, checked."""
    crn = fit.get("crn", False)
    if not isinstance(crn, bool):
        raise InputError(f"fitness.crn must be true or false, got {crn!r}")
    try:
        ema = float(fit.get("ema", 0.0) or 0.0)
    except (TypeError, ValueError):
        raise InputError(f"fitness.ema must be a number in [0, 1), got {fit.get('ema')!r}") from None
    if not 0.0 <= ema < 1.0:
        raise InputError(f"fitness.ema must be in [0, 1) (0 = score the last weights), got {ema}")
    tail = _pos_int(fit, "tail", "fitness") if "tail" in fit else 1
    tail_every = _pos_int(fit, "tail_every", "fitness") if "tail_every" in fit else 100
    return crn, ema, tail, tail_every


def _schedule_options(fit: Mapping[str, Any]) -> tuple[str, float]:
    """(lr_schedule, lr_final) of a fitness section, checked (defaults: constant, 0)."""
    schedule = fit.get("lr_schedule", "constant") or "constant"
    try:
        final = float(fit.get("lr_final", 0.0) or 0.0)
    except (TypeError, ValueError):
        raise InputError(f"fitness.lr_final must be a number in [0, 1], got {fit.get('lr_final')!r}") from None
    lr_rate(str(schedule), 1.0, final, 1)  # checks both
    return str(schedule), final


def _stream_seed(config: Mapping[str, Any], seed: int, crn: bool) -> int:
    """The seed of a trial's random streams: common random numbers (``fitness.crn``) draw
    D_syn's shapes, the initial weights and the batch order of every trial of a search
    from the search's seed, not from the trial's own seed."""
    if not crn:
        return seed
    try:
        stream = int(config.get("seed", 0) or 0)
    except (TypeError, ValueError):
        raise InputError(f"seed must be an integer, got {config.get('seed')!r}") from None
    if stream < 0:
        raise InputError(f"seed must be >= 0, got {stream}")
    return stream


@contextlib.contextmanager
def _torch_settings(device: str, threads: int) -> Iterator[None]:
    """Torch's thread count ``threads`` (and, on CUDA, deterministic algorithms and fresh
    peak-memory statistics) for the block; the previous settings are restored after it."""
    import torch

    old_threads = torch.get_num_threads()
    set_threads(threads)
    prev_det = torch.are_deterministic_algorithms_enabled()
    prev_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    if device.startswith("cuda"):
        # index_add_/scatter_add_ use atomics on CUDA unless deterministic mode is on
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.cuda.reset_peak_memory_stats(device)
    try:
        yield
    finally:
        set_threads(old_threads)
        if device.startswith("cuda"):
            torch.use_deterministic_algorithms(prev_det, warn_only=prev_warn)
