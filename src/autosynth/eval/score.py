"""Scoring: BOP'19 recalls (VSD, MSSD, MSPD) and the paper's metrics of estimated poses.

Per image and object: the depth of the model at every ground-truth and estimated pose
of every method is ray-cast in a single call (one Open3D scene per model, rays limited
to each pose's projected bounding box), then VSD, MSSD and MSPD are computed against
every ground truth of that object and matched one-to-one (`autosynth.eval.matching`).
The paper's metrics (rotation/translation mAP, ADD(-S) at 0.1 d) are taken per instance,
from the estimate made for (or assigned to) it.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ..bop import BopDataset, GroundTruth
from ..geometry.raycast import paste, union_box
from . import metrics as M
from .matching import Group, average_recall
from .results_csv import Estimate

#: summary keys per method (DESIGN.md), in table order.
SUMMARY_KEYS = ("R@5deg", "R@10deg", "R@20deg", "t@1cm", "t@2cm", "t@5cm", "ADD@0.1d",
                "AR_VSD", "AR_MSSD", "AR_MSPD", "AR")


def instance_recalls(err_vsd: np.ndarray, err_mssd: float, err_mspd: float) -> dict[str, float]:
    """One instance's share of the BOP'19 recalls: the fraction of (tau,) thresholds its own
    estimate passes for VSD, MSSD (x d) and MSPD (px at 640 wide), and their mean ``ar``.

    The mean of ``ar`` over instances is the summary's AR whenever the BOP matching gives each
    instance its own estimate (every object at most once per image, as in LM-O and TUD-L);
    per-instance values let experiments bootstrap AR over instances.
    """
    v = float((np.asarray(err_vsd, dtype=float)[:, None] < np.asarray(M.VSD_THRESHOLDS)[None]).mean())
    s = float((err_mssd < np.asarray(M.MSSD_THRESHOLDS)).mean())
    p = float((err_mspd < np.asarray(M.MSPD_THRESHOLDS_PX)).mean())
    return {"vsd_recall": v, "mssd_recall": s, "mspd_recall": p, "ar": (v + s + p) / 3.0}


def score(
    ds: BopDataset,
    selected: dict[tuple[int, int], list[GroundTruth]],
    estimates: dict[str, list[Estimate]],
    inst_count: dict[tuple[int, int, int], int],
    n_observed: dict[tuple[int, int, int], int] | None = None,
    delta: float = M.VSD_DELTA_M,
    on_image: Callable[[], None] | None = None,
) -> tuple[dict[str, dict], list[dict], dict[str, dict]]:
    """Score estimates of several methods on the selected ground truths.

    Args:
        selected: {(scene_id, im_id): [GroundTruth, ...]} target instances to score.
        estimates: {label: [Estimate, ...]}.
        inst_count: {(scene_id, im_id, obj_id): BOP'19 inst_count}.

    Returns:
        (summary {label: {n, SUMMARY_KEYS..., seconds_per_instance}}, instance rows,
        curves {label: {...}} for the plots).
    """
    by_key: dict[str, dict[tuple[int, int, int], list[Estimate]]] = {}
    for label, ests in estimates.items():
        d: dict[tuple[int, int, int], list[Estimate]] = {}
        for e in ests:
            d.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(e)
        by_key[label] = d
    groups: dict[str, list[Group]] = {lab: [] for lab in estimates}
    rows: list[dict] = []
    per_inst: dict[str, list[dict]] = {lab: [] for lab in estimates}
    n_taus = len(M.VSD_TAUS)
    for (s, im), gts in sorted(selected.items()):
        cam, _ = ds.camera(s, im)
        depth = ds.depth(s, im)
        scale_px = cam.width / 640.0
        for o in sorted({g.obj_id for g in gts}):
            G = [g for g in gts if g.obj_id == o]
            model = ds.model(o)
            n_top = inst_count.get((s, im, o), len(G))
            n_targets = min(n_top, len(G))
            chosen = {}
            for lab in estimates:
                ests = by_key[lab].get((s, im, o), [])
                if ests and ests[0].gt_id is None:  # from a CSV: BOP keeps the n_top best
                    ests = sorted(ests, key=lambda e: -e.score)[:n_top]
                chosen[lab] = ests
            poses = [g.pose for g in G] + [e.pose for lab in estimates for e in chosen[lab]]
            crops = model.renderer.render(np.stack(poses), cam)
            gt_crops, k = crops[:len(G)], len(G)
            for lab in estimates:
                ests = chosen[lab]
                E = len(ests)
                err_mssd = np.zeros((E, len(G)))
                err_mspd = np.zeros((E, len(G)))
                err_vsd = np.zeros((E, len(G), n_taus))
                for i, e in enumerate(ests):
                    ce = crops[k + i]
                    for j, g in enumerate(G):
                        err_mssd[i, j] = M.mssd(e.pose, g.pose, model.eval_points, model.symmetries) / model.diameter
                        err_mspd[i, j] = M.mspd(e.pose, g.pose, cam.K, model.eval_points, model.symmetries) / scale_px
                        if not M.overlapping_sphere_projections(0.5 * model.diameter, e.pose[:3, 3], g.pose[:3, 3]):
                            err_vsd[i, j] = 1.0
                            continue
                        box = union_box(ce, gt_crops[j])
                        u0, v0, u1, v1 = box
                        err_vsd[i, j] = M.vsd(depth[v0:v1, u0:u1], paste(ce, box), paste(gt_crops[j], box), cam.K,
                                              model.diameter, delta, M.VSD_TAUS, offset=(u0, v0))
                k += E
                groups[lab].append(Group({"mssd": err_mssd, "mspd": err_mspd, "vsd": err_vsd},
                                         np.array([e.score for e in ests]), n_targets, n_top))
                # per-instance assignment
                assign: dict[int, int] = {}
                if E and ests[0].gt_id is not None:
                    for i, e in enumerate(ests):
                        for j, g in enumerate(G):
                            if g.gt_id == e.gt_id:
                                assign[j] = i
                else:
                    free = set(range(len(G)))
                    for i in np.argsort([-e.score for e in ests], kind="stable"):
                        if not free:
                            break
                        j = min(free, key=lambda jj: err_mssd[i, jj])
                        assign[j] = int(i)
                        free.discard(j)
                for j, g in enumerate(G):
                    row = {"method": lab, "scene_id": s, "im_id": im, "obj_id": o, "gt_id": g.gt_id,
                           "visib_fract": g.visib_fract,
                           "n_observed": (n_observed or {}).get((s, im, g.gt_id), -1)}
                    if j in assign:
                        i = assign[j]
                        e = ests[i]
                        re_, te_ = M.pose_errors(e.pose, g.pose)
                        add_ = M.add(e.pose, g.pose, model.eval_points)
                        adi_ = M.adi(e.pose, g.pose, model.eval_points, model.kdtree)
                        row.update(found=True, score=e.score, failed=e.failed, seconds=e.seconds,
                                   rot_err_deg=re_, trans_err_cm=te_ * 100, add_mm=add_ * 1000, adi_mm=adi_ * 1000,
                                   add_used="adi" if model.symmetric else "add",
                                   add_over_d=(adi_ if model.symmetric else add_) / model.diameter,
                                   mssd_mm=err_mssd[i, j] * model.diameter * 1000,
                                   mspd_px=err_mspd[i, j] * scale_px, vsd_mean=float(err_vsd[i, j].mean()),
                                   **instance_recalls(err_vsd[i, j], err_mssd[i, j], err_mspd[i, j]),
                                   R_est=" ".join(f"{x:.9g}" for x in e.pose[:3, :3].reshape(-1)),
                                   t_est_mm=" ".join(f"{x * 1000:.4f}" for x in e.pose[:3, 3]))
                    else:
                        row.update(found=False, score=float("nan"), failed=True, seconds=float("nan"),
                                   rot_err_deg=float("inf"), trans_err_cm=float("inf"), add_mm=float("inf"),
                                   adi_mm=float("inf"), add_used="adi" if model.symmetric else "add",
                                   add_over_d=float("inf"), mssd_mm=float("inf"), mspd_px=float("inf"),
                                   vsd_mean=1.0, R_est="", t_est_mm="",
                                   **instance_recalls(np.ones(n_taus), np.inf, np.inf))
                    rows.append(row)
                    per_inst[lab].append(row)
        if on_image:
            on_image()
    summary, curves = {}, {}
    for lab in estimates:
        pr = per_inst[lab]
        n = len(pr)
        rot = np.array([r["rot_err_deg"] for r in pr], dtype=float)
        tr = np.array([r["trans_err_cm"] for r in pr], dtype=float) / 100.0
        ad = np.array([r["add_over_d"] for r in pr], dtype=float)

        def frac(a, th, n=n):
            return float((a < th).mean()) if n else 0.0

        ar_vsd, rec_vsd = average_recall(groups[lab], "vsd", M.VSD_THRESHOLDS, n_taus)
        ar_mssd, rec_mssd = average_recall(groups[lab], "mssd", M.MSSD_THRESHOLDS)
        ar_mspd, rec_mspd = average_recall(groups[lab], "mspd", M.MSPD_THRESHOLDS_PX)
        secs = [r["seconds"] for r in pr if r["found"] and math.isfinite(r["seconds"])]
        summary[lab] = {
            "n": n,
            "R@5deg": frac(rot, 5.0), "R@10deg": frac(rot, 10.0), "R@20deg": frac(rot, 20.0),
            "t@1cm": frac(tr, 0.01), "t@2cm": frac(tr, 0.02), "t@5cm": frac(tr, 0.05),
            "ADD@0.1d": frac(ad, M.ADD_THRESHOLD_D),
            "AR_VSD": ar_vsd, "AR_MSSD": ar_mssd, "AR_MSPD": ar_mspd,
            "AR": (ar_vsd + ar_mssd + ar_mspd) / 3.0,
            "found": int(sum(r["found"] for r in pr)),
            "seconds_per_instance": float(np.mean(secs)) if secs else float("nan"),
        }
        curves[lab] = {"rot": rot, "trans": tr, "add": ad, "vsd": rec_vsd.mean(axis=0) if rec_vsd.size else rec_vsd,
                       "mssd": rec_mssd, "mspd": rec_mspd}
    return summary, rows, curves
