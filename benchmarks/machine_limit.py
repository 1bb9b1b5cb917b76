"""The machine's own limit, measured in the same run as a benchmark: dense float32 matmul GFLOP/s.

Every script in ``benchmarks/`` puts `matmul_reference()` into its result JSON under
``machine_limit``, so a step time can be read against what this machine could do at that
moment (2 shared cores: the rate moves with the load, so it is measured, not assumed):

* ``threads_1`` / ``threads_all``: ``torch.mm`` of two 1024 x 1024 float32 matrices
  with one torch thread and with all the process's cores; ``gflops`` is the best of
  ``repeat`` timings (the least-disturbed one: the limit), ``gflops_median`` the median;
* ``load_average``: the 1-minute load when it was measured.

`achieved` turns FLOPs per step and seconds per step into GFLOP/s and the fraction of
both rates; `count_flops` counts a step's FLOPs with ``torch.utils.flop_counter``
(matmul, bmm, addmm, convolution, attention: the dense-algebra part; element-wise ops
count 0, so the fraction is of the work a matmul-bound step would have).

    python benchmarks/machine_limit.py        # print the two rates
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any


def _cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def matmul_gflops(threads: int, n: int = 1024, repeat: int = 5, min_seconds: float = 0.15) -> dict[str, float]:
    """Best and median float32 ``torch.mm`` GFLOP/s of n x n matrices with ``threads`` threads."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    try:
        g = torch.Generator().manual_seed(0)
        a = torch.randn(n, n, generator=g)
        b = torch.randn(n, n, generator=g)
        c = torch.empty(n, n)
        torch.mm(a, b, out=c)  # warm-up (thread pool, caches)
        t0 = time.perf_counter()
        torch.mm(a, b, out=c)
        one = max(time.perf_counter() - t0, 1e-6)
        reps = max(1, int(min_seconds / one))  # each timing lasts about min_seconds
        rates = []
        for _ in range(int(repeat)):
            t0 = time.perf_counter()
            for _ in range(reps):
                torch.mm(a, b, out=c)
            rates.append(2.0 * n ** 3 * reps / (time.perf_counter() - t0) / 1e9)
    finally:
        torch.set_num_threads(old)
    rates.sort()
    return {"gflops": float(rates[-1]), "gflops_median": float(rates[len(rates) // 2]), "threads": int(threads)}


def matmul_reference(repeat: int = 5, n: int = 1024) -> dict[str, Any]:
    """The ``machine_limit`` record: one-thread and all-thread dense matmul rates, now."""
    import torch

    cores = _cores()
    return {
        "what": f"torch.mm float32 {n}x{n}x{n}, best of {repeat} (gflops) and median",
        "threads_1": matmul_gflops(1, n, repeat),
        "threads_all": matmul_gflops(cores, n, repeat),
        "cores": cores,
        "load_average": list(os.getloadavg()),
        "torch": torch.__version__,
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def count_flops(fn) -> int:
    """FLOPs of ``fn()`` (forward and backward if it runs both) as torch's flop counter sees them."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        fn()
    return int(fc.get_total_flops())


def achieved(flops: float, seconds: float, ref: dict[str, Any], threads: int) -> dict[str, float]:
    """GFLOP/s of a step of ``flops`` taking ``seconds`` with ``threads`` threads, and its
    fraction of the one-thread and the all-thread matmul rate of ``ref`` (`matmul_reference`)
    and of the rate for the thread count it used (``fraction_of_limit``)."""
    rate = float(flops) / max(float(seconds), 1e-12) / 1e9
    one, every = ref["threads_1"]["gflops"], ref["threads_all"]["gflops"]
    limit = one if int(threads) <= 1 else every
    return {"flops_per_step": float(flops), "gflops_achieved": rate, "fraction_of_1thread": rate / one,
            "fraction_of_all_threads": rate / every, "fraction_of_limit": rate / limit}


def describe(ref: dict[str, Any]) -> str:
    return (f"dense matmul limit: {ref['threads_1']['gflops']:.1f} GFLOP/s with 1 thread, "
            f"{ref['threads_all']['gflops']:.1f} with {ref['cores']} (load {ref['load_average'][0]:.1f})")


if __name__ == "__main__":
    print(describe(matmul_reference()))
    sys.exit(0)
