"""Seeded initial weights of the learned networks."""

from __future__ import annotations

from ... import seeding
from ...nn.surrogate import init_parameters


def init_weights(model, seed: int):
    """``model`` with seeded initial weights: `autosynth.nn.surrogate.init_parameters` from
    the generator ``seeding.torch_generator(seed, "init")`` (no global RNG), so the same
    run seed gives the same initial network on any device."""
    return init_parameters(model, seeding.torch_generator(seed, "init"))
