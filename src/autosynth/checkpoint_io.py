"""The one writer and the one reader of torch checkpoints.

Both kinds of training state go through here: a fitness trial's
(`autosynth.fitness.checkpoints`) and a registration network's
(`autosynth.registration.learned.checkpoints.save_checkpoint` / `read_checkpoint`). Each
caller builds and checks its own dict (its format tag and keys); this module only writes
and reads the file.

* `write_checkpoint`: ``torch.save`` through `autosynth.io.atomic_path`, so a crash or a
  kill during the write never leaves a half-written file under the checkpoint's name.
* `read_checkpoint_file`: ``torch.load(weights_only=True)`` (tensors, numbers, strings and
  plain containers only; ``allow``: the few extra globals a caller's older files need). A
  checkpoint may come from someone else's run folder: a file whose pickle names any other
  global (a class, ``os.system``) holds code, and is refused before anything in it runs,
  with a message that says so (never torch's advice to load it with
  ``weights_only=False``, i.e. to run that code). Any other unreadable file (truncated,
  random bytes, not a torch file) is an `InputError` naming the file too.
"""

from __future__ import annotations

import os
import pickle
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from .errors import InputError
from .io import atomic_path

#: how torch's weights-only unpickler words a refused global (any case: 2.6 writes
#: "Unsupported global: GLOBAL x.y", 2.13 also "unsupported GLOBAL posix.system whose module ...")
_GLOBAL_REFUSED = re.compile(r"unsupported global|not an allowed global|whose module \S+ is blocked", re.IGNORECASE)
_GLOBAL_NAME = re.compile(r"GLOBAL\s+([\w.]+)", re.IGNORECASE)


def write_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> Path:
    """Atomically ``torch.save`` ``state`` to ``path`` (the folder is created if needed)."""
    import torch

    with atomic_path(path, suffix=".pt") as tmp:
        torch.save(state, tmp)
    return Path(path)


def holds_code(error: BaseException) -> bool:
    """Whether ``error`` (from ``torch.load(weights_only=True)``) is the refusal of a pickled
    global, i.e. the file holds code, not only data."""
    return isinstance(error, pickle.UnpicklingError) and bool(_GLOBAL_REFUSED.search(str(error)))


def read_checkpoint_file(path: str | os.PathLike, what: str = "checkpoint", allow: Iterable[Any] = ()) -> Any:
    """What ``torch.save`` wrote to ``path``, loaded with ``weights_only=True`` on the CPU
    (see the module docstring); ``allow``: globals allowed besides torch's safe set.

    Raises `InputError` naming the file: not found, a folder, holding code (refused, not
    loaded), or unreadable."""
    import torch

    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} not found", p)
    if p.is_dir():
        raise InputError(f"{what} expected, found a folder", p)
    allow = list(allow)
    try:
        if allow:
            with torch.serialization.safe_globals(allow):
                return torch.load(p, map_location="cpu", weights_only=True)
        return torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - untrusted bytes make the unpickler raise anything (IndexError...)
        text = str(e)
        if holds_code(e):
            m = _GLOBAL_NAME.search(text)
            named = f", here {m.group(1)}" if m else ""
            raise InputError(f"refused: the file holds code (pickled globals{named}), objects other than tensors "
                             f"that loading would run; it was not loaded and nothing in it ran (a {what} holds "
                             "only tensors, numbers and strings)", p) from None
        if "WeightsUnpickler error:" in text:  # keep only the cause, not torch's text around it
            text = text.split("WeightsUnpickler error:", 1)[1].strip()
        msg = text.strip().splitlines()[0].strip()[:200] if text.strip() else type(e).__name__
        raise InputError(f"not a readable {what} (truncated, damaged or not a torch file): {msg}", p) from None
