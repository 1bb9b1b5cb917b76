"""Adam over one flat buffer that holds every parameter of a model.

On the CPU, ``torch.optim.Adam(foreach=True)`` runs its "multi-tensor" update as a loop of
per-tensor ops: about ten ops per parameter tensor per step. The surrogate has 20 small
parameter tensors, so its optimiser step was ~200 tiny ops, 2-2.5 ms of a ~30 ms step.
`FlatAdam` makes the model's parameters views into one contiguous tensor, gathers their
gradients into one flat gradient (one ``cat``) and runs the same ``torch.optim.Adam`` on
that single tensor: ten ops per step.

Every op of Adam is element-wise, so each element sees the same arithmetic in the same
order as under the per-tensor update. torch's CPU kernels run a tensor in chunks of two
vectors (16 float32 with AVX2, 32 with AVX-512) and its last ``numel % chunk`` elements in
a scalar loop; every segment of the flat tensor starts at a multiple of ``ALIGN`` = 32
elements, so where every parameter's size is a multiple of 32 (all the surrogate sizes of
the shipped presets) each element is computed in the same kind of lane as before. Where a
size is not, an element of a tail moves from the scalar loop to a vector lane; the scalar
and vector forms of these kernels give the same bits on this project's machines (AVX2,
tests/nn/test_flat_adam.py checks both cases against ``torch.optim.Adam(foreach=True)``).

`state_dict` / `load_state_dict` use the per-parameter layout of ``torch.optim.Adam``, so
checkpoints written before (and after) read either way.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import torch

#: elements per segment boundary: a multiple of the chunk torch's CPU kernels step by
#: (two vectors: 16 float32 with AVX2, 32 with AVX-512)
ALIGN = 32


class FlatAdam:
    """``torch.optim.Adam`` (``foreach=True``) on one flat tensor holding ``params``.

    After construction the parameters are views into ``self.flat`` (their values unchanged);
    `step` uses the parameters' ``.grad`` as the per-tensor optimiser would. torch's Adam
    leaves a parameter without a gradient alone, which one flat update cannot do, so a
    step where one has none is refused (`RuntimeError`); the surrogate uses every
    parameter in every step. The padding between segments has zero gradient and moments
    and never moves.
    """

    def __init__(self, params: Iterable[torch.Tensor], lr: float):
        self.params = [p for p in params]
        if not self.params:
            raise ValueError("FlatAdam needs at least one parameter")
        first = self.params[0]
        if any(p.dtype != first.dtype or p.device != first.device for p in self.params):
            raise ValueError("FlatAdam needs parameters of one dtype on one device")
        self.offsets: list[tuple[int, int]] = []
        total = 0
        for p in self.params:
            self.offsets.append((total, p.numel()))
            total += -(-p.numel() // ALIGN) * ALIGN
        flat = torch.zeros(total, dtype=first.dtype, device=first.device)
        with torch.no_grad():
            for p, (off, n) in zip(self.params, self.offsets):
                flat[off:off + n].copy_(p.detach().reshape(-1))
        self.flat = torch.nn.Parameter(flat)
        with torch.no_grad():
            for p, (off, n) in zip(self.params, self.offsets):
                p.data = self.flat.data[off:off + n].view(p.shape)
        self._grad = torch.zeros_like(flat)
        # holds the hyper-parameters and the state in torch's layout (state_dict); `step`
        # does the update itself: torch's Adam.step spends ~2 ms of Python per call here
        self.opt = torch.optim.Adam([self.flat], lr=float(lr), foreach=True)
        group = self.opt.param_groups[0]
        if group["weight_decay"] or group["amsgrad"] or group["maximize"] or group["capturable"]:
            raise ValueError("FlatAdam implements plain Adam only")

    @property
    def param_groups(self) -> list[dict[str, Any]]:
        return self.opt.param_groups

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            if set_to_none:
                p.grad = None
            elif p.grad is not None:
                p.grad.zero_()
        self.flat.grad = None

    def step(self) -> None:
        """One Adam step: the ops of torch's ``_multi_tensor_adam`` (no weight decay, no
        amsgrad, not capturable) on the flat tensor, with the state torch's Adam keeps."""
        base, size = self.flat.data_ptr(), self.flat.element_size()
        if any(p.data_ptr() != base + off * size for p, (off, _) in zip(self.params, self.offsets)):
            # e.g. model.to(...) after the optimiser was built: the update would miss the model
            raise RuntimeError("FlatAdam.step: the parameters are no longer views into the flat tensor "
                               "(moved or replaced after FlatAdam was built); build it after moving the model")
        grads = [p.grad for p in self.params]
        if any(g is None for g in grads):
            raise RuntimeError("FlatAdam.step: every parameter needs a gradient (one has none)")
        # padding stays zero: zero gradient, zero moments, so the padding never moves
        for g, (off, n) in zip(grads, self.offsets):
            self._grad[off:off + n].copy_(g.reshape(-1))
        group = self.opt.param_groups[0]
        lr, (beta1, beta2), eps = group["lr"], group["betas"], group["eps"]
        state = self.opt.state[self.flat]
        if not state:
            state["step"] = torch.tensor(0.0, dtype=torch.float32)
            state["exp_avg"] = torch.zeros_like(self.flat.data, memory_format=torch.preserve_format)
            state["exp_avg_sq"] = torch.zeros_like(self.flat.data, memory_format=torch.preserve_format)
        p, g = self.flat.data, self._grad
        m, v, step_t = state["exp_avg"], state["exp_avg_sq"], state["step"]
        with torch.no_grad():
            step_t.add_(torch.tensor(1.0), alpha=1.0)
            m.lerp_(g, 1 - beta1)
            v.mul_(beta2)
            v.addcmul_(g, g, value=1 - beta2)
            step = step_t.item()
            step_size = (lr / (1 - beta1 ** step)) * -1
            denom = v.sqrt()
            denom.div_((1 - beta2 ** step) ** 0.5)
            denom.add_(eps)
            p.addcdiv_(m, denom, value=step_size)

    # -------------------------------------------------------------- per-parameter layout
    def state_dict(self) -> dict[str, Any]:
        """The state in ``torch.optim.Adam``'s per-parameter layout (copies)."""
        sd = self.opt.state_dict()
        flat_state = sd["state"].get(0)
        group = {k: v for k, v in sd["param_groups"][0].items() if k != "params"}
        group["params"] = list(range(len(self.params)))
        state: dict[int, dict[str, Any]] = {}
        if flat_state is not None:
            for i, (p, (off, n)) in enumerate(zip(self.params, self.offsets)):
                state[i] = {k: (v.clone() if k == "step" else v[off:off + n].reshape(p.shape).clone())
                            for k, v in flat_state.items()}
        return {"state": state, "param_groups": [group]}

    def load_state_dict(self, sd: Mapping[str, Any]) -> None:
        """Load a state in ``torch.optim.Adam``'s per-parameter layout."""
        groups = list(sd["param_groups"])
        if len(groups) != 1 or len(groups[0]["params"]) != len(self.params):
            raise ValueError(f"optimizer state for {sum(len(g['params']) for g in groups)} parameters "
                             f"in {len(groups)} groups; this model has {len(self.params)} in one")
        ids = list(groups[0]["params"])
        states = [sd["state"].get(i, sd["state"].get(str(i))) for i in ids]
        group = {k: v for k, v in groups[0].items() if k != "params"}
        group["params"] = [0]
        flat_state: dict[str, Any] = {}
        if any(s is not None for s in states):
            if any(s is None for s in states):
                raise ValueError("optimizer state holds moments for some parameters only")
            steps = {float(s["step"]) for s in states}
            if len(steps) != 1:
                raise ValueError(f"optimizer state has parameters at different steps {sorted(steps)}")
            for key in states[0]:
                if key == "step":
                    flat_state[key] = torch.as_tensor(states[0][key]).clone()
                    continue
                buf = torch.zeros_like(self.flat.data)
                for s, (off, n) in zip(states, self.offsets):
                    v = torch.as_tensor(s[key])
                    if v.numel() != n:
                        raise ValueError(f"optimizer state {key!r} has {v.numel()} values for a parameter "
                                         f"of {n}")
                    buf[off:off + n].copy_(v.reshape(-1))
                flat_state[key] = buf
        self.opt.load_state_dict({"state": {0: flat_state} if flat_state else {}, "param_groups": [group]})
