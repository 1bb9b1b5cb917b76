"""Bad shapes anywhere in registration raise `ShapeError` (an `InputError`) naming the argument."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from autosynth.array_checks import ShapeError
from autosynth.nn import assignment
from autosynth.registration import RegistrationResult, get_method
from autosynth.registration.baselines import features as F
from autosynth.registration.baselines import teaser as TE
from autosynth.registration.learned import models
from autosynth.registration.learned.train import pose_metrics
from autosynth.registration.resampling import resample_pair, voxel_downsample
from autosynth.registration.svd import weighted_procrustes

GOOD = np.random.default_rng(0).normal(size=(50, 3))
FLAT = GOOD[:, :2]


@pytest.mark.parametrize("call, name", [
    (lambda: get_method("icp").register(FLAT, GOOD), "source"),
    (lambda: get_method("teaser").register(GOOD, FLAT), "teaser target"),
    (lambda: RegistrationResult(pose=np.eye(3)), "pose"),
    (lambda: F.icp(GOOD, FLAT, np.eye(4), 0.1), "target"),
    (lambda: F.kabsch(GOOD, GOOD[:40]), "dst"),
    (lambda: F.mutual_nearest(np.zeros((5, 33)), np.zeros((6, 32))), "feat_b"),
    (lambda: TE.consistency_edges(GOOD, GOOD[:10], 0.01), "dst"),
    (lambda: resample_pair(GOOD, FLAT, 16, 16, 0.05), "target"),
    (lambda: voxel_downsample(GOOD.T, 0.1), "points"),
    (lambda: weighted_procrustes(torch.zeros(2, 5, 3), torch.zeros(2, 5, 3), torch.ones(2, 4)), "weights"),
    (lambda: models.normalise(torch.zeros(2, 5, 3), torch.zeros(3, 5, 3)), "tgt"),
    (lambda: assignment.sinkhorn_log(torch.zeros(5, 6), torch.tensor(0.0), 3), "scores"),
    (lambda: pose_metrics(np.tile(np.eye(4), (3, 1, 1)), np.tile(np.eye(4), (2, 1, 1)), np.ones(3)), "gt"),
])
def test_bad_shape_raises_shape_error_naming_the_argument(call, name):
    with pytest.raises(ShapeError, match=rf"^{name}: expected shape"):
        call()
