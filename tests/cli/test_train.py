"""`autosynth train` and `autosynth register` through the real console entry point."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import trimesh

from tests.support.common import run_cli, run_here

SMALL = ["--preset", "smoke", "--set", "registration.train.iterations=3", "--set", "registration.train.val_every=3",
         "--set", "registration.train.val_pairs=2", "--set", "threads=1", "--quiet"]


@pytest.fixture(scope="module")
def mesh_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("meshes")
    trimesh.creation.box(extents=(1.0, 0.5, 0.3)).export(d / "box.obj")
    trimesh.creation.cone(0.5, 1.0).export(d / "cone.off")
    trimesh.creation.icosphere(subdivisions=2).export(d / "ball.ply")
    return d


@pytest.fixture(scope="module")
def run(mesh_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "bpnet-run"
    r = run_cli("train", "bpnet", "--data", str(mesh_dir), "--out", str(out), "--seed", "1", *SMALL)
    assert r.returncode == 0, r.stderr
    assert str(out) in r.stdout and "R@10deg" in r.stdout
    return out


@pytest.fixture(scope="module")
def clouds(tmp_path_factory):
    d = tmp_path_factory.mktemp("clouds")
    rng = np.random.default_rng(0)
    src = rng.normal(scale=0.05, size=(400, 3))
    tgt = src[:250] + [0.0, 0.0, 0.6]
    trimesh.PointCloud(src).export(d / "a.ply")
    trimesh.PointCloud(tgt).export(d / "b.ply")
    return d / "a.ply", d / "b.ply"


def _pose(stdout: str) -> np.ndarray:
    rows = [list(map(float, line.split())) for line in stdout.strip().splitlines()[-4:]]
    T = np.array(rows)
    assert T.shape == (4, 4)
    return T


def test_train_writes_run_folder(run):
    for name in ("best.pt", "last.pt", "log.csv", "metrics.json", "config.yaml"):
        assert (run / name).is_file()
    m = json.loads((run / "metrics.json").read_text())
    assert m["net"] == "bpnet" and m["steps"] == 3 and m["seed"] == 1
    # what 3 steps must leave: 3 finite losses logged, 3 Adam updates of every parameter
    import csv

    import torch

    with open(run / "log.csv") as fh:
        losses = [(int(r["step"]), float(r["loss"])) for r in csv.DictReader(fh) if r["loss"]]
    assert [s for s, _ in losses] == [1, 2, 3] and all(np.isfinite(v) and v > 0 for _, v in losses), losses
    last = torch.load(run / "last.pt", weights_only=False)
    assert last["step"] == 3
    n_params = len(last["model"])
    state = last["optimizer"]["state"]
    assert state and all(int(s["step"]) == 3 for s in state.values()), "Adam did not step 3 times"
    assert all(torch.isfinite(v).all() for v in last["model"].values() if v.is_floating_point()), n_params


def _main(*argv):
    """The same entry point in-process (fast), returning (exit status, stdout, stderr)."""
    from autosynth.cli import main

    try:
        main(list(argv))
        return 0
    except SystemExit as e:
        return int(e.code or 0)


def test_register_with_run_folder_and_checkpoint_file(run, clouds, tmp_path, capsys):
    a, b = clouds
    r1 = run_cli("register", "--model", str(run), "--source", str(a), "--target", str(b), "--json", str(tmp_path / "r.json"))
    assert r1.returncode == 0, r1.stderr
    T = _pose(r1.stdout)
    assert np.isfinite(T).all()
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-5)  # a rotation, not a reflection
    # the checkpoint reloads to the same network: the Python API on the same clouds gives
    # the pose the command printed (and wrote to --json)
    from autosynth.registration.learned.models import load_registrar

    reg = load_registrar(str(run), device="cpu")
    api = reg.register(np.asarray(trimesh.load(a).vertices), np.asarray(trimesh.load(b).vertices)).pose
    np.testing.assert_allclose(api, json.loads((tmp_path / "r.json").read_text())["pose"], atol=1e-9)
    assert _main("register", "--model", str(run / "best.pt"), "--source", str(a), "--target", str(b)) == 0
    np.testing.assert_allclose(_pose(capsys.readouterr().out), T, atol=1e-7)
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["method"] == "bpnet" and np.allclose(res["pose"], T, atol=1e-7)


def test_register_bad_inputs_exit_2(run, clouds, tmp_path, capsys):
    a, b = clouds
    nan = tmp_path / "nan.ply"
    pts = np.random.default_rng(0).normal(size=(50, 3))
    pts[3] = np.nan
    trimesh.PointCloud(pts).export(nan)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes((run / "best.pt").read_bytes()[:300])
    flat = tmp_path / "flat.xyz"
    flat.write_text("1 2\n3 4\n")
    out = tmp_path / "never.json"
    # one through a real subprocess, the rest through the same entry point in-process
    r = run_cli("register", "--model", str(corrupt), "--source", str(a), "--target", str(b), "--json", str(out))
    assert r.returncode == 2 and r.stderr.startswith("error:") and "corrupt.pt" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not out.exists()
    cases = [
        ["--model", str(run), "--source", str(nan), "--target", str(b)],
        ["--model", str(tmp_path / "missing.pt"), "--source", str(a), "--target", str(b)],
        ["--method", f"idam:{run}", "--source", str(a), "--target", str(b)],
        ["--model", str(run), "--method", "icp", "--source", str(a), "--target", str(b)],
        ["--model", str(run), "--source", str(flat), "--target", str(b)],
        ["--model", str(run), "--source", str(a), "--target", str(tmp_path / "nope.ply")],
    ]
    for args in cases:
        assert _main("register", *args, "--json", str(out)) == 2, args
        err = capsys.readouterr().err
        assert err.startswith("error:") and "Traceback" not in err, err
        assert not out.exists()


def test_train_bad_inputs_exit_2(mesh_dir, tmp_path, capsys):
    out = tmp_path / "run"
    r = run_cli("train", "bpnet", "--data", str(tmp_path / "missing"), "--out", str(out), *SMALL)
    assert r.returncode == 2 and "not found" in r.stderr and not out.exists()
    for args in (["pointnet", "--data", str(mesh_dir)],
                 ["idam", "--data", str(mesh_dir), "--set", "registration.idam.features=sift"],
                 ["bpnet", "--data", str(mesh_dir), "--set", "registration.pairs.source_points=0"],
                 ["bpnet", "--data", str(mesh_dir), "--set", "registration.bpnet.kk=3"]):
        assert _main("train", *args, "--out", str(out), *SMALL) == 2, args
        assert "Traceback" not in capsys.readouterr().err
    assert not (out / "best.pt").exists() and not (out / "last.pt").exists()


@pytest.mark.slow
def test_train_resumes_after_kill(mesh_dir, tmp_path, capsys):
    out = tmp_path / "killed"
    # enough steps that the run is still going when it is killed: steps with a checkpoint
    # each take ~0.1 s here, so the 60 steps leave seconds of margin after the first
    # checkpoint, while the resume (which redoes nearly all of them) stays short
    iters = 60
    args = ["train", "idam", "--data", str(mesh_dir), "--out", str(out), "--preset", "smoke", "--quiet",
            "--set", f"registration.train.iterations={iters}", "--set", "registration.train.checkpoint_every=1",
            "--set", "registration.train.val_every=100", "--set", "registration.train.val_pairs=2", "--set", "threads=1"]
    env = dict(os.environ)
    env.pop("AUTOSYNTH_DEBUG", None)
    proc = subprocess.Popen([sys.executable, "-m", "autosynth", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    deadline = time.time() + 300
    while not (out / "last.pt").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    time.sleep(0.2)
    assert proc.poll() is None, "training ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    import torch

    step = torch.load(out / "last.pt", weights_only=True)["step"]
    assert 0 < step < iters
    r = run_cli("train", *args[1:], "--resume")
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["steps"] == iters and m["steps_this_run"] == iters - step
    r = run_here(capsys, "train", *args[1:])  # the folder is not empty: refuses without --resume (in-process)
    assert r.returncode == 2 and "--resume" in r.stderr


@pytest.mark.slow
def test_train_group_sigterm_is_a_clean_interruption(mesh_dir, tmp_path):
    """`kill -- -PGID` (a scheduler's SIGTERM to the job) reaches the DataLoader worker too:
    the run must end as terminated (143, one line), not with torch's worker-death traceback."""
    out = tmp_path / "termed"
    iters = 60  # as in test_train_resumes_after_kill: seconds of margin, a short resume
    args = ["train", "bpnet", "--data", str(mesh_dir), "--out", str(out), "--preset", "smoke", "--quiet",
            "--set", f"registration.train.iterations={iters}", "--set", "registration.train.checkpoint_every=1",
            "--set", "registration.train.val_every=100", "--set", "registration.train.val_pairs=2",
            "--set", "registration.train.workers=1", "--set", "threads=1"]
    env = dict(os.environ)
    env.pop("AUTOSYNTH_DEBUG", None)
    proc = subprocess.Popen([sys.executable, "-m", "autosynth", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=env, start_new_session=True)
    deadline = time.time() + 300
    while not (out / "last.pt").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    time.sleep(0.2)
    assert proc.poll() is None, "training ended before it could be terminated"
    os.killpg(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    err = err.decode()
    assert proc.returncode == 143, err
    assert "Traceback" not in err and "killed by signal" not in err, err
    assert "terminated" in err
    r = run_cli("train", *args[1:], "--resume")
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "metrics.json").read_text())["steps"] == iters
