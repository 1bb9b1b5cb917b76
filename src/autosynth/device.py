"""Device and thread selection for the torch parts (surrogate, BPNet, IDAM)."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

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


#: glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
#: blocks below this come from the heap and stay there when freed (glibc's ceiling is 32 MiB)
MMAP_THRESHOLD = 32 << 20
_allocator_tuned: bool | None = None


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep freed blocks of up to ``MMAP_THRESHOLD`` for reuse instead
    of returning them to the kernel. A training step allocates and frees its tensors every
    step (a surrogate step: ~300 blocks of up to 1 MB); with glibc's defaults many of
    them are fresh mappings, and every page of a fresh mapping costs a page fault and
    zeroing on first touch (290-500 faults and 0.6-1.3 ms of kernel time per `quick`
    surrogate step here, ~2 faults after this; docs/results.md "Speed"). Numbers do not
    change: torch aligns its blocks to 64 bytes either way. The process keeps its peak
    heap instead of shrinking after it. Once per process; False (and nothing done) where
    the C library is not glibc."""
    global _allocator_tuned
    if _allocator_tuned is None:
        _allocator_tuned = False
        try:
            import ctypes

            libc = ctypes.CDLL(None)
            mallopt = getattr(libc, "mallopt", None)
            if mallopt is not None and hasattr(libc, "gnu_get_libc_version"):
                _allocator_tuned = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and \
                    bool(mallopt(_M_TRIM_THRESHOLD, 1 << 30))
        except OSError:  # pragma: no cover - no C library to load
            pass
    return _allocator_tuned


def set_threads(threads: int | None = 0) -> int:
    """Set torch's intra-op thread count. 0/None = all cores of this process's CPU set;
    more than those is clamped to them (the configs refuse it: `config.check_threads`).

    Returns the count in force. Called once per process (trial workers set 1 each when
    several run side by side, so they do not oversubscribe the cores). Also keeps freed
    memory for reuse (`keep_freed_memory`): every process that trains calls this first.
    """
    import torch

    keep_freed_memory()

    cores = available_cores()
    threads = min(max(1, int(threads or cores)), cores)  # more threads than cores only slow down (or crash torch)
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    return threads


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MB (10^6 bytes)."""
    import resource
    import sys

    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1e6 if sys.platform == "darwin" else r * 1024 / 1e6


@contextlib.contextmanager
def torch_settings(device: str, threads: int) -> Iterator[None]:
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
