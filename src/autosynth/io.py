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


def check_writable(path: str | os.PathLike, probe: bool = True) -> Path:
    """Raise `InputError` early if ``path`` cannot be created (before any long work).

    ``probe``: also create (and remove) a hidden file in the folder, as the atomic writers'
    temporary file will be: permission bits say nothing for root, nor for ``/proc``, a
    read-only mount or a full quota."""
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
    if probe:
        remove_stale_temps(p)
        _probe(parent, f".{p.name}.probe-", f"output folder {parent}", p)
    return p


def _probe(folder: Path, prefix: str, what: str, path: Path) -> None:
    """Create and remove a file in ``folder``: `InputError` naming ``path`` when that fails
    (permission bits say nothing for root or ``/proc``)."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=prefix, dir=folder)
    except OSError as e:
        raise InputError(f"cannot write in {what}: {e.strerror}", path) from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(tmp)


def check_folder_writable(folder: str | os.PathLike, option: str = "--out") -> Path:
    """Raise `InputError` early if the output folder ``folder`` could not be created or
    written, creating nothing: its nearest existing ancestor must be a folder in which a
    file can be created (probed: permission bits say nothing for root or ``/proc``)."""
    f = Path(folder)
    if f.exists() and not f.is_dir():
        raise InputError(f"{option} must be a folder, found a file", f)
    base = Path(os.path.abspath(f))
    while not base.exists():
        base = base.parent
    if not base.is_dir():
        raise InputError(f"cannot create {option} folder: {base} is a file", f)
    _probe(base, ".autosynth-probe-", str(base), f)
    return f


def check_new_output(path: str | os.PathLike, force: bool = False, option: str = "--out") -> Path:
    """`check_writable`, and refuse to replace an existing file unless ``force``."""
    p = check_writable(path)
    if p.exists() and not force:
        raise InputError(f"output file already exists; pass --force to replace it, or choose another {option}", p)
    return p


def same_path(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether ``a`` and ``b`` name one file: the same inode when both exist (a hard or
    symbolic link, ``./x`` and ``x``), else the same real path (symbolic links resolved)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def check_not_input(out: str | os.PathLike | None, inputs: dict[str, str | os.PathLike | None],
                    option: str = "--out") -> None:
    """Refuse (`InputError`, before any work) an output ``out`` that is also one of the
    ``inputs`` (option -> path; None entries skipped), compared as real files (`same_path`):
    writing it would destroy the input the command reads."""
    if out is None:
        return
    for what, path in inputs.items():
        if path is not None and same_path(out, path):
            raise InputError(f"{option} is the same file as {what}: writing it would overwrite that input; "
                             f"choose another {option}", Path(out))


def check_not_inside(folder: str | os.PathLike, inputs: dict[str, str | os.PathLike | None],
                     option: str = "--out") -> None:
    """Refuse (`InputError`) an output folder that is, or holds, one of the ``inputs`` (real
    paths): a command that replaces its folder whole would delete them."""
    root = os.path.realpath(folder)
    for what, path in inputs.items():
        if path is None:
            continue
        real = os.path.realpath(path)
        if real == root or real.startswith(root.rstrip(os.sep) + os.sep):
            raise InputError(f"{option} folder holds {what} ({path}): the folder is replaced or cleared, which would "
                             f"delete that input; choose another {option}", Path(folder))


def check_png_output(path: str | os.PathLike, option: str = "--out") -> Path:
    """Refuse an image output whose name does not end in ``.png`` (any case): the figures
    are written as PNG only, and PNG bytes under ``x.jpg`` or ``x.txt`` mislead."""
    p = Path(path)
    if p.suffix.lower() != ".png":
        raise InputError(f"{option} must end in .png (figures are written as PNG), got {p.name!r}", p)
    return p


def _host_tag() -> str:
    import hashlib
    import socket

    return hashlib.sha256(socket.gethostname().encode()).hexdigest()[:8]


def temp_prefix(dest: str | os.PathLike) -> str:
    """The name an atomic writer's temporary file of ``dest`` starts with:
    ``.NAME.tmp-PID-HOST-`` (HOST: 8 hex digits of the host name), so a file left by a
    killed writer (``kill -9``, a power cut) can be told from one being written."""
    return f".{Path(dest).name}.tmp-{os.getpid()}-{_host_tag()}-"


def remove_stale_temps(dest: str | os.PathLike) -> list[Path]:
    """Remove the temporary files of ``dest`` (`temp_prefix`) whose writer, on this host,
    is dead (killed before it could remove them); a live writer's are kept. Called by
    the up-front output checks (`check_writable`), so the next run cleans up."""
    d = Path(dest)
    parent = d.parent if str(d.parent) else Path(".")
    head, host = f".{d.name}.tmp-", _host_tag()
    removed = []
    try:
        entries = [e for e in os.scandir(parent) if e.name.startswith(head)]
    except OSError:
        return removed
    for e in entries:
        m = re.match(r"(\d+)-([0-9a-f]{8})-", e.name[len(head):])
        if not m or m.group(2) != host or not e.is_file(follow_symlinks=False):
            continue
        pid = int(m.group(1))
        if pid == os.getpid() or _pid_alive(pid):
            continue
        with contextlib.suppress(OSError):
            os.unlink(e.path)
            removed.append(Path(e.path))
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's process (PermissionError), or cannot tell: keep its file
        return True
    return True


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success fsync and rename it into place.

    On an exception the temporary file is removed and ``path`` is left untouched.
    """
    dest = check_writable(path, probe=False)  # the temporary file below is the probe
    fd, tmp = tempfile.mkstemp(
        prefix=temp_prefix(dest), suffix=suffix if suffix is not None else ".tmp", dir=dest.parent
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
    except BaseException as e:
        with contextlib.suppress(OSError):
            tmp_path.unlink()
        if isinstance(e, OSError) and e.errno is not None and str(dest) not in str(e):
            # a full disk or a quota: Python's text names no file (or only the temporary one);
            # OSError(errno, ...) is the same subclass again (ENOSPC: OSError, EACCES: PermissionError)
            raise OSError(e.errno, f"cannot write {dest}: {e.strerror or e}") from e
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


class DuplicateKeyError(ValueError):
    """A JSON object or YAML mapping that gives one key twice (the strict loaders refuse it:
    the last value would silently win)."""


def _unique_pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise DuplicateKeyError(f"key {k!r} is given twice in one object (which value is meant?)")
        out[k] = v
    return out


def loads_json(text: str) -> Any:
    """``json.loads`` that refuses an object giving one key twice (`DuplicateKeyError`)."""
    return json.loads(text, object_pairs_hook=_unique_pairs)


def _json_problem(e: Exception) -> str:
    if isinstance(e, json.JSONDecodeError):
        return f" (line {e.lineno}, column {e.colno}: {e.msg})"
    return f": {e}"


def read_json(path: str | os.PathLike, what: str = "JSON file") -> Any:
    """Read a JSON file strictly (`loads_json`: a key given twice is refused), raising
    `InputError` naming the file when missing or malformed. Every JSON file a command reads
    from the user (policies, BOP annotations, run files) goes through here."""
    # a byte-order mark (Windows editors write one) is not JSON: utf-8-sig drops it
    return parse_file(path, what, loads_json, (json.JSONDecodeError, DuplicateKeyError), _json_problem,
                      encoding="utf-8-sig")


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
