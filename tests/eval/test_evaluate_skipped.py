"""The evaluation says which instances it could not register, and why (none is dropped silently)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from autosynth.bop import BopDataset
from autosynth.eval.estimates import run_registration
from autosynth.eval.evaluate import evaluate


def _instances(root, k=3):
    ds = BopDataset(root, "lmo", "test", model_points=256, max_observed=256, seed=0)
    out = []
    for s, im in ds.images():
        for g in ds.target_gts(s, im):
            out.append(ds.instance(s, im, g))
    assert len(out) >= k
    return out[:k]


def test_refused_and_too_small_instances_are_listed_with_their_reason(bop_scenes):
    good, nan_inst, tiny = _instances(bop_scenes)
    obs = nan_inst.observed.copy()
    obs[0] = np.nan  # the ICP baseline refuses a cloud with a non-finite point (InputError)
    nan_inst = dataclasses.replace(nan_inst, observed=obs)
    tiny = dataclasses.replace(tiny, observed=tiny.observed[:2])
    with pytest.warns(UserWarning, match=r"icp: no estimate for 2 of 3 instances") as rec:
        done = run_registration("icp", [good, nan_inst, tiny], {"icp_iterations": 5})
    assert [(e.scene_id, e.im_id, e.gt_id) for e in done.estimates] == [(good.scene_id, good.im_id, good.gt_id)]
    assert [(k.scene_id, k.im_id, k.obj_id, k.gt_id) for k in done.skipped] == [
        (i.scene_id, i.im_id, i.obj_id, i.gt_id) for i in (nan_inst, tiny)]
    assert "refused the input" in done.skipped[0].reason and "NaN" in done.skipped[0].reason
    assert done.skipped[1].reason == "2 observed points, at least 3 needed"
    msg = str(rec[0].message)
    for k in done.skipped:  # the warning names each skipped instance
        assert k.describe() in msg


def test_nothing_skipped_means_no_warning(bop_scenes, recwarn):
    done = run_registration("icp", _instances(bop_scenes, 1), {"icp_iterations": 5})
    assert len(done.estimates) == 1 and done.skipped == []
    assert not [w for w in recwarn if "no estimate" in str(w.message)]


def test_evaluate_counts_skipped_instances_in_summary_and_report(bop_scenes, tmp_path):
    cfg = {"eval": {"observed_points": 2, "icp": {"icp_iterations": 5}}}  # every instance keeps 2 points
    with pytest.warns(UserWarning, match=r"icp: no estimate for 2 of 2 instances"):
        res = evaluate(["icp"], bop_scenes, "lmo", out=tmp_path / "rep", max_instances=2, config=cfg)
    assert res["icp"]["n"] == 2 and res["icp"]["skipped"] == 2 and res["icp"]["found"] == 0
    meta = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert [k["reason"] for k in meta["skipped"]["icp"]] == ["2 observed points, at least 3 needed"] * 2
    assert json.loads((tmp_path / "rep" / "summary.json").read_text())["icp"]["skipped"] == 2
