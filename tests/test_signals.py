"""SIGINT and SIGTERM stop `autosynth search` at any moment: finished trials recorded,
outputs written, exit 130 / 143, no leaked-semaphore warning, no traceback."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from autosynth.search.journal import read_journal
from tests.cli.test_search import search_args


def _start(args, ignore_sigint: bool = False):
    """The search in its own session; ``ignore_sigint`` starts it the way a shell script's
    ``cmd &`` does (SIGINT ignored, inherited through exec)."""
    env = dict(os.environ)
    env.pop("AUTOSYNTH_DEBUG", None)

    def pre():
        signal.signal(signal.SIGINT, signal.SIG_IGN if ignore_sigint else signal.SIG_DFL)

    return subprocess.Popen([sys.executable, "-m", "autosynth", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, preexec_fn=pre, start_new_session=True)


def _wait_records(out, n, p, timeout=120):
    deadline = time.time() + timeout
    while time.time() < deadline and p.poll() is None:
        j = out / "journal.jsonl"
        if j.exists() and len(read_journal(j).records) >= n:
            return
        time.sleep(0.05)


def _finish(p, timeout=60):
    try:
        return p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:  # the signal was lost: stop it, then fail
        os.killpg(p.pid, signal.SIGKILL)
        out, err = p.communicate()
        pytest.fail(f"the search ignored the signal and kept running\n{err[-2000:]}")


@pytest.mark.slow
@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_after_some_trials_records_them_and_writes_outputs(tmp_path, sig, code):
    out = tmp_path / "run"
    p = _start(search_args(out, executor="local", workers=2, trials=60, work=2_000_000))
    _wait_records(out, 2, p)
    os.kill(p.pid, sig)  # the search process alone (as `kill PID`, systemd or a batch scheduler)
    _, err = _finish(p)
    assert p.returncode == code, err[-3000:]
    recs = read_journal(out / "journal.jsonl").records
    assert 2 <= len(recs) < 60 and all(r["status"] == "ok" for r in recs)
    assert (out / "best_policy.json").exists() and (out / "search.png").exists()
    assert "leaked" not in err and "Traceback" not in err, err[-3000:]


@pytest.mark.slow
def test_sigterm_to_the_process_group_is_handled_too(tmp_path):
    out = tmp_path / "run"
    p = _start(search_args(out, executor="local", workers=2, trials=60, work=2_000_000))
    _wait_records(out, 2, p)
    os.killpg(p.pid, signal.SIGTERM)  # the search and its workers at once
    _, err = _finish(p)
    assert p.returncode == 143, err[-3000:]
    assert (out / "best_policy.json").exists()
    assert "leaked" not in err and "Traceback" not in err, err[-3000:]


@pytest.mark.slow
def test_early_sigint_works_when_started_with_sigint_ignored(tmp_path):
    # before the first trial ends; started like `autosynth search ... &` from a script
    out = tmp_path / "run"
    p = _start(search_args(out, executor="local", workers=2, trials=60, work=20_000_000), ignore_sigint=True)
    deadline = time.time() + 60
    while not (out / "run.json").exists() and time.time() < deadline and p.poll() is None:
        time.sleep(0.05)
    time.sleep(0.5)
    assert p.poll() is None
    os.killpg(p.pid, signal.SIGINT)
    _, err = _finish(p)
    assert p.returncode == 130, err[-3000:]
    assert "interrupted" in err and "Traceback" not in err, err[-3000:]


class _SlowItems:
    """A dataset whose worker is busy when the signal lands (module level: picklable)."""

    def __len__(self):
        return 10_000

    def __getitem__(self, i):
        time.sleep(0.02)
        return i


@pytest.mark.parametrize("quiet", [True, False])
def test_training_dataloader_worker_ends_cleanly_on_sigterm(quiet):
    """The training DataLoader's worker_init_fn turns SIGTERM into torch's quiet worker exit
    (exit code 0). Without it a worker killed by a group SIGTERM exits by signal (-15) and
    the main process may report `DataLoader worker ... killed by signal` (exit 1) instead of
    the interruption (143). The second case shows what the test tells apart."""
    import torch

    from autosynth.registration.learned.train import _worker_quiet_sigterm

    loader = torch.utils.data.DataLoader(_SlowItems(), batch_size=1, num_workers=1,
                                         worker_init_fn=_worker_quiet_sigterm if quiet else None)
    it = iter(loader)
    next(it)
    (worker,) = it._workers  # torch's worker processes (multiprocessing.Process)
    # from another process, as `kill -- -PGID` or a scheduler sends it: torch's own worker
    # handler exits quietly only on a SIGTERM from the worker's parent
    errors = []
    try:
        subprocess.run(["kill", "-TERM", str(worker.pid)], check=True)
        worker.join(timeout=30)
    except RuntimeError as e:  # torch's SIGCHLD handler in this process: a worker died by a signal
        errors.append(str(e))
        worker.join(timeout=30)
    assert worker.exitcode == (0 if quiet else -signal.SIGTERM)
    assert not errors if quiet else all("killed by signal" in e for e in errors)
    del it
