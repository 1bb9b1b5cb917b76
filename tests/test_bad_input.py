"""Bad input that used to slip through: each case exits 2 with a message that
names the file and the problem, and leaves no output behind."""

from __future__ import annotations

import os
import random
import stat
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh

from autosynth import config as C
from autosynth import io as aio
from autosynth.errors import InputError
from autosynth.geometry.meshio import load_object
from autosynth.search.journal import Journal
from tests.support.common import BUNNY_SMALL, run_cli

LABELS = "2,2,2,2,2,2,2,2,2,2,2"


def cli(capsys, *argv):
    """The console entry point in-process: (exit status, stdout, stderr)."""
    from autosynth.cli import main

    try:
        main(list(argv))
        code = 0
    except SystemExit as e:
        code = int(e.code or 0)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


# ---- silent overwrite ----------------------------------------------------------------------

def test_generate_refuses_an_existing_out_unless_force(tmp_path, capsys):
    out = tmp_path / "mine.h5"
    out.write_bytes(b"an unrelated file")
    args = ["generate", "--labels", LABELS, "--num-shapes", "2", "--points", "16", "--out", str(out), "--preset", "smoke"]
    code, _, err = cli(capsys, *args)
    assert code == 2 and "mine.h5" in err and "already exists" in err and "--force" in err, err
    assert out.read_bytes() == b"an unrelated file"
    code, _, err = cli(capsys, *args, "--force")
    assert code == 0, err
    assert out.read_bytes()[:8] == b"\x89HDF\r\n\x1a\n"


def test_fitness_refuses_an_existing_out(tmp_path, capsys):
    out = tmp_path / "trial.json"
    out.write_text("{}")
    code, _, err = cli(capsys, "fitness", "--labels", LABELS, "--target", str(BUNNY_SMALL), "--preset", "smoke",
                       "--out", str(out))
    assert code == 2 and "trial.json" in err and "already exists" in err and "--force" in err, err
    assert out.read_text() == "{}"


# ---- exit 1 where it should be 2 -----------------------------------------------------------

def _random_bytes(path: Path, seed: int) -> Path:
    g = random.Random(seed)
    path.write_bytes(bytes(g.getrandbits(8) for _ in range(3000)))
    return path


def test_random_bytes_as_model_are_exit_2_naming_the_file(tmp_path, capsys):
    from autosynth.registration.learned.models import read_checkpoint

    # seed 17 makes torch's unpickler raise IndexError, 11 "pop from empty list"
    for seed in (17, 11, 0):
        ckpt = _random_bytes(tmp_path / f"random{seed}.pt", seed)
        with pytest.raises(InputError, match=f"random{seed}.pt.*not a readable checkpoint"):
            read_checkpoint(ckpt)
    a = tmp_path / "a.xyz"
    np.savetxt(a, np.random.default_rng(0).normal(size=(40, 3)))
    code, _, err = cli(capsys, "register", "--model", str(tmp_path / "random17.pt"), "--source", str(a), "--target", str(a))
    assert code == 2 and "random17.pt" in err and "Traceback" not in err, err


def test_checkpoint_with_objects_is_refused_without_torchs_advice(tmp_path):
    import fractions

    import torch

    from autosynth.registration.learned.models import read_checkpoint

    bad = tmp_path / "objects.pt"
    torch.save({"format": "x", "w": torch.zeros(2), "obj": fractions.Fraction(1, 3)}, bad)
    with pytest.raises(InputError) as e:
        read_checkpoint(bad)
    msg = str(e.value)
    assert "objects.pt" in msg and "refused: the file holds code (pickled globals, here fractions.Fraction)" in msg
    assert "weights_only" not in msg and "Re-running" not in msg and "corrupt" not in msg


@pytest.fixture
def deep_policy(tmp_path):
    p = tmp_path / "deep.json"
    p.write_text('{"a":' * 10000 + "1" + "}" * 10000)
    return p


@pytest.mark.parametrize("command", ["generate", "fitness", "show"])
def test_deeply_nested_policy_json_is_exit_2(tmp_path, capsys, deep_policy, command):
    out = tmp_path / ("x.png" if command == "show" else "x.h5" if command == "generate" else "x.json")
    argv = {"generate": ["generate", "--policy", str(deep_policy), "--num-shapes", "2", "--points", "16"],
            "fitness": ["fitness", "--policy", str(deep_policy), "--target", str(BUNNY_SMALL)],
            "show": ["show", str(deep_policy)]}[command]
    code, _, err = cli(capsys, *argv, "--out", str(out), "--preset", "smoke")
    assert code == 2 and "deep.json" in err and "nested too deeply" in err, err
    assert not out.exists()


def test_space_and_preset_folders_and_deep_yaml_are_exit_2(tmp_path, capsys):
    folder = tmp_path / "space.yaml"
    folder.mkdir()
    out = tmp_path / "d.h5"
    base = ["generate", "--labels", LABELS, "--num-shapes", "2", "--points", "16", "--out", str(out)]
    code, _, err = cli(capsys, *base, "--space", str(folder), "--preset", "smoke")
    assert code == 2 and "space.yaml" in err and "folder" in err, err
    code, _, err = cli(capsys, *base, "--preset", str(folder))
    assert code == 2 and "space.yaml" in err and "folder" in err, err
    deep = tmp_path / "deep.yaml"
    deep.write_text("[" * 10000 + "]" * 10000)
    code, _, err = cli(capsys, *base, "--space", str(deep), "--preset", "smoke")
    assert code == 2 and "deep.yaml" in err and "nested too deeply" in err, err
    assert not out.exists()


# ---- validation ----------------------------------------------------------------------------

@pytest.mark.parametrize("item,match", [
    ("fitness.iterations=3.5", "expected an integer, got 3.5"),
    ("fitness.iterations=true", "expected an integer, got true"),
    ("fitness.iterations=null", "expected an integer, got null"),
    ("fitness.lr=true", "expected a number, got true"),
    ("synth.normals=1", "expected true or false, got 1"),
    ("synth.union=3", "expected a string, got 3"),
    ("surrogate.widths=[16, 1.5]", "list items must be an integer"),
    ("surrogate.widths=16", "expected a list"),
    ("search.ray_resources.num_gpus=yes", "expected a number"),
])
def test_set_values_must_have_the_presets_types(item, match):
    with pytest.raises(InputError, match=match):
        C.load_preset("quick", [item])


def test_values_of_the_right_type_still_pass():
    cfg = C.load_preset("quick", ["fitness.lr=1", "fitness.iterations=7", "search.ray_address=127.0.0.1:6379",
                                  "search.ray_resources.num_gpus=1", "search.toy.optimum=[1,2,3,4,5,6,7,8,0,1,2]",
                                  "registration.pairs.max_rotation_deg=180"])
    assert cfg["fitness"]["lr"] == 1 and cfg["search"]["ray_address"] == "127.0.0.1:6379"
    for name in C.available_presets():  # the shipped presets agree with their own schema
        assert C.check_types(C.load_preset(name)) == []


def test_a_preset_file_is_held_to_the_same_types(tmp_path, capsys):
    import yaml

    cfg = C.load_preset("smoke")
    cfg["fitness"]["iterations"] = 3.5
    cfg["synth"]["normals"] = "yes"
    p = tmp_path / "mine.yaml"
    p.write_text(yaml.safe_dump(cfg))
    with pytest.raises(InputError) as e:
        C.load_preset(str(p))
    msg = str(e.value)
    assert "mine.yaml" in msg and "fitness.iterations: expected an integer, got 3.5" in msg
    assert "synth.normals: expected true or false, got 'yes'" in msg
    code, _, err = cli(capsys, "generate", "--labels", LABELS, "--out", str(tmp_path / "d.h5"), "--preset", str(p))
    assert code == 2 and "fitness.iterations" in err, err


# ---- messages ------------------------------------------------------------------------------

def _cloud(path: Path, n: int) -> Path:
    np.savetxt(path, np.random.default_rng(n).normal(size=(n, 3)))
    return path


@pytest.mark.parametrize("n", [1, 5])
@pytest.mark.parametrize("method", ["icp", "model"])
def test_register_needs_8_points_and_names_the_file(tmp_path, capsys, n, method):
    few = _cloud(tmp_path / f"few{n}.xyz", n)
    ok = _cloud(tmp_path / "ok.xyz", 50)
    pick = ["--method", "icp"] if method == "icp" else ["--model", str(tmp_path / "never-read.pt")]
    out = tmp_path / "r.json"
    code, _, err = cli(capsys, "register", *pick, "--source", str(few), "--target", str(ok), "--json", str(out))
    assert code == 2 and f"few{n}.xyz" in err and f"has {n} points, at least 8 needed" in err, err
    assert not out.exists()


def test_register_reads_with_the_one_loader(tmp_path, capsys):
    ok = _cloud(tmp_path / "ok.xyz", 50)
    folder = tmp_path / "folder.ply"
    folder.mkdir()
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    loop = tmp_path / "loop.ply"
    os.symlink(tmp_path / "loop2.ply", loop)
    os.symlink(loop, tmp_path / "loop2.ply")
    for path, want in ((folder, "found a folder"), (empty, "empty (0 bytes)"), (loop, "symbolic link loop"),
                       (tmp_path / "none.ply", "not found")):
        code, _, err = cli(capsys, "register", "--method", "icp", "--source", str(path), "--target", str(ok))
        assert code == 2 and path.name in err and want in err, (path, err)
        assert "Not a ply file" not in err


def _truncations(tmp_path: Path) -> list[Path]:
    """An ASCII PLY cut in its face list, one cut mid-line, and a cut binary PLY."""
    full = BUNNY_SMALL.read_bytes()
    out = []
    for frac in (0.6, 0.999):  # faces missing (0.6 loaded silently before), last line cut
        p = tmp_path / f"ascii{frac}.ply"
        p.write_bytes(full[:int(len(full) * frac)])
        out.append(p)
    p = tmp_path / "half_vertices.ply"
    header_end = full.index(b"end_header\n") + len(b"end_header\n")
    p.write_bytes(full[:header_end + 2000])  # inside the vertex list: 'setting an array element' before
    out.append(p)
    m = trimesh.load(BUNNY_SMALL, process=False)
    binary = trimesh.exchange.ply.export_ply(m, encoding="binary")
    p = tmp_path / "binary.ply"
    p.write_bytes(binary[: len(binary) // 2])
    out.append(p)
    return out


def test_truncated_ply_says_truncated(tmp_path, capsys):
    for p in _truncations(tmp_path):
        with pytest.raises(InputError, match=f"{p.name}: truncated"):
            load_object(p)
    assert len(load_object(BUNNY_SMALL).mesh.faces) > 0  # the whole file still loads
    ok = _cloud(tmp_path / "ok.xyz", 50)
    code, _, err = cli(capsys, "register", "--method", "icp", "--source", str(tmp_path / "ascii0.6.ply"), "--target", str(ok))
    assert code == 2 and "truncated" in err and "ascii0.6.ply" in err, err


def test_out_onto_a_folder_names_the_path(tmp_path, capsys):
    folder = tmp_path / "a_folder"
    folder.mkdir()
    for argv in (["generate", "--labels", LABELS, "--num-shapes", "2", "--points", "16", "--preset", "smoke"],
                 ["fitness", "--labels", LABELS, "--target", str(BUNNY_SMALL), "--preset", "smoke"],
                 ["show", str(BUNNY_SMALL), "--preset", "smoke"]):
        code, _, err = cli(capsys, *argv, "--out", str(folder))
        assert code == 2 and "a_folder" in err and "folder" in err, (argv, err)


def test_cut_off_journal_line_warns_once_without_a_python_warning(tmp_path):
    out = tmp_path / "run"
    toy = "tests.support.toy:fitness"
    args = ["search", "--preset", "smoke", "--target", str(BUNNY_SMALL), "--fitness", toy, "--set", "search.toy.work=0",
            "--trials", "6", "--population", "3", "--executor", "serial", "--seed", "2", "--out", str(out)]
    assert run_cli(*args).returncode == 0
    j = out / "journal.jsonl"
    text = j.read_text()
    j.write_text(text[: len(text) - 25])
    r = run_cli(*args, "--resume")
    assert r.returncode == 0, r.stderr
    both = r.stdout + r.stderr
    assert both.count("is cut off") == 1, both
    assert "Warning" not in both and "run.py" not in both and "src/autosynth" not in both, both


# ---- artefacts follow the umask -------------------------------------------------------------

@pytest.mark.parametrize("mask", [0o022, 0o002, 0o077])
def test_artefacts_follow_the_umask(tmp_path, mask):
    old = os.umask(mask)
    try:
        aio.write_json(tmp_path / "a.json", {"x": 1})
        aio.write_text(tmp_path / "b.txt", "x")
        with Journal(tmp_path / "journal.jsonl") as j:
            j.append({"trial": 0})
    finally:
        os.umask(old)
    want = 0o666 & ~mask
    for name in ("a.json", "b.txt", "journal.jsonl"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == want, (name, oct(want))


def test_current_umask_reads_without_changing_it():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        before = os.umask(0o022)
        os.umask(before)
        assert aio.current_umask() == before


# ---- issue 25: the contract's exit codes and checks before the work ---------------------------

@pytest.mark.parametrize("argv", [["search", "--bogus"], ["nocmd"], ["status"], ["register", "--source"]])
def test_usage_errors_exit_2(argv):
    """Old code: exit 1 and "error: NoSuchOption" (typer's own copy of click raises its own
    UsageError, which the entry point did not catch)."""
    r = run_cli(*argv)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Error:" in r.stderr and "Traceback" not in r.stderr


def _collinear(path):
    t = np.linspace(-0.05, 0.05, 40)
    np.savetxt(path, np.stack([t, 2 * t, -t], axis=1))  # a line: no pose is determined
    return path


def test_register_refuses_a_collinear_cloud(tmp_path, capsys):
    """Old code printed an arbitrary pose with exit 0 (fitness refused the same file)."""
    line = _collinear(tmp_path / "line.xyz")
    good = tmp_path / "ok.xyz"
    np.savetxt(good, np.random.default_rng(0).normal(size=(60, 3)) * 0.05)
    code, out, err = cli(capsys, "register", "--method", "icp", "--source", str(line), "--target", str(good))
    assert code == 2 and "line.xyz" in err and "collinear" in err and out == ""


@pytest.mark.parametrize("kind", ["collinear", "nan"])
def test_search_checks_the_target_before_the_first_trial(tmp_path, kind):
    """Old code ran every trial and left a run folder (with the real fitness every trial
    failed, exit 1; the toy fitness ignores the target, so old code even exited 0)."""
    tgt = _collinear(tmp_path / "t.xyz") if kind == "collinear" else tmp_path / "t.xyz"
    if kind == "nan":
        pts = np.random.default_rng(1).normal(size=(50, 3))
        pts[7, 1] = np.nan
        np.savetxt(tgt, pts)
    out = tmp_path / "run"
    r = run_cli("search", "--preset", "smoke", "--target", str(tgt), "--fitness", "tests.support.toy:fitness",
                "--trials", "4", "--population", "2", "--out", str(out))
    assert r.returncode == 2 and "t.xyz" in r.stderr, r.stderr
    assert not out.exists()


def test_negative_max_instances_names_the_option(tmp_path, bop_scenes):
    """Old code: "no target instances to evaluate", without naming the option."""
    r = run_cli("evaluate", "--method", "icp", "--bop-root", str(bop_scenes), "--dataset", "lmo",
                "--max-instances", "-1", "--out", str(tmp_path / "rep"), "--no-progress", "--preset", "smoke")
    assert r.returncode == 2 and "--max-instances" in r.stderr, r.stderr
    assert not (tmp_path / "rep").exists()


_SIGNAL_IN_IMPORT = r'''
import importlib.abc, os, signal, sys, time

from autosynth import cli

class Pybind11Init(importlib.abc.MetaPathFinder):
    """Open3D's extension module as pybind11 builds it: an exception raised while its init
    runs (here the SIGTERM's KeyboardInterrupt, delivered by the real handler) comes out of
    the import as "ImportError: initialization failed" (PYBIND11_MODULE's raise_from)."""
    def find_spec(self, name, path=None, target=None):
        if name == "open3d":
            try:
                os.kill(os.getpid(), int(os.environ["SIG"]))
                time.sleep(10)
            except KeyboardInterrupt as e:
                raise ImportError("initialization failed") from e
        return None

sys.meta_path.insert(0, Pybind11Init())
sys.exit(cli.main(sys.argv[1:]))
'''


@pytest.mark.parametrize("sig, code, word", [(15, 143, "terminated"), (2, 130, "interrupted")])
def test_a_signal_while_open3d_is_imported_keeps_its_exit_status(tmp_path, sig, code, word):
    """Old code: exit 1 and "error: ImportError: initialization failed" (SIGTERM; SIGINT alike)."""
    import subprocess
    import sys

    cloud = tmp_path / "c.xyz"
    np.savetxt(cloud, np.random.default_rng(0).normal(size=(60, 3)) * 0.05)
    env = dict(os.environ)
    env.pop("AUTOSYNTH_DEBUG", None)
    env["SIG"] = str(sig)
    r = subprocess.run([sys.executable, "-c", _SIGNAL_IN_IMPORT, "register", "--method", "icp", "--source",
                        str(cloud), "--target", str(cloud)], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == code, (r.returncode, r.stderr)
    assert word in r.stderr and "ImportError" not in r.stderr
