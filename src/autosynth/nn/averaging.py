"""Exponential moving average of a network's weights, shared by the surrogate's fitness
trials (``fitness.ema``) and the registration training loop (``registration.train.ema``)."""

from __future__ import annotations

from ..errors import InputError


class WeightAverage:
    """``update(t)`` after step t (1-based) moves ``averaged``'s weights and floating-point
    buffers towards ``model``'s with decay ``min(decay, 1 - 1/t)`` (a plain running mean
    until the horizon ``1 / (1 - decay)`` is reached, so the initial weights do not linger)
    and copies the integer buffers (BatchNorm's batch counts). ``averaged`` is a module of
    the same architecture; it must hold the average of the step before the first update
    (the model's own weights when starting from step 0)."""

    def __init__(self, model, averaged, decay: float):
        self.live = list(model.parameters()) + [b for b in model.buffers() if b.is_floating_point()]
        self.avg = list(averaged.parameters()) + [b for b in averaged.buffers() if b.is_floating_point()]
        self.live_int = [b for b in model.buffers() if not b.is_floating_point()]
        self.avg_int = [b for b in averaged.buffers() if not b.is_floating_point()]
        if len(self.live) != len(self.avg) or any(a.shape != b.shape for a, b in zip(self.live, self.avg)):
            raise InputError("the averaged model does not match the trained one")
        self.decay = float(decay)

    def update(self, t: int) -> None:
        import torch

        with torch.no_grad():
            torch._foreach_lerp_(self.avg, [x.detach() for x in self.live], 1.0 - min(self.decay, 1.0 - 1.0 / t))
            for a, b in zip(self.avg_int, self.live_int):
                a.copy_(b)
