"""``python -m autosynth``: the signal handling first (standard library only), then the CLI.

A SIGINT or SIGTERM while typer and the command modules import exits 130 / 143 with one
line (`autosynth._signals`), never a traceback or a lost signal.
"""

from . import _signals


def _stopped() -> int:
    import sys

    print("terminated" if _signals.terminated else "interrupted", file=sys.stderr)
    return 143 if _signals.terminated else 130


def run() -> int:
    """The console script (``autosynth``) and ``python -m autosynth``."""
    _signals.install()
    try:
        with _signals.deferred():  # a signal while the CLI imports is raised here, once it has
            from .cli import main
        return main()
    except KeyboardInterrupt:  # before the CLI's own handling exists, or after it ended
        return _stopped()


if __name__ == "__main__":
    raise SystemExit(run())
