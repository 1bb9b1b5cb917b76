"""One shape check for the whole package: named dimensions, expected vs actual.

Public functions that take arrays or tensors state the layout they expect at the top::

    dims = check_shape(src, "B N 3", "src")
    check_shape(tgt, "B M 3", "tgt", dims)     # B must match src's B

A pattern is a space-separated list of dimensions: an integer is a fixed size, a name
binds the size it first meets (and must agree wherever the same name appears again,
across calls that share ``dims``), ``*`` takes any size and ``...`` any number of
leading dimensions (at the start only). A mismatch raises `ShapeError`, whose message
names the argument, the pattern, the actual shape and the first offending dimension.

Works for anything with a ``.shape`` (NumPy arrays, torch tensors) and for nested
sequences (through ``numpy.shape``).
"""

from __future__ import annotations

from collections.abc import MutableMapping
from typing import Any

import numpy as np

from .errors import InputError


class ShapeError(InputError):
    """An array or tensor whose shape does not fit what the function expects.

    A subclass of `InputError` (itself a `ValueError`), so the command line reports it
    as bad input and callers that catch either keep working.
    """


def _shape_of(x: Any) -> tuple[int, ...]:
    shape = getattr(x, "shape", None)
    if shape is None:
        try:
            shape = np.shape(x)
        except ValueError as e:  # ragged nested sequence
            raise ShapeError(f"not an array: {str(e).splitlines()[0]}") from None
    return tuple(int(s) for s in shape)


def check_shape(x: Any, pattern: str, name: str = "input", dims: MutableMapping[str, int] | None = None) -> dict[str, int]:
    """Check ``x`` against ``pattern``; return the named sizes (``dims`` updated in place).

    >>> check_shape(np.zeros((2, 5, 3)), "B N 3", "src")
    {'B': 2, 'N': 5}
    """
    tokens = pattern.split()
    out: MutableMapping[str, int] = {} if dims is None else dims
    shape = _shape_of(x)
    lead = bool(tokens) and tokens[0] == "..."
    if "..." in tokens[1:]:
        raise ValueError(f"shape pattern {pattern!r}: '...' may only stand first")
    body = tokens[1:] if lead else tokens
    want = f"({', '.join(tokens)})"

    def fail(why: str) -> None:
        raise ShapeError(f"{name}: expected shape {want}, got {shape}: {why}")

    if (len(shape) < len(body)) if lead else (len(shape) != len(body)):
        fail(f"{len(shape)} dimensions instead of {'at least ' if lead else ''}{len(body)}")
    actual = shape[len(shape) - len(body):]
    for i, (tok, size) in enumerate(zip(body, actual, strict=True)):
        if tok == "*":
            continue
        if tok.lstrip("-").isdigit():
            if size != int(tok):
                fail(f"dimension {i + len(shape) - len(body)} is {size}, not {tok}")
            continue
        if tok in out and out[tok] != size:
            fail(f"{tok} = {size} here but {out[tok]} elsewhere")
        out[tok] = size
    return dict(out)
