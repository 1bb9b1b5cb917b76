"""What the tests share besides fixtures: the real data files, and the command line run in a
subprocess (`run_cli`) or in this process (`run_main`, `run_here`)."""

from __future__ import annotations

import os
import subprocess
import sys

from autosynth.paths import shared_data_dir

DATA = shared_data_dir()
BUNNY = DATA / "stanford_bunny" / "bun_zipper.ply"
BUNNY_SMALL = DATA / "stanford_bunny" / "bun_zipper_res3.ply"


def run_cli(*args: str, cwd: str | os.PathLike | None = None, timeout: float = 600, env=None):
    """Run the real `autosynth` console entry point in a subprocess."""
    e = dict(os.environ)
    e.pop("AUTOSYNTH_DEBUG", None)
    if env:
        e.update(env)
    return subprocess.run(
        [sys.executable, "-m", "autosynth", *args],
        cwd=cwd, capture_output=True, text=True, timeout=timeout, env=e,
    )


def run_main(*args: str) -> int:
    """The same entry point as `run_cli`, in this process (no interpreter start, no torch
    import: seconds less per call); returns the exit status, output goes to capsys.
    For the refusals and error paths: each test keeps at least one real subprocess."""
    import torch

    from autosynth.cli import main

    threads = torch.get_num_threads()  # a command's `threads` setting must not outlive it
    try:
        main(list(args))
        return 0
    except SystemExit as e:
        return int(e.code or 0)
    finally:
        torch.set_num_threads(threads)


def run_here(capsys, *args: str) -> subprocess.CompletedProcess:
    """`run_main` with the output read from ``capsys``, shaped like `run_cli`'s result."""
    capsys.readouterr()
    code = run_main(*args)
    out = capsys.readouterr()
    return subprocess.CompletedProcess(["autosynth", *args], code, out.out, out.err)
