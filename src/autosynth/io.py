"""Atomic, provenance-carrying writes and strict JSON reading.

Every artefact is written to a temporary file in the destination folder, fsynced and
renamed into place, so a crash never leaves a half-written file that looks complete.
Its mode follows the process umask like any other tool's output (0644 under the usual
umask 022), not the 0600 of the temporary file.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import re
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from . import __version__
from .errors import InputError
from .paths import REPO_ROOT


def check_writable(path: str | os.PathLike) -> Path:
    """Raise `InputError` early if ``path`` cannot be created (before any long work)."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"cannot create output folder {parent}: {e.strerror}", p) from None
    if not os.access(parent, os.W_OK):
        raise InputError(f"output folder {parent} is not writable", p)
    if p.is_dir():
        raise InputError("output path is a folder, expected a file", p)
    return p


def check_new_output(path: str | os.PathLike, force: bool = False, option: str = "--out") -> Path:
    """`check_writable`, and refuse to replace an existing file unless ``force``."""
    p = check_writable(path)
    if p.exists() and not force:
        raise InputError(f"output file already exists; pass --force to replace it, or choose another {option}", p)
    return p


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success fsync and rename it into place.

    On an exception the temporary file is removed and ``path`` is left untouched.
    """
    dest = check_writable(path)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{dest.name}.", suffix=suffix if suffix is not None else ".tmp", dir=dest.parent
    )
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as fh:
            os.fchmod(fh.fileno(), 0o666 & ~current_umask())
            os.fsync(fh.fileno())
        os.replace(tmp_path, dest)
        _fsync_dir(dest.parent)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp_path.unlink()
        raise


def current_umask() -> int:
    """The process umask, read without changing it (Linux ``/proc``; else set and restore)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # pragma: no cover - systems without /proc
    os.umask(mask)
    return mask


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "to_dict"):
        return o.to_dict()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _sanitize(o: Any) -> Any:
    """Replace non-finite floats by None so the output is strict JSON."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _sanitize(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_sanitize(v) for v in o]
    return o


def dumps_json(obj: Any, indent: int | None = 2) -> str:
    """Strict JSON text (NaN/inf become null, NumPy types converted)."""
    plain = json.loads(json.dumps(obj, default=_json_default, allow_nan=True))
    return json.dumps(_sanitize(plain), indent=indent, sort_keys=False, allow_nan=False)


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> Path:
    """Atomically write ``obj`` as strict JSON to ``path``."""
    text = dumps_json(obj, indent=indent) + "\n"
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


#: an absolute POSIX path standing alone or inside a text ("median trial of /tmp/run/search"):
#: a "/" that starts a word, followed by path characters (URLs' "//" and ratios such as "1/2" do not match)
_ABS_PATH = re.compile(r"(?<![\w.~/-])/(?:[^\s/'\"(),;:=]+/)*[^\s/'\"(),;:=]+/?")


def relative_paths(obj: Any, root: str | os.PathLike | None = None) -> Any:
    """A copy of a JSON-able ``obj`` where every absolute path is written relative to ``root``.

    Strings are rewritten wherever they occur (values, keys, lists; a path inside a longer
    text too), so a result file says ``benchmarks/results/x.json`` or
    ``../shared/data/bunny.ply`` instead of this machine's absolute paths. ``root``: the
    repository root by default (`autosynth.paths.REPO_ROOT`).
    """
    if root is None:
        root = REPO_ROOT
    base = os.path.abspath(root)

    def rel(m: re.Match) -> str:
        return os.path.relpath(m.group(0), base) + ("/" if m.group(0).endswith("/") else "")

    def walk(x: Any) -> Any:
        if isinstance(x, str):
            return _ABS_PATH.sub(rel, x)
        if isinstance(x, os.PathLike):
            return walk(os.fspath(x))
        if isinstance(x, dict):
            return {walk(k): walk(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [walk(v) for v in x]
        return x

    return walk(obj)


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Atomically write a text file."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes (read in 1 MiB chunks)."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def parse_file(path: str | os.PathLike, what: str, parse: Callable[[str], Any],
               errors: tuple[type[Exception], ...] = (), explain: Callable[[Exception], str] = lambda e: f": {e}",
               encoding: str | None = None) -> Any:
    """``parse(text)`` of the text file at ``path``, with one `InputError` naming the file for
    each way opening it fails: ``"{what} not found"``, ``"{what} expected, found a folder"``,
    ``"cannot read {what}: ..."`` (``encoding`` None = the locale's), and, when ``parse``
    raises one of ``errors``, ``"malformed {what}"`` + ``explain(error)`` (``": message"``
    by default), or ``"malformed {what}: nested too deeply to read"`` when it recurses too
    deep."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} not found", p)
    if p.is_dir():
        raise InputError(f"{what} expected, found a folder", p)
    try:
        text = p.read_text(encoding=encoding)
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read {what}: {e}", p) from None
    try:
        return parse(text)
    except errors as e:
        raise InputError(f"malformed {what}{explain(e)}", p) from None
    except RecursionError:  # e.g. 10,000 nested arrays: the decoders recurse per level
        raise InputError(f"malformed {what}: nested too deeply to read", p) from None


def read_json(path: str | os.PathLike, what: str = "JSON file") -> Any:
    """Read a JSON file, raising `InputError` naming the file when missing or malformed."""
    # a byte-order mark (Windows editors write one) is not JSON: utf-8-sig drops it
    return parse_file(path, what, json.loads, (json.JSONDecodeError,),
                      lambda e: f" (line {e.lineno}, column {e.colno}: {e.msg})", encoding="utf-8-sig")


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """A version of the code that changes with the code: ``git`` short commit of the checkout
    this package runs from, with ``+dirty`` when tracked files differ from that commit (e.g.
    ``1f05ff0+dirty``); the package version (``0.1.0``) when it does not run from a git
    checkout (a wheel) or git is unavailable. Read once per process."""
    import subprocess

    pkg = Path(__file__).resolve().parent

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(pkg), *args], capture_output=True, text=True, timeout=5,
                              check=True).stdout.strip()

    try:
        top = Path(git("rev-parse", "--show-toplevel")).resolve()
        if not (top / "src" / "autosynth").resolve() == pkg:  # a git repository around an installed copy
            return __version__
        commit = git("rev-parse", "--short", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError, ValueError):
        return __version__
    return commit + ("+dirty" if dirty else "") if commit else __version__


def provenance(**extra: Any) -> dict[str, Any]:
    """Metadata every artefact carries: package version, code version (`code_version`: the
    git commit of a checkout), time, host, plus ``extra``."""
    import datetime
    import platform

    info = {
        "autosynth_version": __version__,
        "code_version": code_version(),
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "host": platform.node(),
        "python": platform.python_version(),
    }
    info.update(extra)
    return info
