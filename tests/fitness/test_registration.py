"""The registration fitness (eq. 1: fitness.score: registration) and the target-free
control (fitness.score: holdout)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from autosynth.config import load_preset
from autosynth.errors import InputError
from autosynth.fitness import run_trial
from tests.support.common import BUNNY_SMALL, run_cli

POLICY = "2,2,2,1,1,1,2,2,2,1,0"


def _reg(*sets):
    return load_preset("smoke", ["threads=1", "fitness.score=registration", "fitness.registration.views=3",
                                 "fitness.num_shapes=4", *sets])


def test_view_score_worked_by_hand():
    """mean of min(error, theta) / theta: errors 0, 15, 30, 90 deg at theta 30 give
    (0 + 0.5 + 1 + 1) / 4 = 0.625; at theta 90: (0 + 1/6 + 1/3 + 1) / 4 = 0.375."""
    from autosynth.fitness.registration import view_score

    assert view_score(np.array([0.0, 15.0, 30.0, 90.0]), 30.0) == pytest.approx(0.625)
    assert view_score(np.array([0.0, 15.0, 30.0, 90.0]), 90.0) == pytest.approx(0.375)
    assert view_score(np.array([180.0]), 30.0) == 1.0


def test_view_errors_are_the_rotation_errors_of_the_networks_poses(data_dir):
    """The score's errors are the rotation errors of the network's test-time poses, worked
    here from the same poses through the rotation-error formula: a pose rotated by 90 deg
    about z from the truth is 90 deg off."""
    from autosynth.fitness.registration import target_views, view_errors
    from autosynth.fitness.settings import read_settings
    from autosynth.geometry.rotations import rotation_error_deg
    from autosynth.registration.learned import models
    from autosynth.registration.learned.train import evaluate_pairs

    cfg = _reg()
    s = read_settings(cfg, str(BUNNY_SMALL))
    spec = models.get_net("bpnet")
    model = models.init_weights(spec.build(dict(s.registration.net_config)), 0)
    dense = models.dense_features_for(dict(s.registration.net_config))
    views = target_views(s, dense)
    assert len(views) == 3 and views is target_views(s, dense)  # cached: every trial scores the same views
    err = view_errors(spec, model, views, "cpu")
    _, pred = evaluate_pairs(spec, model, views, "cpu")
    gt = np.stack([v.pose for v in views])
    assert np.allclose(err, rotation_error_deg(pred[:, :3, :3], gt[:, :3, :3]))
    rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert rotation_error_deg((rz @ gt[0, :3, :3])[None], gt[:1, :3, :3])[0] == pytest.approx(90.0)


def test_registration_trial_is_deterministic_and_keeps_the_record_keys(data_dir):
    cfg = _reg("fitness.iterations=4")
    a = run_trial(POLICY, str(BUNNY_SMALL), cfg, seed=2, score_at=[2])
    b = run_trial(POLICY, str(BUNNY_SMALL), cfg, seed=2, score_at=[2])
    assert a["fitness"] == b["fitness"] and a["fitness_at"] == b["fitness_at"] and a["curve"] == b["curve"]
    assert a["fitness_score"] == "registration" and set(a["fitness_at"]) == {"2", "4"}
    assert 0.0 <= a["fitness"] <= 1.0 and a["registration"]["views"] == 3
    assert 0.0 <= a["registration"]["untrained"]["score"] <= 1.0
    for key in ("fitness", "policy", "labels", "seed", "seconds", "seconds_at", "curve", "iters_per_s", "provenance",
                "config", "target", "timings"):
        assert key in a
    json.dumps(a)  # JSON-ready
    c = run_trial(POLICY, str(BUNNY_SMALL), cfg, seed=3)
    assert c["stream_seed"] == 3 and c["curve"] != a["curve"]  # another seed, other pairs


def test_a_killed_registration_trial_resumes_to_the_uninterrupted_value(data_dir, tmp_path):
    """With a checkpoint the trial saves its state at every score point; killed after one,
    it continues from there with the batches an uninterrupted run sees, to the same value.
    A rung's shorter trial continued to a longer budget gives the same value too."""
    cfg = _reg("fitness.iterations=20", "fitness.tail=2", "fitness.tail_every=4")
    whole = run_trial(POLICY, str(BUNNY_SMALL), cfg, seed=1)
    ck = tmp_path / "trial.ckpt"

    def kill(phase, done, total, info):
        if phase == "train" and done == 20:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_trial(POLICY, str(BUNNY_SMALL), cfg, seed=1, progress=kill, checkpoint=ck)
    import torch

    assert torch.load(ck, weights_only=True)["iteration"] == 16
    resumed = run_trial(POLICY, str(BUNNY_SMALL), cfg, seed=1, resume=ck)
    assert resumed["fitness"] == whole["fitness"] and resumed["resumed_from"] == 16
    short = run_trial(POLICY, str(BUNNY_SMALL), _reg("fitness.iterations=16", "fitness.tail=2", "fitness.tail_every=4"),
                      seed=1, checkpoint=tmp_path / "rung.ckpt")
    assert short["fitness"] != whole["fitness"]
    longer = run_trial(POLICY, str(BUNNY_SMALL), cfg, seed=1, resume=tmp_path / "rung.ckpt")
    assert longer["fitness"] == whole["fitness"]
    with pytest.raises(InputError, match="another policy, seed or config"):
        run_trial(POLICY, str(BUNNY_SMALL), cfg, seed=2, resume=ck)


@pytest.mark.parametrize("sets, match", [
    (["fitness.registration.views=0"], "views"),
    (["fitness.registration.max_error_deg=0.0"], "max_error_deg"),
    (["fitness.registration.max_error_deg=200.0"], "max_error_deg"),
    (["fitness.registration.net=pointnet"], "pointnet"),
    (["fitness.registration.workers=-1"], "workers"),
    (["fitness.ema=0.5"], "ema"),
    (["fitness.lr_schedule=cosine"], "lr_schedule"),
])
def test_bad_registration_settings_are_refused(data_dir, sets, match):
    with pytest.raises(InputError, match=match):
        run_trial(POLICY, str(BUNNY_SMALL), _reg("fitness.iterations=2", *sets), seed=0)


def test_unknown_registration_key_and_point_cloud_target_are_refused(data_dir, tmp_path):
    from autosynth.fitness.settings import registration_options

    with pytest.raises(InputError, match="unknown key 'view'"):
        registration_options({"registration": {"view": 3}})
    cloud = tmp_path / "cloud.xyz"
    np.savetxt(cloud, np.random.default_rng(0).normal(size=(500, 3)))
    with pytest.raises(InputError, match="needs a triangle mesh"):
        run_trial(POLICY, str(cloud), _reg("fitness.iterations=2"), seed=0)


def test_holdout_control_is_the_held_out_chamfer_of_the_same_training(data_dir):
    """fitness.score: holdout scores the held-out shapes' Chamfer alone: the same training
    as a relative trial, whose record carries that value as fitness_holdout."""
    sets = ("threads=1", "fitness.iterations=6", "fitness.tail=2", "fitness.tail_every=2", "fitness.holdout=5")
    rel = run_trial(POLICY, None, load_preset("smoke", [*sets, "fitness.score=relative"]), seed=3, score_at=[4])
    hold = run_trial(POLICY, None, load_preset("smoke", [*sets, "fitness.score=holdout"]), seed=3, score_at=[4])
    assert hold["fitness_score"] == "holdout" and hold["fitness"] == rel["fitness_holdout"]
    assert hold["fitness"] == (rel["holdout_at"]["4"] + rel["holdout_at"]["6"]) / 2
    assert hold["fitness_target"] == rel["fitness_target"] and hold["curve"] == rel["curve"]
    with pytest.raises(InputError, match="holdout"):
        run_trial(POLICY, None, load_preset("smoke", ["threads=1", "fitness.iterations=2", "fitness.score=holdout"]),
                  seed=0)


def test_cli_fitness_and_search_run_with_the_registration_fitness(data_dir, tmp_path):
    out = tmp_path / "trial.json"
    r = run_cli("fitness", "--labels", POLICY, "--target", str(BUNNY_SMALL), "--preset", "smoke", "--seed", "0",
                "--set", "fitness.score=registration", "--set", "fitness.registration.views=2",
                "--set", "fitness.num_shapes=3", "--set", "fitness.iterations=2", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["fitness_score"] == "registration" and "eq. 1" in r.stdout
    run = tmp_path / "search"
    r = run_cli("search", "--target", str(BUNNY_SMALL), "--preset", "smoke", "--seed", "0", "--trials", "3",
                "--population", "2", "--executor", "serial", "--out", str(run),
                "--set", "fitness.score=registration", "--set", "fitness.registration.views=2",
                "--set", "fitness.num_shapes=3", "--set", "fitness.iterations=2")
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in (run / "journal.jsonl").read_text().splitlines()]
    assert len([x for x in lines if x.get("status") == "ok"]) == 3
    assert all(x["result"]["fitness_score"] == "registration" for x in lines if x.get("status") == "ok")


def test_no_preset_ranks_by_the_target_free_control():
    """The held-out Chamfer alone never looks at the target: it is a control for measuring
    the other definitions, never what a preset searches with."""
    from autosynth.fitness import SCORES, fitness_score

    assert "holdout" in SCORES
    for name in ("smoke", "quick", "cpu", "paper"):
        cfg = load_preset(name, [])
        assert fitness_score(cfg) != "holdout", name
        assert set(cfg["fitness"]["registration"]) == {"net", "views", "max_error_deg", "workers"}
        # issue 40: quick and cpu search with the one definition whose Spearman with accuracy is
        # below 0 on both BOP datasets (docs/results.md, Table 4); smoke and paper keep the paper's
        assert fitness_score(cfg) == ("relative" if name in ("quick", "cpu") else "target"), name


@pytest.mark.parametrize("sets, match", [
    (["fitness.score=relative"], "holdout"),
    (["fitness.score=registration", "fitness.registration.views=0"], "views"),
])
def test_a_search_refuses_fitness_settings_no_trial_could_run_before_its_first_trial(tmp_path, sets, match):
    from autosynth.search.driver import prepare_config

    cfg = load_preset("smoke", sets)
    with pytest.raises(InputError, match=match):
        prepare_config(cfg, target=str(BUNNY_SMALL))
    r = run_cli("search", "--target", str(BUNNY_SMALL), "--preset", "smoke", "--out", str(tmp_path / "s"),
                *[x for kv in sets for x in ("--set", kv)])
    assert r.returncode == 2 and match in r.stderr and not (tmp_path / "s" / "journal.jsonl").exists()
