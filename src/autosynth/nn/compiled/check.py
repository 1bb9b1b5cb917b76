"""Whether an op runs its compiled CPU loops (`autosynth.nn.compiled`) on given tensors.

Every op with a compiled form asks here, so the rule is written once: the loops take
CPU tensors of float32 or float64, all of one dtype. An op's ``impl`` argument is
``auto`` (compiled when the tensors qualify, else torch), ``cpu`` (compiled, refused for
tensors that do not qualify) or ``torch`` (never compiled: the reference).
"""

from __future__ import annotations

import torch

#: the ``impl`` values every op with a compiled form accepts
IMPLS = ("auto", "cpu", "torch")


def compiled_ok(*tensors: torch.Tensor) -> bool:
    """Whether the compiled CPU loops take these tensors: all on the CPU, float32 or
    float64, one dtype."""
    first = tensors[0].dtype
    return all(t.device.type == "cpu" and t.dtype == first for t in tensors) and first in (torch.float32, torch.float64)


def use_compiled(what: str, impl: str, *tensors: torch.Tensor) -> bool:
    """Whether op ``what`` with ``impl`` (auto / cpu / torch) runs its compiled form on
    ``tensors``: ``cpu`` always (a `ValueError` for tensors the loops do not take),
    ``auto`` when they take them, ``torch`` never."""
    if impl not in IMPLS:
        raise ValueError(f"unknown {what} impl {impl!r}; valid: {', '.join(IMPLS)}")
    ok = compiled_ok(*tensors)
    if impl == "cpu" and not ok:
        got = ", ".join(f"{t.dtype} on {t.device}" for t in tensors)
        raise ValueError(f"{what}: impl='cpu' needs float32/float64 CPU tensors of one dtype, got {got}")
    return impl == "cpu" or (impl == "auto" and ok)
