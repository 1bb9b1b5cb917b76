"""The search journal: ``journal.jsonl``, one JSON object per finished trial.

It is the source of truth of a run: every trial is appended (one ``os.write`` of one
line, then fsync) before the search moves on, and ``--resume`` replays it. Keys of a
record (DESIGN.md requires the first five):

``trial`` (int, unique), ``parent`` (trial number or null), ``policy`` (op -> label),
``fitness`` (float, null when failed), ``status`` (``ok`` | ``failed``), ``kind``
(``init`` | ``child`` | ``reeval`` | ``random`` | ``promote``), ``labels`` (list of 11 ints),
``removed``/``tournament``/``member`` (what Algorithm 1 did), ``seed`` (of the attempt
that produced the result), ``error`` (last error or null), ``attempts`` (one entry per
failed attempt: error, seed, seconds, worker), ``seconds``, ``started``, ``finished``
(UTC ISO times), ``worker`` (host:pid), ``result`` (other keys the fitness returned).
With a rung schedule (``search.rungs``) also ``rung`` and ``iterations`` (the training
budget of that evaluation); a ``promote`` record is member ``member`` trained on to
``rung``, continued from its checkpoint, and has the member's seed.

Reading: a last line that is cut off or unparsable (a run killed while writing) is
dropped with a warning; any other bad line is an `InputError` naming the line.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..io import dumps_json

JOURNAL_NAME = "journal.jsonl"
STATUSES = ("ok", "failed")
KINDS = ("init", "child", "reeval", "random", "promote")
#: fields that depend on timing or on the machine, not on the seed
VOLATILE = ("seconds", "started", "finished", "worker", "attempts", "result", "error")


@dataclass
class JournalRead:
    records: list[dict[str, Any]]
    dropped_tail: str | None = None  # the cut-off last line, if any
    good_bytes: int = 0  # length of the valid prefix of the file
    warnings: list[str] = field(default_factory=list)


def _check_record(r: Any, where: str) -> dict[str, Any]:
    if not isinstance(r, dict):
        raise InputError(f"{where}: expected a JSON object, found {type(r).__name__}")
    for key in ("trial", "parent", "policy", "fitness", "status", "kind", "labels"):
        if key not in r:
            raise InputError(f"{where}: missing key {key!r}")
    t = r["trial"]
    if not isinstance(t, int) or isinstance(t, bool) or t < 0:
        raise InputError(f"{where}: 'trial' must be a non-negative integer, got {t!r}")
    if r["parent"] is not None and not isinstance(r["parent"], int):
        raise InputError(f"{where}: 'parent' must be an integer or null, got {r['parent']!r}")
    if r["status"] not in STATUSES:
        raise InputError(f"{where}: 'status' must be one of {', '.join(STATUSES)}, got {r['status']!r}")
    if r["kind"] not in KINDS:
        raise InputError(f"{where}: 'kind' must be one of {', '.join(KINDS)}, got {r['kind']!r}")
    fit = r["fitness"]
    if fit is not None and (not isinstance(fit, (int, float)) or isinstance(fit, bool) or not math.isfinite(fit)):
        raise InputError(f"{where}: 'fitness' must be a finite number or null, got {fit!r}")
    if (fit is None) != (r["status"] == "failed"):
        raise InputError(f"{where}: status {r['status']!r} does not match fitness {fit!r}")
    if not isinstance(r["policy"], dict):
        raise InputError(f"{where}: 'policy' must be an object mapping operations to labels")
    labels = r["labels"]
    if not isinstance(labels, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in labels):
        raise InputError(f"{where}: 'labels' must be a list of integers, got {labels!r}")
    return r


def read_journal(path: str | os.PathLike) -> JournalRead:
    """Parse and validate ``journal.jsonl``; a cut-off last line is dropped, not an error."""
    p = Path(path)
    if not p.exists():
        return JournalRead([])
    try:
        data = p.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read journal: {e.strerror}", p) from None
    out = JournalRead([])
    pos = 0
    lineno = 0
    seen: dict[int, int] = {}
    while pos < len(data):
        end = data.find(b"\n", pos)
        last = end == -1 or data[end + 1:].strip() == b""
        chunk = data[pos:] if end == -1 else data[pos:end]
        lineno += 1
        nxt = len(data) if end == -1 else end + 1
        if chunk.strip() == b"":
            if end == -1:
                break
            pos = nxt
            out.good_bytes = pos
            continue
        try:
            rec = json.loads(chunk.decode("utf-8"))
            if end == -1:
                raise ValueError("line not terminated")
            _check_record(rec, f"{p}: line {lineno}")
        except (ValueError, UnicodeDecodeError, InputError, RecursionError) as e:
            if last and not isinstance(e, InputError):
                out.dropped_tail = chunk.decode("utf-8", "replace")
                out.warnings.append(f"{p}: line {lineno} is cut off (run killed while writing); ignored")
                break
            if isinstance(e, InputError):
                raise
            raise InputError(f"line {lineno}: corrupt journal line ({e}); "
                             f"only a cut-off last line is tolerated", p) from None
        t = rec["trial"]
        if t in seen:
            raise InputError(f"line {lineno}: trial {t} already recorded on line {seen[t]}", p)
        seen[t] = lineno
        out.records.append(rec)
        pos = nxt
        out.good_bytes = pos
    return out


class Journal:
    """Append-only writer: `append` returns after the line is on disk (fsync)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd: int | None = None

    def open(self, good_bytes: int | None = None) -> Journal:
        """Open for appending; with ``good_bytes``, first cut the file to that length
        (removes a cut-off last line left by a killed run)."""
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o666)  # umask applies
        if good_bytes is not None and os.fstat(fd).st_size > good_bytes:
            os.ftruncate(fd, good_bytes)
            os.fsync(fd)
        self._fd = fd
        return self

    def append(self, record: dict[str, Any]) -> None:
        if self._fd is None:
            self.open()
        line = (dumps_json(record, indent=None) + "\n").encode("utf-8")
        n = os.write(self._fd, line)
        while n < len(line):  # os.write may be partial on some file systems
            n += os.write(self._fd, line[n:])
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> Journal:
        return self if self._fd is not None else self.open()

    def __exit__(self, *exc) -> None:
        self.close()


def deterministic_view(records: Iterable[dict[str, Any]], sort: bool = True) -> list[dict[str, Any]]:
    """Records without the timing/machine fields (what a seed determines), by trial
    number when ``sort`` (else in journal order)."""
    out = [{k: v for k, v in r.items() if k not in VOLATILE} for r in records]
    return sorted(out, key=lambda r: r["trial"]) if sort else out
