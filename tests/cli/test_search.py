"""`autosynth search` / `autosynth status` through real subprocesses: kill -9 and resume,
Ctrl-C, bad input (exit 2, nothing left behind). Repeated refusals of one test go through
the same entry point in-process (`conftest.run_main`) after a first real one."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from autosynth.search.journal import deterministic_view, read_journal
from tests.support.common import BUNNY_SMALL, run_cli, run_main

TOY = "tests.support.toy:fitness"


def search_args(out, *extra, trials=14, work=250_000, executor="serial", workers=1):
    return ["search", "--preset", "smoke", "--target", str(BUNNY_SMALL), "--fitness", TOY,
            "--set", f"search.toy.work={work}", "--trials", str(trials), "--population", "4",
            "--executor", executor, "--workers", str(workers), "--seed", "11", "--out", str(out), *extra]


def popen(args):
    env = dict(os.environ)
    env.pop("AUTOSYNTH_DEBUG", None)
    return subprocess.Popen([sys.executable, "-m", "autosynth", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)


def _lines(path):
    try:
        return path.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def kill_resume_cycles(out, args_fn, seed, cycles, total, trial_s=0.3):
    """Start, wait until 1-3 more trials are recorded, SIGKILL a random moment later (so
    the kill lands inside a trial or a write), resume; repeat until ``cycles`` kills or a
    complete journal (``total`` records: a kill while the last outputs are written leaves
    nothing for another cycle to do); then let it finish.
    Returns the journals seen after each kill."""
    g = np.random.default_rng(seed)
    seen = []
    first = True
    for _ in range(cycles):
        before = _lines(out / "journal.jsonl")
        p = popen(args_fn(out, *([] if first else ["--resume"])))
        first = False
        goal = before + int(g.integers(1, 4))
        deadline = time.time() + 120
        while p.poll() is None and _lines(out / "journal.jsonl") < goal and time.time() < deadline:
            time.sleep(0.02)
        time.sleep(float(g.uniform(0.0, trial_s)))
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)  # the search and its workers, at once
        p.communicate(timeout=60)
        if (out / "journal.jsonl").exists():
            seen.append(read_journal(out / "journal.jsonl").records)
        if p.returncode == 0 or (seen and len(seen[-1]) >= total):
            break
    done = run_cli(*args_fn(out, "--resume"), timeout=300)
    assert done.returncode == 0, done.stderr
    return seen


def assert_no_loss(seen, final):
    by_trial = {r["trial"]: r for r in final}
    assert len(by_trial) == len(final), "a trial is recorded twice"
    for journal in seen:
        for r in journal:
            assert by_trial[r["trial"]] == r, f"finished trial {r['trial']} lost or changed on resume"


@pytest.mark.slow
def test_kill9_serial_resume_gives_the_uninterrupted_journal(tmp_path):
    ref = run_cli(*search_args(tmp_path / "ref"), timeout=300)
    assert ref.returncode == 0, ref.stderr
    want = read_journal(tmp_path / "ref" / "journal.jsonl").records
    out = tmp_path / "killed"
    seen = kill_resume_cycles(out, search_args, seed=0, cycles=6, total=14)
    assert sum(0 < len(s) < 14 for s in seen) >= 3, "kills must land mid-run"
    lens = [len(s) for s in seen]  # every kill came after progress: the journal grew each cycle
    assert all(b > a for a, b in zip([0, *lens], lens)), lens
    final = read_journal(out / "journal.jsonl").records
    assert len(final) == 14
    assert deterministic_view(final, sort=False) == deterministic_view(want, sort=False)
    assert_no_loss(seen, final)
    best = json.loads((out / "best_policy.json").read_text())
    assert best["policy"] and best["fitness"] == min(r["fitness"] for r in want if r["fitness"] is not None)
    assert (out / "search.png").stat().st_size > 1000


@pytest.mark.slow
def test_kill9_local_two_workers_loses_and_duplicates_nothing(tmp_path):
    args = lambda out, *e: search_args(out, *e, executor="local", workers=2, trials=16)  # noqa: E731
    out = tmp_path / "run"
    seen = kill_resume_cycles(out, args, seed=1, cycles=5, total=16)
    # kills landed mid-run: after progress (the journal grew each cycle), before the end
    lens = [len(s) for s in seen]
    assert sum(0 < n < 16 for n in lens) >= 3 and all(b > a for a, b in zip([0, *lens], lens)), lens
    final = read_journal(out / "journal.jsonl").records
    assert sorted(r["trial"] for r in final) == list(range(16))
    assert sum(r["kind"] != "reeval" for r in final) == 16
    assert_no_loss(seen, final)
    assert all(r["status"] == "ok" for r in final)


@pytest.mark.slow
def test_ctrl_c_stops_cleanly_and_resume_finishes(tmp_path, capsys):
    out = tmp_path / "run"
    # trials long enough (about a second each) that the run cannot finish while `status` runs
    p = popen(search_args(out, executor="local", workers=2, trials=40, work=3_000_000))
    deadline = time.time() + 60
    while time.time() < deadline:
        if (out / "journal.jsonl").exists() and len(read_journal(out / "journal.jsonl").records) >= 3:
            break
        time.sleep(0.1)
    live = run_cli("status", str(out))
    assert live.returncode == 0 and "running" in live.stdout, live.stdout
    eta_row = [ln for ln in live.stdout.splitlines() if "ETA" in ln][0]
    assert any(ch.isdigit() for ch in eta_row), eta_row
    os.killpg(p.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole process group
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    recs = read_journal(out / "journal.jsonl").records
    assert 3 <= len(recs) < 40 and all(r["status"] == "ok" for r in recs), "Ctrl-C must not record failures"
    assert (out / "best_policy.json").exists()
    st = run_cli("status", str(out))
    assert st.returncode == 0 and "stopped" in st.stdout and f"{len(recs)}/40" in st.stdout
    code, err = _refused(capsys, *search_args(out, "--resume", executor="local", workers=2, trials=40, work=1000))
    # work is part of the config: a different value must be refused
    assert code == 2 and "search.toy.work: 3000000 -> 1000" in err


def test_search_and_status_end_to_end(tmp_path):
    out = tmp_path / "run"
    r = run_cli(*search_args(out, work=1000, executor="local", workers=2, trials=10))
    assert r.returncode == 0, r.stderr
    assert "best fitness" in r.stdout
    for name in ("journal.jsonl", "config.yaml", "best_policy.json", "search.png", "gallery.png", "run.json"):
        assert (out / name).exists(), name
    best = json.loads((out / "best_policy.json").read_text())
    recs = read_journal(out / "journal.jsonl").records
    assert len(recs) == 10 and all({"trial", "parent", "policy", "fitness", "status", "seed", "seconds",
                                    "worker"} <= set(x) for x in recs)
    # the best policy is the journal's lowest fitness (first such trial), worked out here
    low = min((r for r in recs if r["status"] == "ok"), key=lambda r: (r["fitness"], r["trial"]))
    assert (best["policy"], best["fitness"], best["trial"]) == (low["policy"], low["fitness"], low["trial"])
    # gallery.png draws search.gallery shapes of that policy: its cells are, pixel for pixel,
    # a gallery of the shape engine's points of the best policy (seed: the search's)
    from autosynth.config import load_preset
    from autosynth.policy import Policy
    from autosynth.synth import generate_points
    from autosynth.viz import gallery
    from tests.support.gallery import gallery_cells

    cfg = load_preset(str(out / "config.yaml"))
    n = int(cfg["search"]["gallery"])
    pts = generate_points(Policy.from_dict(best["policy"]), n, int(cfg["synth"]["points"]), seed=11,
                          union=str(cfg["synth"]["union"]))
    ref = gallery(pts, tmp_path / "ref.png", title="best policy, the same layout")
    for a, b in zip(gallery_cells(out / "gallery.png", n), gallery_cells(ref, n)):
        np.testing.assert_array_equal(a, b)
    st = run_cli("status", str(out))
    assert st.returncode == 0 and "finished" in st.stdout and "10/10" in st.stdout
    assert f"{best['fitness']:.6g}" in st.stdout
    # resuming a finished run is a no-op that succeeds
    again = run_cli(*search_args(out, "--resume", work=1000, executor="serial", trials=10))
    assert again.returncode == 0, again.stderr
    assert read_journal(out / "journal.jsonl").records == recs


@pytest.mark.parametrize("extra, msg", [
    (["--strategy", "annealing"], "unknown strategy 'annealing'"),
    (["--executor", "cluster"], "unknown executor 'cluster'"),
    (["--population", "30"], "population (30) is larger than the trial budget (14)"),
    (["--set", "search.removal=best"], "unknown search.removal"),
    (["--fitness", "nosuchmodule:f"], "cannot import module"),
    (["--target", "/nonexistent/obj.ply"], "target object not found"),
])
def test_bad_input_exits_2_and_leaves_nothing(tmp_path, extra, msg):
    out = tmp_path / "run"
    r = run_cli(*search_args(out, work=0), *extra)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert msg in r.stderr
    assert not out.exists()


def _refused(capsys, *args):
    """Exit status and stderr of the entry point run in-process (a refusal comes before any
    work: no subprocess start and torch import per case; the first refusal is a real one)."""
    capsys.readouterr()
    code = run_main(*args)
    return code, capsys.readouterr().err


def test_bad_journal_and_mismatched_resume(tmp_path, capsys):
    out = tmp_path / "run"
    assert run_cli(*search_args(out, work=0, trials=8)).returncode == 0
    # an existing run without --resume
    r = run_cli(*search_args(out, work=0, trials=8))
    assert r.returncode == 2 and "--resume" in r.stderr
    # another configuration
    code, err = _refused(capsys, *search_args(out, "--resume", work=0, trials=9))
    assert code == 2 and "configuration differs" in err and "search.trials: 8 -> 9" in err
    code, err = _refused(capsys, *search_args(out, "--resume", "--set", "search.toy.noise=0.5", work=0, trials=8))
    assert code == 2 and "search.toy.noise: 0.0 -> 0.5" in err
    # the executor may change on resume
    assert run_cli(*search_args(out, "--resume", work=0, trials=8, executor="local", workers=2)).returncode == 0
    # a corrupt middle line
    j = out / "journal.jsonl"
    lines = j.read_text().splitlines()
    lines[2] = lines[2][:30]
    j.write_text("\n".join(lines) + "\n")
    code, err = _refused(capsys, *search_args(out, "--resume", work=0, trials=8))
    assert code == 2 and "line 3" in err and "journal.jsonl" in err
    # a cut-off last line is tolerated: the trial is run again
    good = run_cli(*search_args(tmp_path / "ok", work=0, trials=8))
    assert good.returncode == 0
    j2 = tmp_path / "ok" / "journal.jsonl"
    full = j2.read_text()
    j2.write_text(full[: len(full) - 40])
    r = run_cli(*search_args(tmp_path / "ok", "--resume", work=0, trials=8))
    assert r.returncode == 0, r.stderr
    assert deterministic_view(read_journal(j2).records) == deterministic_view(
        [json.loads(x) for x in full.splitlines()])
    code, err = _refused(capsys, "status", str(tmp_path / "nothing-here"))
    assert code == 2 and "run folder not found" in err


def _descendants(pid):
    kids = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as fh:
                    ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d))
    out, todo = [], [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="needs /proc")
def test_kill9_of_the_search_alone_leaves_no_orphan_worker(tmp_path):
    p = popen(search_args(tmp_path / "run", executor="local", workers=2, work=50_000_000, trials=6))
    deadline = time.time() + 60
    procs = []
    while time.time() < deadline and len(procs) < 3:  # forkserver + 2 workers
        time.sleep(0.2)
        procs = _descendants(p.pid)
    assert len(procs) >= 3, procs
    p.kill()  # SIGKILL of the search process only, not its group
    p.communicate(timeout=30)
    deadline = time.time() + 10
    while time.time() < deadline and any(_alive(q) for q in procs):
        time.sleep(0.2)
    left = [q for q in procs if _alive(q)]
    for q in left:  # clean up before failing
        os.kill(q, signal.SIGKILL)
    assert not left, f"orphan worker processes kept running: {left}"


@pytest.mark.slow
def test_search_with_the_real_surrogate_fitness(tmp_path):
    """The default fitness (autosynth.fitness:run_trial) on the smoke preset, through the CLI."""
    out = tmp_path / "run"
    r = run_cli("search", "--preset", "smoke", "--target", str(BUNNY_SMALL), "--trials", "3", "--population", "2",
                "--executor", "serial", "--seed", "0", "--out", str(out), timeout=600)
    assert r.returncode == 0, r.stderr
    recs = read_journal(out / "journal.jsonl").records
    assert len(recs) == 3 and all(r["status"] == "ok" and r["fitness"] > 0 for r in recs)
    assert recs[2]["kind"] == "child" and recs[2]["parent"] in (0, 1)
    assert "iters_per_s" in recs[0]["result"] and "config" not in recs[0]["result"]
    assert (out / "gallery.png").exists()
