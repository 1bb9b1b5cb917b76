"""Writing: the report folder of an evaluation (tables, per-instance rows, results CSVs, plots)."""

from __future__ import annotations

import csv
import io
import math
import os
import shutil
from pathlib import Path

import numpy as np

from ..io import current_umask, write_json, write_text
from ..labels import idam_caveat
from ..runfolder import replace_folder, staging_folder, write_marker
from . import metrics as M
from .results_csv import Estimate, results_file_name, write_results_csv
from .score import SUMMARY_KEYS


def display_label(lab: str, names: dict[str, str] | None) -> str:
    """A method's label in tables and plots: ``LABEL (NETWORK)`` for a learned method (the
    network its checkpoint holds, `autosynth.labels.network_name`), else the label."""
    name = (names or {}).get(lab)
    return f"{lab} ({name})" if name else lab


def table_text(summary: dict[str, dict], dataset: str, names: dict[str, str] | None = None) -> tuple[str, str]:
    """The Table-1 layout as (Markdown, CSV) text; ``names``: label -> network name of the
    learned methods (Markdown rows ``LABEL (NETWORK)``, CSV column ``network``, last)."""
    names = names or {}
    head = ["Method", "R 5°", "R 10°", "R 20°", "t 1cm", "t 2cm", "t 5cm", "ADD 0.1d", "VSD", "MSSD", "MSPD", "AR", "n", "s/inst"]
    lines = [f"Results on {dataset} (rotation / translation mAP, ADD(-S), BOP'19 recalls)", "",
             "| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method", *SUMMARY_KEYS, "n", "seconds_per_instance", "network"])
    for lab, s in summary.items():
        vals = [f"{s[k]:.2f}" for k in SUMMARY_KEYS[:7]] + [f"{s[k]:.3f}" for k in SUMMARY_KEYS[7:]]
        spi = s["seconds_per_instance"]
        lines.append("| " + " | ".join([display_label(lab, names), *vals, str(s["n"]),
                                         "-" if not math.isfinite(spi) else f"{spi:.3f}"]) + " |")
        w.writerow([lab, *[f"{s[k]:.6f}" for k in SUMMARY_KEYS], s["n"], f"{spi:.6f}", names.get(lab, "")])
    idam = [lab for lab in summary if names.get(lab, "").startswith("IDAM")]
    if idam:
        lines += ["", f"Note on {', '.join(idam)}: {idam_caveat(dataset.split('/')[0])}"]
    return "\n".join(lines) + "\n", buf.getvalue()


def instances_csv(rows: list[dict]) -> str:
    """One CSV row per (method, instance) of `autosynth.eval.score.score`."""
    cols = ["method", "scene_id", "im_id", "obj_id", "gt_id", "visib_fract", "n_observed", "found", "failed",
            "score", "seconds", "rot_err_deg", "trans_err_cm", "add_mm", "adi_mm", "add_used", "add_over_d",
            "mssd_mm", "mspd_px", "vsd_mean", "vsd_recall", "mssd_recall", "mspd_recall", "ar", "R_est", "t_est_mm"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def _legend_outside(ax) -> None:
    """The methods' legend to the right of the axes, where it cannot cover a curve."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)


def recall_plots(out: Path, curves: dict[str, dict], dataset: str, names: dict[str, str] | None = None) -> list[Path]:
    """Recall-vs-threshold plots of every method; returns the PNG paths.

    The legend (one entry per method: `display_label`, naming the network of a learned one)
    sits outside the axes, to their right (on the last panel of the BOP recall figure), so no
    curve is drawn under it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []

    def cdf(ax, values, xs, scale, xlabel):
        for lab, c in curves.items():
            v = c[values]
            ax.plot(xs * scale, [(v < x).mean() if len(v) else 0 for x in xs], label=display_label(lab, names))
        ax.set_xlabel(xlabel)
        ax.set_ylabel("recall")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        _legend_outside(ax)

    specs = [("recall_rotation.png", "rot", np.linspace(0, 30, 121), 1.0, "rotation error threshold (deg)"),
             ("recall_translation.png", "trans", np.linspace(0, 0.10, 101), 100.0, "translation error threshold (cm)"),
             ("recall_add.png", "add", np.linspace(0, 0.3, 121), 1.0, "ADD(-S) threshold (fraction of diameter)")]
    for name, key, xs, scale, xlabel in specs:
        fig, ax = plt.subplots(figsize=(6.8, 3.6))  # the axes and the legend beside them
        cdf(ax, key, xs, scale, xlabel)
        ax.set_title(f"{dataset}: recall vs threshold")
        fig.tight_layout()
        p = out / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    fig, axes = plt.subplots(1, 3, figsize=(13.8, 3.6))
    for ax, key, ths, xlabel in ((axes[0], "vsd", M.VSD_THRESHOLDS, "VSD threshold (mean over taus)"),
                                 (axes[1], "mssd", M.MSSD_THRESHOLDS, "MSSD threshold (fraction of diameter)"),
                                 (axes[2], "mspd", M.MSPD_THRESHOLDS_PX, "MSPD threshold (px at 640 wide)")):
        for lab, c in curves.items():
            ax.plot(ths, c[key], marker="o", ms=3, label=display_label(lab, names))
        ax.set_xlabel(xlabel)
        ax.set_ylabel("recall")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    _legend_outside(axes[2])  # one legend for the three panels (the same methods, the same colours)
    fig.suptitle(f"{dataset}: BOP'19 recalls")
    fig.tight_layout()
    p = out / "recall_bop.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)
    return written


def write_report(out: Path, dataset: str, split: str, estimates: dict[str, list[Estimate]], summary: dict[str, dict],
                 rows: list[dict], curves: dict[str, dict], meta: dict, result: dict,
                 names: dict[str, str] | None = None) -> Path:
    """Write the report folder ``out`` (layout: `autosynth.eval.evaluate`); ``summary.json`` last.

    Args:
        estimates, summary, curves: per method label; rows: per (method, instance) (`score`).
        meta: what ``report.json`` holds; result: what ``summary.json`` holds.
        names: label -> network name of each learned method (tables and plot legends).
    """
    # assembled beside ``out`` and renamed into place: an interrupted, failed or repeated
    # evaluation leaves the previous report or the new one, never a mix or a part
    staged = staging_folder(out)
    try:
        for lab in estimates:
            write_results_csv(staged / "results" / results_file_name(lab, dataset, split), estimates[lab])
        md, tcsv = table_text(summary, f"{dataset}/{split}", names)
        write_text(staged / "table.md", md)
        write_text(staged / "table.csv", tcsv)
        write_text(staged / "instances.csv", instances_csv(rows))
        recall_plots(staged, curves, f"{dataset}/{split}", names)
        write_json(staged / "report.json", meta)
        write_json(staged / "summary.json", result)  # last: its presence marks a complete report
        write_marker(staged, "evaluate")
        os.chmod(staged, 0o777 & ~current_umask())  # mkdtemp's 0700 -> what mkdir would give
        replace_folder(staged, out)
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)
        raise
    return out
