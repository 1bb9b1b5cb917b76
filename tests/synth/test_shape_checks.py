"""Bad shapes at the public entry points of synth/ and nn/ raise the one `ShapeError`, naming the dims."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from autosynth.array_checks import ShapeError
from autosynth.nn.chamfer import chamfer
from autosynth.nn.dgcnn import EdgeConv
from autosynth.nn.knn import knn
from autosynth.nn.surrogate import SurrogateAE, SurrogateSpec
from autosynth.synth import write_dataset


def test_dataset_arrays(tmp_path):
    out = tmp_path / "d.h5"
    pts = np.zeros((2, 5, 3), np.float32)
    with pytest.raises(ShapeError, match=r"'points': expected shape \(N, P, 3\), got \(2, 5\)"):
        write_dataset(out, pts[..., 0])
    with pytest.raises(ShapeError, match=r"'normals': .*P = 4 here but 5 elsewhere") as e:
        write_dataset(out, pts, normals=np.zeros((2, 4, 3), np.float32))
    assert str(out) in str(e.value) and not out.exists()
    with pytest.raises(ShapeError, match="N, P >= 1"):
        write_dataset(out, np.zeros((0, 5, 3), np.float32))


def test_network_inputs():
    x = torch.zeros(2, 16, 3)
    with pytest.raises(ShapeError, match=r"y: expected shape \(B, m, D\), got \(3, 16, 3\): B = 3 here but 2"):
        chamfer(x, torch.zeros(3, 16, 3))
    with pytest.raises(ShapeError, match="empty cloud"):
        chamfer(x, torch.zeros(2, 0, 3))
    with pytest.raises(ShapeError, match=r"x: expected shape \(B, N, C\), got \(16, 3\)"):
        knn(x[0], 4)
    with pytest.raises(ShapeError, match=r"EdgeConv input x: expected shape \(B, N, 3\), got \(2, 16, 4\)"):
        EdgeConv(3, 8, k=4)(torch.zeros(2, 16, 4))
    model = SurrogateAE(SurrogateSpec(k=20))
    with pytest.raises(ShapeError, match=r"surrogate input x: expected shape \(B, N, 3\)"):
        model.encode(torch.zeros(2, 32, 2))
    with pytest.raises(ShapeError, match="at least k=20 points, got 16"):
        model.encode(x)
