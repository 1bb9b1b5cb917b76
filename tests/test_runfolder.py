"""Run folders nobody can corrupt (issue 25): one writer at a time (a real race of two
`autosynth search` processes on one folder), stale locks taken over by --resume only,
an ownership marker checked before writing, training resumed only on its own data,
`status` only on search runs, and evaluation reports replaced whole."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import trimesh

from autosynth.errors import InputError
from autosynth.runfolder import MARKER, RunLock, folder_kind, lock_path, replace_folder, staging_folder
from autosynth.search.journal import read_journal
from tests.support.common import BUNNY_SMALL, run_cli, run_main

TOY = "tests.support.toy:fitness"
TRAIN = ["--preset", "smoke", "--set", "registration.train.iterations=3", "--set", "registration.train.val_every=3",
         "--set", "registration.train.val_pairs=2", "--set", "threads=1", "--quiet"]


def search_args(out, *extra, trials=8, work=150_000):
    return ["search", "--preset", "smoke", "--target", str(BUNNY_SMALL), "--fitness", TOY,
            "--set", f"search.toy.work={work}", "--trials", str(trials), "--population", "4",
            "--executor", "serial", "--seed", "5", "--out", str(out), *extra]


def refused(capsys, *args):
    """(exit status, stderr) of the entry point run in this process: for the refusals that
    come before any work (a subprocess start costs seconds: it imports torch). The races,
    kills and locks between processes keep real subprocesses."""
    capsys.readouterr()
    code = run_main(*args)
    return code, capsys.readouterr().err


def popen(args):
    env = dict(os.environ)
    env.pop("AUTOSYNTH_DEBUG", None)
    return subprocess.Popen([sys.executable, "-m", "autosynth", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)


@pytest.fixture(scope="module")
def mesh_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("meshes")
    trimesh.creation.box(extents=(1.0, 0.5, 0.3)).export(d / "box.obj")
    trimesh.creation.icosphere(subdivisions=2).export(d / "ball.ply")
    return d


@pytest.fixture(scope="module")
def train_run(mesh_dir, tmp_path_factory):
    """A real (3-step) training run folder made by `autosynth train`."""
    out = tmp_path_factory.mktemp("train") / "bpnet-run"
    r = run_cli("train", "bpnet", "--data", str(mesh_dir), "--out", str(out), "--seed", "1", *TRAIN)
    assert r.returncode == 0, r.stderr
    return out


# ---- the lock ------------------------------------------------------------------------------

def test_two_searches_started_at_once_on_one_folder(tmp_path):
    """Old code: both exited 0 and the journal held every trial twice (status and --resume
    refused it). Now exactly one runs; the other exits 2 naming the holder's PID and
    writes nothing; the journal holds each trial once."""
    out = tmp_path / "run"
    procs = [popen(search_args(out)) for _ in range(2)]
    res = [p.communicate(timeout=300) for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 2], [(p.returncode, e[1][-400:]) for p, e in zip(procs, res)]
    loser = next(i for i, p in enumerate(procs) if p.returncode == 2)
    winner = 1 - loser
    err = res[loser][1]
    assert "in use by PID" in err and str(procs[winner].pid) in err, err
    recs = read_journal(out / "journal.jsonl").records
    trials = [r["trial"] for r in recs]
    assert len(trials) == len(set(trials)) == 8
    assert not lock_path(out).exists(), "the lock is removed when its holder ends"
    assert run_cli("status", str(out)).returncode == 0


@pytest.mark.slow
def test_a_stale_lock_is_taken_over_by_resume_only(tmp_path, capsys):
    """A search killed with SIGKILL leaves its lock file: a new search without --resume is
    refused (exit 2, naming the dead PID and --resume); --resume takes the lock over and
    finishes the run."""
    out = tmp_path / "run"
    p = popen(search_args(out, trials=12, work=300_000))
    deadline = time.time() + 120
    while p.poll() is None and time.time() < deadline:
        if (out / "journal.jsonl").exists() and (out / "journal.jsonl").read_bytes().count(b"\n") >= 2:
            break
        time.sleep(0.05)
    assert p.poll() is None, "search ended before it could be killed"
    os.killpg(p.pid, signal.SIGKILL)
    p.communicate(timeout=60)
    assert lock_path(out).exists()
    assert json.loads(lock_path(out).read_text())["pid"] == p.pid
    code, err = refused(capsys, *search_args(out, trials=12, work=300_000))
    assert code == 2 and "stale lock" in err and str(p.pid) in err and "--resume" in err
    r = run_cli(*search_args(out, "--resume", trials=12, work=300_000))
    assert r.returncode == 0, r.stderr
    assert len(read_journal(out / "journal.jsonl").records) == 12
    assert not lock_path(out).exists()


def test_lock_refuses_a_second_holder_in_process_and_cleans_up(tmp_path):
    folder = tmp_path / "a" / "run"
    with RunLock(folder, "search") as lk:
        rec = json.loads(lk.path.read_text())
        assert rec["pid"] == os.getpid() and rec["command"] == "search"
        with pytest.raises(InputError, match=f"in use by PID {os.getpid()}"):
            RunLock(folder, "train").acquire()
    assert not lock_path(folder).exists() and not folder.exists(), "a lock alone creates no run folder"


@pytest.mark.parametrize("command", ["search", "train", "evaluate", "pipeline"])
def test_every_folder_command_honours_the_lock(tmp_path, command, mesh_dir, bop_scenes):
    """The folder is held (by this test process): each command exits 2 naming this PID and
    writes nothing. Old code took no lock: each went on writing into the held folder."""
    out = tmp_path / "held"
    argv = {"search": search_args(out, trials=4, work=1000),
            "train": ["train", "bpnet", "--data", str(mesh_dir), "--out", str(out), *TRAIN],
            "evaluate": _evaluate_args(bop_scenes, out, "icp") + ["--max-instances", "1"],
            "pipeline": ["pipeline", "--preset", "smoke", "--target", str(BUNNY_SMALL), "--out", str(out)]}[command]
    with RunLock(out, "test"):
        r = run_cli(*argv)
    assert r.returncode == 2 and f"in use by PID {os.getpid()}" in r.stderr, r.stderr[-800:]
    assert not out.exists()


def test_stale_lock_rules_in_process(tmp_path):
    """A lock file naming a dead PID (nobody holds its flock): taken over when the folder is
    absent or empty, refused over a non-empty folder unless takeover (--resume)."""
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    folder = tmp_path / "run"
    stale = json.dumps({"pid": dead.pid, "host": os.uname().nodename, "command": "search"})
    lock_path(folder).write_text(stale)
    with RunLock(folder, "search") as lk:  # no folder: nothing to protect
        assert lk.took_over["pid"] == dead.pid
    folder.mkdir()
    (folder / "journal.jsonl").write_text("")
    lock_path(folder).write_text(stale)
    with pytest.raises(InputError, match=f"stale lock.*PID {dead.pid}.*--resume"):
        RunLock(folder, "search").acquire()
    with RunLock(folder, "search", takeover=True) as lk:
        assert lk.took_over["pid"] == dead.pid
    assert not lock_path(folder).exists()


# ---- ownership -----------------------------------------------------------------------------

def test_search_out_onto_a_training_run_is_refused(train_run, capsys):
    """Old code: wrote its journal into the training run and replaced its config.yaml."""
    before = (train_run / "config.yaml").read_bytes()
    names = sorted(p.name for p in train_run.iterdir())
    code, err = refused(capsys, *search_args(train_run, trials=4))
    assert code == 2 and "training run" in err and "autosynth train" in err, err
    assert (train_run / "config.yaml").read_bytes() == before
    assert sorted(p.name for p in train_run.iterdir()) == names
    assert json.loads((train_run / MARKER).read_text())["command"] == "train"


def test_search_out_onto_a_report_folder_is_refused(tmp_path, bop_scenes, capsys):
    """A real report folder of `autosynth evaluate`; old code wrote the search into it."""
    rep = tmp_path / "report"
    r = run_cli("evaluate", "--method", "icp", "--bop-root", str(bop_scenes), "--dataset", "lmo",
                "--out", str(rep), "--max-instances", "1", "--no-progress", "--preset", "smoke")
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in rep.iterdir())
    code, err = refused(capsys, *search_args(rep, trials=4))
    assert code == 2 and "evaluation report" in err, err
    assert sorted(p.name for p in rep.iterdir()) == names and not (rep / "config.yaml").exists()


def test_status_on_a_training_run_is_exit_2(train_run):
    """Old code: 'search run ... 0/8 trials', exit 0."""
    r = run_cli("status", str(train_run))
    assert r.returncode == 2 and "not a search run folder" in r.stderr and "training run" in r.stderr, r.stderr


def test_train_resume_with_other_data_is_refused(train_run, tmp_path, capsys):
    """Old code accepted it: metrics.json and config.yaml then named data the weights were
    not trained on."""
    other = tmp_path / "other"
    other.mkdir()
    trimesh.creation.cone(0.5, 1.0).export(other / "cone.off")
    before = {n: (train_run / n).read_bytes() for n in ("config.yaml", "metrics.json", "last.pt")}
    code, err = refused(capsys, "train", "bpnet", "--data", str(other), "--out", str(train_run), "--resume", *TRAIN)
    assert code == 2 and "--data" in err and str(other) in err, err
    assert {n: (train_run / n).read_bytes() for n in before} == before


def test_folder_kind_recognises_folders_from_before_the_marker(tmp_path):
    for kind, files in (("search", ["journal.jsonl"]), ("train", ["last.pt", "log.csv"]),
                        ("evaluate", ["summary.json", "instances.csv"]), ("pipeline", ["pipeline.json"])):
        d = tmp_path / kind
        d.mkdir()
        for f in files:
            (d / f).write_text("")
        assert folder_kind(d) == kind
    assert folder_kind(tmp_path / "absent") is None


# ---- reports replaced whole ----------------------------------------------------------------

def test_replace_folder_swaps_whole_reports(tmp_path):
    target = tmp_path / "rep"
    target.mkdir()
    (target / "old_results.csv").write_text("old")
    staged = staging_folder(target)
    (staged / "summary.json").write_text("{}")
    replace_folder(staged, target)
    assert sorted(p.name for p in target.iterdir()) == ["summary.json"]
    assert [p.name for p in tmp_path.iterdir()] == ["rep"], "no temporary folder left beside it"


def _evaluate_args(root, out, *methods):
    args = ["evaluate", "--bop-root", str(root), "--dataset", "lmo", "--out", str(out), "--no-progress",
            "--preset", "smoke"]
    for m in methods:
        args += ["--method", m]
    return args


def test_repeated_evaluation_leaves_no_previous_results_csv(tmp_path, bop_scenes):
    """Old code: a second evaluate with another method onto the same report folder left
    the first method's results CSV beside the new one."""
    rep = tmp_path / "rep"
    assert run_cli(*_evaluate_args(bop_scenes, rep, "icp"), "--max-instances", "1").returncode == 0
    assert [p.name for p in (rep / "results").iterdir()] == ["icp_lmo-test.csv"]
    r = run_cli(*_evaluate_args(bop_scenes, rep, "fgr"), "--max-instances", "1")
    assert r.returncode == 0, r.stderr
    assert [p.name for p in (rep / "results").iterdir()] == ["fgr_lmo-test.csv"]
    assert list(json.loads((rep / "summary.json").read_text())) == ["fgr"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]


def _writing(rep) -> bool:
    """The report is being written: instances.csv is there (old code: in the report folder
    itself; now: in the staging folder beside it)."""
    return any((d / "instances.csv").exists() for d in [rep, *rep.parent.glob(f".{rep.name}.tmp-*")])


def test_sigterm_while_the_report_is_written_leaves_no_partial_report(tmp_path, bop_scenes):
    """Old code: a SIGTERM while the report was written (its plots take seconds) left
    instances.csv, results/, table.* and no summary.json. Now: exit 143, no report folder
    (this is the first run), nothing beside it."""
    rep = tmp_path / "rep"
    p = popen(_evaluate_args(bop_scenes, rep, "icp", "fgr"))
    deadline = time.time() + 120
    while p.poll() is None and time.time() < deadline and not _writing(rep):
        time.sleep(0.005)
    assert p.poll() is None, "evaluate finished before the signal"
    os.killpg(p.pid, signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 143, err[-1000:]
    assert not rep.exists(), sorted(x.name for x in rep.iterdir())
    assert os.listdir(tmp_path) == [], os.listdir(tmp_path)


def test_a_failed_report_write_keeps_the_previous_report(tmp_path, bop_scenes, monkeypatch):
    """A full disk (ENOSPC) half-way through writing the report: the previous report stays
    whole and no staging folder is left."""
    import errno

    from autosynth.eval import report as W
    from autosynth.eval.evaluate import evaluate

    rep = tmp_path / "rep"
    evaluate(["icp"], bop_scenes, "lmo", out=rep, max_instances=1)
    before = {p.relative_to(rep): p.read_bytes() for p in rep.rglob("*") if p.is_file()}

    def full_disk(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(W, "recall_plots", full_disk)  # after the CSVs and tables are written
    with pytest.raises(OSError, match="No space"):
        evaluate(["fgr"], bop_scenes, "lmo", out=rep, max_instances=1)
    after = {p.relative_to(rep): p.read_bytes() for p in rep.rglob("*") if p.is_file()}
    assert after == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]
    assert np.all([not p.name.startswith(".") for p in tmp_path.iterdir()])


def test_train_resume_with_another_seed_is_refused(train_run, mesh_dir, capsys):
    """Sibling: --resume with another --seed changed the pair stream mid-run and recorded the new seed."""
    before = (train_run / "last.pt").read_bytes()
    code, err = refused(capsys, "train", "bpnet", "--data", str(mesh_dir), "--out", str(train_run), "--resume", "--seed",
                        "2", *TRAIN)
    assert code == 2 and "--seed 1" in err, err
    assert (train_run / "last.pt").read_bytes() == before


def test_evaluate_out_onto_a_training_run_is_refused(train_run, bop_scenes, capsys):
    """Sibling: old code wrote the report's files (results/, table.*, summary.json) into the training run."""
    names = sorted(p.name for p in train_run.iterdir())
    code, err = refused(capsys, *_evaluate_args(bop_scenes, train_run, "icp"), "--max-instances", "1")
    assert code == 2 and "training run" in err, err
    assert sorted(p.name for p in train_run.iterdir()) == names


def test_pipeline_force_never_clears_a_search_run(tmp_path, capsys):
    """Sibling: old `pipeline --force` removed any folder it was given, a search run included."""
    run = tmp_path / "search"
    assert run_cli(*search_args(run, trials=4, work=1000)).returncode == 0
    journal = (run / "journal.jsonl").read_bytes()
    code, err = refused(capsys, "pipeline", "--preset", "smoke", "--target", str(BUNNY_SMALL), "--out", str(run), "--force")
    assert code == 2 and "search run" in err, err
    assert (run / "journal.jsonl").read_bytes() == journal


def test_a_json_file_with_a_byte_order_mark_is_read(tmp_path):
    """Sibling of the results CSV's BOM: JSON inputs (policies, BOP annotations) too."""
    from autosynth.io import read_json

    p = tmp_path / "p.json"
    p.write_bytes(b"\xef\xbb\xbf" + json.dumps({"rotation": 2}).encode())
    assert read_json(p) == {"rotation": 2}


def test_render_bop_out_onto_a_training_run_is_refused(train_run):
    """Sibling: old code wrote a BOP dataset folder (lmo/) into the training run."""
    names = sorted(p.name for p in train_run.iterdir())
    r = run_cli("render-bop", "--preset", "smoke", "--out", str(train_run), "--scenes", "1", "--images-per-scene", "1")
    assert r.returncode == 2 and "training run" in r.stderr, r.stderr
    assert sorted(p.name for p in train_run.iterdir()) == names
