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

#: summary keys per method (DESIGN.md), in table order; the R@ and t@ keys stand for
#: `metrics.ROT_THRESHOLDS_DEG` and `metrics.TRANS_THRESHOLDS_M`, in that order.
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
    by_key = _by_key(estimates)
    groups: dict[str, list[Group]] = {lab: [] for lab in estimates}
    rows: list[dict] = []
    per_inst: dict[str, list[dict]] = {lab: [] for lab in estimates}
    for (s, im), gts in sorted(selected.items()):
        cam, _ = ds.camera(s, im)
        depth = ds.depth(s, im)
        for o in sorted({g.obj_id for g in gts}):
            G = [g for g in gts if g.obj_id == o]
            n_top = inst_count.get((s, im, o), len(G))
            scored = _score_object(ds.model(o), cam, depth, (s, im, o), G, n_top, by_key, delta, n_observed or {})
            for lab, (group, lab_rows) in scored.items():
                groups[lab].append(group)
                rows.extend(lab_rows)
                per_inst[lab].extend(lab_rows)
        if on_image:
            on_image()
    summary, curves = {}, {}
    for lab in estimates:
        summary[lab], curves[lab] = _summarise(per_inst[lab], groups[lab])
    return summary, rows, curves


def _by_key(estimates: dict[str, list[Estimate]]) -> dict[str, dict[tuple[int, int, int], list[Estimate]]]:
    """``{label: {(scene_id, im_id, obj_id): [Estimate, ...]}}``, each list in input order."""
    by_key: dict[str, dict[tuple[int, int, int], list[Estimate]]] = {}
    for label, ests in estimates.items():
        d: dict[tuple[int, int, int], list[Estimate]] = {}
        for e in ests:
            d.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(e)
        by_key[label] = d
    return by_key


def _score_object(model, cam, depth: np.ndarray, key: tuple[int, int, int], G: list[GroundTruth], n_top: int,
                  by_key: dict, delta: float, n_observed: dict) -> dict[str, tuple[Group, list[dict]]]:
    """One object in one image: ``{label: (its matching Group, its instance rows)}``.

    The depth of the model at every ground-truth and estimated pose is ray-cast in one call;
    a method's estimates from a CSV (no ``gt_id``) are cut to its ``n_top`` best, as BOP does.
    """
    s, im, o = key
    scale_px = cam.width / 640.0
    chosen = {}
    for lab in by_key:
        ests = by_key[lab].get(key, [])
        if ests and ests[0].gt_id is None:  # from a CSV: BOP keeps the n_top best
            ests = sorted(ests, key=lambda e: -e.score)[:n_top]
        chosen[lab] = ests
    poses = [g.pose for g in G] + [e.pose for lab in by_key for e in chosen[lab]]
    crops = model.renderer.render(np.stack(poses), cam)
    gt_crops, k = crops[:len(G)], len(G)
    out = {}
    for lab in by_key:
        ests = chosen[lab]
        errs = _errors(ests, G, crops[k:k + len(ests)], gt_crops, model, cam, depth, delta)
        k += len(ests)
        group = Group({"mssd": errs[0], "mspd": errs[1], "vsd": errs[2]}, np.array([e.score for e in ests]),
                      min(n_top, len(G)), n_top)
        assign = _assign(ests, G, errs[0])
        rows = [_instance_row(lab, key, g, ests[assign[j]] if j in assign else None,
                              tuple(err[assign[j], j] for err in errs) if j in assign else None,
                              model, scale_px, n_observed.get((s, im, g.gt_id), -1))
                for j, g in enumerate(G)]
        out[lab] = (group, rows)
    return out


def _errors(ests: list[Estimate], G: list[GroundTruth], est_crops, gt_crops, model, cam, depth: np.ndarray,
            delta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MSSD (x d), MSPD (px at 640 wide) and VSD (per tau) errors of every estimate against every
    ground truth: arrays (E, G), (E, G) and (E, G, taus)."""
    scale_px = cam.width / 640.0
    E = len(ests)
    err_mssd = np.zeros((E, len(G)))
    err_mspd = np.zeros((E, len(G)))
    err_vsd = np.zeros((E, len(G), len(M.VSD_TAUS)))
    for i, e in enumerate(ests):
        ce = est_crops[i]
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
    return err_mssd, err_mspd, err_vsd


def _assign(ests: list[Estimate], G: list[GroundTruth], err_mssd: np.ndarray) -> dict[int, int]:
    """``{gt index: estimate index}``: by ``gt_id`` when the estimates name their instance,
    else greedily by decreasing score to the free ground truth of least MSSD."""
    assign: dict[int, int] = {}
    if ests and ests[0].gt_id is not None:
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
    return assign


def _instance_row(lab: str, key: tuple[int, int, int], g: GroundTruth, e: Estimate | None,
                  errs: tuple[float, float, np.ndarray] | None, model, scale_px: float, n_obs: int) -> dict:
    """The ``instances.csv`` row of ground truth ``g``: the errors of its estimate ``e`` (with
    its MSSD, MSPD and VSD errors ``errs``), or not found when ``e`` is None."""
    s, im, o = key
    row = {"method": lab, "scene_id": s, "im_id": im, "obj_id": o, "gt_id": g.gt_id,
           "visib_fract": g.visib_fract, "n_observed": n_obs}
    if e is not None:
        mssd_, mspd_, vsd_ = errs
        re_, te_ = M.pose_errors(e.pose, g.pose)
        add_ = M.add(e.pose, g.pose, model.eval_points)
        adi_ = M.adi(e.pose, g.pose, model.eval_points, model.kdtree)
        row.update(found=True, score=e.score, failed=e.failed, seconds=e.seconds,
                   rot_err_deg=re_, trans_err_cm=te_ * 100, add_mm=add_ * 1000, adi_mm=adi_ * 1000,
                   add_used="adi" if model.symmetric else "add",
                   add_over_d=(adi_ if model.symmetric else add_) / model.diameter,
                   mssd_mm=mssd_ * model.diameter * 1000,
                   mspd_px=mspd_ * scale_px, vsd_mean=float(vsd_.mean()),
                   **instance_recalls(vsd_, mssd_, mspd_),
                   R_est=" ".join(f"{x:.9g}" for x in e.pose[:3, :3].reshape(-1)),
                   t_est_mm=" ".join(f"{x * 1000:.4f}" for x in e.pose[:3, 3]))
    else:
        row.update(found=False, score=float("nan"), failed=True, seconds=float("nan"),
                   rot_err_deg=float("inf"), trans_err_cm=float("inf"), add_mm=float("inf"),
                   adi_mm=float("inf"), add_used="adi" if model.symmetric else "add",
                   add_over_d=float("inf"), mssd_mm=float("inf"), mspd_px=float("inf"),
                   vsd_mean=1.0, R_est="", t_est_mm="",
                   **instance_recalls(np.ones(len(M.VSD_TAUS)), np.inf, np.inf))
    return row


def _summarise(pr: list[dict], groups: list[Group]) -> tuple[dict, dict]:
    """A method's summary entry (`SUMMARY_KEYS`, ``n``, ``found``, ``seconds_per_instance``)
    and its recall curves, from its instance rows ``pr`` and matching groups."""
    n = len(pr)
    rot = np.array([r["rot_err_deg"] for r in pr], dtype=float)
    tr = np.array([r["trans_err_cm"] for r in pr], dtype=float) / 100.0
    ad = np.array([r["add_over_d"] for r in pr], dtype=float)

    def frac(a, th):
        return float((a < th).mean()) if n else 0.0

    ar_vsd, rec_vsd = average_recall(groups, "vsd", M.VSD_THRESHOLDS, len(M.VSD_TAUS))
    ar_mssd, rec_mssd = average_recall(groups, "mssd", M.MSSD_THRESHOLDS)
    ar_mspd, rec_mspd = average_recall(groups, "mspd", M.MSPD_THRESHOLDS_PX)
    secs = [r["seconds"] for r in pr if r["found"] and math.isfinite(r["seconds"])]
    entry = {
        "n": n,
        **{k: frac(rot, th) for k, th in zip(SUMMARY_KEYS[0:3], M.ROT_THRESHOLDS_DEG, strict=True)},
        **{k: frac(tr, th) for k, th in zip(SUMMARY_KEYS[3:6], M.TRANS_THRESHOLDS_M, strict=True)},
        "ADD@0.1d": frac(ad, M.ADD_THRESHOLD_D),
        "AR_VSD": ar_vsd, "AR_MSSD": ar_mssd, "AR_MSPD": ar_mspd,
        "AR": (ar_vsd + ar_mssd + ar_mspd) / 3.0,
        "found": int(sum(r["found"] for r in pr)),
        "seconds_per_instance": float(np.mean(secs)) if secs else float("nan"),
    }
    curves = {"rot": rot, "trans": tr, "add": ad, "vsd": rec_vsd.mean(axis=0) if rec_vsd.size else rec_vsd,
              "mssd": rec_mssd, "mspd": rec_mspd}
    return entry, curves
