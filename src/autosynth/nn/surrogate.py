"""The surrogate task model: a small DGCNN point-cloud autoencoder (paper, Sec. 3.4).

Encoder: DGCNN (EdgeConv stack + per-point embedding) -> global max and mean pooling ->
linear projection to a low-dimensional latent code (so the network cannot copy its
input). Decoder: an MLP from the latent code to ``points * 3`` coordinates.

Input and output clouds are (B, N, 3) float tensors in the unit-sphere normalised frame;
the output always has ``points`` points, whatever N of the input.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import nn

from ..array_checks import ShapeError, check_shape
from ..errors import InputError
from .compiled.ops import max_mean_pool
from .dgcnn import DGCNN


@dataclass(frozen=True)
class SurrogateSpec:
    """Architecture sizes (the ``surrogate:`` section of a preset)."""

    points: int = 512
    k: int = 10
    widths: Sequence[int] = field(default=(32, 32, 64))
    embedding: int = 128
    latent: int = 32
    decoder: Sequence[int] = field(default=(256, 256))
    dynamic: bool = True

    @classmethod
    def from_config(cls, section: Mapping[str, Any]) -> SurrogateSpec:
        """Build from a preset's ``surrogate`` mapping, validating every size."""
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(section) - known)
        if unknown:
            raise InputError(f"surrogate: unknown keys {unknown}; valid keys: {', '.join(sorted(known))}")
        try:
            spec = cls(
                points=int(section.get("points", cls.points)),
                k=int(section.get("k", cls.k)),
                widths=tuple(int(w) for w in section.get("widths", (32, 32, 64))),
                embedding=int(section.get("embedding", cls.embedding)),
                latent=int(section.get("latent", cls.latent)),
                decoder=tuple(int(w) for w in section.get("decoder", (256, 256))),
                dynamic=bool(section.get("dynamic", cls.dynamic)),
            )
        except (TypeError, ValueError) as e:
            raise InputError(f"surrogate: sizes must be integers ({e})") from None
        spec.validate()
        return spec

    def validate(self) -> None:
        if self.points < 2:
            raise InputError(f"surrogate.points must be >= 2, got {self.points}")
        if not 1 <= self.k <= self.points:
            raise InputError(f"surrogate.k must be in [1, surrogate.points], got {self.k}")
        if not self.widths or min(self.widths) < 1:
            raise InputError(f"surrogate.widths must be a non-empty list of positive ints, got {list(self.widths)}")
        if self.embedding < 1 or self.latent < 1 or any(w < 1 for w in self.decoder):
            raise InputError("surrogate.embedding, latent and decoder widths must be positive")
        if self.latent >= self.points * 3:
            raise InputError(
                f"surrogate.latent ({self.latent}) must be well below the input size "
                f"({self.points} points x 3 = {self.points * 3}), or the network can copy its input"
            )

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["widths"] = list(self.widths)
        d["decoder"] = list(self.decoder)
        return d


class SurrogateAE(nn.Module):
    """DGCNN autoencoder. forward: x (B, N, 3) -> (B, spec.points, 3)."""

    def __init__(self, spec: SurrogateSpec, naive: bool = False):
        super().__init__()
        self.spec = spec
        self.encoder = DGCNN(widths=spec.widths, k=spec.k, embedding=spec.embedding,
                             dynamic=spec.dynamic, naive=naive)
        self.to_latent = nn.Linear(2 * spec.embedding, spec.latent)
        layers: list[nn.Module] = []
        prev = spec.latent
        for w in spec.decoder:
            layers += [nn.Linear(prev, w), nn.ReLU()]
            prev = w
        layers.append(nn.Linear(prev, spec.points * 3))
        self.decoder = nn.Sequential(*layers)

    def set_naive(self, naive: bool, public_knn: bool = False) -> None:
        """Use the public DGCNN form (reference, benchmarks) or the fast form;
        ``public_knn`` also builds the kNN graphs as the public code does."""
        self.encoder.set_naive(naive, public_knn=public_knn)

    def input_graphs(self, x: torch.Tensor) -> torch.Tensor | None:
        """The encoder's first kNN graph of every cloud x (B, N, 3), to pass to `forward`
        as ``graph`` when the same clouds come back (a trial's D_syn: 512 clouds drawn
        8000 times); bitwise what `forward` computes itself. None where that would not
        hold: off the CPU (batched GPU products may round by batch), and with the public
        code's kNN (`set_naive`, ``public_knn``), which the benchmarks time per step."""
        if x.device.type != "cpu" or getattr(self.encoder, "public_knn", False):
            return None
        check_shape(x, "B N 3", "surrogate input x")
        return self.encoder.input_graph(x)

    def encode(self, x: torch.Tensor, graph: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, N, 3) -> latent codes (B, latent); ``graph``: `input_graphs` (x) or None."""
        n = check_shape(x, "B N 3", "surrogate input x")["N"]
        if n < self.spec.k:
            raise ShapeError(f"surrogate input x: needs at least k={self.spec.k} points, got {n}")
        f = self.encoder(x, graph)  # (B, N, E)
        pooled = max_mean_pool(f, "torch" if self.encoder.convs[0].naive else "auto")  # (B, 2E)
        return self.to_latent(pooled)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """latent codes (B, latent) -> clouds (B, points, 3)."""
        return self.decoder(z).view(z.shape[0], self.spec.points, 3)

    def forward(self, x: torch.Tensor, graph: torch.Tensor | None = None) -> torch.Tensor:
        return self.decode(self.encode(x, graph))


def build_surrogate(section: Mapping[str, Any], naive: bool = False) -> SurrogateAE:
    """A fresh surrogate from a preset's ``surrogate`` section (initialise under a seed)."""
    return SurrogateAE(SurrogateSpec.from_config(section), naive=naive)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def init_parameters(model: nn.Module, generator: torch.Generator) -> nn.Module:
    """Re-initialise every parameter of ``model`` from ``generator`` (no global RNG).

    The surrogate and the registration networks share it. Weights of linear maps:
    Kaiming-uniform with a = sqrt(5) (PyTorch's default for Linear/Conv); their biases:
    U(-1/sqrt(fan_in), 1/sqrt(fan_in)); attention (`torch.nn.MultiheadAttention`):
    Xavier-uniform input projection, zero biases; every matrix of a `torch.nn.Transformer`
    then Xavier-uniform (what its constructor does); batch and layer norms: weight 1,
    bias 0, running statistics reset. Parameters are drawn on the CPU in module order, so
    the result does not depend on the device the model later moves to. A parameter none
    of these rules covers is a `TypeError` (a new layer type needs a rule here), unless its
    module names it in ``constant_init`` (parameters the module sets to fixed values itself).
    """
    from .dgcnn import EdgeConv, PointLinear  # lazy: loads torch

    done: set[int] = set()

    def draw(param: torch.Tensor, init, **kw) -> None:
        w = torch.empty(param.shape, dtype=param.dtype)
        init(w, generator=generator, **kw)
        param.copy_(w)
        done.add(id(param))

    def zero(param: torch.Tensor | None) -> None:
        if isinstance(param, torch.Tensor):
            param.zero_()
            done.add(id(param))

    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (nn.Linear, EdgeConv, PointLinear)):
                draw(m.weight, nn.init.kaiming_uniform_, a=5 ** 0.5)
                bias = getattr(m, "bias", None)
                if isinstance(bias, torch.Tensor):
                    bound = 1.0 / max(1, m.weight.shape[1]) ** 0.5
                    draw(bias, nn.init.uniform_, a=-bound, b=bound)
            elif isinstance(m, (nn.modules.batchnorm._BatchNorm, nn.LayerNorm)):
                m.reset_parameters()
                done.update(id(q) for q in m.parameters(recurse=False))
        for m in model.modules():  # after the Linear rule, which also met their output projections
            if isinstance(m, nn.MultiheadAttention):
                for w in (m.in_proj_weight, m.q_proj_weight, m.k_proj_weight, m.v_proj_weight):
                    if isinstance(w, torch.Tensor):
                        draw(w, nn.init.xavier_uniform_)
                zero(m.in_proj_bias)
                zero(m.out_proj.bias)
                for b in (m.bias_k, m.bias_v):
                    if isinstance(b, torch.Tensor):
                        draw(b, nn.init.xavier_normal_)
        for m in model.modules():
            if isinstance(m, nn.Transformer):
                for q in m.parameters():
                    if q.dim() > 1:
                        draw(q, nn.init.xavier_uniform_)
    for m in model.modules():  # parameters a module sets to fixed values itself (e.g. a residual gain of 0)
        for name in getattr(m, "constant_init", ()):
            done.add(id(getattr(m, name)))
    missed = [name for name, q in model.named_parameters() if id(q) not in done]
    if missed:
        raise TypeError(f"init_parameters has no rule for {', '.join(missed[:5])}")
    return model
