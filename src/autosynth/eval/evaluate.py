"""Run registration methods on a BOP split, score them, and write the report folder.

``evaluate(methods, root, dataset, split, out, max_instances, config)`` runs every
method (``icp``, ``fgr``, ``ransac``, ``bpnet:CKPT``, ``idam:CKPT``, any registered name,
or ``file:POSES.csv`` for a BOP'19 results CSV made by any tool) on every target
instance: source = points sampled on the model (metres, model frame), target = the
observed cloud (metres, camera frame); the estimate is T_cam_from_model.

Scoring, per image and object: the depth of the model at every ground-truth and
estimated pose of every method is ray-cast in a single call (one Open3D scene per
model, rays limited to each pose's projected bounding box), then VSD, MSSD and MSPD
are computed against every ground truth of that object and matched one-to-one
(`autosynth.eval.matching`). The paper's metrics (rotation/translation mAP, ADD(-S) at
0.1 d) are taken per instance, from the estimate made for (or assigned to) it.

Report folder::

    summary.json        {spec: {n, R@5deg, ..., AR, label, provenance, ...}} one entry per method
    report.json         dataset, split, instance count, labels, timings, provenance
    table.md, table.csv  the paper's Table-1 layout
    instances.csv        one row per (method, instance): errors and the estimated pose
    results/<label>_<dataset>-<split>.csv   BOP'19 results CSV per method (`results_file_name`)
    recall_rotation.png, recall_translation.png, recall_add.png, recall_bop.png
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import re
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..io import check_writable, provenance, write_json, write_text
from . import metrics as M
from .bop import BopDataset, GroundTruth, Instance
from .matching import Group, average_recall
from .raycast import paste, union_box
from .results_csv import Estimate, read_results_csv, results_file_name, write_results_csv

#: summary keys per method (DESIGN.md), in table order.
SUMMARY_KEYS = ("R@5deg", "R@10deg", "R@20deg", "t@1cm", "t@2cm", "t@5cm", "ADD@0.1d",
                "AR_VSD", "AR_MSSD", "AR_MSPD", "AR")


def method_label(spec: str) -> str:
    """Short label of a method spec (``bpnet:runs/a/models/x_y`` -> ``bpnet-x-y``).

    Letters, digits and ``-`` only: it is the METHOD of the BOP'19 results file name
    ``METHOD_DATASET-SPLIT.csv``, where an ``_`` (or anything the toolkit splits at) would
    break the toolkit's parsing (`results_csv.results_file_name`).
    """
    name, _, arg = spec.partition(":")
    if arg:
        stem = Path(arg.rstrip("/")).name
        stem = re.sub(r"\.(pt|pth|ckpt|csv)$", "", stem)
        name = f"{name}-{stem}"
    return re.sub(r"[^A-Za-z0-9-]+", "-", name).strip("-") or "method"


def _eval_cfg(config: dict | None) -> dict:
    cfg = dict((config or {}).get("eval", {}) or {})
    return cfg


def _method_kwargs(spec: str, ecfg: dict) -> dict:
    name = spec.partition(":")[0]
    kw = ecfg.get(name)
    return dict(kw) if isinstance(kw, dict) else {}


def run_registration(spec: str, instances: Sequence[Instance], kwargs: dict | None = None,
                     on_step: Callable[[], None] | None = None) -> list[Estimate]:
    """One estimate per instance with at least 3 observed points (others: none)."""
    from ..registration.base import get_method

    method = get_method(spec, **(kwargs or {}))
    out = []
    for inst in instances:
        if len(inst.observed) >= 3:
            try:
                r = method.register(inst.model_points, inst.observed)
                out.append(Estimate(inst.scene_id, inst.im_id, inst.obj_id, float(r.score), r.pose,
                                    gt_id=inst.gt_id, seconds=float(r.seconds), failed=bool(r.failed)))
            except InputError:  # the method refused this input (degenerate cloud)
                pass
        if on_step:
            on_step()
    per_image: dict[tuple[int, int], float] = {}
    for e in out:
        per_image[(e.scene_id, e.im_id)] = per_image.get((e.scene_id, e.im_id), 0.0) + e.seconds
    for e in out:
        e.time = per_image[(e.scene_id, e.im_id)]
    return out


@dataclasses.dataclass
class _Row:
    values: dict[str, Any]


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
                                   R_est=" ".join(f"{x:.9g}" for x in e.pose[:3, :3].reshape(-1)),
                                   t_est_mm=" ".join(f"{x * 1000:.4f}" for x in e.pose[:3, 3]))
                    else:
                        row.update(found=False, score=float("nan"), failed=True, seconds=float("nan"),
                                   rot_err_deg=float("inf"), trans_err_cm=float("inf"), add_mm=float("inf"),
                                   adi_mm=float("inf"), add_used="adi" if model.symmetric else "add",
                                   add_over_d=float("inf"), mssd_mm=float("inf"), mspd_px=float("inf"),
                                   vsd_mean=1.0, R_est="", t_est_mm="")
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


def _table(summary: dict[str, dict], dataset: str) -> tuple[str, str]:
    head = ["Method", "R 5°", "R 10°", "R 20°", "t 1cm", "t 2cm", "t 5cm", "ADD 0.1d", "VSD", "MSSD", "MSPD", "AR", "n", "s/inst"]
    lines = [f"Results on {dataset} (rotation / translation mAP, ADD(-S), BOP'19 recalls)", "",
             "| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method", *SUMMARY_KEYS, "n", "seconds_per_instance"])
    for lab, s in summary.items():
        vals = [f"{s[k]:.2f}" for k in SUMMARY_KEYS[:7]] + [f"{s[k]:.3f}" for k in SUMMARY_KEYS[7:]]
        spi = s["seconds_per_instance"]
        lines.append("| " + " | ".join([lab, *vals, str(s["n"]), "-" if not math.isfinite(spi) else f"{spi:.3f}"]) + " |")
        w.writerow([lab, *[f"{s[k]:.6f}" for k in SUMMARY_KEYS], s["n"], f"{spi:.6f}"])
    return "\n".join(lines) + "\n", buf.getvalue()


def _rows_csv(rows: list[dict]) -> str:
    cols = ["method", "scene_id", "im_id", "obj_id", "gt_id", "visib_fract", "n_observed", "found", "failed",
            "score", "seconds", "rot_err_deg", "trans_err_cm", "add_mm", "adi_mm", "add_used", "add_over_d",
            "mssd_mm", "mspd_px", "vsd_mean", "R_est", "t_est_mm"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def _plots(out: Path, curves: dict[str, dict], dataset: str) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []

    def cdf(ax, values, xs, scale, xlabel):
        for lab, c in curves.items():
            v = c[values]
            ax.plot(xs * scale, [(v < x).mean() if len(v) else 0 for x in xs], label=lab)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("recall")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)

    specs = [("recall_rotation.png", "rot", np.linspace(0, 30, 121), 1.0, "rotation error threshold (deg)"),
             ("recall_translation.png", "trans", np.linspace(0, 0.10, 101), 100.0, "translation error threshold (cm)"),
             ("recall_add.png", "add", np.linspace(0, 0.3, 121), 1.0, "ADD(-S) threshold (fraction of diameter)")]
    for name, key, xs, scale, xlabel in specs:
        fig, ax = plt.subplots(figsize=(5, 3.6))
        cdf(ax, key, xs, scale, xlabel)
        ax.set_title(f"{dataset}: recall vs threshold")
        fig.tight_layout()
        p = out / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, key, ths, xlabel in ((axes[0], "vsd", M.VSD_THRESHOLDS, "VSD threshold (mean over taus)"),
                                 (axes[1], "mssd", M.MSSD_THRESHOLDS, "MSSD threshold (fraction of diameter)"),
                                 (axes[2], "mspd", M.MSPD_THRESHOLDS_PX, "MSPD threshold (px at 640 wide)")):
        for lab, c in curves.items():
            ax.plot(ths, c[key], marker="o", ms=3, label=lab)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("recall")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{dataset}: BOP'19 recalls")
    fig.tight_layout()
    p = out / "recall_bop.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)
    return written


def evaluate(
    methods: Sequence[str],
    bop_root: str | os.PathLike,
    dataset: str,
    split: str = "test",
    out: str | os.PathLike | None = None,
    max_instances: int | None = None,
    config: dict | None = None,
    seed: int | None = None,
    progress: bool = False,
) -> dict:
    """Evaluate methods on a BOP split; write the report folder ``out`` when given.

    Args:
        methods: method specs (see module docstring); labels must be distinct.
        bop_root, dataset, split: the BOP data (``bop_root/dataset/split``).
        max_instances: score only the first N target instances (sorted by scene, image,
            GT index); None/0 = all.
        config: a preset dict; reads its ``eval`` section (points, VSD delta, and the
            per-method kwargs ``eval.<method>``).
        progress: show a rich progress bar.

    Returns:
        The summary dict (what ``summary.json`` holds): ``summary[spec]`` is the entry of
        the method given as ``spec`` (the string passed in ``methods``), with ``n``, the
        `SUMMARY_KEYS` (fractions in [0, 1]), ``label`` (its name in tables and file
        names), ``found``, ``seconds_per_instance``, ``dataset``, ``split``, ``provenance``.
    """
    if not methods:
        raise InputError("give at least one --method")
    ecfg = _eval_cfg(config)
    seed = int((config or {}).get("seed", 0) if seed is None else seed)
    labels = [method_label(m) for m in methods]
    if len(set(labels)) != len(labels):
        raise InputError(f"methods must have distinct names, got {labels}")
    csv_inputs = {}
    for spec, lab in zip(methods, labels):
        if spec.startswith("file:"):
            csv_inputs[lab] = read_results_csv(spec[5:])
        else:
            from ..registration.base import available_methods

            if spec.partition(":")[0] not in available_methods():
                raise InputError(f"unknown method {spec!r}; valid: {', '.join(available_methods())}, file:POSES.csv")
    root = bop_root
    ds = BopDataset(root, dataset, split, model_points=int(ecfg.get("model_points", 2048)),
                    max_observed=int(ecfg.get("observed_points", 2048)), seed=seed,
                    targets=str(ecfg.get("targets", "auto")), masks=str(ecfg.get("masks", "file")))
    if out is not None:
        out = Path(out)
        if out.exists() and not out.is_dir():
            raise InputError("report output must be a folder", out)
        if not out.exists():
            check_writable(out)  # creates the parent only; the report folder comes at the end
    inst_count = {(s, im, o): n for s, im, o, n in ds.targets}
    selected: dict[tuple[int, int], list[GroundTruth]] = {}
    count = 0
    limit = int(max_instances or 0)
    for s, im in ds.images():
        for g in ds.target_gts(s, im):
            if limit and count >= limit:
                break
            selected.setdefault((s, im), []).append(g)
            count += 1
    if count == 0:
        raise InputError("no target instances to evaluate", ds.split_dir)
    reg_specs = [(spec, lab) for spec, lab in zip(methods, labels) if not spec.startswith("file:")]
    steps = count * len(reg_specs) + count + len(selected)
    bar = _Bar(progress, steps)
    instances: list[Instance] = []
    n_obs = {}
    with bar:
        if reg_specs:
            for (s, im), gts in sorted(selected.items()):
                for g in gts:
                    inst = ds.instance(s, im, g)
                    instances.append(inst)
                    n_obs[(s, im, g.gt_id)] = len(inst.observed)
                    bar.step("loading instances")
        else:
            bar.advance(count)
        estimates: dict[str, list[Estimate]] = {}
        t_methods = {}
        for spec, lab in zip(methods, labels):
            if lab in csv_inputs:
                keys = {(s, im) for s, im in selected}
                estimates[lab] = [e for e in csv_inputs[lab] if (e.scene_id, e.im_id) in keys]
                continue
            t0 = time.perf_counter()
            estimates[lab] = run_registration(spec, instances, _method_kwargs(spec, ecfg),
                                              on_step=lambda lab=lab: bar.step(f"registering: {lab}"))
            t_methods[lab] = time.perf_counter() - t0
        t0 = time.perf_counter()
        summary, rows, curves = score(ds, selected, estimates, inst_count, n_obs,
                                      delta=float(ecfg.get("vsd_delta_mm", 15.0)) * 1e-3,
                                      on_image=lambda: bar.step("scoring"))
        t_score = time.perf_counter() - t0
    prov = provenance(methods=list(methods), labels=labels, seed=seed, eval_config=ecfg,
                      bop_root=str(root), dataset=dataset, split=split, max_instances=limit or None)
    result = {spec: {**summary[lab], "label": lab, "dataset": dataset, "split": split, "provenance": prov}
              for spec, lab in zip(methods, labels)}
    meta = {"dataset": dataset, "split": split, "bop_root": str(root), "instances": count,
            "labels": dict(zip(methods, labels)),
            "timing": {"registration_s": t_methods, "scoring_s": t_score}, "provenance": prov}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        for lab in labels:
            write_results_csv(out / "results" / results_file_name(lab, dataset, split), estimates[lab])
        md, tcsv = _table(summary, f"{dataset}/{split}")
        write_text(out / "table.md", md)
        write_text(out / "table.csv", tcsv)
        write_text(out / "instances.csv", _rows_csv(rows))
        _plots(out, curves, f"{dataset}/{split}")
        write_json(out / "report.json", meta)
        write_json(out / "summary.json", result)  # last: its presence marks a complete report
    return result


class _Bar:
    """A rich progress bar, or nothing."""

    def __init__(self, enabled: bool, total: int):
        self.enabled, self.total = enabled, total
        self._p = None

    def __enter__(self):
        if self.enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._p = Progress(TextColumn("{task.description:<28}"), BarColumn(), MofNCompleteColumn(),
                               TimeElapsedColumn(), transient=False)
            self._p.__enter__()
            self._task = self._p.add_task("evaluating", total=self.total)
        return self

    def step(self, desc: str) -> None:
        if self._p is not None:
            self._p.update(self._task, advance=1, description=desc)

    def advance(self, n: int) -> None:
        if self._p is not None:
            self._p.update(self._task, advance=n)

    def __exit__(self, *exc):
        if self._p is not None:
            self._p.__exit__(*exc)
        return False
