"""A fitness trial's checkpoint: the training state a killed or promoted trial continues from.

One format for both kinds of trial (the surrogate's and eq. 1's), written and read through
`autosynth.checkpoint_io` (atomic writes; ``weights_only`` reads that refuse a file holding
code). A checkpoint carries the trial's key (`autosynth.fitness.settings`): one of another
policy, seed or config is refused instead of continued.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..checkpoint_io import read_checkpoint_file, write_checkpoint
from ..errors import InputError

#: the format tag of a fitness trial's checkpoint
CHECKPOINT_FORMAT = "autosynth-fitness-checkpoint-1"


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
    """Read a fitness trial's checkpoint; InputError naming the file if it is unreadable or
    belongs to another (policy, seed, config).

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


def save_trial_state(path, *, key: str, iteration: int, **state: Any) -> None:
    """Write a trial's training state ``state`` (tensors, numbers, strings, plain containers)
    under its key and iteration, atomically."""
    write_checkpoint(path, {"format": CHECKPOINT_FORMAT, "key": key, "iteration": int(iteration), **state})


def save_checkpoint(path, *, key: str, iteration: int, model, optimizer_state, d_syn: np.ndarray,
                    ema: Mapping[str, Any] | None = None, scores: Mapping[str, float] | None = None) -> None:
    """A surrogate trial's state: weights, Adam state, D_syn; ``ema``: the weight average's
    state (fitness.ema > 0), else not stored; ``scores``: D_tgt scores so far (fitness.tail)."""
    import torch

    state = {"model": model.state_dict(), "optimizer": optimizer_state,
             "d_syn": torch.from_numpy(np.ascontiguousarray(d_syn))}  # a tensor: loadable with weights_only
    if ema is not None:
        state["ema"] = ema
    if scores is not None:
        state["scores"] = dict(scores)
    save_trial_state(path, key=key, iteration=iteration, **state)
