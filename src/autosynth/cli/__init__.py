"""The ``autosynth`` command line: a thin layer over the library.

Each command lives in its own module of this package and registers itself on `app`.
Exit status: 0 on success, 2 for bad input (`InputError`, usage errors), 1 for anything
else, 130 when interrupted (SIGINT, Ctrl-C), 143 when terminated (SIGTERM). Both signals
unwind the command the same way (a `KeyboardInterrupt`), so what a command does on
Ctrl-C (a search records its finished trials and writes its outputs) it also does on
SIGTERM. Set ``AUTOSYNTH_DEBUG=1`` for full tracebacks.
"""

from __future__ import annotations

import importlib
import os
import sys

import typer

from .. import __version__, _signals
from ..errors import InputError

app = typer.Typer(
    name="autosynth",
    help="AutoSynth: search procedural 3D datasets that best train point-cloud registration networks.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

def _version(value: bool) -> None:
    if value:
        typer.echo(f"autosynth {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
) -> None:
    """AutoSynth: search procedural 3D datasets that best train point-cloud registration networks."""


# Command modules, in the order shown by --help. Each defines its command on `app`.
COMMAND_MODULES = (
    "generate",  # D_syn(P) from a policy
    "show",  # gallery of a dataset or policy
    "fitness",  # one surrogate trial
    "search",  # Algorithm 1
    "status",  # progress of a search run
    "train",  # BPNet / IDAM training
    "register",  # one pair with any method
    "evaluate",  # BOP evaluation, and render-bop
    "pipeline",  # the whole method end to end
)

_loaded = False


def _load_commands() -> None:
    global _loaded
    if not _loaded:
        with _signals.deferred():  # a signal meanwhile is raised once they are loaded (not inside a C module's init)
            for name in COMMAND_MODULES:
                importlib.import_module(f"{__name__}.{name}")
        _loaded = True


def _exception_classes(name: str) -> tuple[type[BaseException], ...]:
    """Every class called ``name`` among click's exceptions and typer's own copies of them.

    typer >= 0.17 ships its own copy of click (``typer._click``): its parser raises
    ``typer._click.exceptions.UsageError``, which is not click's, so catching only
    ``click.exceptions.UsageError`` let an unknown option or a missing argument fall
    through to the generic handler (exit 1 instead of the contract's 2).
    """
    found: list[type[BaseException]] = []
    for mod_name in ("click.exceptions", "typer._click.exceptions", "typer.exceptions"):
        try:
            mod = importlib.import_module(mod_name)
        except ImportError:  # pragma: no cover - a typer without its own click copy
            continue
        cls = getattr(mod, name, None)
        if isinstance(cls, type) and issubclass(cls, BaseException) and cls not in found:
            found.append(cls)
    return tuple(found)


_USAGE_ERRORS = _exception_classes("UsageError")
_EXITS = _exception_classes("Exit")
_ABORTS = _exception_classes("Abort")
_CLICK_ERRORS = _exception_classes("ClickException")

def install_signal_handlers() -> dict:
    """`autosynth._signals.install` (SIGTERM -> exit 143, SIGINT -> exit 130, also when started
    with SIGINT ignored; heavy imports defer them). Returns what was there before."""
    return _signals.install()


def _restore_signal_handlers(old: dict) -> None:
    _signals.restore(old)


def _interrupted_exit() -> None:
    if _signals.terminated:
        typer.echo("terminated", err=True)
        sys.exit(143)
    typer.echo("interrupted", err=True)
    sys.exit(130)


def main(argv: list[str] | None = None) -> int:
    """Console-script entry point."""
    old_handlers = install_signal_handlers()
    try:
        return _main(argv)
    finally:  # a caller in the same process (tests, notebooks) gets its own handlers back
        _restore_signal_handlers(old_handlers)


def _main(argv: list[str] | None) -> int:
    debug = os.environ.get("AUTOSYNTH_DEBUG", "") not in ("", "0")
    try:
        _load_commands()  # inside the handling: a signal while the command modules import exits 130 / 143 too
        rv = app(args=argv, prog_name="autosynth", standalone_mode=False)
        if _signals.signalled():  # a library swallowed the signal's KeyboardInterrupt: still the signal
            _interrupted_exit()
        # typer (non-standalone) *returns* the code of typer.Exit and of Ctrl-C (130)
        if isinstance(rv, int) and not isinstance(rv, bool) and rv != 0:
            if rv == 130:
                _interrupted_exit()
            sys.exit(rv)
    except InputError as e:
        if _signals.signalled():  # see below: an error made of a signal's unwinding is still the signal
            _interrupted_exit()
        if debug:
            raise
        typer.echo(f"error: {e}", err=True)
        sys.exit(2)
    except _USAGE_ERRORS as e:  # unknown option or command, missing argument: exit 2
        e.show()
        sys.exit(2)
    except _EXITS as e:
        sys.exit(e.exit_code)
    except (*_ABORTS, KeyboardInterrupt):
        _interrupted_exit()
    except _CLICK_ERRORS as e:
        e.show()
        sys.exit(e.exit_code)
    except Exception as e:  # a bug or an environment failure
        if _signals.signalled():
            # the signal's KeyboardInterrupt was turned into another error on its way out: a C
            # extension's module init (pybind11, e.g. Open3D's) reports any exception raised
            # while it imports as "ImportError: initialization failed". Still exit 143 (130).
            _interrupted_exit()
        if debug:
            raise
        typer.echo(f"error: {type(e).__name__}: {e}", err=True)
        typer.echo("(set AUTOSYNTH_DEBUG=1 for the traceback)", err=True)
        sys.exit(1)
    return 0
