"""Training pairs through the evaluation scenes' sensor model; checkpoint choice on BOP-format
validation scenes of objects that are not evaluation objects."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from autosynth.config import load_preset
from autosynth.errors import InputError
from autosynth.eval.render_bop import evaluation_model_folders, models_from_meshes, validation_scene_renderer
from autosynth.registration.learned.train import _better, train
from autosynth.registration.pairs.make import PairConfig, _sensed_view, make_pair
from autosynth.registration.pairs.meshes import normalise_mesh


def _view(**sensor):
    cfg = PairConfig(source_points=64, target_points=48, image_size=160, source_dense=512, **sensor)
    mesh = normalise_mesh(trimesh.creation.box(extents=(1.0, 0.7, 0.5)))
    r = 0.1
    scaled = trimesh.Trimesh(np.asarray(mesh.vertices) * r, mesh.faces, process=False)
    T = np.eye(4)
    T[:3, :3] = trimesh.transformations.rotation_matrix(0.6, [1, 1, 0])[:3, :3]
    T[2, 3] = 0.6
    return scaled, T, r, cfg


def test_sensor_off_makes_the_pairs_it_always_made():
    cfg = PairConfig(source_points=64, target_points=48, image_size=160, source_dense=512, noise_std=0.001)
    assert not cfg.sensor
    mesh = normalise_mesh(trimesh.creation.cone(0.5, 1.0))
    a = make_pair(mesh, np.random.default_rng(4), cfg)
    b = make_pair(mesh, np.random.default_rng(4), PairConfig(**(vars(cfg) | {"occluders": 0, "depth_scale": 0.0})))
    np.testing.assert_array_equal(a.target, b.target)
    on = make_pair(mesh, np.random.default_rng(4), PairConfig(**(vars(cfg) | {"occluders": 1})))
    assert on.target.shape == a.target.shape and not np.array_equal(on.target, a.target)


def test_quantisation_puts_every_depth_on_the_grid():
    scaled, T, r, cfg = _view(depth_scale=1.0, noise_std_mm=2.0)
    pts = _sensed_view(scaled, T, r, cfg.camera(), cfg, np.random.default_rng(0))
    mm = pts[:, 2] * 1000.0
    np.testing.assert_allclose(mm, np.round(mm), atol=1e-3)
    assert len(np.unique(np.round(mm))) > 3  # noise spreads them over several steps


def test_occluders_hide_part_of_the_object_and_a_grown_mask_takes_in_their_depth():
    scaled, T, r, cfg = _view()
    clean = _sensed_view(scaled, T, r, cfg.camera(), PairConfig(**(vars(cfg) | {"mask_error_px": 0})), np.random.default_rng(0))
    near = float(clean[:, 2].min())
    counts, foreign = [], 0
    for s in range(12):
        occ = PairConfig(**(vars(cfg) | {"occluders": 2}))
        counts.append(len(_sensed_view(scaled, T, r, cfg.camera(), occ, np.random.default_rng(s))))
        grown = PairConfig(**(vars(cfg) | {"occluders": 2, "mask_error_px": 3}))
        g = _sensed_view(scaled, T, r, cfg.camera(), grown, np.random.default_rng(s))
        foreign += int((g[:, 2] < near - 1e-3).sum())  # in front of the object: occluder depth in the mask
    assert max(counts) <= len(clean) and np.mean(counts) < 0.97 * len(clean)
    assert foreign > 0


def test_sensor_keys_are_checked():
    with pytest.raises(InputError, match="sensor"):
        PairConfig(edge_dropout=1.5)
    with pytest.raises(InputError, match="sensor"):
        PairConfig(occluders=-1)


def test_meshes_of_arbitrary_units_become_bop_models(tmp_path, data_dir):
    with pytest.warns(UserWarning, match="igea.ply"):
        out = models_from_meshes(data_dir / "common_meshes", tmp_path / "models", seed=3)
    info = json.loads((out / "models_info.json").read_text())
    names = json.loads((out / "source_files.json").read_text())
    assert "igea.ply" not in names.values()  # a point cloud, skipped
    assert len(info) == len(names) >= 10
    from scipy.spatial.distance import pdist

    for oid, inf in info.items():
        m = trimesh.load(out / f"obj_{int(oid):06d}.ply", process=False)
        v = np.asarray(m.vertices)
        hull = np.asarray(trimesh.convex.convex_hull(v).vertices)
        assert abs(pdist(hull).max() - inf["diameter"]) < 1e-3 * inf["diameter"]
        assert 80.0 <= inf["diameter"] <= 250.0  # mm
        np.testing.assert_allclose([inf["min_x"], inf["size_z"]], [v[:, 0].min(), np.ptp(v[:, 2])], rtol=1e-6, atol=1e-6)
    with pytest.warns(UserWarning):
        again = models_from_meshes(data_dir / "common_meshes", tmp_path / "again", seed=3)
    assert (again / "obj_000001.ply").read_bytes() == (out / "obj_000001.ply").read_bytes()


def test_validation_objects_cannot_be_evaluation_objects(tmp_path):
    cfg = load_preset("cpu", [])
    evals = evaluation_model_folders(cfg)
    assert any(p.parent.name == "bop_lmo" for p in evals) and any(p.parent.name == "bop_tudl" for p in evals)
    render = validation_scene_renderer(cfg, seed=0, progress=False)
    for folder in ("data:bop_lmo/models", "data:bop_tudl/models"):
        with pytest.raises(InputError, match="evaluation objects"):
            render(tmp_path / "v", folder)
    # the cpu preset's validation shapes are none of the evaluation objects
    from autosynth.paths import resolve_data_path

    val = resolve_data_path(cfg["registration"]["train"]["val_data"]).resolve()
    assert val not in evals and not any(val in p.parents or p in val.parents for p in evals)


def test_checkpoint_choice_follows_the_validation_scenes():
    a = {"R@10deg": 0.9, "rot_median_deg": 3.0, "scenes_R@10deg": 0.2, "scenes_rot_median_deg": 40.0}
    b = {"R@10deg": 0.5, "rot_median_deg": 9.0, "scenes_R@10deg": 0.4, "scenes_rot_median_deg": 20.0}
    assert _better(a, b, "scenes_") and not _better(b, a, "scenes_")
    assert _better(b, a) and not _better(a, b)  # without the scenes: the held-out training pairs decide


def test_training_scores_validation_scenes_and_draws_both_curves(tmp_path, bop_scenes):
    sets = ["registration.train.iterations=4", "registration.train.val_every=2", "registration.train.checkpoint_every=2",
            "registration.train.val_pairs=3", "threads=1", "device=cpu",
            f"registration.train.val_data=bop:{bop_scenes}/lmo/test", "registration.train.val_instances=5"]
    cfg = load_preset("smoke", sets)
    mesh = normalise_mesh(trimesh.creation.box(extents=(1.0, 0.6, 0.3)))
    run = train("bpnet", "boxes", cfg, tmp_path / "run", seed=0, progress=False, meshes=[mesh, mesh])
    m = json.loads((run / "metrics.json").read_text())
    assert [h["step"] for h in m["history"]] == [0, 2, 4]
    assert all(h["scenes_n"] == 5 and 0.0 <= h["scenes_R@10deg"] <= 1.0 for h in m["history"])
    assert m["scenes_val_instances"] == 5
    later = m["history"][1:]
    top = max(later, key=lambda h: (h["scenes_R@10deg"], -h["scenes_rot_median_deg"]))
    assert m["best"]["step"] == top["step"]
    assert (run / "learning_curve.png").stat().st_size > 0 and (run / "scenes_val_pairs.h5").is_file()
    header = (run / "log.csv").read_text().splitlines()[0]
    assert "scenes_R@10deg" in header
