"""Shared helpers of the experiment scripts: machine facts, tables, results-page sections."""

from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
#: the current answers, written by hand from the JSONs; a script section kept there is rewritten there
RESULTS_MD = ROOT / "docs" / "results.md"
#: the dated log beside it (``results_log.md`` in RESULTS_MD's folder): every other script section
RESULTS_LOG_NAME = "results_log.md"
RESULTS_DIR = ROOT / "experiments" / "results"


def machine() -> dict[str, Any]:
    """What the numbers were measured on."""
    import torch

    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        cpus = os.cpu_count()
    mem = None
    try:
        with open("/proc/meminfo") as fh:
            mem = round(int(fh.readline().split()[1]) / 2**20, 1)
    except OSError:
        pass
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": cpu, "cores": cpus, "memory_gib": mem, "torch": torch.__version__,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "python": platform.python_version(), "load_avg": os.getloadavg(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }


def machine_line(m: dict[str, Any]) -> str:
    dev = m["cuda"] or "CPU only"
    return (f"{m['cpu']}, {m['cores']} cores, {m['memory_gib']} GiB, {dev}, torch {m['torch']}; "
            f"load average at start {m['load_avg'][0]:.1f}; {m['date']}")


def md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3f}"
        return "–" if v is None else str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def results_log() -> Path:
    """The log page: ``results_log.md`` beside `RESULTS_MD`."""
    return RESULTS_MD.with_name(RESULTS_LOG_NAME)


def section_page(key: str) -> Path:
    """The page that holds the ``<!-- KEY -->`` markers: docs/results.md or docs/results_log.md.
    A key on neither page belongs to the log (new measurements are dated entries there; the
    results page is rewritten by hand when they change a current answer)."""
    start = f"<!-- {key} -->"
    for page in (RESULTS_MD, results_log()):
        if page.exists() and start in page.read_text():
            return page
    return results_log()


def write_section(key: str, text: str) -> Path:
    """Replace the section between the ``<!-- KEY -->`` markers of the page holding them
    (`section_page`), or append it to the log page; returns the page written."""
    page = section_page(key)
    page.parent.mkdir(parents=True, exist_ok=True)
    doc = page.read_text() if page.exists() else "# Measured results: the log\n\n"
    start, end = f"<!-- {key} -->", f"<!-- /{key} -->"
    block = f"{start}\n{text.rstrip()}\n{end}"
    if start in doc:
        doc = re.sub(re.escape(start) + r".*?" + re.escape(end), lambda _: block, doc, flags=re.S)
    else:
        doc = doc.rstrip() + "\n\n" + block + "\n"
    from autosynth.io import write_text

    write_text(page, doc)
    return page


def save_json(name: str, obj: Any) -> Path:
    """Write ``experiments/results/NAME.json``; paths in it relative to the repository."""
    from autosynth.io import relative_paths, write_json

    return write_json(RESULTS_DIR / f"{name}.json", relative_paths(obj))


def spearman(a: Sequence[float], b: Sequence[float]) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


def run_cli(*args: str, log: Path | None = None) -> None:
    """Run an autosynth command, streaming its output (or writing it to ``log``, for commands
    run side by side); raise on failure."""
    cmd = [sys.executable, "-m", "autosynth", *args]
    print("$", "autosynth", *args, flush=True)
    if log is None:
        subprocess.run(cmd, check=True)
        return
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as fh:
        r = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT)
    if r.returncode:
        raise SystemExit(f"autosynth {' '.join(args)} failed ({r.returncode}); see {log}")


def summary_of(report_dir: Path) -> dict[str, Any]:
    return json.loads((Path(report_dir) / "summary.json").read_text())


def seeds_bootstrap(cells: dict[str, Any], reference: str | None = None, n: int = 4000, seed: int = 0,
                    level: float = 0.95) -> dict[str, Any]:
    """Mean and percentile bootstrap interval of per-instance scores averaged over training seeds.

    ``cells[name]`` is an (S, I) array: one row per training seed, one column per evaluated
    instance, the same instances in the same order in every cell. Each bootstrap draw
    resamples the instances (shared by all cells, so differences are paired over instances)
    and, independently per cell, the seeds. With ``reference``, the differences
    ``reference - other`` get the same treatment, with ``p_not_better``: the fraction of
    draws in which the reference is not above the other.
    """
    import numpy as np

    arrs = {k: np.asarray(v, dtype=float) for k, v in cells.items()}
    if not arrs:
        return {"cells": {}, "differences": {}}
    shapes = {a.shape[1] for a in arrs.values()}
    if len(shapes) != 1 or any(a.ndim != 2 or a.shape[0] < 1 for a in arrs.values()):
        raise ValueError(f"cells must be (seeds, instances) arrays over the same instances, got "
                         f"{ {k: a.shape for k, a in arrs.items()} }")
    n_inst = shapes.pop()
    rng = np.random.default_rng(seed)
    draws = {k: np.empty(n) for k in arrs}
    for b in range(n):
        ii = rng.integers(0, n_inst, n_inst)
        for k, a in arrs.items():
            ss = rng.integers(0, a.shape[0], a.shape[0])
            draws[k][b] = a[ss][:, ii].mean()
    q = [(1 - level) / 2, (1 + level) / 2]
    out: dict[str, Any] = {"cells": {}, "differences": {}, "instances": n_inst, "draws": n, "level": level}
    for k, a in arrs.items():
        out["cells"][k] = {"mean": float(a.mean()), "ci": [float(x) for x in np.quantile(draws[k], q)],
                           "per_seed": [float(x) for x in a.mean(axis=1)]}
    if reference is not None:
        for k in arrs:
            if k == reference:
                continue
            d = draws[reference] - draws[k]
            out["differences"][k] = {"mean": float(arrs[reference].mean() - arrs[k].mean()),
                                     "ci": [float(x) for x in np.quantile(d, q)],
                                     "p_not_better": float((d <= 0).mean())}
    return out


#: seeded random orderings of the permutation p beyond 9 values (`spearman_permutation_p`)
PERMUTATION_DRAWS = 20000


def spearman_permutation_p(x: Sequence[float], y: Sequence[float], draws: int = PERMUTATION_DRAWS,
                           seed: int = 0) -> float:
    """One-sided permutation p of a negative Spearman rho: the fraction of the n!
    orderings of ``y`` whose rho with ``x`` is at most the observed one, exact for n <= 9;
    for more values, from ``draws`` seeded random orderings, (count + 1) / (draws + 1). It
    asks whether the sets' order could be chance, which the instance bootstrap does not."""
    import itertools

    import numpy as np
    from scipy.stats import rankdata

    if len(x) != len(y) or len(x) < 3:
        raise ValueError(f"need at least 3 paired values, got {len(x)} and {len(y)}")

    rx, ry = rankdata(x), rankdata(y)  # Spearman = Pearson of the (average) ranks
    rx = (rx - rx.mean()) / np.linalg.norm(rx - rx.mean())
    ry = ry - ry.mean()
    observed = spearman(x, y) + 1e-12
    if len(x) <= 9:
        perms = np.array(list(itertools.permutations(ry)))
        return float(np.mean(perms @ rx / np.linalg.norm(ry) <= observed))
    rng = np.random.default_rng(seed)
    perms = np.stack([rng.permutation(ry) for _ in range(int(draws))])
    return float((np.sum(perms @ rx / np.linalg.norm(ry) <= observed) + 1) / (int(draws) + 1))


def spearman_bootstrap(x: Sequence[float], cells: Sequence[Any], n: int = 4000, seed: int = 0,
                       level: float = 0.95) -> dict[str, Any]:
    """Spearman rho between ``x`` (one value per set) and the sets' mean scores, with a
    percentile bootstrap interval.

    ``cells[j]`` is the (S_j, I) score array of set j (training seeds x instances, the same
    instances in every set). Each draw resamples the instances (shared by all sets) and,
    per set, its seeds, then correlates ``x`` with the resampled means. ``p_not_negative``
    is the fraction of draws with rho >= 0; draws where the means are all equal (rho
    undefined) count as not negative.
    """
    import numpy as np

    arrs = [np.asarray(c, dtype=float) for c in cells]
    if len(arrs) != len(x) or len(arrs) < 3:
        raise ValueError(f"need one cell per x value and at least 3 sets, got {len(x)} values, {len(arrs)} cells")
    if len({a.shape[1] for a in arrs}) != 1 or any(a.ndim != 2 or a.shape[0] < 1 for a in arrs):
        raise ValueError(f"cells must be (seeds, instances) arrays over the same instances, got "
                         f"{[a.shape for a in arrs]}")
    n_inst = arrs[0].shape[1]
    rng = np.random.default_rng(seed)
    rhos = np.empty(n)
    for b in range(n):
        ii = rng.integers(0, n_inst, n_inst)
        means = [a[rng.integers(0, a.shape[0], a.shape[0])][:, ii].mean() for a in arrs]
        rhos[b] = spearman(x, means) if np.ptp(means) > 0 else np.nan
    q = [(1 - level) / 2, (1 + level) / 2]
    ok = rhos[~np.isnan(rhos)]
    means = [a.mean() for a in arrs]
    rho = spearman(x, means) if np.ptp(means) > 0 else float("nan")
    return {"rho": rho, "p_permutation": spearman_permutation_p(x, means) if np.ptp(means) > 0 else float("nan"),
            "ci": [float(v) for v in np.quantile(ok, q)] if len(ok) else [float("nan")] * 2,
            "p_not_negative": float(np.mean(np.nan_to_num(rhos, nan=1.0) >= 0)),
            "sets": len(arrs), "instances": n_inst, "draws": n, "undefined_draws": int(n - len(ok)), "level": level}
