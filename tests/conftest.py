"""Shared fixtures: the real data folder beside the checkout, temp dirs, CLI runner."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from autosynth.paths import shared_data_dir

DATA = shared_data_dir()

# `tests.support` (helpers such as the toy fitness ``tests.support.toy:fitness``) is imported
# by name in this process, in worker processes (forkserver, Ray) and in the CLI subprocesses:
# put the repository root on the path of all of them.
ROOT = str(Path(__file__).resolve().parents[1])
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
if ROOT not in os.environ.get("PYTHONPATH", "").split(os.pathsep):
    os.environ["PYTHONPATH"] = os.pathsep.join([ROOT, *filter(None, [os.environ.get("PYTHONPATH")])])
BUNNY = DATA / "stanford_bunny" / "bun_zipper.ply"
BUNNY_SMALL = DATA / "stanford_bunny" / "bun_zipper_res3.ply"


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not DATA.is_dir():
        pytest.fail(f"shared data folder not found at {DATA} (set AUTOSYNTH_DATA)")
    return DATA


@pytest.fixture(scope="session", autouse=True)
def _few_threads():
    # keep tests from oversubscribing the two cores: under pytest-xdist (`make test` runs two
    # workers) each worker's in-process torch work gets one thread
    import torch

    torch.set_num_threads(1 if os.environ.get("PYTEST_XDIST_WORKER") else min(2, torch.get_num_threads()))
    yield


#: the files whose tests take longest (end-to-end runs): collected first, so that with
#: `pytest -n 2 --dist loadfile` they start at once instead of forming the tail of the run
SLOW_FILES = ("test_pipeline.py", "test_cli_train.py", "test_bop_train.py", "test_bpnet_fast.py", "test_search_cli.py",
              "test_surrogate.py", "test_run_folders.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOW_FILES)}
    items.sort(key=lambda it: rank.get(Path(str(it.fspath)).name, len(SLOW_FILES)))  # stable: file order kept otherwise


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


# ---- evaluation: a tiny BOP dataset rendered from the real LM-O models ----------
@pytest.fixture(scope="session")
def bop_scenes(tmp_path_factory, data_dir):
    """A BOP root holding ``lmo``: 1 scene x 2 images, 320 x 240, exact depth, one occluder."""
    from autosynth.eval.render_bop import SceneOptions, named_camera, write_scenes
    from autosynth.geometry.sensor import NoiseModel

    root = tmp_path_factory.mktemp("bop")
    write_scenes(root, "lmo", data_dir / "bop_lmo" / "models", 1, 2, seed=3, noise=NoiseModel.none(),
                 camera=named_camera("lm", 0.5), options=SceneOptions(occluders=1, distance_m=(0.5, 0.7)))
    return root
