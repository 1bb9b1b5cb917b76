"""Thread and allocator settings of the processes that train (`autosynth.device`)."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

from autosynth.device import available_cores, set_threads

_PROBE = r"""
import resource, sys
import numpy as np
if sys.argv[1] == "tuned":
    from autosynth.device import keep_freed_memory
    assert keep_freed_memory() is True
def churn():
    # what a training step does: blocks of a few hundred kB to 1 MB live at once, then freed
    blocks = []
    for size in (1 << 18, 1 << 19, 1 << 20, 3 << 18) * 3:
        a = np.empty(size // 8)
        a[:] = 1.0
        blocks.append(a)
    del blocks
churn()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    churn()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


@pytest.mark.skipif(platform.system() != "Linux" or not platform.libc_ver()[0] == "glibc",
                    reason="keep_freed_memory tunes glibc's malloc")
def test_keep_freed_memory_stops_the_page_faults_of_a_training_step():
    """With glibc's defaults the freed top of the heap is given back after every step and
    taken again in the next, each page a fault on first touch (~8 MB x 20 rounds: ~40000
    faults); kept for reuse, next to none."""
    untuned, tuned = _faults("default"), _faults("tuned")
    assert untuned > 2000
    assert tuned < 200


def test_set_threads_all_cores_and_explicit():
    import torch

    old = torch.get_num_threads()
    try:
        assert set_threads(0) == available_cores() == torch.get_num_threads()
        assert set_threads(1) == 1 == torch.get_num_threads()
    finally:
        torch.set_num_threads(old)
