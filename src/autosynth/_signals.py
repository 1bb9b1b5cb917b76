"""SIGINT / SIGTERM for the command line, installed before anything heavy is imported.

Standard library only, so `autosynth.__main__` installs it first thing, before typer and
the command modules load. Both signals unwind the command as a `KeyboardInterrupt` (what a
command does on Ctrl-C it also does on SIGTERM); the CLI exits 130 (SIGINT) or 143
(SIGTERM) with one line, no traceback (`autosynth.cli`).

Imports defer the signal: the CLI's own start-up (typer, the command modules) runs in a
`deferred` section, and so does every later import of a heavy package's module
(`DeferredImports`: trimesh, torch, Open3D, numba, h5py, SciPy, ...): a signal meanwhile is
only noted, and raised as soon as that import returns, in plain Python code. A `KeyboardInterrupt` raised inside such an import was lost: trimesh
imports its optional parts under ``except BaseException`` (the interrupt became a
placeholder and the command ran to its end, exit 0), and a C extension's module init
(pybind11, Open3D's) turns it into ``ImportError``. `signalled` also stays set, so the CLI
exits 130 / 143 even if some library swallowed the interrupt elsewhere.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import signal
import sys
import threading
from collections.abc import Iterator

#: packages whose modules defer a signal while they import (the top-level package and each
#: submodule: ``scipy.spatial`` may first load long after ``scipy``)
HEAVY = frozenset({"trimesh", "torch", "open3d", "numba", "h5py", "matplotlib", "scipy", "numpy", "manifold3d",
                   "rich", "sklearn", "cv2", "PIL", "llvmlite", "ray", "typer", "click"})

terminated = False  #: a SIGTERM arrived
interrupted = False  #: a SIGINT arrived
_defer = 0  #: depth of deferred sections
_pending = False  #: a signal arrived in a deferred section and is still to be raised


def signalled() -> bool:
    return terminated or interrupted


def _raise() -> None:
    raise KeyboardInterrupt("terminated (SIGTERM)") if terminated else KeyboardInterrupt


def _on_sigterm(signum, frame) -> None:
    """SIGTERM unwinds like Ctrl-C (cleanup and outputs run); later ones are only noted."""
    global terminated, _pending
    if terminated:
        return  # already unwinding: let the cleanup finish (a group kill may send several)
    terminated = True
    if _defer:
        _pending = True
        return
    _raise()


def _on_sigint(signum, frame) -> None:
    """SIGINT: `KeyboardInterrupt`, as Python's default handler, noted."""
    global interrupted, _pending
    interrupted = True
    if _defer:
        _pending = True
        return
    raise KeyboardInterrupt


_HANDLERS = {signal.SIGTERM: _on_sigterm, signal.SIGINT: _on_sigint}


def installed() -> bool:
    return all(signal.getsignal(s) is h for s, h in _HANDLERS.items())


def install() -> dict:
    """SIGTERM -> `KeyboardInterrupt` (exit 143), and SIGINT -> `KeyboardInterrupt` (exit
    130) even when this process was started with SIGINT ignored (``cmd &`` in a shell
    script does that), and heavy imports deferring them (`DeferredImports`). Returns what
    was there before, for `restore`. Installing again (the CLI's `main` after
    `autosynth.__main__`) keeps a signal already noted."""
    global terminated, interrupted, _pending, _defer
    if sys.platform == "win32" or threading.current_thread() is not threading.main_thread():  # pragma: no cover
        return {}
    old: dict = {"finder": _FINDER in sys.meta_path}
    if not installed():
        terminated = interrupted = _pending = False
        _defer = 0
    for sig, handler in _HANDLERS.items():
        old[sig] = signal.getsignal(sig)
        signal.signal(sig, handler)
    if _FINDER not in sys.meta_path:
        sys.meta_path.insert(0, _FINDER)
    return old


def restore(old: dict) -> None:
    """Put back what `install` found (a caller in the same process gets its own handlers)."""
    for sig, handler in old.items():
        if sig != "finder" and handler is not None:
            signal.signal(sig, handler)
    if "finder" in old and not old["finder"]:
        with contextlib.suppress(ValueError):
            sys.meta_path.remove(_FINDER)


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """A signal arriving inside is raised when the (outermost) section ends."""
    global _defer, _pending
    _defer += 1
    try:
        yield
    finally:
        _defer -= 1
        if not _defer and _pending:
            _pending = False
            _raise()  # replaces an exception made of the signal (pybind11's ImportError)


class DeferredImports(importlib.abc.MetaPathFinder):
    """First in ``sys.meta_path`` while the CLI runs: the import of a `HEAVY` package or of
    one of its modules runs in a `deferred` section (the spec comes from the other finders, unchanged; only its
    loader's ``exec_module`` is wrapped)."""

    _finding = False

    def find_spec(self, fullname, path, target=None):
        if fullname.partition(".")[0] not in HEAVY or self._finding or not installed():
            return None
        self._finding = True
        try:
            for finder in sys.meta_path:
                if finder is self or not hasattr(finder, "find_spec"):
                    continue
                spec = finder.find_spec(fullname, path, target)
                if spec is not None:
                    break
            else:
                return None
        finally:
            self._finding = False
        loader = spec.loader
        run = getattr(loader, "exec_module", None)
        if run is None or getattr(run, "_autosynth_deferred", False):
            return spec

        def exec_module(module, _run=run):
            with deferred():
                _run(module)

        exec_module._autosynth_deferred = True
        try:
            loader.exec_module = exec_module  # this module's own loader object (one per spec)
        except (AttributeError, TypeError):  # pragma: no cover - a loader that cannot be wrapped
            pass
        return spec


_FINDER = DeferredImports()
