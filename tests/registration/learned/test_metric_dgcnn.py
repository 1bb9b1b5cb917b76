"""``learned: metric_dgcnn``: BPNet's network refining the learned FPFH metric. Untrained (gain 0)
it is exactly the metric; a few training steps move it; ``--init`` of an ``fpfh_metric`` run
gives it that run's metric, so its untrained self matches as the trained metric does."""

import json

import pytest
import torch
import trimesh

from autosynth.config import load_preset
from autosynth.errors import InputError
from autosynth.registration.learned import bpnet, models
from autosynth.registration.learned.describe import describe_run
from autosynth.registration.learned.train import train
from autosynth.registration.pairs.meshes import normalise_mesh

SMALL = {"k": 6, "widths": [8, 8, 16, 16], "embedding": 16, "heads": 2, "ff": 32, "sinkhorn_iters": 10,
         "match_radius": 0.2, "features": "fpfh_dense", "fpfh_radius": [0.12, 0.3], "metric_hidden": 8}


def _inputs(seed, width=33):
    g = torch.Generator().manual_seed(seed)
    src = torch.randn(2, 30, 3, generator=g, dtype=torch.float64)
    tgt = torch.randn(2, 20, 3, generator=g, dtype=torch.float64)
    feats = (torch.rand(2, 30, width, generator=g, dtype=torch.float64),
             torch.rand(2, 20, width, generator=g, dtype=torch.float64))
    return g, src, tgt, feats


@pytest.mark.parametrize("scales", [[1.0], [1.0, 2.0]])
def test_untrained_refinement_is_exactly_the_metric(scales):
    """Same seed: the metric part has the fpfh_metric's initial weights; with any metric weights
    (a trained one: a random residual here) and the gain at 0 the log-assignment is bitwise the
    metric's; with the gain set, BPNet's network changes it."""
    g, src, tgt, feats = _inputs(11, 33 * len(scales))
    cfg = {**SMALL, "fpfh_scales": scales}
    met = models.init_weights(bpnet.build({**cfg, "learned": "fpfh_metric"}), 0).double().eval()
    ref = models.init_weights(bpnet.build({**cfg, "learned": "metric_dgcnn"}), 0).double().eval()
    assert ref.emb is not None and ref.pointer is not None and float(ref.gain.detach()) == 0.0
    torch.testing.assert_close(ref.metric.inner.weight, met.metric.inner.weight, rtol=0, atol=0)
    assert set(bpnet.metric_state(ref.state_dict())) == set(met.state_dict())
    with torch.no_grad():
        met.metric.outer.copy_(torch.randn(met.metric.outer.shape, generator=g, dtype=torch.float64))
        met.log_beta.fill_(2.7)
        ref.load_state_dict(bpnet.metric_state(met.state_dict()), strict=False)
        a, b = ref(src, tgt, feats), met(src, tgt, feats)
        assert torch.equal(a, b)
        ref.gain.fill_(0.5)
        assert not torch.allclose(ref(src, tgt, feats), b)
    n_met = sum(p.numel() for p in met.parameters())
    assert sum(p.numel() for p in ref.parameters()) > n_met


def test_metric_dgcnn_needs_dense_features():
    with pytest.raises(InputError, match="fpfh_dense"):
        bpnet.build({**SMALL, "features": "xyz", "learned": "metric_dgcnn"})


def _meshes():
    return [normalise_mesh(trimesh.creation.box(extents=(1.0, 0.6, 0.3))), normalise_mesh(trimesh.creation.cone(0.5, 1.0)),
            normalise_mesh(trimesh.creation.cylinder(0.3, 1.0, sections=16))]


def _cfg(learned, iterations=3, **extra):
    sets = [f"registration.train.iterations={iterations}", "registration.train.val_every=3",
            "registration.train.checkpoint_every=3", "registration.train.val_pairs=2", "threads=1", "device=cpu",
            "registration.bpnet.features=fpfh_dense", f"registration.bpnet.learned={learned}"]
    return load_preset("smoke", sets + [f"{k}={v}" for k, v in extra.items()])


def _val_output(run):
    """The run's best network's log-assignment on a fixed input (float32, as trained)."""
    spec, model, ck = models.load_network(run)
    _, src, tgt, feats = _inputs(3)
    with torch.no_grad():
        return model(src.float(), tgt.float(), tuple(f.float() for f in feats)), model, ck


@pytest.fixture(scope="module")
def metric_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("metric") / "metric"
    return train("bpnet", "shapes", _cfg("fpfh_metric", **{"registration.train.lr": 0.05}), out, seed=0,
                 progress=False, meshes=_meshes())


def test_training_steps_move_the_refinement_and_reports_name_it(tmp_path):
    run = train("bpnet", "shapes", _cfg("metric_dgcnn", **{"registration.train.lr": 0.05}), tmp_path / "run",
                seed=0, progress=False, meshes=_meshes())
    _, model, ck = _val_output(run)
    assert ck["net_config"]["learned"] == "metric_dgcnn" and float(model.gain.detach()) != 0.0
    untrained = models.init_weights(bpnet.build(ck["net_config"]), 0).eval()
    assert any(not torch.equal(v, untrained.state_dict()[k]) for k, v in model.state_dict().items()
               if not k.startswith("metric.") and "running" not in k and "num_batches" not in k)
    # the registrar behind `evaluate --method bpnet:RUN` takes the run (dense features, any point counts)
    import numpy as np

    pts = np.asarray(trimesh.sample.sample_surface(trimesh.creation.torus(1.0, 0.4), 400, seed=1)[0])
    res = models.load_model(run, device="cpu").register(pts, pts[:250] + [0.0, 0.0, 0.3])
    assert res.pose.shape == (4, 4) and np.isfinite(res.pose).all()
    d = describe_run(run)
    assert d["name"] == "FPFH-metric+BPNet" and d["learned"] == "metric_dgcnn" and d["preset"] == "smoke"
    m = json.loads((run / "metrics.json").read_text())
    assert m["network_name"] == "FPFH-metric+BPNet" and m["parameters"] == d["parameters"]


def test_init_from_a_metric_run_takes_its_metric(tmp_path, metric_run):
    """``init`` = an fpfh_metric run: the metric and its scale come from there (the untrained
    refinement scores bitwise as the trained metric), BPNet's network from the seed with gain 0;
    the init record says it took the metric part. A metric of other sizes is refused."""
    run = train("bpnet", "shapes", _cfg("metric_dgcnn", iterations=1), tmp_path / "ref", seed=4, progress=False,
                meshes=_meshes(), init=metric_run)
    _, met, _ = _val_output(metric_run)
    ck = models.read_checkpoint(run / "last.pt")
    init = ck["extra"]["init"]
    assert init["part"] == "metric" and init["learned"] == "fpfh_metric"
    # the weights the run started from: the metric run's metric, the rest of step 0 = the seeded network
    start = models.init_weights(bpnet.build(ck["net_config"]), 4)
    start.load_state_dict(bpnet.metric_state(met.state_dict()), strict=False)
    start.eval()
    _, src, tgt, feats = _inputs(3)
    with torch.no_grad():
        torch.testing.assert_close(start.metric.outer, met.metric.outer, rtol=0, atol=0)
        assert float(met.metric.outer.abs().sum()) > 0  # the metric run did learn
        assert torch.equal(start(src.float(), tgt.float(), tuple(f.float() for f in feats)),
                           met(src.float(), tgt.float(), tuple(f.float() for f in feats)))
    m = json.loads((run / "metrics.json").read_text())
    assert m["init"]["part"] == "metric"
    # its validation at step 0 (before any step) is the trained metric's on the same pairs
    assert m["history"][0]["rot_median_deg"] == _metric_val(metric_run, run)["rot_median_deg"]
    with pytest.raises(InputError, match="architecture differs"):
        train("bpnet", "shapes", _cfg("metric_dgcnn", iterations=1, **{"registration.bpnet.metric_hidden": 16}),
              tmp_path / "bad", seed=4, progress=False, meshes=_meshes(), init=metric_run)


def _metric_val(metric_run, run):
    """Validation metrics of the metric run's best network on the refinement run's validation pairs."""
    from autosynth.registration.learned.train import evaluate_pairs
    from autosynth.registration.pairs.cache import read_pairs

    spec, model, _ = models.load_network(metric_run)
    return evaluate_pairs(spec, model, read_pairs(run / "val_pairs.h5"))[0]


def test_a_fine_tuning_run_keeps_its_start_when_no_step_validates_better(tmp_path, metric_run):
    """With --init, step 0 holds trained weights and is a checkpoint candidate: at a zero
    learning rate every step validates alike, so best.pt is the start (the metric itself); a
    run from seeded weights still never keeps its untrained step 0."""
    run = train("bpnet", "shapes", _cfg("metric_dgcnn", iterations=2, **{"registration.train.lr": 0.0,
                                                                          "registration.train.val_every": 1}),
                tmp_path / "keep", seed=4, progress=False, meshes=_meshes(), init=metric_run)
    m = json.loads((run / "metrics.json").read_text())
    assert [h["step"] for h in m["history"]] == [0, 1, 2] and m["best"]["step"] == 0
    fresh = train("bpnet", "shapes", _cfg("metric_dgcnn", iterations=2, **{"registration.train.lr": 0.0,
                                                                            "registration.train.val_every": 1}),
                  tmp_path / "fresh", seed=4, progress=False, meshes=_meshes())
    assert json.loads((fresh / "metrics.json").read_text())["best"]["step"] == 1
