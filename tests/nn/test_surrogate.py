"""Surrogate autoencoder: shapes, fast == naive, seeded initialisation, it learns."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from autosynth.config import load_preset
from autosynth.errors import InputError
from autosynth.fitness.training import train_surrogate
from autosynth.nn.chamfer import chamfer
from autosynth.nn.surrogate import SurrogateAE, SurrogateSpec, build_surrogate, count_parameters, init_parameters
from autosynth.policy import Policy
from autosynth.synth import generate_points

SMALL = dict(points=64, k=6, widths=[8, 8, 16], embedding=32, latent=8, decoder=[64])


def _model(seed=0, **kw):
    m = build_surrogate({**SMALL, **kw})
    return init_parameters(m, torch.Generator().manual_seed(seed))


def test_code_is_a_set_function_of_each_cloud_alone():
    """In eval mode (running BatchNorm statistics) the latent code of a cloud depends on
    that cloud only, and on its points as a set: reordering the points (kNN graph, max and
    mean pooling are order-free) or the other clouds of the batch changes nothing. Worked
    out from what the encoder is, not from its output: a pooling that reads a given point
    or a statistic across the batch breaks it."""
    m = _model(4).double().eval()
    g = torch.Generator().manual_seed(1)
    x = torch.rand(3, 64, 3, dtype=torch.float64, generator=g) * 2 - 1
    perm = torch.randperm(64, generator=g)
    with torch.no_grad():
        z = m.encode(x)
        torch.testing.assert_close(m.encode(x[:, perm]), z, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(m.encode(x[1:2]), z[1:2], rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(m.encode(x.flip(0)), z.flip(0), rtol=1e-10, atol=1e-12)
        # and the code does depend on the cloud: a different cloud, a different code
        assert (m.encode(x[:, :, [1, 0, 2]]) - z).abs().max() > 1e-4
        # the reconstruction is the decoder of that code, one cloud per code
        torch.testing.assert_close(m(x), m.decode(z))
        for n in (6, 200):  # any number of points in (at least k), the spec's number out
            y = x[:, torch.randint(0, 64, (n,), generator=g)]
            assert m.encode(y).shape == (3, 8) and m(y).shape == (3, 64, 3)


@pytest.mark.parametrize("bad", [dict(latent=64 * 3), dict(k=65), dict(widths=[]), dict(points=1), dict(bogus=1)])
def test_spec_validation(bad):
    with pytest.raises(InputError):
        SurrogateSpec.from_config({**SMALL, **bad})


def test_every_preset_builds_a_valid_surrogate():
    for name in ("smoke", "quick", "cpu", "paper"):
        spec = SurrogateSpec.from_config(load_preset(name)["surrogate"])
        assert spec.latent < spec.points * 3 // 10  # a real bottleneck
        assert count_parameters(SurrogateAE(spec)) > 0


def test_seeded_initialisation_is_reproducible():
    a, b, c = _model(1), _model(1), _model(2)
    for pa, pb in zip(a.state_dict().values(), b.state_dict().values()):
        assert torch.equal(pa, pb)
    assert any(not torch.equal(pa, pc) for pa, pc in zip(a.parameters(), c.parameters()))


@pytest.mark.parametrize("public_knn", [False, True])
def test_fast_model_equals_naive_model(public_knn):
    fast = _model(3).double()
    naive = copy.deepcopy(fast)
    naive.set_naive(True, public_knn=public_knn)
    x = torch.rand(4, 64, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 2 - 1
    y1, y2 = fast(x), naive(x)
    torch.testing.assert_close(y1, y2, rtol=1e-9, atol=1e-9)
    g1 = torch.autograd.grad(chamfer(y1, x).sum(), list(fast.parameters()))
    g2 = torch.autograd.grad(chamfer(y2, x).sum(), list(naive.parameters()))
    for a, r in zip(g1, g2):
        torch.testing.assert_close(a, r, rtol=1e-7, atol=1e-9)


def _train_mode_chamfer(model, data):
    m = copy.deepcopy(model)  # batch statistics, without touching the real running stats
    m.train()
    with torch.no_grad():
        x = torch.from_numpy(data)
        return float(torch.cat([chamfer(m(x[s:s + 8]), x[s:s + 8]) for s in range(0, len(x), 8)]).mean())


def test_training_lowers_training_chamfer_threefold():
    cfg = load_preset("quick", ["surrogate.points=128"])
    data = generate_points(Policy.from_labels("2,2,2,1,1,1,2,2,2,1,0"), 16, 128, seed=5)
    model = init_parameters(build_surrogate(cfg["surrogate"]), torch.Generator().manual_seed(0))
    before = _train_mode_chamfer(model, data)
    out = train_surrogate(model, data, iterations=150, batch_size=cfg["fitness"]["batch_size"],
                          lr=cfg["fitness"]["lr"], seed=0, log_every=50)
    after = _train_mode_chamfer(model, data)
    assert len(out["curve"]) == 3 and out["iters_per_s"] > 0
    assert after * 3 <= before, (before, after)
    assert out["curve"][-1]["train_chamfer"] < out["curve"][0]["train_chamfer"]


def test_training_rejects_bad_data():
    m = _model()
    with pytest.raises(InputError):
        train_surrogate(m, np.zeros((4, 64, 2), np.float32), iterations=1, batch_size=2, lr=1e-3, seed=0)
    bad = np.zeros((4, 64, 3), np.float32)
    bad[1, 2, 0] = np.nan
    with pytest.raises(InputError):
        train_surrogate(m, bad, iterations=1, batch_size=2, lr=1e-3, seed=0)


def test_cached_input_graph_trains_bitwise_as_searching_every_batch(monkeypatch):
    """`train_surrogate` computes the first kNN graph of every training cloud once and
    hands each batch its rows; the trained weights equal those of a run that searches the
    graph of every batch again (`fitness.GRAPH_CACHE_ELEMS` = 0), to the last bit."""
    import autosynth.fitness.training as fitness

    data = generate_points(Policy.from_labels("2,1,1,1,1,1,2,2,2,1,1"), 12, SMALL["points"], 3)
    runs = []
    for limit in (fitness.GRAPH_CACHE_ELEMS, 0):
        monkeypatch.setattr(fitness, "GRAPH_CACHE_ELEMS", limit)
        m = _model(seed=4)
        train_surrogate(m, data, iterations=12, batch_size=4, lr=1e-3, seed=2)
        runs.append(m.state_dict())
    assert all(torch.equal(runs[0][k], runs[1][k]) for k in runs[1])
    # and the graph handed to forward is the one forward computes itself
    m = _model(seed=4)
    x = torch.from_numpy(np.asarray(data[:5], dtype=np.float32))
    graphs = m.input_graphs(x)
    assert graphs.shape == (5, SMALL["points"], SMALL["k"])
    assert torch.equal(m(x, graphs), m(x))
    with pytest.raises(ValueError):  # a graph of the wrong shape is refused, not silently read
        m(x, graphs[:, :, :3])
    m.set_naive(True, public_knn=True)  # the public code's kNN: benchmarks time it per step
    assert m.input_graphs(x) is None
