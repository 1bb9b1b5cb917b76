"""The one writer of torch checkpoints: ``torch.save`` through `autosynth.io.atomic_path`.

Both kinds of training state go through `write_checkpoint`: a fitness trial's
(`autosynth.fitness.save_checkpoint`) and a registration network's
(`autosynth.registration.learned.checkpoints.save_checkpoint`). Each caller builds its
own dict (its format tag and keys); this module only writes it, so a crash or a kill
during the write never leaves a half-written file under the checkpoint's name (the
temporary file beside it is fsynced and renamed into place).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from .io import atomic_path


def write_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> Path:
    """Atomically ``torch.save`` ``state`` to ``path`` (the folder is created if needed)."""
    import torch

    with atomic_path(path, suffix=".pt") as tmp:
        torch.save(state, tmp)
    return Path(path)
