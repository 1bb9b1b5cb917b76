"""FlatAdam: torch's Adam (foreach) on one flat tensor, bitwise, in torch's state layout."""

import copy

import pytest
import torch

from autosynth.nn.chamfer import chamfer
from autosynth.nn.flat_adam import ALIGN, FlatAdam
from autosynth.nn.surrogate import SurrogateAE, SurrogateSpec, init_parameters


def _grads(params, gen):
    for p in params:
        p.grad = torch.randn(p.shape, generator=gen, dtype=p.dtype)


def _odd_params(dtype=torch.float32):
    g = torch.Generator().manual_seed(0)
    shapes = [(7,), (33,), (1,), (5, 3), (64,), (17, 19)]  # not multiples of the vector chunk
    return [torch.nn.Parameter(torch.randn(s, generator=g, dtype=dtype)) for s in shapes]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_flat_adam_is_torch_adam_bitwise_on_odd_sizes_and_a_changing_rate(dtype):
    a = _odd_params(dtype)
    b = [torch.nn.Parameter(p.detach().clone()) for p in a]
    ref = torch.optim.Adam(a, lr=3e-3, foreach=True)
    flat = FlatAdam(b, lr=3e-3)
    assert flat.flat.numel() % ALIGN == 0
    for t in range(25):
        for opt in (ref, flat):
            opt.param_groups[0]["lr"] = 3e-3 * (1 - t / 30)  # what the cosine schedule does
        ga, gb = torch.Generator().manual_seed(t), torch.Generator().manual_seed(t)
        _grads(a, ga)
        _grads(b, gb)
        ref.step()
        flat.step()
        ref.zero_grad()
        flat.zero_grad()
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    sa, sb = ref.state_dict(), flat.state_dict()
    assert sa["param_groups"] == sb["param_groups"]
    assert sa["state"].keys() == sb["state"].keys()
    for i in sa["state"]:
        for key in sa["state"][i]:
            assert torch.equal(sa["state"][i][key], sb["state"][i][key]), (i, key)


def test_flat_adam_trains_the_surrogate_bitwise_and_continues_from_torchs_state():
    """20 surrogate steps with FlatAdam equal 20 with torch's Adam to the bit; a run continued
    from torch's saved state (the checkpoints of earlier versions) equals an uninterrupted one."""
    spec = SurrogateSpec(points=64, k=6, widths=(8, 8, 16), embedding=24, latent=8, decoder=(32,))
    m0 = init_parameters(SurrogateAE(spec), torch.Generator().manual_seed(1))
    xs = [torch.randn(4, 64, 3, generator=torch.Generator().manual_seed(i)) for i in range(30)]

    def train(model, opt, steps):
        for x in steps:
            loss = chamfer(model(x), x).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

    m1, m2, m3 = copy.deepcopy(m0), copy.deepcopy(m0), copy.deepcopy(m0)
    ref = torch.optim.Adam(m1.parameters(), lr=1e-3, foreach=True)
    train(m1, ref, xs[:20])
    train(m2, FlatAdam(m2.parameters(), lr=1e-3), xs[:20])
    for (k, x), y in zip(m1.state_dict().items(), m2.state_dict().values()):
        assert torch.equal(x, y), k
    # continue m1 with torch's Adam; m3 takes m1's weights and torch's state into a FlatAdam
    m3.load_state_dict(m1.state_dict())
    cont = FlatAdam(m3.parameters(), lr=1e-3)
    cont.load_state_dict(ref.state_dict())
    train(m1, ref, xs[20:])
    train(m3, cont, xs[20:])
    for (k, x), y in zip(m1.state_dict().items(), m3.state_dict().values()):
        assert torch.equal(x, y), k


def test_flat_adam_refuses_what_it_cannot_do():
    ps = _odd_params()
    opt = FlatAdam(ps, lr=1e-3)
    ps[0].grad = torch.ones_like(ps[0])
    with pytest.raises(RuntimeError, match="needs a gradient"):
        opt.step()
    with pytest.raises(ValueError, match="one dtype"):
        FlatAdam([torch.nn.Parameter(torch.zeros(3)), torch.nn.Parameter(torch.zeros(3, dtype=torch.float64))], 1e-3)
    with pytest.raises(ValueError, match="at least one"):
        FlatAdam([], 1e-3)
    moved = _odd_params()
    opt2 = FlatAdam(moved, lr=1e-3)
    moved[2].data = moved[2].data.clone()  # what Module.to() does to a parameter
    for p in moved:
        p.grad = torch.ones_like(p)
    with pytest.raises(RuntimeError, match="no longer views"):
        opt2.step()
    other = torch.optim.Adam(_odd_params()[:2], lr=1e-3)
    with pytest.raises(ValueError, match="this model has 6"):
        opt.load_state_dict(other.state_dict())
