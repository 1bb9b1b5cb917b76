"""Table 7 plumbing: BOP training splits, pairs read from them, fine-tuning with --init."""

import json

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist

from autosynth.bop import BopDataset
from autosynth.config import load_preset
from autosynth.errors import InputError
from autosynth.eval.render_bop import SceneOptions, named_camera, write_scenes
from autosynth.geometry.sensor import NoiseModel
from autosynth.io import sha256_file
from autosynth.registration.learned import models
from autosynth.registration.learned.train import train
from autosynth.registration.pairs.bop_items import is_bop_split, load_bop_items, parse_bop_split
from autosynth.registration.pairs.datasets import BopPairDataset
from autosynth.registration.pairs.make import PairConfig
from tests.support.common import run_cli, run_here, run_main

SCENE_KW = dict(noise=NoiseModel.none(), camera=named_camera("tudl", 0.5),
                options=SceneOptions(occluders=0, distance_m=(0.5, 0.7)))


@pytest.fixture(scope="module")
def bop_root(tmp_path_factory, data_dir):
    """``tudl`` with a training split (3 scenes x 2 images) and a test split (1 x 2), exact depth."""
    root = tmp_path_factory.mktemp("bop_train")
    models_dir = data_dir / "bop_tudl" / "models"
    write_scenes(root, "tudl", models_dir, 3, 2, seed=11, split="train", **SCENE_KW)
    write_scenes(root, "tudl", models_dir, 1, 2, seed=12, **SCENE_KW)  # test split added to the same dataset
    return root


def _cfg(iterations=2, **extra):
    sets = [f"registration.train.iterations={iterations}", "registration.train.val_every=2",
            "registration.train.checkpoint_every=2", "registration.train.val_pairs=3", "threads=1", "device=cpu"]
    return load_preset("smoke", sets + [f"{k}={v}" for k, v in extra.items()])


# ------------------------------------------------------------------------- writer
def test_writer_writes_a_loadable_train_split(bop_root):
    d = bop_root / "tudl"
    assert (d / "train" / "000003" / "depth" / "000001.png").is_file()
    for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"):
        assert (d / "train" / "000001" / name).is_file()
    assert (d / "train" / "autosynth_provenance.json").is_file()
    assert json.loads((d / "train" / "autosynth_provenance.json").read_text())["split"] == "train"
    ds = BopDataset(bop_root, "tudl", "train")
    assert ds.scene_ids == [1, 2, 3] and len(ds) == 3 * 2 * 2  # every instance: no targets file for train
    targets = json.loads((d / "test_targets_bop19.json").read_text())  # written by the test split only
    assert targets and {t["scene_id"] for t in targets} == {1}
    # train and test never share an arrangement or a viewpoint
    tr = [g.pose for g in BopDataset(bop_root, "tudl", "train").scene_gt(1)[0]]
    te = [g.pose for g in BopDataset(bop_root, "tudl", "test").scene_gt(1)[0]]
    assert not any(np.allclose(a, b, atol=1e-6) for a in tr for b in te)


def test_splits_are_separate_streams_and_names_checked(tmp_path, data_dir):
    models_dir = data_dir / "bop_tudl" / "models"
    kw = dict(SCENE_KW, camera=named_camera("tudl", 0.25))
    a = write_scenes(tmp_path, "tudl", models_dir, 1, 1, seed=5, split="train_pbr", **kw)
    write_scenes(tmp_path, "tudl", models_dir, 1, 1, seed=5, split="test", **kw)
    write_scenes(tmp_path, "tudl", models_dir, 1, 1, seed=5, split="train_real", **kw)
    # same seed, different split: different scenes
    assert (a / "train_pbr/000001/scene_gt.json").read_text() != (a / "test/000001/scene_gt.json").read_text()
    assert (a / "train_pbr/000001/scene_gt.json").read_text() != (a / "train_real/000001/scene_gt.json").read_text()
    with pytest.raises(InputError, match="exists"):
        write_scenes(tmp_path, "tudl", models_dir, 1, 1, seed=5, split="train_pbr", **kw)
    before = (a / "test/000001/scene_gt.json").read_text()
    write_scenes(tmp_path, "tudl", models_dir, 1, 1, seed=6, split="train_pbr", overwrite=True, **kw)
    assert (a / "test/000001/scene_gt.json").read_text() == before  # overwrite replaces that split only
    for bad in ("Train", "a/b", "models", "", "../x"):
        with pytest.raises(InputError, match="split name"):
            write_scenes(tmp_path, "tudl", models_dir, 1, 1, seed=5, split=bad, **kw)
    with pytest.raises(InputError, match="other object models"):
        write_scenes(tmp_path, "tudl", data_dir / "bop_lmo" / "models", 1, 1, seed=5, split="val", **kw)
    assert sorted(p.name for p in a.iterdir() if p.name.startswith(".")) == []  # no temp folder left
    assert not (a / "val").exists()


# -------------------------------------------------------------------------- pairs
def test_bop_pairs_shapes_units_and_pose(bop_root):
    cfg = load_preset("smoke")
    pcfg = PairConfig.from_config(cfg["registration"]["pairs"])
    split = parse_bop_split(f"bop:{bop_root / 'tudl' / 'train'}")
    assert split.dataset == "tudl" and split.split == "train"
    items, model_pts = load_bop_items(split, pcfg, seed=0)
    assert len(items) >= 8 and set(model_pts) == {2, 3}
    ds = BopPairDataset(items, model_pts, pcfg, seed=0)
    bop = BopDataset(bop_root, "tudl", "train")
    for i in range(4):
        p = ds.pair(i)
        assert p.source.shape == (pcfg.source_points, 3) and p.source.dtype == np.float32
        assert p.target.shape == (pcfg.target_points, 3) and p.target.dtype == np.float32
        assert p.pose.shape == (4, 4) and np.allclose(p.pose[:3, :3] @ p.pose[:3, :3].T, np.eye(3), atol=1e-6)
        obj = bop.model(p.info["mesh_index"])
        # metres: the model cloud spans about the object's BOP diameter (mm / 1000)
        span = pdist(p.source.astype(np.float64)).max()
        assert 0.5 * obj.diameter < span < 1.05 * obj.diameter and 0.05 < obj.diameter < 0.5
        assert 0.2 < np.median(p.target[:, 2]) < 1.0  # camera frame, the rendered distances
        # the GT pose maps the model onto the observed cloud
        dense = obj.sample_points(20000, seed=1) @ p.pose[:3, :3].T + p.pose[:3, 3]
        d, _ = cKDTree(dense).query(p.target)
        assert np.median(d) < 3e-3 and np.percentile(d, 95) < 8e-3
        d_wrong, _ = cKDTree(obj.sample_points(20000, seed=1) + p.pose[:3, 3]).query(p.target)
        assert np.median(d_wrong) > 3 * np.median(d)  # the check can fail: identity rotation does not fit
        assert 0 < p.info["scale"] < obj.diameter
    a, b = ds.pair(5), ds.pair(5)
    assert np.array_equal(a.target, b.target) and np.array_equal(a.source, b.source)  # seeded
    assert not np.array_equal(ds.pair(5).target, ds.pair(5 + len(items)).target)  # same instance, other subset
    item = ds[0]
    assert item["source"].dtype == torch.float32 and item["pose"].dtype == torch.float64


def test_visibility_threshold_from_config(bop_root):
    split = parse_bop_split(f"bop:{bop_root / 'tudl' / 'train'}")
    cfg = load_preset("smoke")["registration"]["pairs"]
    base = PairConfig.from_config(cfg)
    items, _ = load_bop_items(split, base, seed=0)
    fr = sorted(it.visib_fract for it in items)
    thr = (fr[0] + fr[-1]) / 2
    assert fr[0] < thr  # the split holds instances on both sides of the threshold
    kept, _ = load_bop_items(split, PairConfig.from_config(cfg | {"min_visib_fract": thr}), seed=0)
    assert 0 < len(kept) < len(items) and all(it.visib_fract >= thr for it in kept)
    with pytest.raises(InputError, match="min_visib_fract"):
        PairConfig.from_config(cfg | {"min_visib_fract": 1.5})


def test_parse_bop_split(bop_root, data_dir, tmp_path):
    d = bop_root / "tudl"
    assert is_bop_split(d / "train") and not is_bop_split(d) and not is_bop_split(d / "models")
    plain = parse_bop_split(d / "train")  # an unambiguous plain path
    assert plain.root == bop_root and plain.split == "train"
    assert parse_bop_split(data_dir / "common_meshes") is None  # other training data
    assert parse_bop_split(d / "models") is None  # a mesh folder
    with pytest.raises(InputError, match="name one of its splits.*test, train"):
        parse_bop_split(f"bop:{d}")
    with pytest.raises(InputError, match="does not exist"):
        parse_bop_split(f"bop:{tmp_path / 'nope'}")
    with pytest.raises(InputError, match="no scene folders"):
        parse_bop_split(f"bop:{d / 'models'}")
    (tmp_path / "ds" / "train" / "000001").mkdir(parents=True)
    with pytest.raises(InputError, match="models_info.json"):
        parse_bop_split(f"bop:{tmp_path / 'ds' / 'train'}")


# ---------------------------------------------------------------------- training
def test_train_on_bop_split_and_finetune_from_init(bop_root, tmp_path):
    data = f"bop:{bop_root / 'tudl' / 'train'}"
    r1 = train("bpnet", data, _cfg(), tmp_path / "r1", seed=0, progress=False)
    m1 = json.loads((r1 / "metrics.json").read_text())
    assert m1["steps"] == 2 and m1["train_instances"] > 0 and m1["init"] is None
    assert m1["val_images"] == 1 and m1["train_images"] == 5  # 6 images: one held out
    best1 = models.read_checkpoint(r1 / "best.pt")
    # lr = 0: the fine-tuning run's weights stay exactly those it started from
    r2 = train("bpnet", data, _cfg(**{"registration.train.lr": 0.0}), tmp_path / "r2", seed=0, progress=False,
               init=r1)
    best2 = models.read_checkpoint(r2 / "best.pt")
    assert best2["model"].keys() == best1["model"].keys()
    # learned parameters (batch-norm running statistics still move in train mode, even at lr = 0)
    net = models.get_net("bpnet").build(models.net_config("bpnet", best1["net_config"]))
    params = [n for n, _ in net.named_parameters()]
    assert len(params) > 10
    assert all(torch.equal(best1["model"][k], best2["model"][k]) for k in params)
    # ... while a run without --init starts elsewhere (the comparison can fail)
    r3 = train("bpnet", data, _cfg(**{"registration.train.lr": 0.0}), tmp_path / "r3", seed=5, progress=False)
    best3 = models.read_checkpoint(r3 / "best.pt")
    assert not any(torch.equal(best1["model"][k], best3["model"][k]) for k in params if best1["model"][k].numel() > 1)
    m2 = json.loads((r2 / "metrics.json").read_text())
    assert m2["init"]["checkpoint"] == str((r1 / "best.pt").resolve())
    assert m2["init"]["sha256"] == sha256_file(r1 / "best.pt") and m2["init"]["net"] == "bpnet"
    assert m2["steps"] == 2 and m2["history"][0]["step"] == 0  # fresh run: step count from 0
    # same validation pairs: the fine-tuning run's step 0 is the init checkpoint's best
    assert m2["untrained"]["rot_median_deg"] == pytest.approx(m1["best"]["rot_median_deg"])
    assert m2["init"]["sha256"] in (r2 / "config.yaml").read_text()
    assert best2["extra"]["init"]["sha256"] == m2["init"]["sha256"]
    adam = models.read_checkpoint(r2 / "last.pt")["optimizer"]["state"]  # fresh: r1's 2 steps not counted
    assert adam and max(int(v["step"]) for v in adam.values()) <= 2
    # a resumed fine-tuning run keeps its init record
    r2b = train("bpnet", data, _cfg(iterations=4), tmp_path / "r2", seed=0, progress=False, resume=True)
    assert json.loads((r2b / "metrics.json").read_text())["init"]["sha256"] == m2["init"]["sha256"]


def test_init_refusals_leave_no_run_folder(bop_root, tmp_path):
    data = f"bop:{bop_root / 'tudl' / 'train'}"
    r1 = train("bpnet", data, _cfg(), tmp_path / "r1", seed=0, progress=False)
    cases = [
        (dict(net="idam"), "holds a 'bpnet' network, not 'idam'"),
        (dict(cfg=_cfg(**{"registration.bpnet.k": 6})), "architecture differs.*k: 8 there vs 6 here"),
        (dict(init=tmp_path / "missing.pt"), "not found"),
        (dict(resume=True), "mutually exclusive"),
        (dict(data=f"bop:{bop_root / 'tudl'}"), "name one of its splits"),
    ]
    for i, (kw, msg) in enumerate(cases):
        out = tmp_path / f"bad{i}"
        args = dict(net="bpnet", data=data, cfg=_cfg(), init=r1, resume=False) | kw
        with pytest.raises(InputError, match=msg):
            train(args["net"], args["data"], args["cfg"], out, seed=0, progress=False, init=args["init"],
                  resume=args["resume"])
        assert not out.exists()


@pytest.mark.slow
def test_cli_train_bop_finetune_and_bad_input(bop_root, tmp_path, capsys):
    small = ["--preset", "smoke", "--set", "registration.train.iterations=2", "--set", "registration.train.val_every=2",
             "--set", "registration.train.val_pairs=2", "--set", "threads=1", "--quiet"]
    split = bop_root / "tudl" / "train"
    r = run_cli("train", "bpnet", "--data", f"bop:{split}", "--out", str(tmp_path / "a"), *small)
    assert r.returncode == 0, r.stderr
    # a plain path to the split folder works too (the entry point in-process: a second
    # training subprocess would only add its interpreter start and imports)
    r = run_here(capsys, "train", "bpnet", "--data", str(split), "--init", str(tmp_path / "a"), "--out",
                 str(tmp_path / "b"), *small)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "b" / "metrics.json").read_text())["init"]["sha256"] == sha256_file(
        tmp_path / "a" / "best.pt")
    bad = [
        (["idam", "--data", f"bop:{split}", "--init", str(tmp_path / "a")], "not 'idam'"),
        (["bpnet", "--data", f"bop:{split}", "--init", str(tmp_path / "a"), "--resume"], "mutually exclusive"),
        (["bpnet", "--data", f"bop:{bop_root / 'tudl'}"], "name one of its splits"),
        (["bpnet", "--data", f"bop:{tmp_path / 'nowhere'}"], "does not exist"),
        (["bpnet", "--data", f"bop:{split}", "--init", str(tmp_path / "nope.pt")], "not found"),
    ]
    # one refusal (a missing split) through a real subprocess, the others through the same
    # entry point in-process (each subprocess start costs seconds: it imports torch)
    for i, (args, msg) in enumerate(bad):
        out = tmp_path / f"bad{i}"
        if msg == "does not exist":
            r = run_cli("train", *args, "--out", str(out), *small)
            code, err = r.returncode, r.stderr
        else:
            capsys.readouterr()
            code, err = run_main("train", *args, "--out", str(out), *small), capsys.readouterr().err
        assert code == 2, (args, err)
        assert "error:" in err and msg in err, err
        assert "Traceback" not in err
        assert not out.exists()
    r = run_cli("render-bop", "--models", str(bop_root / "tudl" / "models"), "--dataset", "tudl", "--out",
                str(bop_root), "--split", "train", "--preset", "smoke")
    assert r.returncode == 2 and "exists" in r.stderr
    r = run_cli("render-bop", "--help")
    assert "--split" in r.stdout and "train_pbr" in r.stdout
    r = run_cli("train", "--help")
    assert "--init" in r.stdout and "bop:" in r.stdout


@pytest.mark.parametrize("scales", [(1.0,), (1.0, 2.0)])
def test_bop_pairs_dense_features_equal_the_direct_computation(bop_root, scales):
    """BopPairDataset keeps each model's dense FPFH tables (one per scale); the features must
    be those of `models.DenseFeatures` called on the pair's clouds, on first and repeated use."""
    pcfg = PairConfig.from_config(load_preset("smoke")["registration"]["pairs"])
    items, model_pts = load_bop_items(parse_bop_split(f"bop:{bop_root / 'tudl' / 'train'}"), pcfg, seed=0)
    dense = models.DenseFeatures((0.12, 0.3), scales)
    ds = BopPairDataset(items, model_pts, pcfg, seed=0, features=dense)
    for i in (0, 1, 2, 0, len(items)):
        p = ds.pair(i)
        it = items[i % len(items)]
        fs, ft = dense(model_pts[it.obj_id], it.observed, p.source, p.target, p.info["scale"])
        np.testing.assert_array_equal(p.features[0], fs)
        np.testing.assert_array_equal(p.features[1], ft)
        assert fs.shape == (len(p.source), 33 * len(scales))
