"""Issue 42: run folders behind links, signals during start-up, config files that lie,
outputs that clobber inputs. Each test failed on the code before the fix (said per test).

Refusals run the entry point in this process (`cli`: no interpreter start); the races,
signals and resource limits use real subprocesses."""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from autosynth import config as C
from autosynth import io as aio
from autosynth.errors import InputError
from autosynth.runfolder import MARKER, RunLock, lock_path
from autosynth.search.journal import read_journal
from tests.support.common import BUNNY_SMALL, run_cli
from tests.test_bad_input import LABELS, cli

TOY = "tests.support.toy:fitness"
GEN = ["generate", "--labels", LABELS, "--num-shapes", "2", "--points", "16", "--preset", "smoke"]


def search_args(out, *extra, trials=8, work=150_000):
    return ["search", "--preset", "smoke", "--target", str(BUNNY_SMALL), "--fitness", TOY,
            "--set", f"search.toy.work={work}", "--trials", str(trials), "--population", "4",
            "--executor", "serial", "--seed", "5", "--out", str(out), *extra]


def popen(args, **kw):
    env = dict(os.environ)
    env.pop("AUTOSYNTH_DEBUG", None)
    return subprocess.Popen([sys.executable, "-m", "autosynth", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, start_new_session=True, **kw)


def _cloud(path: Path, scale: float = 1.0) -> Path:
    pts = np.random.default_rng(0).normal(size=(60, 3)) * 0.05 * scale
    np.savetxt(path, pts)
    return path


# ---- 1. locks on the real path ---------------------------------------------------------------

def test_a_folder_and_a_link_to_it_are_one_lock(tmp_path):
    """Old code keyed the lock on the name given: `search --out s5` beside `search --out
    link_s5` both ran and journalled every trial twice. A real race of two processes."""
    real = tmp_path / "s5"
    real.mkdir()
    link = tmp_path / "link_s5"
    link.symlink_to(real, target_is_directory=True)
    assert lock_path(link) == lock_path(real)
    procs = [popen(search_args(real)), popen(search_args(link))]
    res = [p.communicate(timeout=300) for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 2], [(p.returncode, e[1][-400:]) for p, e in zip(procs, res)]
    loser = next(i for i, p in enumerate(procs) if p.returncode == 2)
    assert "in use by PID" in res[loser][1], res[loser][1]
    trials = [r["trial"] for r in read_journal(real / "journal.jsonl").records]
    assert len(trials) == len(set(trials)) == 8
    assert run_cli("status", str(real)).returncode == 0


@pytest.mark.parametrize("command", ["train", "evaluate", "pipeline"])
def test_every_folder_command_locks_the_real_folder(tmp_path, capsys, command, bop_scenes):
    """The real folder is held; each command given a link to it exits 2 (old: it ran)."""
    real = tmp_path / "real"
    real.mkdir()
    link = tmp_path / "link"
    link.symlink_to(real, target_is_directory=True)
    argv = {"train": ["train", "bpnet", "--data", str(BUNNY_SMALL), "--preset", "smoke", "--out", str(link),
                      "--resume"],
            "evaluate": ["evaluate", "--method", "icp", "--bop-root", str(bop_scenes), "--dataset", "lmo",
                         "--preset", "smoke", "--out", str(link), "--max-instances", "1", "--no-progress"],
            "pipeline": ["pipeline", "--preset", "smoke", "--target", str(BUNNY_SMALL), "--out", str(link),
                         "--resume"]}[command]
    with RunLock(real, "test"):
        code, _, err = cli(capsys, *argv)
    assert code == 2 and f"in use by PID {os.getpid()}" in err, err[-800:]
    assert list(real.iterdir()) == []


# ---- 2. pipeline --force clears only what a pipeline wrote -------------------------------------

def test_pipeline_force_refuses_a_folder_autosynth_never_made(tmp_path, capsys):
    """Old code: `pipeline --out mydata --force` deleted thesis.tex and the subfolders."""
    mine = tmp_path / "mydata"
    (mine / "chapters").mkdir(parents=True)
    (mine / "thesis.tex").write_text("\\documentclass{book}")
    (mine / "chapters" / "one.tex").write_text("...")
    code, _, err = cli(capsys, "pipeline", "--preset", "smoke", "--target", str(BUNNY_SMALL), "--out", str(mine),
                       "--force")
    assert code == 2 and "mydata" in err and "not made by autosynth" in err, err
    assert (mine / "thesis.tex").exists() and (mine / "chapters" / "one.tex").exists()


def test_pipeline_force_keeps_files_the_user_added_to_a_run(tmp_path):
    from autosynth.pipeline import PipelineOptions, prepare_run_folder

    out = tmp_path / "run"
    for sub in ("stages", "search", "models/bpnet-searched"):
        (out / sub).mkdir(parents=True)
    (out / "stages" / "search.json").write_text("{}")
    (out / "pipeline.json").write_text(json.dumps({"identity": {}}))
    (out / MARKER).write_text(json.dumps({"command": "pipeline"}))
    (out / "report.md").write_text("old")
    (out / "notes.txt").write_text("mine")
    (out / ".report.md.tmp-1-00000000-x.tmp").write_text("a killed writer's")
    prepare_run_folder(C.load_preset("smoke"), PipelineOptions(target=BUNNY_SMALL, out=out, force=True))
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted([MARKER, "notes.txt", "pipeline.json"]), names


def test_pipeline_force_refuses_an_out_holding_its_target(tmp_path, capsys):
    import shutil

    out = tmp_path / "run"
    (out / "data").mkdir(parents=True)
    (out / MARKER).write_text(json.dumps({"command": "pipeline"}))
    tgt = out / "data" / "bunny.ply"
    shutil.copy(BUNNY_SMALL, tgt)
    code, _, err = cli(capsys, "pipeline", "--preset", "smoke", "--target", str(tgt), "--out", str(out), "--force")
    assert code == 2 and "--target" in err and "bunny.ply" in err, err
    assert tgt.exists()


# ---- 3. an output is never an input ------------------------------------------------------------

def test_show_onto_its_own_policy_is_refused(tmp_path, capsys):
    """Old code replaced the policy JSON with a PNG (and did so without --force)."""
    from autosynth.policy import Policy

    pol = tmp_path / "pol.json"
    Policy.from_labels(LABELS).save(pol)
    before = pol.read_bytes()
    link = tmp_path / "same.json"
    link.symlink_to(pol)
    for out in (pol, link):
        code, _, err = cli(capsys, "show", str(pol), "--out", str(out), "--preset", "smoke", "--force")
        assert code == 2 and "same file" in err and out.name in err, err
    assert pol.read_bytes() == before


def test_show_refuses_an_existing_out_and_a_name_that_is_not_png(tmp_path, capsys):
    png = tmp_path / "mine.png"
    png.write_bytes(b"someone's picture")
    code, _, err = cli(capsys, "show", str(BUNNY_SMALL), "--out", str(png), "--preset", "smoke")
    assert code == 2 and "already exists" in err and "--force" in err, err
    assert png.read_bytes() == b"someone's picture"
    for name in ("x.txt", "x.jpg"):
        code, _, err = cli(capsys, "show", str(BUNNY_SMALL), "--out", str(tmp_path / name), "--preset", "smoke")
        assert code == 2 and ".png" in err and name in err, err
        assert not (tmp_path / name).exists()
    code, _, err = cli(capsys, *GEN, "--out", str(tmp_path / "d.h5"), "--gallery", str(tmp_path / "g.jpg"))
    assert code == 2 and ".png" in err and not (tmp_path / "d.h5").exists(), err


def test_generate_gallery_onto_its_out_is_refused(tmp_path, capsys):
    """Old code: "wrote g.h5: 4 shapes", and g.h5 held a PNG."""
    g = tmp_path / "g.h5"
    code, _, err = cli(capsys, *GEN, "--out", str(g), "--gallery", str(g))
    assert code == 2 and "same file" in err and "--gallery" in err, err
    assert not g.exists()


def test_fitness_out_onto_its_policy_is_refused(tmp_path, capsys):
    from autosynth.policy import Policy

    pol = tmp_path / "pol.json"
    Policy.from_labels(LABELS).save(pol)
    before = pol.read_bytes()
    code, _, err = cli(capsys, "fitness", "--policy", str(pol), "--target", str(BUNNY_SMALL), "--preset", "smoke",
                       "--out", str(pol), "--force")
    assert code == 2 and "same file as --policy" in err, err
    assert pol.read_bytes() == before


def test_register_json_onto_its_source_is_refused(tmp_path, capsys):
    """Old code overwrote the source cloud with the result JSON."""
    src = _cloud(tmp_path / "src.xyz")
    other = _cloud(tmp_path / "other.xyz")
    before = src.read_bytes()
    for opt, pair in (("--source", (src, other)), ("--target", (other, src))):
        code, _, err = cli(capsys, "register", "--method", "icp", "--source", str(pair[0]), "--target", str(pair[1]),
                           "--json", str(src))
        assert code == 2 and f"same file as {opt}" in err and "src.xyz" in err, err
    assert src.read_bytes() == before


def test_evaluate_out_holding_its_results_csv_is_refused(tmp_path, capsys, bop_scenes):
    """Sibling: `evaluate` replaces its report folder whole, so a `file:` results CSV (or a
    checkpoint) inside it would be deleted by the evaluation reading it."""
    rep = tmp_path / "report"
    (rep / "results").mkdir(parents=True)
    csv = rep / "results" / "mine_lmo-test.csv"
    csv.write_text("scene_id,im_id,obj_id,score,R,t,time\n")
    code, _, err = cli(capsys, "evaluate", "--method", f"file:{csv}", "--bop-root", str(bop_scenes), "--dataset",
                       "lmo", "--preset", "smoke", "--out", str(rep), "--no-progress")
    assert code == 2 and "mine_lmo-test.csv" in err and "replaced or cleared" in err, err
    assert csv.exists()


# ---- 4. signals during start-up ----------------------------------------------------------------

def _stop_during_start_up(tmp_path, sig, code, delays):
    """Start `generate` (4000 shapes: many seconds of work) and send ``sig`` after each delay.
    Old code: a signal while trimesh imported was swallowed (exit 0, full file written);
    earlier, a traceback and exit 130 for SIGTERM."""
    hit = 0
    for i, d in enumerate(delays):
        out = tmp_path / f"g{i}.h5"
        p = popen(["generate", "--labels", LABELS, "--num-shapes", "4000", "--preset", "smoke", "--out", str(out)])
        time.sleep(d)
        if p.poll() is not None:  # finished before the signal: nothing to test at this delay
            p.communicate()
            continue
        os.kill(p.pid, sig)
        try:
            _, err = p.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            pytest.fail(f"the signal at {d} s was lost: generate kept running")
        assert p.returncode == code, (d, p.returncode, err[-1500:])
        assert "Traceback" not in err, (d, err[-1500:])
        hit += 1
    assert hit >= len(delays) - 1, "the machine was too fast for the start-up window"


def test_sigint_during_start_up_is_never_lost(tmp_path):
    _stop_during_start_up(tmp_path, signal.SIGINT, 130, (0.25, 0.5, 0.8, 1.1, 1.4, 1.8))


def test_sigterm_during_start_up_exits_143(tmp_path):
    _stop_during_start_up(tmp_path, signal.SIGTERM, 143, (0.3, 0.7, 1.2, 1.6))


def test_a_heavy_import_that_swallows_the_interrupt_still_delivers_it(tmp_path, monkeypatch):
    """What trimesh does (optional imports under ``except BaseException``), in miniature: a
    signal inside the import is deferred to its end, and raised there."""
    from autosynth import _signals

    pkg = tmp_path / "swallower"
    pkg.mkdir()
    (pkg / "__init__.py").write_text(
        "import os, signal, time\n"
        "try:\n"
        "    os.kill(os.getpid(), signal.SIGINT)\n"
        "    time.sleep(0.05)\n"
        "except BaseException:\n"
        "    SWALLOWED = True\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(_signals, "HEAVY", _signals.HEAVY | {"swallower"})
    old = _signals.install()
    try:
        with pytest.raises(KeyboardInterrupt):
            import swallower  # noqa: F401
        assert _signals.interrupted and not _signals.terminated
    finally:
        _signals.restore(old)
        sys.modules.pop("swallower", None)
    assert _signals.DeferredImports not in map(type, sys.meta_path)


# ---- 5. threads bounded ------------------------------------------------------------------------

@pytest.mark.parametrize("command", [["fitness", "--labels", LABELS, "--target", str(BUNNY_SMALL)],
                                     ["train", "bpnet", "--data", str(BUNNY_SMALL)], GEN[:-2]])
def test_threads_above_the_cores_are_refused(tmp_path, capsys, command):
    """Old code: `fitness --set threads=100000` segfaulted (139), train exited 1."""
    from autosynth.device import available_cores

    code, _, err = cli(capsys, *command, "--preset", "smoke", "--out", str(tmp_path / "o"),
                       "--set", "threads=100000")
    assert code == 2 and "threads=100000" in err and str(available_cores()) in err, err
    assert not (tmp_path / "o").exists()


# ---- 6. strict YAML / JSON and preset keys -----------------------------------------------------

def _preset(tmp_path, cfg, name="mine.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return p


def test_billion_laughs_is_refused_before_it_expands(tmp_path, capsys):
    lines = ['a0: &a0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    lines += [f"a{i}: &a{i} [" + ",".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 10)]
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text("\n".join(lines) + "\n")
    t = time.perf_counter()
    code, _, err = cli(capsys, *GEN, "--out", str(tmp_path / "d.h5"), "--preset", str(bomb))
    assert code == 2 and "bomb.yaml" in err and "aliases" in err, err
    assert time.perf_counter() - t < 5
    space = tmp_path / "space.yaml"
    space.write_text("ops: &o {rotation: [0, 1, 2, 3, 4, 5, 6, 7, 8]}\nagain: *o\n")
    code, _, err = cli(capsys, *GEN[:-2], "--out", str(tmp_path / "d.h5"), "--space", str(space))
    assert code == 2 and "space.yaml" in err and "aliases" in err, err


def test_preset_file_keys_are_checked_like_set(tmp_path, capsys):
    """Old code ignored unknown sections and keys, and a file with only `seed: 0` exited 1
    with KeyError: 'target'."""
    base = C.load_preset("smoke")
    cases = []
    c = json.loads(json.dumps(base))
    c["bogus_section"] = {"x": 1}
    cases.append((c, "bogus_section"))
    c = json.loads(json.dumps(base))
    c["fitness"]["foo"] = 1
    cases.append((c, "fitness.foo"))
    c = json.loads(json.dumps(base))
    c["fitness"]["iteration"] = c["fitness"].pop("iterations")  # misspelt
    cases.append((c, "fitness.iteration"))
    for i, (cfg, key) in enumerate(cases):
        p = _preset(tmp_path, cfg, f"p{i}.yaml")
        code, _, err = cli(capsys, *GEN[:-2], "--out", str(tmp_path / "d.h5"), "--preset", str(p))
        assert code == 2 and p.name in err and f"unknown key {key!r}" in err, err
    p = _preset(tmp_path, {"seed": 0}, "only_seed.yaml")
    code, _, err = cli(capsys, *GEN[:-2], "--out", str(tmp_path / "d.h5"), "--preset", str(p))
    assert code == 2 and "only_seed.yaml" in err and "lacks required keys" in err and "target" in err, err
    assert "KeyError" not in err
    # a dataset of one's own under pipeline.render is the user's name, not a typo
    c = json.loads(json.dumps(base))
    c["pipeline"]["render"]["ycbv"] = "data:ycbv/models"
    assert C.load_preset(str(_preset(tmp_path, c, "ok.yaml")))["pipeline"]["render"]["ycbv"] == "data:ycbv/models"


def test_a_config_holding_one_object_twice_is_written_without_aliases():
    shared = [1, 2]
    text = C.dump_yaml({"a": shared, "b": shared})
    assert "&" not in text and C.strict_yaml(text) == {"a": [1, 2], "b": [1, 2]}


def test_a_key_given_twice_is_refused_in_json_and_yaml(tmp_path, capsys):
    pol = tmp_path / "pol.json"
    d = dict.fromkeys(("rotation", "translation", "scale", "shear_x", "shear_y", "shear_z", "stretch_x",
                       "stretch_y", "stretch_z", "num_primitives", "truncation"), 2)
    text = json.dumps(d)
    pol.write_text(text[:-1] + ', "rotation": 7}')
    code, _, err = cli(capsys, "generate", "--policy", str(pol), "--out", str(tmp_path / "d.h5"), "--preset", "smoke")
    assert code == 2 and "pol.json" in err and "'rotation' is given twice" in err, err
    with pytest.raises(yaml.YAMLError, match="given twice"):
        C.strict_yaml("seed: 0\nseed: 1\n")
    from autosynth.synth.spec import check_spec

    with pytest.raises(InputError, match="'version' is given twice"):  # a shape spec stored in a dataset
        check_spec('{"version": 1, "version": 2, "primitives": []}')


# ---- 7. outputs checked before work ------------------------------------------------------------

@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs /proc")
def test_outputs_under_proc_are_refused_up_front(tmp_path, capsys):
    """Old code did all the work and then failed with exit 1 and a temp-file traceback
    (as root, permission bits say "writable" for /proc: the check now probes)."""
    src = _cloud(tmp_path / "a.xyz")
    for argv in (GEN + ["--out", "/proc/autosynth-x.h5"],
                 GEN + ["--out", str(tmp_path / "d.h5"), "--gallery", "/proc/autosynth-g.png"],
                 ["fitness", "--labels", LABELS, "--target", str(BUNNY_SMALL), "--preset", "smoke",
                  "--out", "/proc/autosynth-t.json"],
                 ["show", str(BUNNY_SMALL), "--preset", "smoke", "--out", "/proc/autosynth-s.png"],
                 ["render-bop", "--preset", "smoke", "--out", "/proc/autosynth-bop"],
                 ["register", "--method", "icp", "--source", str(src), "--target", str(src),
                  "--json", "/proc/autosynth-r.json"]):
        t = time.perf_counter()
        code, _, err = cli(capsys, *argv)
        assert code == 2 and "/proc" in err and "Traceback" not in err, (argv, err)
        assert time.perf_counter() - t < 20, argv
    assert not (tmp_path / "d.h5").exists()


# ---- 8. render-bop --dataset is one folder name -------------------------------------------------

def test_render_bop_dataset_outside_the_root_is_refused(tmp_path, capsys):
    for name in ("../esc", "/abs", "a/b", ".."):
        out = tmp_path / "bop"
        code, _, err = cli(capsys, "render-bop", "--preset", "smoke", "--out", str(out), "--dataset", name,
                           "--models", str(BUNNY_SMALL.parent), "--scenes", "1", "--images-per-scene", "1")
        assert code == 2 and "dataset name" in err and "FileNotFoundError" not in err, (name, err)
        assert not out.exists() and not (tmp_path / "esc").exists()
    # the library writer too: a preset file's pipeline.render keys name the rendered datasets
    from autosynth.eval.render_bop import write_scenes

    with pytest.raises(InputError, match="dataset name"):
        write_scenes(tmp_path / "bop", "../esc", BUNNY_SMALL.parent, 1, 1, 0)
    assert not (tmp_path / "bop").exists() and not (tmp_path / "esc").exists()


# ---- 9. register: clouds in different units -----------------------------------------------------

def test_register_names_a_scale_mismatch(tmp_path, capsys):
    """Old code: exit 1 with Open3D's "voxel_size is too small"."""
    a = _cloud(tmp_path / "a.xyz")
    b = _cloud(tmp_path / "b.xyz", scale=1e9)
    code, _, err = cli(capsys, "register", "--method", "fgr", "--source", str(a), "--target", str(b))
    assert code == 2 and "scale mismatch" in err and "a.xyz" in err and "b.xyz" in err, err


# ---- 10. one safe checkpoint reader ------------------------------------------------------------

class _Payload:
    def __init__(self, cmd):
        self.cmd = cmd

    def __reduce__(self):
        return (os.system, (self.cmd,))


def test_both_checkpoint_readers_say_the_file_holds_code(tmp_path):
    """torch 2.13 words the refusal "unsupported GLOBAL posix.system ..." (lower-case
    "unsupported", upper-case GLOBAL): the registration reader's case-sensitive test missed
    it and called the file "corrupt", quoting torch's weights_only=False advice."""
    import torch

    from autosynth.fitness.checkpoints import load_checkpoint
    from autosynth.registration.learned.checkpoints import read_checkpoint

    marker = tmp_path / "pwned"
    bad = tmp_path / "tampered.pt"
    torch.save({"format": "x", "model": _Payload(f"touch {marker}")}, bad)
    for read in (read_checkpoint, lambda p: load_checkpoint(p, "k")):
        with pytest.raises(InputError) as e:
            read(bad)
        msg = str(e.value)
        assert "tampered.pt" in msg and "holds code" in msg and "refused" in msg, msg
        assert "corrupt" not in msg and "weights_only" not in msg, msg
    assert not marker.exists()
    from autosynth.checkpoint_io import holds_code

    assert holds_code(__import__("pickle").UnpicklingError("Trying to load unsupported GLOBAL posix.system"))


# ---- 11. status, a training killed early, generate's temporary files ----------------------------

def test_status_on_a_file_and_a_negative_top(tmp_path, capsys):
    f = tmp_path / "notes.txt"
    f.write_text("x")
    code, _, err = cli(capsys, "status", str(f))
    assert code == 2 and "not a run folder" in err and "not found" not in err, err
    code, _, err = cli(capsys, "status", str(tmp_path), "--top", "-1")
    assert code == 2 and "--top" in err, err


def test_train_resume_restarts_a_run_killed_before_its_first_checkpoint(tmp_path, capsys):
    """What a training killed before `last.pt` leaves: config.yaml (its provenance line) and
    the validation pairs. Old code: --resume said "no last.pt", a rerun "not empty"."""
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    import trimesh

    trimesh.creation.box(extents=(1.0, 0.5, 0.3)).export(meshes / "box.obj")
    trimesh.creation.icosphere(subdivisions=2).export(meshes / "ball.ply")
    out = tmp_path / "run"
    out.mkdir()
    prov = {"kind": "registration_training", "net": "bpnet", "data": str(meshes), "seed": 1}
    (out / "config.yaml").write_text("# " + json.dumps(prov) + "\nseed: 1\n")
    (out / "val_pairs.h5").write_bytes(b"half-written")
    (out / ".last.pt.tmp-1-00000000-abcd.pt").write_bytes(b"partial")
    args = ["train", "bpnet", "--data", str(meshes), "--out", str(out), "--seed", "1", "--preset", "smoke",
            "--set", "registration.train.iterations=2", "--set", "registration.train.val_every=2",
            "--set", "registration.train.checkpoint_every=2", "--set", "registration.train.val_pairs=2",
            "--set", "threads=1", "--quiet"]
    code, _, err = cli(capsys, *args)
    assert code == 2 and "not empty" in err and "--resume" in err, err
    code, _, err = cli(capsys, *args, "--resume")
    assert code == 0, err
    assert (out / "last.pt").is_file() and not (out / ".last.pt.tmp-1-00000000-abcd.pt").exists()


def test_stale_temporary_files_of_an_output_are_removed(tmp_path, capsys):
    """A writer killed with SIGKILL leaves `.NAME.tmp-PID-HOST-...`: the next run that writes
    NAME removes it (its PID is dead); a live writer's is kept."""
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        out = tmp_path / "g.h5"
        host = aio._host_tag()
        stale = tmp_path / f".g.h5.tmp-{dead.pid}-{host}-abcdefgh.h5.tmp"
        busy = tmp_path / f".g.h5.tmp-{live.pid}-{host}-abcdefgh.h5.tmp"
        other = tmp_path / f".other.h5.tmp-{dead.pid}-{host}-abcdefgh.h5.tmp"
        for f in (stale, busy, other):
            f.write_bytes(b"x" * 1000)
        assert aio.temp_prefix(out).startswith(".g.h5.tmp-")
        code, _, err = cli(capsys, *GEN, "--out", str(out))
        assert code == 0, err
        assert not stale.exists() and busy.exists() and other.exists()
    finally:
        live.kill()
        live.wait()


def test_a_failing_dataset_write_names_the_file(tmp_path):
    """A full disk, made real with a file-size limit (writes past it fail with EFBIG): old
    code printed HDF5's internal text naming only its temporary file."""
    out = tmp_path / "g.h5"

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))

    p = popen(["generate", "--labels", LABELS, "--num-shapes", "64", "--points", "1024", "--preset", "smoke",
               "--out", str(out)], preexec_fn=limit)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 1, err[-1500:]
    assert f"cannot write the dataset file {out}" in err and "Traceback" not in err, err[-1500:]
    assert sorted(p.name for p in tmp_path.iterdir()) == [], "no output and no temporary file left"


def test_a_failing_atomic_write_names_its_file(tmp_path):
    """Any atomic write (a trial JSON, a report) that fails on a full disk names its file."""
    old = resource.getrlimit(resource.RLIMIT_FSIZE)
    old_handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (1000, old[1]))
    try:
        with pytest.raises(OSError, match="cannot write .*trial.json: File too large"):
            aio.write_text(tmp_path / "trial.json", "x" * 100_000)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, old)
        signal.signal(signal.SIGXFSZ, old_handler)
    assert list(tmp_path.iterdir()) == []

