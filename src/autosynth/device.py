"""Device and thread selection for the torch parts (surrogate, BPNet, IDAM)."""

from __future__ import annotations

import os

from .errors import InputError


def pick_device(name: str | None = "auto") -> str:
    """Return ``"cuda"`` when available for ``auto`` (or None), else ``"cpu"``.

    An explicit ``cuda`` / ``cuda:N`` that is not available is an `InputError`.
    """
    import torch

    if name in (None, "", "auto"):
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise InputError(f"--device {name} requested but CUDA is not available (use cpu or auto)")
        return name
    raise InputError(f"unknown device {name!r}: expected auto, cpu, cuda or cuda:N")


def available_cores() -> int:
    """Cores this process may run on (its CPU set; all cores where there is none)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - non-Linux
        return os.cpu_count() or 1


def set_threads(threads: int | None = 0) -> int:
    """Set torch's intra-op thread count. 0/None = all cores of this process's CPU set.

    Returns the count in force. Called once per process (trial workers set 1 each when
    several run side by side, so they do not oversubscribe the cores).
    """
    import torch

    threads = max(1, int(threads or available_cores()))
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    return threads


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MB (10^6 bytes)."""
    import resource
    import sys

    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1e6 if sys.platform == "darwin" else r * 1024 / 1e6
