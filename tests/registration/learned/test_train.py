"""Training loop: run folder, logs, resume equality, overfit gap, metrics vs a naive twin."""

import json

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from autosynth import seeding
from autosynth.config import load_preset
from autosynth.errors import InputError
from autosynth.geometry.rotations import rotation_error_deg
from autosynth.registration.learned import models
from autosynth.registration.learned.train import evaluate_pairs, pose_metrics, train
from autosynth.registration.pairs.datasets import PairDataset
from autosynth.registration.pairs.make import PairConfig
from autosynth.registration.pairs.meshes import normalise_mesh


def _meshes():
    return [normalise_mesh(trimesh.creation.box(extents=(1.0, 0.6, 0.3))), normalise_mesh(trimesh.creation.cone(0.5, 1.0)),
            normalise_mesh(trimesh.creation.cylinder(0.3, 1.0, sections=16))]


def _cfg(iterations=4, **extra):
    sets = [f"registration.train.iterations={iterations}", "registration.train.val_every=2",
            "registration.train.checkpoint_every=2", "registration.train.val_pairs=3", "threads=1", "device=cpu"]
    return load_preset("smoke", sets + [f"{k}={v}" for k, v in extra.items()])


def test_rotation_error_matches_scipy():
    rng = np.random.default_rng(0)
    for n in (1, 7, 50):
        A = Rotation.random(n, random_state=int(rng.integers(1000)))
        B = Rotation.random(n, random_state=int(rng.integers(1000)))
        ref = np.degrees((A.inv() * B).magnitude())
        np.testing.assert_allclose(rotation_error_deg(A.as_matrix(), B.as_matrix()), ref, atol=1e-6)


def test_pose_metrics():
    gt = np.tile(np.eye(4), (4, 1, 1))
    pred = gt.copy()
    pred[1, :3, :3] = Rotation.from_euler("x", 7, degrees=True).as_matrix()
    pred[2, :3, :3] = Rotation.from_euler("x", 15, degrees=True).as_matrix()
    pred[3, :3, :3] = Rotation.from_euler("x", 90, degrees=True).as_matrix()
    pred[3, :3, 3] = [0.1, 0, 0]
    m = pose_metrics(pred, gt, np.full(4, 0.05))
    assert m["R@5deg"] == 0.25 and m["R@10deg"] == 0.5 and m["R@20deg"] == 0.75
    assert m["rot_median_deg"] == pytest.approx(11.0)
    assert m["trans_median_m"] == 0.0 and m["n"] == 4


@pytest.mark.parametrize("net", ["bpnet", "idam"])
def test_run_folder_logs_and_reload(tmp_path, net):
    out = train(net, "shapes", _cfg(), tmp_path / "run", seed=0, progress=False, meshes=_meshes())
    for name in ("best.pt", "last.pt", "log.csv", "metrics.json", "config.yaml", "val_pairs.h5"):
        assert (out / name).is_file(), name
    m = json.loads((out / "metrics.json").read_text())
    assert m["steps"] == 4 and m["net"] == net and m["untrained"]["step"] == 0
    assert [h["step"] for h in m["history"]] == [0, 2, 4]
    assert m["peak_rss_mb"] > 0 and "autosynth_version" in m["provenance"]
    lines = (out / "log.csv").read_text().splitlines()
    assert lines[0].startswith("step,loss") and len(lines) == 1 + 5  # step 0 + 4 steps (log_every=1)
    # iters_per_s is this run's steps over the training loop's time: that time lies between
    # the logged time from the end of step 1 to the end of step 4 and the whole run's seconds
    import csv

    logged = {int(r["step"]): float(r["seconds"]) for r in csv.DictReader((out / "log.csv").open())}
    assert m["steps_this_run"] == 4 and sorted(logged) == [0, 1, 2, 3, 4]
    loop_s = m["steps_this_run"] / m["iters_per_s"]
    assert logged[4] - logged[1] <= loop_s <= m["seconds"], (logged, loop_s, m["seconds"])
    assert load_preset(str(out / "config.yaml"))["registration"]["train"]["iterations"] == 4
    # the best checkpoint reloads and gives identical outputs, twice
    reg = models.load_model(out, device="cpu")
    src = np.random.default_rng(0).normal(scale=0.05, size=(200, 3))
    tgt = src[:90] + [0, 0, 0.5]
    a, b = reg.register(src, tgt), models.load_model(out / "best.pt", device="cpu").register(src, tgt)
    np.testing.assert_array_equal(a.pose, b.pose)


def test_resume_continues_exactly(tmp_path):
    ref = train("bpnet", "shapes", _cfg(4), tmp_path / "ref", seed=3, progress=False, meshes=_meshes())
    part = train("bpnet", "shapes", _cfg(2), tmp_path / "part", seed=3, progress=False, meshes=_meshes())
    with pytest.raises(InputError, match="not empty"):
        train("bpnet", "shapes", _cfg(4), part, seed=3, progress=False, meshes=_meshes())
    with pytest.raises(InputError, match="idam"):
        train("idam", "shapes", _cfg(4), part, seed=3, resume=True, progress=False, meshes=_meshes())
    train("bpnet", "shapes", _cfg(4), part, seed=3, resume=True, progress=False, meshes=_meshes())
    a = torch.load(ref / "last.pt", weights_only=True)
    b = torch.load(part / "last.pt", weights_only=True)
    assert a["step"] == b["step"] == 4
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    ma = json.loads((ref / "metrics.json").read_text())
    mb = json.loads((part / "metrics.json").read_text())
    assert [h["rot_median_deg"] for h in ma["history"]] == [h["rot_median_deg"] for h in mb["history"]]
    assert (part / "log.csv").read_text().count("\n4,") == 1
    # a run saved before a network key existed (here fpfh_scales) resumes with that key's default
    old = train("bpnet", "shapes", _cfg(2), tmp_path / "old", seed=3, progress=False, meshes=_meshes())
    ck = torch.load(old / "last.pt", weights_only=False)
    del ck["net_config"]["fpfh_scales"]
    torch.save(ck, old / "last.pt")
    train("bpnet", "shapes", _cfg(4), old, seed=3, resume=True, progress=False, meshes=_meshes())
    c = torch.load(old / "last.pt", weights_only=True)
    assert c["step"] == 4 and all(torch.equal(a["model"][k], c["model"][k]) for k in a["model"])
    # --resume on a fresh folder starts the run; on a folder with other files it refuses
    fresh = train("bpnet", "shapes", _cfg(2), tmp_path / "fresh", seed=3, resume=True, progress=False, meshes=_meshes())
    assert (fresh / "last.pt").is_file()
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    with pytest.raises(InputError, match="no last.pt"):
        train("bpnet", "shapes", _cfg(4), tmp_path / "other", seed=3, resume=True, progress=False, meshes=_meshes())


def test_weight_average_is_the_moving_average_of_the_trained_weights_and_resumes(tmp_path):
    """registration.train.ema: the trained weights are those of a run without it (bitwise);
    every checkpoint's "model" is their moving average with decay min(ema, 1 - 1/t), worked by
    hand from the weights of 1-, 2- and 3-step runs; --resume continues both exactly."""
    w = [torch.load(train("bpnet", "shapes", _cfg(n), tmp_path / f"plain{n}", seed=5, progress=False,
                          meshes=_meshes()) / "last.pt", weights_only=True)["model"] for n in (1, 2, 3)]
    ema = train("bpnet", "shapes", _cfg(3, **{"registration.train.ema": 0.6}), tmp_path / "ema", seed=5,
                progress=False, meshes=_meshes())
    ck = torch.load(ema / "last.pt", weights_only=True)
    for k, v in w[2].items():
        assert torch.equal(ck["train_model"][k], v), k  # averaging does not change training
    for k in w[0]:
        if not w[0][k].is_floating_point():  # BatchNorm's batch count is copied
            assert torch.equal(ck["model"][k], w[2][k]), k
            continue
        a = w[0][k].double()  # t = 1: decay min(0.6, 0) = 0, the weights themselves
        for t, wt in ((2, w[1][k]), (3, w[2][k])):
            d = min(0.6, 1 - 1 / t)
            a = d * a + (1 - d) * wt.double()
        torch.testing.assert_close(ck["model"][k].double(), a, rtol=1e-5, atol=1e-7, msg=k)
    assert not torch.equal(ck["model"]["emb.out.lin.weight"], w[2]["emb.out.lin.weight"])
    # the evaluated network (run folder -> best.pt) holds an average, not a trained weight set
    best = torch.load(ema / "best.pt", weights_only=True)
    assert "train_model" not in best and best["step"] in (2, 3)
    # resume: 2 steps, then on to 3, equals the uninterrupted run bitwise
    part = train("bpnet", "shapes", _cfg(2, **{"registration.train.ema": 0.6}), tmp_path / "part", seed=5,
                 progress=False, meshes=_meshes())
    with pytest.raises(InputError, match="ema"):
        train("bpnet", "shapes", _cfg(3), part, seed=5, resume=True, progress=False, meshes=_meshes())
    train("bpnet", "shapes", _cfg(3, **{"registration.train.ema": 0.6}), part, seed=5, resume=True, progress=False,
          meshes=_meshes())
    cp = torch.load(part / "last.pt", weights_only=True)
    for key in ("model", "train_model"):
        for k in ck[key]:
            assert torch.equal(cp[key][k], ck[key][k]), (key, k)
    with pytest.raises(InputError, match="ema must be in"):
        train("bpnet", "shapes", _cfg(2, **{"registration.train.ema": 1.0}), tmp_path / "bad", seed=5,
              progress=False, meshes=_meshes())


def test_bad_training_config(tmp_path):
    with pytest.raises(InputError, match="unknown key"):
        train("bpnet", "x", load_preset("smoke") | {"registration": {"train": {"iterationz": 3}}}, tmp_path / "r",
              meshes=_meshes(), progress=False)
    with pytest.raises(InputError, match="unknown registration network"):
        train("pointnetlk", "x", _cfg(), tmp_path / "r2", meshes=_meshes(), progress=False)


@pytest.mark.slow
@pytest.mark.parametrize("net,lr,steps", [("bpnet", 3e-3, 100), ("idam", 3e-3, 140)])
def test_training_beats_untrained_on_a_tiny_overfit_set(net, lr, steps):
    """Acceptance: a briefly trained network is clearly better than its untrained state."""
    cfg = PairConfig(source_points=64, target_points=48, image_size=96, voxel=0.1, source_dense=256)
    pairs = [PairDataset(_meshes()[:2], cfg, 0).pair(i) for i in range(4)]
    ncfg = {"bpnet": {"k": 8, "widths": [16, 16, 32, 32], "embedding": 32, "ff": 64, "sinkhorn_iters": 10, "match_radius": 0.15},
            "idam": {"k": 6, "embedding": 16, "iterations": 2, "keep_ratio": 0.5, "match_radius": 0.15}}[net]
    spec = models.get_net(net)
    torch.manual_seed(0)
    model = spec.build(models.net_config(net, ncfg))
    before, _ = evaluate_pairs(spec, model, pairs)
    opt = torch.optim.Adam(model.parameters(), lr)
    src = torch.from_numpy(np.stack([p.source for p in pairs]))
    tgt = torch.from_numpy(np.stack([p.target for p in pairs]))
    pose = torch.from_numpy(np.stack([p.pose for p in pairs])).float()
    n = models.normalise(src, tgt)
    R = pose[:, :3, :3]
    tn = models.normalise_pose(R, pose[:, :3, 3], n)
    model.train()
    for s in range(steps):
        loss, _ = spec.loss(model, n.src, n.tgt, R, tn, seeding.torch_generator(0, s))
        opt.zero_grad()
        loss.backward()
        opt.step()
    after, _ = evaluate_pairs(spec, model, pairs)
    assert before["R@10deg"] == 0.0 and before["rot_median_deg"] > 90
    assert after["rot_median_deg"] < 30 and after["rot_median_deg"] < before["rot_median_deg"] - 60
    assert after["R@20deg"] >= 0.5


@pytest.mark.parametrize("net", ["bpnet", "idam"])
def test_initial_weights_come_from_the_run_seed_not_the_global_rng(net):
    spec = models.get_net(net)
    cfg = models.net_config(net, {})

    def weights(seed, global_seed):
        torch.manual_seed(global_seed)  # whatever the global RNG holds must not matter
        model = spec.build(cfg)
        state = torch.get_rng_state()
        model = models.init_weights(model, seed)
        assert torch.equal(torch.get_rng_state(), state)  # init drew nothing from the global RNG
        return model.state_dict()

    a, b, c = weights(5, 1), weights(5, 2), weights(6, 1)
    params = [k for k, v in a.items() if v.is_floating_point() and "running" not in k]
    assert all(torch.equal(a[k], b[k]) for k in params)
    moved = [k for k in params if not torch.equal(a[k], c[k])]
    # every weight matrix depends on the seed (norm weights and zero biases do not)
    assert {k for k in params if a[k].dim() > 1} <= set(moved)


@pytest.mark.parametrize("workers", [0, 1])
def test_auto_threads_leave_the_pair_workers_their_cores(tmp_path, workers):
    """threads: 0 = every core of the process, minus the DataLoader workers that render pairs
    (they would otherwise share cores with torch's threads); metrics.json records the count."""
    import os

    cores = len(os.sched_getaffinity(0))
    before = torch.get_num_threads()
    try:
        cfg = load_preset("smoke", ["registration.train.iterations=2", "registration.train.val_every=2",
                                    "registration.train.val_pairs=3", "threads=0", "device=cpu",
                                    f"registration.train.workers={workers}"])
        out = train("idam", "shapes", cfg, tmp_path / "run", seed=0, progress=False, meshes=_meshes())
        assert json.loads((out / "metrics.json").read_text())["threads"] == max(1, cores - workers)
    finally:
        torch.set_num_threads(before)
