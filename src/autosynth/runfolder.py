"""Run folders: one writer at a time, an ownership marker, reports replaced whole.

Every command that writes a folder (``search``, ``train``, ``evaluate``, ``pipeline``)
goes through this module:

* **Lock** (`RunLock`): ``PARENT/.NAME.lock`` beside the folder ``PARENT/NAME``, held
  with ``flock`` for the whole command and holding the writer's PID, host, command and
  start time (JSON). A second process asking for the same folder gets an `InputError`
  (exit 2) naming the holder's PID. The kernel releases the ``flock`` when its holder
  dies, so a lock file left by a killed process is recognised as stale (it can be
  locked but still names a PID); it is taken over only by a command that continues the
  folder (``--resume``), or by one that replaces the folder whole (``evaluate``), or under
  a lock this process holds on a folder above (a resumed pipeline's stages), or when the
  killed writer left no folder or an empty one (nothing to protect). The lock sits beside the folder, not inside it, so the folder
  itself can be renamed into place (`replace_folder`) while it is held.
* **Ownership marker** (``NAME/.autosynth-run.json``: ``command``, version, creation
  time): says which command made the folder. `check_owner` refuses a folder made by
  another command (a search ``--out`` pointed at a training run or at a report), and a
  non-empty folder that no autosynth command made. Folders from before the marker are
  recognised by their files (`folder_kind`).
* **Reports** (`staging_folder`, `replace_folder`): assembled in a temporary folder
  beside the target (``PARENT/.NAME.tmp-PID-XXXX``) and renamed into place at the end,
  so an interrupted, failed or repeated evaluation never leaves a mix of two reports,
  or a partial one.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import socket
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from .errors import InputError
from .io import (
    _fsync_dir,  # the one directory fsync of the atomic writers
    provenance,
    write_json,
)

MARKER = ".autosynth-run.json"
LOCK_SUFFIX = ".lock"

#: what each command's folder is called in messages
KINDS = {"search": "search run", "train": "training run", "evaluate": "evaluation report",
         "pipeline": "pipeline run"}

#: folders this process holds a lock on (resolved), innermost last
_HELD: list[Path] = []


def real_folder(folder: str | os.PathLike) -> Path:
    """The folder's real path: symbolic links resolved (in every component, the last one
    too), so ``s5`` and a link ``link_s5 -> s5`` are one folder, with one lock."""
    return Path(os.path.realpath(folder))


def lock_path(folder: str | os.PathLike) -> Path:
    """``PARENT/.NAME.lock`` of the folder ``PARENT/NAME``, on its real path (`real_folder`):
    every name of one folder (a symbolic link to it, ``a/../b``) gives the same lock."""
    f = real_folder(folder)
    return f.parent / f".{f.name}{LOCK_SUFFIX}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    except OSError:
        return False
    return True


def _read_holder(path: Path) -> dict:
    for _ in range(50):  # the holder writes its record right after it takes the lock
        try:
            text = path.read_text()
        except OSError:
            return {}
        if text.strip():
            try:
                rec = json.loads(text)
                return rec if isinstance(rec, dict) else {}
            except json.JSONDecodeError:
                pass
        time.sleep(0.01)
    return {}


def _describe(rec: dict) -> str:
    pid = rec.get("pid", "?")
    cmd = rec.get("command")
    since = rec.get("started")
    host = rec.get("host")
    extra = ", ".join(x for x in (f"autosynth {cmd}" if cmd else "", f"on {host}" if host else "",
                                  f"since {since}" if since else "") if x)
    return f"PID {pid}" + (f" ({extra})" if extra else "")


class RunLock:
    """The lock of one run folder (a context manager; see the module docstring).

    Args:
        folder: the run folder (need not exist; its parent is created).
        command: the command taking it (``search``, ``train``, ...), recorded in the lock.
        takeover: take over a stale lock (left by a killed process): ``--resume``, or a
            command that replaces the folder whole.
        option: the option that named the folder, for messages.
    """

    def __init__(self, folder: str | os.PathLike, command: str, takeover: bool = False, option: str = "--out"):
        self.folder = Path(folder)
        self.command, self.takeover, self.option = command, bool(takeover), option
        self.real = real_folder(folder)  # resolved once: the lock and `_HELD` use this name
        self.path = lock_path(folder)
        self._fd: int | None = None
        self.took_over: dict | None = None

    def _under_held(self) -> bool:
        me = self.real
        return any(h == me or h in me.parents for h in _HELD)

    def acquire(self) -> RunLock:
        import fcntl  # POSIX (the package's platform); imported here so the module imports anywhere

        parent = self.path.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise InputError(f"cannot create output folder {parent}: {e.strerror}", self.folder) from None
        if not os.access(parent, os.W_OK):
            raise InputError(f"output folder {parent} is not writable", self.folder)
        if self.folder.is_dir() and not os.access(self.folder, os.W_OK | os.X_OK):  # before any work starts
            raise InputError(f"{self.option} folder is not writable", self.folder)
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as e:
                raise InputError(f"cannot create the lock file {self.path}: {e.strerror}", self.folder) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                os.close(fd)
                if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise
                holder = _read_holder(self.path)
                raise InputError(f"run folder is in use by {_describe(holder)}: one writer at a time; wait for it "
                                 f"to finish or stop it (lock {self.path})", self.folder) from None
            try:  # the file we locked may have been removed by a holder that just finished
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            break
        old = _read_holder_fd(fd)
        # a stale lock guards nothing when its writer died before writing the folder
        nothing = not self.folder.is_dir() or not _contents(self.folder)
        if old.get("pid") is not None and not (self.takeover or nothing or self._under_held()):
            alive = old.get("host") == socket.gethostname() and _pid_alive(int(old["pid"]))
            os.close(fd)
            state = "held by a process that no longer holds it" if alive else "left by a killed process"
            raise InputError(f"run folder has a stale lock {state}: {_describe(old)}; pass --resume to take it "
                             f"over and continue the run, or choose another {self.option} (lock {self.path})",
                             self.folder)
        self.took_over = old or None
        rec = {"pid": os.getpid(), "host": socket.gethostname(), "command": self.command,
               "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "folder": str(self.folder)}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(rec) + "\n").encode(), 0)
        os.fsync(fd)
        self._fd = fd
        _HELD.append(self.real)
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(ValueError):
            _HELD.remove(self.real)
        with contextlib.suppress(OSError):
            self.path.unlink()  # still locked: a waiting process re-checks the inode and retries
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _read_holder_fd(fd: int) -> dict:
    try:
        data = os.pread(fd, 1 << 16, 0)
        rec = json.loads(data.decode()) if data.strip() else {}
    except (OSError, ValueError):
        return {}
    return rec if isinstance(rec, dict) else {}


# ----------------------------------------------------------------------------- ownership
def _is_own_file(name: str) -> bool:
    return name == MARKER


def folder_kind(folder: str | os.PathLike) -> str | None:
    """The command that made ``folder``: its marker's ``command``; for folders from before
    the marker, inferred from their files; None when absent, empty or unrecognised."""
    f = Path(folder)
    if not f.is_dir():
        return None
    m = f / MARKER
    if m.is_file():
        try:
            rec = json.loads(m.read_text())
            if isinstance(rec, dict) and isinstance(rec.get("command"), str):
                return rec["command"]
        except (OSError, ValueError):
            pass
    names = {p.name for p in f.iterdir()}
    if "pipeline.json" in names or "stages" in names:
        return "pipeline"
    if names & {"journal.jsonl", "best_policy.json", "run.json"}:
        return "search"
    if names & {"last.pt", "best.pt", "log.csv", "val_pairs.h5"} or (
            "metrics.json" in names and "summary.json" not in names):
        return "train"
    if names & {"summary.json", "report.json", "instances.csv", "table.md", "table.csv"}:
        return "evaluate"
    if "config.yaml" in names:
        try:
            first = (f / "config.yaml").read_text().splitlines()[:1]
        except (OSError, UnicodeDecodeError):
            first = []
        if first and "registration_training" in first[0]:
            return "train"
    return None


def _contents(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if not _is_own_file(p.name))


def check_owner(folder: str | os.PathLike, command: str, option: str = "--out") -> str | None:
    """Refuse ``folder`` unless it is absent, empty, or made by ``command``; returns its kind.

    `InputError` naming the folder, what made it, and what to do instead.
    """
    f = Path(folder)
    if f.exists() and not f.is_dir():
        raise InputError(f"{option} must be a folder ({KINDS.get(command, 'run folder')}), found a file", f)
    if not f.is_dir():
        return None
    if not os.access(f, os.W_OK | os.X_OK):
        raise InputError(f"{option} folder is not writable", f)
    kind = folder_kind(f)
    if kind is None:
        rest = _contents(f)
        if not rest:
            return None
        shown = ", ".join(rest[:5]) + (", ..." if len(rest) > 5 else "")
        raise InputError(f"{option} folder is not empty and was not made by autosynth {command} (it holds "
                         f"{shown}); choose another {option}", f)
    if kind != command:
        raise InputError(f"{option} folder is a {KINDS.get(kind, kind)} written by `autosynth {kind}`, not a "
                         f"{KINDS.get(command, command)}; choose another {option}", f)
    return kind


def write_marker(folder: str | os.PathLike, command: str) -> Path:
    """Write (atomically) the ownership marker of ``folder`` if it has none."""

    f = Path(folder)
    m = f / MARKER
    if not m.exists():
        write_json(m, {"command": command, "kind": KINDS.get(command, command), **provenance()})
    return m


@contextlib.contextmanager
def owned_folder(folder: str | os.PathLike, command: str, resume: bool = False, option: str = "--out",
                 takeover: bool | None = None) -> Iterator[RunLock]:
    """Lock ``folder`` and check its owner (in that order: the check sees no writer at work)."""
    with RunLock(folder, command, takeover=resume if takeover is None else takeover, option=option) as lk:
        check_owner(folder, command, option)
        yield lk


# ----------------------------------------------------------------------------- reports
def staging_folder(target: str | os.PathLike) -> Path:
    """A new empty temporary folder beside ``target`` (same file system: renamed into place)."""
    t = Path(os.path.abspath(target))
    t.parent.mkdir(parents=True, exist_ok=True)
    for old in [*t.parent.glob(f".{t.name}.tmp-*"), *t.parent.glob(f".{t.name}.old-*")]:  # a killed writer's (we hold the lock)
        shutil.rmtree(old, ignore_errors=True)
    return Path(tempfile.mkdtemp(prefix=f".{t.name}.tmp-{os.getpid()}-", dir=t.parent))


def replace_folder(staged: str | os.PathLike, target: str | os.PathLike) -> Path:
    """Rename the complete folder ``staged`` to ``target``, replacing what was there.

    The old folder is first renamed aside and removed after the new one is in place,
    so ``target`` holds either the old report or the new one, never a mix.
    """
    s, t = Path(staged), Path(target)
    aside = None
    if t.exists():
        aside = Path(tempfile.mkdtemp(prefix=f".{t.name}.old-{os.getpid()}-", dir=t.parent))
        os.rmdir(aside)
        os.replace(t, aside)
    try:
        os.replace(s, t)
    except BaseException:
        if aside is not None and not t.exists():
            os.replace(aside, t)
        raise
    _fsync_dir(t.parent)
    if aside is not None:
        shutil.rmtree(aside, ignore_errors=True)
    return t

