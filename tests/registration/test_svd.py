"""Weighted SVD (Kabsch): exact recovery, reflections, degenerate input, gradients."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from autosynth.errors import InputError
from autosynth.registration.svd import (
    DegenerateAlignmentWarning,
    rigid_from_correspondences,
    weighted_procrustes,
    weighted_procrustes_naive,
)


def _case(B, N, seed, weighted=True):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(B, N, 3))
    R = Rotation.random(B, random_state=seed).as_matrix()
    t = rng.normal(size=(B, 3))
    tgt = np.einsum("bij,bnj->bni", R, src) + t[:, None]
    w = rng.uniform(0.1, 2.0, size=(B, N)) if weighted else None
    return src, tgt, R, t, w


@pytest.mark.parametrize("B,N", [(1, 3), (1, 4), (2, 10), (5, 100), (3, 1000)])
@pytest.mark.parametrize("weighted", [False, True])
def test_exact_recovery_and_naive_agreement(B, N, weighted):
    src, tgt, R, t, w = _case(B, N, seed=B * 1000 + N, weighted=weighted)
    Rt, tt = weighted_procrustes(torch.from_numpy(src), torch.from_numpy(tgt), None if w is None else torch.from_numpy(w))
    np.testing.assert_allclose(Rt.numpy(), R, atol=1e-8)
    np.testing.assert_allclose(tt.numpy(), t, atol=1e-8)
    Rn, tn = weighted_procrustes_naive(src, tgt, w)
    np.testing.assert_allclose(Rt.numpy(), Rn, atol=1e-8)
    np.testing.assert_allclose(tt.numpy(), tn, atol=1e-8)


def test_noisy_weighted_matches_naive_float32():
    src, tgt, _, _, w = _case(4, 64, seed=3)
    tgt = tgt + np.random.default_rng(0).normal(scale=0.05, size=tgt.shape)
    Rt, tt = weighted_procrustes(torch.tensor(src, dtype=torch.float32), torch.tensor(tgt, dtype=torch.float32),
                                 torch.tensor(w, dtype=torch.float32))
    Rn, tn = weighted_procrustes_naive(src, tgt, w)
    np.testing.assert_allclose(Rt.numpy(), Rn, atol=1e-4)
    np.testing.assert_allclose(tt.numpy(), tn, atol=1e-4)


def test_zero_weights_ignore_outliers():
    src, tgt, R, t, _ = _case(1, 50, seed=7, weighted=False)
    tgt[0, :10] += 5.0  # outliers
    w = np.ones((1, 50))
    w[0, :10] = 0
    Rt, tt = weighted_procrustes(torch.from_numpy(src), torch.from_numpy(tgt), torch.from_numpy(w))
    np.testing.assert_allclose(Rt.numpy()[0], R[0], atol=1e-8)


def test_reflection_gives_a_proper_rotation():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(1, 30, 3))
    tgt = src * np.array([1.0, 1.0, -1.0])  # a mirror image: best orthogonal map has det -1
    Rt, _ = weighted_procrustes(torch.from_numpy(src), torch.from_numpy(tgt))
    assert np.linalg.det(Rt.numpy()[0]) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(Rt.numpy()[0] @ Rt.numpy()[0].T, np.eye(3), atol=1e-9)
    Rn, _ = weighted_procrustes_naive(src, tgt)
    np.testing.assert_allclose(Rt.numpy(), Rn, atol=1e-8)


@pytest.mark.parametrize("kind", ["two_points", "collinear", "zero_weights"])
def test_degenerate_input_warns(kind):
    rng = np.random.default_rng(2)
    if kind == "two_points":
        src = rng.normal(size=(1, 2, 3))
        w = None
    elif kind == "collinear":
        src = np.linspace(0, 1, 10)[None, :, None] * np.array([1.0, 2.0, 3.0])
        w = None
    else:
        src = rng.normal(size=(1, 10, 3))
        w = torch.zeros(1, 10, dtype=torch.float64)
    with pytest.warns(DegenerateAlignmentWarning):
        R, t = weighted_procrustes(torch.from_numpy(src), torch.from_numpy(src + 1.0), w)
    assert torch.isfinite(R).all() and torch.isfinite(t).all()
    assert np.linalg.det(R.numpy()[0]) == pytest.approx(1.0, abs=1e-9)


def test_gradients_flow_and_match_finite_differences():
    src, tgt, _, _, w = _case(2, 12, seed=5)
    tgt = tgt + np.random.default_rng(1).normal(scale=0.1, size=tgt.shape)
    s = torch.from_numpy(src).requires_grad_(True)
    tt = torch.from_numpy(tgt).requires_grad_(True)
    ww = torch.from_numpy(w).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b, c: weighted_procrustes(a, b, c, warn=False), (s, tt, ww), atol=1e-6)


def test_bad_shapes_raise():
    with pytest.raises(InputError):
        weighted_procrustes(torch.zeros(2, 5, 2), torch.zeros(2, 5, 2))
    with pytest.raises(InputError):
        weighted_procrustes(torch.zeros(2, 5, 3), torch.zeros(2, 6, 3))
    with pytest.raises(InputError):
        weighted_procrustes(torch.zeros(2, 5, 3), torch.zeros(2, 5, 3), torch.zeros(2, 4))


def test_rigid_from_correspondences_4x4():
    src, tgt, R, t, _ = _case(1, 20, seed=9, weighted=False)
    T = rigid_from_correspondences(src[0], tgt[0])
    assert T.shape == (4, 4) and T.dtype == np.float64
    np.testing.assert_allclose(T[:3, :3], R[0], atol=1e-9)
    np.testing.assert_allclose(T[:3, 3], t[0], atol=1e-9)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
