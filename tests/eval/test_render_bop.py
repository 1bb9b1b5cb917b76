"""The BOP writer: files, JSON contents, depth and masks consistent with the known poses."""

import json

import numpy as np
import pytest
from PIL import Image

from autosynth import seeding
from autosynth.bop import BopDataset, load_ply_mesh
from autosynth.errors import InputError
from autosynth.eval.render_bop import SceneOptions, dataset_name_for, named_camera, write_scenes
from autosynth.geometry.raycast import ModelRenderer
from autosynth.geometry.render import Camera
from autosynth.geometry.sensor import NoiseModel


def test_layout_and_json(bop_scenes):
    d = bop_scenes / "lmo"
    for f in ("camera.json", "test_targets_bop19.json", "autosynth_provenance.json", "models/models_info.json",
              "models/obj_000001.ply", "models_eval/models_info.json", "test/000001/scene_camera.json",
              "test/000001/scene_gt.json", "test/000001/scene_gt_info.json", "test/000001/depth/000000.png",
              "test/000001/mask_visib/000001_000003.png", "test/000001/mask/000000_000000.png"):
        assert (d / f).exists(), f
    info = json.loads((d / "models/models_info.json").read_text())
    assert sorted(info) == ["1", "5", "6", "9"]  # only the objects with a mesh
    cam = json.loads((d / "test/000001/scene_camera.json").read_text())["0"]
    assert len(cam["cam_K"]) == 9 and cam["depth_scale"] == 0.1
    gt = json.loads((d / "test/000001/scene_gt.json").read_text())["0"]
    assert [g["obj_id"] for g in gt] == [1, 5, 6, 9]
    R = np.array(gt[0]["cam_R_m2c"]).reshape(3, 3)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert 300 < np.linalg.norm(gt[0]["cam_t_m2c"]) < 1000  # millimetres
    gi = json.loads((d / "test/000001/scene_gt_info.json").read_text())["1"]
    for g in gi:
        assert 0 <= g["visib_fract"] <= 1 and g["px_count_visib"] <= g["px_count_all"]
    targets = json.loads((d / "test_targets_bop19.json").read_text())
    assert targets and all(set(t) == {"scene_id", "im_id", "obj_id", "inst_count"} for t in targets)


def test_depth_and_masks_match_the_poses(bop_scenes):
    d = bop_scenes / "lmo"
    cam_j = json.loads((d / "test/000001/scene_camera.json").read_text())["1"]
    gts = json.loads((d / "test/000001/scene_gt.json").read_text())["1"]
    infos = json.loads((d / "test/000001/scene_gt_info.json").read_text())["1"]
    png = np.asarray(Image.open(d / "test/000001/depth/000001.png"))
    assert png.dtype == np.uint16
    depth_m = png * cam_j["depth_scale"] * 1e-3
    cam = Camera(np.array(cam_j["cam_K"]).reshape(3, 3), png.shape[1], png.shape[0])
    for g, (a, inf) in enumerate(zip(gts, infos)):
        v, f = load_ply_mesh(d / "models" / f"obj_{a['obj_id']:06d}.ply")
        T = np.eye(4)
        T[:3, :3] = np.array(a["cam_R_m2c"]).reshape(3, 3)
        T[:3, 3] = np.array(a["cam_t_m2c"]) * 1e-3
        alone = ModelRenderer(v * 1e-3, f).render(T[None], cam)[0].full(cam)
        mask = np.asarray(Image.open(d / f"test/000001/mask/000001_{g:06d}.png")) > 0
        visib = np.asarray(Image.open(d / f"test/000001/mask_visib/000001_{g:06d}.png")) > 0
        assert (mask == (alone > 0)).all()
        assert not (visib & ~mask).any()
        assert int(visib.sum()) == inf["px_count_visib"] and int(mask.sum()) == inf["px_count_all"]
        # exact depth (no noise): where the object is visible the PNG holds its rendered depth
        np.testing.assert_allclose(depth_m[visib], alone[visib], atol=0.06e-3)


def test_noise_model_grows_with_distance_and_drops_edges():
    r = seeding.rng(0)
    depth = np.full((100, 100), 0.5)
    depth[:, 50:] = 2.0
    n = NoiseModel(depth_std_mm=2.0, edge_dropout=1.0)
    out = n.apply(depth, r)
    near, far = out[:, 5:45] - 0.5, out[:, 55:95] - 2.0
    # sigma(z) = 2 mm x z^2: 0.5 mm at 0.5 m, 8 mm at 2 m. The noise has mean 0, so the sum
    # of squares over n = 4000 pixels is sigma^2 chi2(n); its two-sided 1e-6 interval is
    # sigma x [0.946, 1.056], so a noise 10% off fails (the old bound accepted 0.3-0.7 mm)
    from scipy import stats

    for err, sigma in ((near, 2e-3 * 0.25), (far, 2e-3 * 4.0)):
        lo, hi = stats.chi2.ppf([0.5e-6, 1 - 0.5e-6], err.size)
        ss = float((err.astype(np.float64) ** 2).sum()) / sigma ** 2
        assert lo < ss < hi, f"noise std {np.sqrt(ss / err.size) * sigma:.4g}, expected {sigma}"
    assert (out[:, 49:51] == 0).all() and (out[:, 5:45] > 0).all()
    assert (NoiseModel.none().apply(depth, r) == depth.astype(np.float32)).all()


def test_deterministic_and_refuses_to_overwrite(tmp_path, data_dir):
    kw = dict(noise=NoiseModel(), camera=named_camera("tudl", 0.25), options=SceneOptions(table=False))
    a = write_scenes(tmp_path / "a", "tudl", data_dir / "bop_tudl" / "models", 1, 1, 7, **kw)
    b = write_scenes(tmp_path / "b", "tudl", data_dir / "bop_tudl" / "models", 1, 1, 7, **kw)
    c = write_scenes(tmp_path / "c", "tudl", data_dir / "bop_tudl" / "models", 1, 1, 8, **kw)
    pa = (a / "test/000001/depth/000000.png").read_bytes()
    assert pa == (b / "test/000001/depth/000000.png").read_bytes()
    assert pa != (c / "test/000001/depth/000000.png").read_bytes()
    assert (a / "test/000001/scene_gt.json").read_text() == (b / "test/000001/scene_gt.json").read_text()
    assert not (a / "models_eval").exists()  # TUD-L ships no models_eval
    with pytest.raises(InputError, match="exists"):
        write_scenes(tmp_path / "a", "tudl", data_dir / "bop_tudl" / "models", 1, 1, 7, **kw)
    assert BopDataset(tmp_path / "a", "tudl").targets  # readable


def test_bad_inputs(tmp_path, data_dir):
    with pytest.raises(InputError, match="models_info.json"):
        write_scenes(tmp_path, "x", tmp_path, 1, 1, 0)
    with pytest.raises(InputError, match=r"\[7\]"):
        write_scenes(tmp_path, "x", data_dir / "bop_lmo" / "models", 1, 1, 0, obj_ids=[7])
    with pytest.raises(InputError):
        write_scenes(tmp_path, "x", data_dir / "bop_lmo" / "models", 0, 1, 0)
    assert not any(p.name.startswith(".x.") for p in tmp_path.iterdir())  # no temp folder left
    assert dataset_name_for(data_dir / "bop_lmo" / "models") == "lmo"


def test_scene_kwargs_from_presets():
    from autosynth.config import load_preset
    from autosynth.eval.render_bop import scene_kwargs

    kw = scene_kwargs(load_preset("smoke"), "tudl")
    assert (kw["camera"].width, kw["camera"].height) == (320, 240)
    assert kw["camera"].K[0, 0] == pytest.approx(515.0 / 2)
    assert kw["noise"].depth_std_mm == 1.0 and kw["options"].occluders == 1
    with pytest.raises(InputError, match="camera"):
        scene_kwargs(load_preset("smoke", ["eval.render.camera=kinect"]), "lmo")


def test_visible_mask_stays_inside_the_full_mask_on_the_demo_scenes(tmp_path, data_dir):
    """The quick preset's LM-O scenes with the pipeline's seed (what `make demo` renders): the
    scene z-buffer once marked an edge pixel visible that the object's own render left out,
    giving visib_fract 1.0001, which the reader rightly refuses. BOP: mask_visib within mask."""
    from autosynth.config import load_preset
    from autosynth.eval.render_bop import scene_kwargs

    cfg = load_preset("quick")
    r = cfg["eval"]["render"]
    seed = seeding.derive_int(int(cfg["seed"]), "bop", "lmo") % (2**31)
    lmo = write_scenes(tmp_path, "lmo", data_dir / "bop_lmo" / "models", int(r["scenes"]), int(r["images_per_scene"]),
                        seed=seed, overwrite=True, **scene_kwargs(cfg, "lmo"))
    ds = BopDataset(tmp_path, "lmo")
    for sd in sorted(p for p in (lmo / "test").iterdir() if p.is_dir()):
        assert ds.scene_gt(int(sd.name))  # the reader checks scene_gt_info.json
        info = json.loads((sd / "scene_gt_info.json").read_text())
        for im, lst in info.items():
            for g, e in enumerate(lst):
                assert 0 <= e["visib_fract"] <= 1
                mask = np.asarray(Image.open(sd / "mask" / f"{int(im):06d}_{g:06d}.png")) > 0
                visib = np.asarray(Image.open(sd / "mask_visib" / f"{int(im):06d}_{g:06d}.png")) > 0
                assert not (visib & ~mask).any()
