"""Target dataset, one fitness trial, the `autosynth fitness` command."""

from __future__ import annotations

import json
import multiprocessing as mp

import numpy as np
import pytest

from autosynth.config import load_preset
from autosynth.errors import InputError
from autosynth.fitness import run_trial
from autosynth.fitness.settings import read_settings, surrogate_checkpoint_key, trial_threads
from autosynth.target import clear_cache, make_target
from tests.support.common import BUNNY, BUNNY_SMALL, run_cli, run_main

POLICY = "2,2,2,1,1,1,2,2,2,1,0"
KEYS = {"fitness", "policy", "seed", "seconds", "curve", "peak_rss_mb", "iters_per_s", "provenance"}


def _smoke(*sets):
    return load_preset("smoke", ["threads=1", *sets])


# ----------------------------------------------------------------------------- target
def test_target_shape_normalisation_and_cache(data_dir):
    a = make_target(BUNNY_SMALL, rotations=6, points=200, seed=0)
    assert a.shape == (6, 200, 3) and a.dtype == np.float32
    assert not a.flags.writeable
    r = np.linalg.norm(a, axis=2)
    assert r.max() <= 1.0 + 1e-5 and r.max() > 0.8  # unit sphere, farthest point near 1
    assert make_target(BUNNY_SMALL, 6, 200, 0) is a  # cached
    b = make_target(BUNNY_SMALL, 6, 200, 1)
    assert not np.array_equal(a, b)
    assert not np.allclose(a[0].mean(0), a[1].mean(0), atol=1e-3)  # the copies are not one copy


def test_target_copies_are_rotated_surface_samples_of_the_normalised_box(tmp_path):
    """A box of extents 1 x 2 x 3 centred at (7, -3, 5): normalised (bounding-box centre at
    the origin, farthest point at 1) its half extents are (1, 2, 3) / sqrt(14), worked out
    by hand. Each copy is that box under some rotation, sampled on its surface: rotated
    back onto its principal axes (a box's surface covariance is diagonal in its axes,
    eigenvalues in the order of the extents) every point lies on a face, i.e. its largest
    |coordinate| / half extent is 1. Off-centre, mis-scaled, unrotated or volume samples fail."""
    import trimesh

    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    box.apply_translation([7.0, -3.0, 5.0])
    path = tmp_path / "box.ply"
    box.export(path)
    t = make_target(path, rotations=4, points=3000, seed=0).astype(np.float64)
    half = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    axes = []
    for copy in t:
        np.testing.assert_allclose(np.linalg.norm(copy, axis=1).max(), 1.0, atol=0.02)  # corners sampled near
        _, v = np.linalg.eigh(copy.T @ copy / len(copy))  # about the origin: the box centre
        for _ in range(100):  # then align exactly: each point onto its face, orthogonal Procrustes
            q = copy @ v  # eigenvalues ascending <-> extents ascending
            face = np.argmax(np.abs(q) / half, axis=1)
            y = np.clip(q, -half, half)
            y[np.arange(len(y)), face] = np.sign(q[np.arange(len(y)), face]) * half[face]
            u, _, wt = np.linalg.svd(copy.T @ y)
            v = u @ wt
        q = np.abs(copy @ v) / half
        np.testing.assert_allclose(q.max(axis=1), 1.0, atol=1e-4)  # on a face
        assert (q <= 1.0 + 1e-4).all()  # and inside the box
        axes.append(np.abs(v[:, 2]))
    # the copies are rotated differently: the long axis points elsewhere in each
    assert min(np.linalg.norm(axes[i] - axes[j]) for i in range(4) for j in range(i)) > 0.05


def test_folder_target_spreads_rotations_over_its_objects(tmp_path, data_dir):
    import shutil

    d = tmp_path / "set"
    d.mkdir()
    shutil.copy(BUNNY_SMALL, d / "a_bunny.ply")
    shutil.copy(data_dir / "bop_lmo" / "models_eval" / "obj_000001.ply", d / "b_ape.ply")
    t = make_target(d, rotations=4, points=300, seed=0)
    bunny = make_target(BUNNY_SMALL, rotations=4, points=300, seed=0)
    # copies 0 and 2 show the bunny (same rotation and sample streams), 1 and 3 the ape
    np.testing.assert_array_equal(t[0], bunny[0])
    np.testing.assert_array_equal(t[2], bunny[2])
    assert not np.array_equal(t[1], bunny[1])
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no mesh or point-cloud file"):
        make_target(empty, rotations=2, points=10)


def test_point_cloud_target_is_a_rotated_subset(tmp_path):
    g = np.random.default_rng(0)
    cloud = g.normal(size=(300, 3)) * [1.0, 2.0, 3.0] + 7.0
    p = tmp_path / "cloud.xyz"
    np.savetxt(p, cloud)
    t = make_target(p, rotations=3, points=300, seed=0)
    c = (cloud.min(0) + cloud.max(0)) / 2
    norms = np.sort(np.linalg.norm(cloud - c, axis=1))
    norms /= norms[-1]
    for copy in t:  # a rotation keeps every distance to the centre
        np.testing.assert_allclose(np.sort(np.linalg.norm(copy, axis=1)), norms, atol=1e-5)


def test_target_rotations_are_uniform_on_so3():
    from autosynth import seeding
    from autosynth.geometry.rotations import random_rotations  # what make_target draws D_tgt's poses with
    from tests.support import so3_law

    Rs = random_rotations(4000, seeding.rng(0, "so3-test"))
    assert Rs.shape == (4000, 3, 3)
    so3_law.assert_haar(Rs)
    with pytest.raises(AssertionError, match="uniform-SO"):
        so3_law.assert_haar(so3_law.uniform_in_angle(4000, seeding.rng(1, "so3-test")))


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("case", ["missing", "empty", "nonfinite", "all_equal", "flat_cloud", "flat_mesh", "line"])
def test_bad_targets_raise_naming_the_file(tmp_path, case):
    if case == "missing":
        p = tmp_path / "nope.ply"
    elif case == "empty":
        p = _write(tmp_path, "empty.ply", "")
    elif case == "nonfinite":
        p = _write(tmp_path, "nan.xyz", "0 0 0\n1 0 0\nnan 1 0\n0 0 1\n")
    elif case == "all_equal":
        p = _write(tmp_path, "same.xyz", "1 2 3\n" * 10)
    elif case == "flat_cloud":
        g = np.random.default_rng(0)
        pts = np.c_[g.random((50, 2)), np.full(50, 0.5)]
        p = tmp_path / "plane.xyz"
        np.savetxt(p, pts)
    elif case == "line":
        t = np.linspace(0, 1, 20)[:, None]
        p = tmp_path / "line.xyz"
        np.savetxt(p, t * [1.0, 2.0, 3.0])
    else:
        p = _write(tmp_path, "plane.off", "OFF\n4 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n3 0 2 3\n")
    clear_cache()
    with pytest.raises(InputError) as e:
        make_target(p, 4, 32, 0)
    assert p.name in str(e.value)


def test_bad_sizes():
    with pytest.raises(InputError):
        make_target(BUNNY_SMALL, 0, 10, 0)
    with pytest.raises(InputError):
        make_target(BUNNY_SMALL, 2, 0, 0)


# ----------------------------------------------------------------------------- threads
def test_trial_threads(monkeypatch):
    monkeypatch.delenv("AUTOSYNTH_PARALLEL_TRIALS", raising=False)
    assert trial_threads(3) == 3
    assert trial_threads(0) >= 1
    monkeypatch.setenv("AUTOSYNTH_PARALLEL_TRIALS", "1000")
    assert trial_threads(0) == 1
    assert trial_threads(2) == 2
    with pytest.raises(InputError):
        trial_threads(-1)


# ----------------------------------------------------------------------------- trials
def test_trial_keys_and_bitwise_determinism(data_dir):
    cfg = _smoke()
    a = run_trial(POLICY, str(BUNNY), cfg, seed=4)
    assert KEYS <= set(a)
    assert np.isfinite(a["fitness"]) and a["fitness"] > 0
    assert a["policy"] == dict(zip(a["policy"], [2, 2, 2, 1, 1, 1, 2, 2, 2, 1, 0]))
    assert len(a["policy"]) == 11 and a["seed"] == 4 and a["threads"] == 1
    assert [c["iteration"] for c in a["curve"]] == [5, 10]
    assert a["peak_rss_mb"] > 0 and a["iters_per_s"] > 0
    json.dumps(a, allow_nan=False)  # strict JSON
    b = run_trial(POLICY, str(BUNNY), cfg, seed=4)
    assert a["fitness"] == b["fitness"] and a["curve"] == b["curve"]
    c = run_trial(POLICY, str(BUNNY), cfg, seed=5)
    assert c["fitness"] != a["fitness"]


def test_fitness_is_the_trained_surrogates_chamfer_on_d_tgt_of_the_policys_d_syn(data_dir, tmp_path):
    """The fitness recomputed outside the trial from its checkpoint (the checkpoint format
    is a contract): D_syn is the policy's own dataset (`generate_points` of that policy
    with the trial's D_syn seed), and the fitness is the mean Chamfer x 1e3 of the saved
    weights' reconstructions of D_tgt (`make_target` with the preset's target settings).
    A trial that trains on another policy's shapes, scores another set, or drops the
    scale fails here; two policies give two fitness values."""
    import torch

    from autosynth import seeding
    from autosynth.fitness.training import SCALE, evaluate_chamfer
    from autosynth.nn.surrogate import SurrogateAE, SurrogateSpec
    from autosynth.policy import Policy
    from autosynth.synth import generate_points

    cfg = _smoke()
    fit, tgt = cfg["fitness"], cfg["target"]
    spec = SurrogateSpec.from_config(cfg["surrogate"])
    got = {}
    for labels in ("0,0,0,0,0,0,0,0,0,0,0", "8,8,8,8,8,8,8,8,8,8,8"):
        ck = tmp_path / f"{labels[0]}.ckpt"
        r = run_trial(labels, None, cfg, seed=0, checkpoint=ck)
        state = torch.load(ck, weights_only=True)
        want = generate_points(Policy.from_labels(labels), fit["num_shapes"], spec.points,
                               seeding.derive_int(0, "fitness", "dsyn"), union=str(cfg["synth"]["union"]))
        np.testing.assert_array_equal(state["d_syn"].numpy(), want)
        model = SurrogateAE(spec)
        model.load_state_dict(state["model"])
        d_tgt = make_target(tgt["path"], tgt["rotations"], tgt["points"], tgt["seed"])
        again = float((evaluate_chamfer(model, d_tgt, fit["eval_batch"]) * SCALE).mean())
        assert r["fitness"] == pytest.approx(again, rel=1e-9, abs=0), (labels, r["fitness"], again)
        assert 0.5 < r["fitness"] < 1e3  # x 1e3 of a squared distance on the unit sphere
        got[labels] = r["fitness"]
    assert len(set(got.values())) == 2


def test_trial_rejects_bad_input(data_dir, tmp_path):
    with pytest.raises(InputError):
        run_trial("9,0,0,0,0,0,0,0,0,0,0", None, _smoke(), 0)
    with pytest.raises(InputError):
        run_trial(POLICY, str(tmp_path / "missing.ply"), _smoke(), 0)
    with pytest.raises(InputError):
        run_trial(POLICY, None, _smoke("fitness.iterations=0"), 0)
    with pytest.raises(InputError):
        run_trial(POLICY, None, _smoke(), -1)


def test_trial_is_picklable_and_runs_in_a_worker_process(data_dir):
    cfg = load_preset("smoke")  # threads 0: automatic, 1 inside a worker process
    # a spawned worker receives the task (function, policy, target, config, seed) pickled:
    # an unpicklable function or config fails here, and the worker's fitness must be ours
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        r = pool.apply(run_trial, (POLICY, None, cfg, 4))
    assert r["threads"] == 1
    local = run_trial(POLICY, None, _smoke(), 4)  # same thread count, same process kind of work
    assert r["fitness"] == local["fitness"]


@pytest.mark.slow
def test_fitness_ranks_the_target_itself_above_unrelated_shapes(data_dir):
    """What the search relies on: a surrogate trained on D_syn reconstructs D_tgt better
    the closer D_syn is to the target. Trained (the trial's own training and scoring
    functions, smoke network) on 16 rotated copies of the target object itself, on a unit
    sphere and on a flat square plate (both also randomly rotated, unit-sphere sized like
    the target), the fitness on D_tgt (other rotations and samples) must be lowest for the
    target object, by a margin (measured: 39 vs 54 plate, 81 sphere at seed 0; 40 vs 59,
    67 at seed 1). The order of sphere and plate is not known in advance: not checked."""
    import torch
    from scipy.spatial.transform import Rotation

    from autosynth import seeding
    from autosynth.fitness.training import SCALE, evaluate_chamfer, train_surrogate
    from autosynth.nn.surrogate import SurrogateAE, SurrogateSpec, init_parameters

    cfg = _smoke()
    spec = SurrogateSpec.from_config(cfg["surrogate"])
    P, n = spec.points, 16
    d_tgt = make_target(BUNNY_SMALL, 8, P, 0)
    g = seeding.rng(0, "fitness-order")

    def rotated(make):
        return np.stack([make() @ R.T for R in Rotation.random(n, random_state=g).as_matrix()]).astype(np.float32)

    def sphere():
        x = g.standard_normal((P, 3))
        return x / np.linalg.norm(x, axis=1, keepdims=True)

    def plate():
        x = np.c_[g.uniform(-1, 1, (P, 2)), np.zeros(P)]
        return x / np.linalg.norm(x, axis=1).max()

    d_syn = {"target": np.array(make_target(BUNNY_SMALL, n, P, 1)), "sphere": rotated(sphere), "plate": rotated(plate)}
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        fit = {}
        for name, data in d_syn.items():
            model = SurrogateAE(spec)
            init_parameters(model, seeding.torch_generator(0, "init"))  # the same start for all three
            train_surrogate(model, data, iterations=120, batch_size=4, lr=0.005, seed=0, log_every=120)
            fit[name] = float(evaluate_chamfer(model, d_tgt).mean() * SCALE)
    finally:
        torch.set_num_threads(old)
    assert fit["target"] < 0.8 * min(fit["sphere"], fit["plate"]), fit


# ----------------------------------------------------------------------------- CLI
def _policy_file(tmp_path, labels=(2, 2, 2, 1, 1, 1, 2, 2, 2, 1, 0)):
    from autosynth.policy import OPS

    p = tmp_path / "policy.json"
    p.write_text(json.dumps(dict(zip(OPS, labels))))
    return p


def test_cli_fitness_writes_trial(tmp_path, data_dir):
    out = tmp_path / "trial.json"
    r = run_cli("fitness", "--policy", str(_policy_file(tmp_path)), "--target", str(BUNNY_SMALL),
                "--preset", "smoke", "--seed", "2", "--out", str(out), "--device", "cpu", "--set", "threads=1")
    assert r.returncode == 0, r.stderr
    assert "fitness" in r.stdout
    d = json.loads(out.read_text())
    assert KEYS <= set(d) and d["seed"] == 2 and d["device"] == "cpu"
    assert d["provenance"]["autosynth_version"]
    assert f"{d['fitness']:.4f}" in r.stdout


@pytest.mark.parametrize("case", ["preset", "policy", "target", "flat", "set"])
def test_cli_fitness_bad_input_exit_2_and_no_output(tmp_path, case, data_dir, capsys):
    out = tmp_path / "trial.json"
    args = ["fitness", "--policy", str(_policy_file(tmp_path)), "--preset", "smoke", "--out", str(out)]
    if case == "preset":
        args[args.index("smoke")] = "nosuchpreset"
    elif case == "policy":
        args[2] = str(_policy_file(tmp_path, labels=(2,) * 10 + (9,)))
    elif case == "target":
        args += ["--target", str(tmp_path / "missing.ply")]
    elif case == "flat":
        p = tmp_path / "plane.off"
        p.write_text("OFF\n4 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n3 0 2 3\n")
        args += ["--target", str(p)]
    else:
        args += ["--set", "fitness.iteratons=3"]
    if case == "preset":  # one case through a real subprocess, the others in-process (no torch import each)
        r = run_cli(*args)
        code, err = r.returncode, r.stderr
    else:
        capsys.readouterr()
        code, err = run_main(*args), capsys.readouterr().err
    assert code == 2, (code, err)
    assert "error" in err.lower()
    if case == "preset":
        assert "smoke" in err and "quick" in err and "paper" in err
    if case == "policy":
        assert "policy.json" in err
    assert not out.exists()
    assert not any(tmp_path.glob(".trial.json*"))


def test_two_threads_bitwise_determinism(data_dir):
    cfg = _smoke("threads=2", "fitness.iterations=4", "fitness.log_every=2")
    a = run_trial(POLICY, None, cfg, seed=8)
    b = run_trial(POLICY, None, cfg, seed=8)
    assert a["threads"] == 2
    assert a["fitness"] == b["fitness"] and a["curve"] == b["curve"]


# ----------------------------------------------------------------------------- fidelity
def test_score_read_from_a_longer_run_equals_the_shorter_trial(data_dir):
    """Constant-LR Adam + a batch stream fixed by (seed, iteration): the fitness scored at
    iteration 6 of a 14-iteration run is the 6-iteration trial's fitness to the last bit."""
    short = run_trial(POLICY, None, _smoke("fitness.iterations=6"), seed=3)
    mid = run_trial(POLICY, None, _smoke("fitness.iterations=10"), seed=3)
    long = run_trial(POLICY, None, _smoke("fitness.iterations=14"), seed=3, score_at=[6, 10, 99])
    assert long["fitness_at"] == {"6": short["fitness"], "10": mid["fitness"], "14": long["fitness"]}
    assert short["fitness_at"] == {"6": short["fitness"]} and short["resumed_from"] == 0
    # scoring on the way does not perturb training
    plain = run_trial(POLICY, None, _smoke("fitness.iterations=14"), seed=3)
    assert plain["fitness"] == long["fitness"] and plain["curve"] == long["curve"]


def test_resume_from_checkpoint_equals_an_uninterrupted_trial(data_dir, tmp_path):
    ck = tmp_path / "t.ckpt"
    first = run_trial(POLICY, None, _smoke("fitness.iterations=5"), seed=2, checkpoint=ck)
    assert ck.is_file() and first["resumed_from"] == 0
    cont = run_trial(POLICY, None, _smoke("fitness.iterations=12"), seed=2, resume=ck,
                     checkpoint=tmp_path / "t12.ckpt", score_at=[3, 8])
    whole = run_trial(POLICY, None, _smoke("fitness.iterations=12"), seed=2, score_at=[8])
    assert cont["resumed_from"] == 5
    assert cont["fitness"] == whole["fitness"]
    assert cont["fitness_at"] == {"8": whole["fitness_at"]["8"], "12": whole["fitness"]}
    again = run_trial(POLICY, None, _smoke("fitness.iterations=15"), seed=2, resume=tmp_path / "t12.ckpt")
    assert again["fitness"] == run_trial(POLICY, None, _smoke("fitness.iterations=15"), seed=2)["fitness"]


def test_resume_rejects_a_foreign_or_broken_checkpoint(data_dir, tmp_path):
    ck = tmp_path / "t.ckpt"
    run_trial(POLICY, None, _smoke("fitness.iterations=4"), seed=2, checkpoint=ck)
    with pytest.raises(InputError, match="another policy"):
        run_trial(POLICY, None, _smoke("fitness.iterations=8"), seed=3, resume=ck)
    with pytest.raises(InputError, match="another policy"):
        run_trial(POLICY, None, _smoke("fitness.iterations=8", "fitness.lr=0.01"), seed=2, resume=ck)
    with pytest.raises(InputError, match="beyond"):
        run_trial(POLICY, None, _smoke("fitness.iterations=3"), seed=2, resume=ck)
    bad = tmp_path / "bad.ckpt"
    bad.write_text("not a checkpoint")
    with pytest.raises(InputError, match="bad.ckpt"):
        run_trial(POLICY, None, _smoke("fitness.iterations=8"), seed=2, resume=bad)
    with pytest.raises(InputError, match="not found"):
        run_trial(POLICY, None, _smoke("fitness.iterations=8"), seed=2, resume=tmp_path / "none.ckpt")


class _Payload:
    """Unpickling this calls ``os.system(cmd)``: what a crafted checkpoint would run."""

    def __init__(self, cmd: str):
        self.cmd = cmd

    def __reduce__(self):
        import os

        return (os.system, (self.cmd,))


def test_a_malicious_fitness_checkpoint_is_refused_without_running_its_code(tmp_path):
    """A pickle that runs a shell command on load, placed where a rung checkpoint goes:
    the old ``torch.load(weights_only=False)`` ran it (the marker file appeared) before the
    format check; now the load refuses it (InputError naming the file) and nothing runs."""
    import torch

    from autosynth.fitness.checkpoints import load_checkpoint

    marker = tmp_path / "pwned"
    bad = tmp_path / "3-r0.ckpt"
    torch.save({"format": "autosynth-fitness-checkpoint-1", "key": "k", "iteration": 1,
                "model": _Payload(f"touch {marker}")}, bad)
    with pytest.raises(InputError, match="3-r0.ckpt.*objects other than tensors") as ei:
        load_checkpoint(bad, "k")
    assert "weights_only=False" not in str(ei.value)  # not torch's advice to run the file's code
    with pytest.raises(InputError, match="3-r0.ckpt"):
        run_trial(POLICY, None, _smoke("fitness.iterations=4"), seed=2, resume=bad)
    assert not marker.exists(), "the checkpoint's code ran on load"


def test_a_checkpoint_from_before_d_syn_was_a_tensor_still_resumes(data_dir, tmp_path):
    """Checkpoints written by earlier versions hold D_syn as a NumPy array: they still load
    (the array's reconstruction is allowed, nothing else) and resume bitwise as before."""
    import torch

    ck = tmp_path / "t.ckpt"
    run_trial(POLICY, None, _smoke("fitness.iterations=4"), seed=2, checkpoint=ck)
    state = torch.load(ck, weights_only=True)
    state["d_syn"] = state["d_syn"].numpy()  # the old format
    torch.save(state, ck)
    cont = run_trial(POLICY, None, _smoke("fitness.iterations=7"), seed=2, resume=ck)
    assert cont["resumed_from"] == 4
    assert cont["fitness"] == run_trial(POLICY, None, _smoke("fitness.iterations=7"), seed=2)["fitness"]


# ----------------------------------------------------------------------------- noise reduction
def test_common_random_numbers_use_the_search_seed_not_the_trial_seed(data_dir):
    """fitness.crn: D_syn, initial weights and batches come from config["seed"]: a crn
    trial under search seed 4 is bitwise the plain trial with seed 4, whatever its own seed."""
    plain4 = run_trial(POLICY, None, _smoke("fitness.iterations=4"), seed=4)
    crn = run_trial(POLICY, None, _smoke("fitness.iterations=4", "fitness.crn=true", "seed=4"), seed=9)
    assert crn["fitness"] == plain4["fitness"] and crn["curve"] == plain4["curve"]
    assert crn["seed"] == 9 and crn["crn"] is True and crn["stream_seed"] == 4
    other = run_trial(POLICY, None, _smoke("fitness.iterations=4", "fitness.crn=true", "seed=5"), seed=9)
    assert other["fitness"] != crn["fitness"]
    # off (the presets' default): the trial seed drives everything, as before
    off = run_trial(POLICY, None, _smoke("fitness.iterations=4", "seed=4"), seed=9)
    assert off["fitness"] != crn["fitness"] and off["stream_seed"] == 9 and off["crn"] is False


def test_weight_average_is_deterministic_and_leaves_training_unchanged(data_dir):
    plain = run_trial(POLICY, None, _smoke("fitness.iterations=12"), seed=3, score_at=[6])
    assert plain["fitness_last_at"] == plain["fitness_at"]
    a = run_trial(POLICY, None, _smoke("fitness.iterations=12", "fitness.ema=0.8"), seed=3, score_at=[6])
    b = run_trial(POLICY, None, _smoke("fitness.iterations=12", "fitness.ema=0.8"), seed=3, score_at=[6])
    assert a["fitness"] == b["fitness"] and a["fitness_at"] == b["fitness_at"]  # to the last bit
    # the average only watches: the last weights and their scores are the plain trial's
    assert a["fitness_last_at"] == plain["fitness_at"] and a["curve"] == plain["curve"]
    assert a["fitness"] != plain["fitness"] and a["fitness_at"]["12"] == a["fitness"]
    # the average after 6 iterations of a 12-iteration run is the 6-iteration trial's
    short = run_trial(POLICY, None, _smoke("fitness.iterations=6", "fitness.ema=0.8"), seed=3)
    assert a["fitness_at"]["6"] == short["fitness"]


def test_weight_average_resumes_from_a_checkpoint_bitwise(data_dir, tmp_path):
    ck = tmp_path / "e.ckpt"
    run_trial(POLICY, None, _smoke("fitness.iterations=5", "fitness.ema=0.8"), seed=2, checkpoint=ck)
    cont = run_trial(POLICY, None, _smoke("fitness.iterations=11", "fitness.ema=0.8"), seed=2, resume=ck)
    whole = run_trial(POLICY, None, _smoke("fitness.iterations=11", "fitness.ema=0.8"), seed=2)
    assert cont["resumed_from"] == 5 and cont["fitness"] == whole["fitness"]
    # a checkpoint without the average (or of another ema) is another config's
    plain_ck = tmp_path / "p.ckpt"
    run_trial(POLICY, None, _smoke("fitness.iterations=5"), seed=2, checkpoint=plain_ck)
    with pytest.raises(InputError, match="another"):
        run_trial(POLICY, None, _smoke("fitness.iterations=8", "fitness.ema=0.8"), seed=2, resume=plain_ck)


@pytest.mark.parametrize("sets, match", [(["fitness.ema=1.0"], "ema"), (["fitness.ema=-0.1"], "ema"),
                                         (["fitness.crn=maybe"], "crn")])
def test_bad_noise_reduction_settings_are_refused(data_dir, sets, match):
    with pytest.raises(InputError, match=match):
        run_trial(POLICY, None, _smoke("fitness.iterations=2", *sets), seed=0)


def test_tail_fitness_is_the_mean_of_the_last_scores_and_resumes(data_dir, tmp_path):
    """fitness.tail = 3 every 2 iterations: the mean of the scores at 10, 8 and 6, which a
    plain trial scoring on the way sees; and the tail of 6 read from a longer run."""
    plain = run_trial(POLICY, None, _smoke("fitness.iterations=10"), seed=1, score_at=[4, 6, 8])
    at = plain["fitness_at"]
    seen = []
    tail = run_trial(POLICY, None, _smoke("fitness.iterations=10", "fitness.tail=3", "fitness.tail_every=2"),
                     seed=1, score_at=[6], progress=lambda phase, done, total, info: seen.append((phase, info)))
    assert tail["fitness"] == (at["10"] + at["8"] + at["6"]) / 3
    assert seen[-1] == ("evaluate", {"fitness": tail["fitness"]})  # what the command prints is the fitness
    assert set(tail["fitness_at"]) == {"6", "10"} and tail["fitness_at"]["10"] == tail["fitness"]
    assert tail["fitness_last_at"] == {"6": at["6"], "10": at["10"]} and tail["curve"] == plain["curve"]
    six = run_trial(POLICY, None, _smoke("fitness.iterations=6", "fitness.tail=3", "fitness.tail_every=2"), seed=1)
    assert tail["fitness_at"]["6"] == six["fitness"]
    # resumed: the continuation equals the whole trial; a tail reaching back before the
    # checkpoint into scores it does not hold is refused
    sets = ("fitness.tail=3", "fitness.tail_every=2")
    ck = tmp_path / "tail.ckpt"
    run_trial(POLICY, None, _smoke("fitness.iterations=5", *sets), seed=1, checkpoint=ck)
    cont = run_trial(POLICY, None, _smoke("fitness.iterations=10", *sets), seed=1, resume=ck)
    assert cont["fitness"] == tail["fitness"]
    with pytest.raises(InputError, match="tail"):
        run_trial(POLICY, None, _smoke("fitness.iterations=8", *sets), seed=1, resume=ck)  # needs 4
    # a short trial averages only the tail points in its second half: 4 and 2 of 4, not 0
    four = run_trial(POLICY, None, _smoke("fitness.iterations=4", *sets), seed=1)
    two = run_trial(POLICY, None, _smoke("fitness.iterations=4"), seed=1, score_at=[2])["fitness_at"]
    assert four["fitness"] == (two["4"] + two["2"]) / 2


# ----------------------------------------------------------------------------- learning-rate schedule
def test_cosine_rate_is_the_worked_formula_and_constant_leaves_the_optimiser_alone():
    from autosynth.fitness.settings import lr_rate

    assert lr_rate("constant", 1e-3, 0.0, 100) is None
    rate = lr_rate("cosine", 2e-3, 0.1, 4)
    # step t uses lr * (f + (1 - f) * (1 + cos(pi (t - 1) / T)) / 2), worked by hand for T = 4, f = 0.1
    want = [2e-3, 2e-3 * (0.1 + 0.9 * (1 + 0.5 ** 0.5) / 2), 2e-3 * (0.1 + 0.9 * 0.5),
            2e-3 * (0.1 + 0.9 * (1 - 0.5 ** 0.5) / 2)]
    assert [rate(t) for t in (1, 2, 3, 4)] == pytest.approx(want, rel=1e-12)
    for bad, match in [(("linear", 0.0), "lr_schedule"), (("cosine", 1.5), "lr_final"), (("cosine", -0.1), "lr_final")]:
        with pytest.raises(InputError, match=match):
            lr_rate(bad[0], 1e-3, bad[1], 10)


def test_cosine_trial_steps_at_the_scheduled_rates_and_is_not_continued_to_another_budget(data_dir, tmp_path,
                                                                                         monkeypatch):
    from autosynth.nn.flat_adam import FlatAdam

    seen: list[float] = []
    step = FlatAdam.step

    def spy(self, *a, **k):  # records the rate each step used, then steps as usual
        seen.append(self.param_groups[0]["lr"])
        return step(self, *a, **k)

    sets = ("fitness.iterations=6", "fitness.lr_schedule=cosine", "fitness.lr_final=0.2", "fitness.lr=0.004")
    with monkeypatch.context() as m:
        m.setattr(FlatAdam, "step", spy)
        cos = run_trial(POLICY, None, _smoke(*sets), seed=4)
    from autosynth.fitness.settings import lr_rate

    assert seen == pytest.approx([lr_rate("cosine", 0.004, 0.2, 6)(t) for t in range(1, 7)], rel=1e-12)
    assert seen[0] == 0.004 and seen[-1] < 0.004 * 0.3
    const = run_trial(POLICY, None, _smoke(*sets[:1], "fitness.lr=0.004"), seed=4)
    assert cos["fitness"] != const["fitness"]
    assert run_trial(POLICY, None, _smoke(*sets), seed=4)["fitness"] == cos["fitness"]  # deterministic
    # a 3-iteration cosine trial is not the first half of a 6-iteration one (its rates differ):
    # continuing its checkpoint to 6 iterations is refused
    ck = tmp_path / "cos.ckpt"
    run_trial(POLICY, None, _smoke("fitness.iterations=3", *sets[1:]), seed=4, checkpoint=ck)
    assert ck.is_file()
    with pytest.raises(InputError, match="another"):
        run_trial(POLICY, None, _smoke(*sets), seed=4, resume=ck)


def test_search_rungs_refuse_a_decaying_schedule():
    from autosynth.search.driver import prepare_config

    cfg = load_preset("smoke", ["search.rungs=[2, 4]", "search.eta=2", "fitness.lr_schedule=cosine"])
    with pytest.raises(InputError, match="lr_schedule"):
        prepare_config(cfg, target=str(BUNNY_SMALL))
    prepare_config(load_preset("smoke", ["search.rungs=[2, 4]", "search.eta=2"]), target=str(BUNNY_SMALL))


# ----------------------------------------------------------------------------- repeated trainings
def test_repeated_trial_is_the_mean_of_independent_one_repeat_trials(data_dir, tmp_path):
    from autosynth import seeding
    from autosynth.fitness.settings import repeat_seeds

    sets = ("fitness.iterations=6", "fitness.tail=2", "fitness.tail_every=2")
    one = run_trial(POLICY, None, _smoke(*sets), seed=3, score_at=[4])
    other = run_trial(POLICY, None, _smoke(*sets), seed=seeding.derive_int(3, "repeat", 1), score_at=[4])
    two = run_trial(POLICY, None, _smoke(*sets, "fitness.repeats=2"), seed=3, score_at=[4])
    assert repeat_seeds(read_settings(_smoke("fitness.repeats=2")), 3) == [(3, 0), (seeding.derive_int(3, "repeat", 1), 0)]
    assert two["fitness"] == (one["fitness"] + other["fitness"]) / 2 and one["fitness"] != other["fitness"]
    assert two["fitness_at"] == {t: (one["fitness_at"][t] + other["fitness_at"][t]) / 2 for t in ("4", "6")}
    assert [r["fitness"] for r in two["repeats"]] == [one["fitness"], other["fitness"]]
    assert two["seed"] == 3 and two["curve"] == one["curve"] and two["config"]["fitness"]["repeats"] == 2
    assert two["seconds"] >= sum(r["seconds"] for r in two["repeats"])
    assert run_trial(POLICY, None, _smoke(*sets, "fitness.repeats=2"), seed=3, score_at=[4])["fitness"] == two["fitness"]
    # one repeat is the plain trial, bitwise
    assert run_trial(POLICY, None, _smoke(*sets, "fitness.repeats=1"), seed=3)["fitness"] == one["fitness"]
    # under common random numbers the repeats draw from derived search seeds, so they differ too
    crn = run_trial(POLICY, None, _smoke(*sets, "fitness.crn=true", "fitness.repeats=2"), seed=3)
    assert crn["repeats"][0]["fitness"] != crn["repeats"][1]["fitness"]
    with pytest.raises(InputError, match="repeats"):
        run_trial(POLICY, None, _smoke(*sets, "fitness.repeats=2"), seed=3, checkpoint=tmp_path / "c.ckpt")
    with pytest.raises(InputError, match="repeats"):
        run_trial(POLICY, None, _smoke(*sets, "fitness.repeats=0"), seed=3)


def test_search_rungs_refuse_repeated_trainings():
    from autosynth.search.driver import prepare_config

    cfg = load_preset("smoke", ["search.rungs=[2, 4]", "search.eta=2", "fitness.repeats=2"])
    with pytest.raises(InputError, match="repeats"):
        prepare_config(cfg, target=str(BUNNY_SMALL))


def test_new_fitness_options_at_their_defaults_keep_the_checkpoint_key_of_earlier_versions():
    import copy

    from autosynth.policy import Policy

    def _checkpoint_key(pol, seed, config):
        return surrogate_checkpoint_key(pol, seed, read_settings(config))

    pol = Policy.from_labels(POLICY)
    cfg = load_preset("smoke")
    old = copy.deepcopy(cfg)
    for k in ("lr_schedule", "lr_final", "repeats"):
        del old["fitness"][k]
    assert _checkpoint_key(pol, 1, cfg) == _checkpoint_key(pol, 1, old)
    longer = load_preset("smoke", ["fitness.iterations=99"])
    assert _checkpoint_key(pol, 1, longer) == _checkpoint_key(pol, 1, cfg)  # a constant-rate trial continues
    cos = load_preset("smoke", ["fitness.lr_schedule=cosine"])
    cos99 = load_preset("smoke", ["fitness.lr_schedule=cosine", "fitness.iterations=99"])
    assert len({_checkpoint_key(pol, 1, c) for c in (cfg, cos, cos99)}) == 3


def test_a_checkpoint_of_another_training_arithmetic_is_not_continued(monkeypatch):
    """The key holds `ARITHMETIC`: checkpoints written before the fused kernels (other
    roundings) no longer match, so such a trial trains again rather than continuing."""
    from autosynth.fitness import settings
    from autosynth.policy import Policy

    pol = Policy.from_labels(POLICY)
    s = read_settings(load_preset("smoke"))
    now = settings.surrogate_checkpoint_key(pol, 1, s)
    monkeypatch.setattr(settings, "ARITHMETIC", settings.ARITHMETIC - 1)
    assert settings.surrogate_checkpoint_key(pol, 1, s) != now


def test_held_out_shapes_leave_the_trial_unchanged_and_the_relative_score_is_their_ratio(data_dir, tmp_path):
    """fitness.holdout draws shapes training never sees from their own stream: the D_tgt
    scores stay those of the trial without them to the last bit; fitness.score: relative
    makes every score D_tgt's Chamfer over the held-out shapes', worked here from the
    record's own target_at / holdout_at and from a direct evaluation of the held-out set."""
    import torch

    from autosynth import seeding
    from autosynth.fitness.training import SCALE, evaluate_chamfer
    from autosynth.nn.surrogate import SurrogateAE, SurrogateSpec
    from autosynth.policy import Policy
    from autosynth.synth import generate_points

    sets = ("fitness.iterations=6", "fitness.tail=2", "fitness.tail_every=2")
    plain = run_trial(POLICY, None, _smoke(*sets), seed=3, score_at=[4])
    held = run_trial(POLICY, None, _smoke(*sets, "fitness.holdout=5"), seed=3, score_at=[4])
    assert held["fitness_at"] == plain["fitness_at"] and held["curve"] == plain["curve"]
    assert held["fitness_score"] == plain["fitness_score"] == "target" and "holdout_at" not in plain
    assert held["target_at"] == plain["fitness_last_at"] and set(held["holdout_at"]) == {"4", "6"}
    ck = tmp_path / "rel.ckpt"
    rel = run_trial(POLICY, None, _smoke(*sets, "fitness.holdout=5", "fitness.score=relative"), seed=3,
                    score_at=[4], checkpoint=ck)
    assert rel["target_at"] == held["target_at"] and rel["holdout_at"] == held["holdout_at"]
    ratio = {t: held["target_at"][t] / held["holdout_at"][t] for t in ("4", "6")}
    assert rel["fitness_last_at"] == ratio and rel["fitness_score"] == "relative"
    assert rel["fitness"] == (ratio["4"] + ratio["6"]) / 2 and rel["fitness_at"]["6"] == rel["fitness"]
    assert rel["fitness_target"] == held["fitness_target"] == held["fitness"] == plain["fitness_target"]
    # the held-out shapes: the policy's own, from their own seed, scored by the trained weights
    cfg = _smoke(*sets, "fitness.holdout=5")
    spec = SurrogateSpec.from_config(cfg["surrogate"])
    shapes = generate_points(Policy.from_labels(POLICY), 5, spec.points, seeding.derive_int(3, "fitness", "holdout"))
    model = SurrogateAE(spec)
    model.load_state_dict(torch.load(ck, weights_only=True)["model"])
    assert float(evaluate_chamfer(model, shapes).mean() * SCALE) == pytest.approx(rel["holdout_at"]["6"], rel=1e-6)
    # the options at their defaults keep earlier checkpoints' key; set, they make their own
    pol = Policy.from_labels(POLICY)
    def _checkpoint_key(pol, seed, config):
        return surrogate_checkpoint_key(pol, seed, read_settings(config))

    keys = {_checkpoint_key(pol, 3, _smoke(*s)) for s in (sets, (*sets, "fitness.holdout=0", "fitness.score=target"))}
    assert len(keys) == 1
    assert _checkpoint_key(pol, 3, cfg) not in keys
    for bad, match in ((["fitness.score=relative"], "holdout"), (["fitness.score=ratio", "fitness.holdout=2"], "score"),
                       (["fitness.holdout=-1"], "holdout")):
        with pytest.raises(InputError, match=match):
            run_trial(POLICY, None, _smoke(*sets, *bad), seed=3)
