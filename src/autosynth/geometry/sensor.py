"""The sensor model shared by evaluation scenes (`render-bop`) and training views
(`registration.pairs`): seeded, documented depth noise for rendered depth images.

Applied to a clean ray-cast z-depth image (metres, 0 = no return), in this order:

1. **Axial noise growing with distance** (structured-light sensors such as the
   Kinect/PrimeSense of LM and TUD-L): Gaussian with standard deviation
   ``sigma(z) = depth_std_mm * 1e-3 * (z / ref_distance_m) ** 2`` metres, i.e.
   ``depth_std_mm`` at ``ref_distance_m`` and quadratic in depth.
2. **Edge dropout**: pixels next to a depth discontinuity (a 4-neighbour whose depth
   differs by more than ``edge_jump_mm``, or that has no return) lose their return with
   probability ``edge_dropout``: the shadows and flying pixels at silhouettes.
3. **Random dropout**: any pixel loses its return with probability ``dropout``.

Quantisation (`quantise`) rounds depth to multiples of ``depth_scale`` mm, as a uint16
PNG with that unit stores it. Occluders and clutter are scene content, not noise: see
`autosynth.eval.render_bop.SceneOptions` and `autosynth.registration.pairs.make`.
Calibration against a real capture: docs/sensor.md.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class NoiseModel:
    """Parameters of the depth noise (all default to a mild PrimeSense-like sensor)."""

    depth_std_mm: float = 1.0
    ref_distance_m: float = 1.0
    edge_dropout: float = 0.5
    edge_jump_mm: float = 20.0
    dropout: float = 0.0

    @classmethod
    def from_config(cls, section: dict | None, defaults: NoiseModel | None = None) -> NoiseModel:
        """From a preset section holding ``noise_std_mm``, ``edge_dropout``, ``dropout`` (and
        optionally ``edge_jump_mm``): ``eval.render`` for evaluation scenes and
        ``registration.pairs`` for training views use the same keys and this one reader.
        Missing keys take ``defaults`` (the class defaults when None)."""
        d = defaults or cls()
        s = dict(section or {})
        return cls(depth_std_mm=float(s.get("noise_std_mm", d.depth_std_mm)), ref_distance_m=d.ref_distance_m,
                   edge_dropout=float(s.get("edge_dropout", d.edge_dropout)),
                   edge_jump_mm=float(s.get("edge_jump_mm", d.edge_jump_mm)), dropout=float(s.get("dropout", d.dropout)))

    @property
    def active(self) -> bool:
        """Does `apply` change anything?"""
        return self.depth_std_mm > 0 or self.edge_dropout > 0 or self.dropout > 0

    @classmethod
    def none(cls) -> NoiseModel:
        """No noise at all (exact depth up to the PNG quantisation)."""
        return cls(0.0, 1.0, 0.0, 20.0, 0.0)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def apply(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noisy copy of ``depth`` ((H, W) float, metres, 0 = no return)."""
        if not (self.depth_std_mm >= 0 and 0 <= self.edge_dropout <= 1 and 0 <= self.dropout <= 1):
            raise ValueError(f"noise model out of range: {self.to_dict()}")
        d = np.asarray(depth, dtype=np.float64).copy()
        valid = d > 0
        if self.depth_std_mm > 0:
            sigma = self.depth_std_mm * 1e-3 * (d / self.ref_distance_m) ** 2
            d = np.where(valid, d + rng.standard_normal(d.shape) * sigma, 0.0)
            d[d < 0] = 0.0
        if self.edge_dropout > 0:
            jump = self.edge_jump_mm * 1e-3
            edge = np.zeros_like(valid)
            for axis in (0, 1):
                diff = np.abs(np.diff(depth, axis=axis)) > jump
                pad_lo = [(0, 0), (0, 0)]
                pad_hi = [(0, 0), (0, 0)]
                pad_lo[axis] = (1, 0)
                pad_hi[axis] = (0, 1)
                edge |= np.pad(diff, pad_lo) | np.pad(diff, pad_hi)
            edge &= valid
            drop = edge & (rng.random(d.shape) < self.edge_dropout)
            d[drop] = 0.0
        if self.dropout > 0:
            d[rng.random(d.shape) < self.dropout] = 0.0
        return d.astype(np.float32)


def quantise(depth: np.ndarray, depth_scale_mm: float) -> np.ndarray:
    """``depth`` (metres) rounded to multiples of ``depth_scale_mm`` millimetres (0 = unchanged),
    as storing it in a uint16 depth PNG with that ``depth_scale`` does."""
    if not depth_scale_mm > 0:
        return depth
    q = float(depth_scale_mm) * 1e-3
    return (np.round(np.asarray(depth, dtype=np.float64) / q) * q).astype(np.float32)
