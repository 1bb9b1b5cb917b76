"""``RUN/report.md``: the paper's tables for a pipeline run, with its figures.

Layout follows the paper: per evaluation dataset a Table-1-style comparison (rotation
mAP at 5/10/20 degrees, translation mAP at 1/2/5 cm, ADD at 0.1 d, BOP VSD/MSSD/MSPD/AR)
of the classical baselines and each network per training set; a Table-6-style
ablation of the search's feedback (full-range vs no-feedback vs the surrogate-guided
search) when the ablation sets were trained; the search curve; shape galleries of each
training set; the recall-vs-threshold plots of the evaluation; and the cost of each stage.
"""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path
from typing import Any

from . import io as aio
from .errors import InputError
from .labels import fitness_label, fitness_score, fitness_unit, idam_caveat

METRIC_COLS = [
    ("R@5deg", "5°"), ("R@10deg", "10°"), ("R@20deg", "20°"),
    ("t@1cm", "1cm"), ("t@2cm", "2cm"), ("t@5cm", "5cm"),
    ("ADD@0.1d", "ADD 0.1d"),
    ("AR_VSD", "VSD"), ("AR_MSSD", "MSSD"), ("AR_MSPD", "MSPD"), ("AR", "AR"),
]

DISPLAY = {
    "icp": "ICP", "fgr": "FGR(FPFH)", "ransac": "RANSAC(FPFH)", "teaser": "TEASER++(FPFH)",
    "super4pcs": "Super4PCS", "ppf": "PPF voting + ICP",
}


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    try:
        return f"{float(v):.3f}"
    except (TypeError, ValueError):
        return str(v)


def metrics_table(rows: list[tuple[str, dict[str, Any]]]) -> str:
    """Markdown table: one row per (name, summary-entry)."""
    head = "| Method | n | " + " | ".join(c for _, c in METRIC_COLS) + " |"
    sep = "|---|---:|" + "---:|" * len(METRIC_COLS)
    lines = [head, sep]
    for name, m in rows:
        lines.append(f"| {name} | {m.get('n', '–')} | " + " | ".join(_fmt(m.get(k)) for k, _ in METRIC_COLS) + " |")
    return "\n".join(lines)


def _read_summary(path: Path) -> dict[str, Any]:
    return aio.read_json(path, "evaluation summary") if path.exists() else {}


def _lookup(summary: dict[str, Any], spec: str) -> dict[str, Any] | None:
    if spec in summary:
        return summary[spec]
    methods = summary.get("methods")
    if isinstance(methods, dict) and spec in methods:
        return methods[spec]
    return None


def _journal_stats(journal: Path) -> dict[str, Any]:
    if not journal.exists():
        return {}
    rows, bad = [], []
    for i, line in enumerate(journal.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            bad.append(i)
    if bad:  # e.g. a line torn by a kill; the trial counts below leave it out
        warnings.warn(f"report.md: skipped {len(bad)} malformed line(s) of {journal} (line {', '.join(map(str, bad[:10]))})",
                      stacklevel=2)
    ok = [r for r in rows if r.get("fitness") is not None]
    secs = [float(r.get("seconds") or 0.0) for r in ok]
    return {
        "trials": len(rows),
        "ok": len(ok),
        "failed": len(rows) - len(ok),
        "mean_trial_s": sum(secs) / len(secs) if secs else None,
        "best": min((r["fitness"] for r in ok), default=None),
    }


def _train_log(run_dir: Path) -> dict | None:
    """A training run's metrics.json (seconds, steps, steps_this_run), None if missing or unreadable."""
    p = run_dir / "metrics.json"
    if not p.exists():
        return None
    try:
        d = aio.read_json(p, "training log")
    except InputError as e:  # corrupt or unreadable: the cost table goes without this row's source
        warnings.warn(f"report.md: skipped a training log: {e}", stacklevel=2)
        return None
    return d if isinstance(d, dict) and isinstance(d.get("seconds"), (int, float)) else None


def _train_note(log: dict | None) -> str:
    if log is None:
        return ""
    steps, part = log.get("steps"), log.get("steps_this_run")
    if isinstance(steps, int) and isinstance(part, int) and part < steps:
        return f"resumed: this part ran {part} of {steps} steps ({log['seconds']:.1f} s in the loop)"
    return f"{steps} steps" if isinstance(steps, int) else ""


def _networks_section(out: Path, sets: list[str]) -> list[str]:
    """The report's "Networks" table: one row per training run, read from its own checkpoint
    (name, learned path, parameters, steps, the preset and fitness it was trained under)."""
    from .registration.learned.describe import describe_spec  # lazy: loads torch

    rows = []
    for net in ("bpnet", "idam"):
        for s in sets:
            d = describe_spec(f"{net}:{out / 'models' / f'{net}-{s}'}")
            if d is not None:
                rows.append(f"| `models/{net}-{s}` | {d['name']} | {d['path']} | {d['parameters']:,} | {d['steps']} | "
                            f"`{d.get('preset')}` | `{d.get('fitness')}` | `{d.get('code_version')}` |")
    if not rows:
        return []
    return ["## Networks", "",
            "Each learned row names the network its run folder holds (read from its checkpoint): `BPNet` is BPNet's "
            "own network (`learned: dgcnn`), `FPFH-metric` a residual MLP on the dense FPFH into BPNet's Sinkhorn head "
            "(`learned: fpfh_metric`), `FPFH-metric+BPNet` BPNet's network refining that metric "
            "(`learned: metric_dgcnn`); `IDAM` / `IDAM(FPFH)` IDAM with GNN / FPFH features.", "",
            "| run | network | learned path | parameters | steps | trained under preset | its fitness.score | code |",
            "|---|---|---|---:|---:|---|---|---|", *rows, ""]


def write_report(cfg, opts, out: Path, sets: list[str], specs: dict[str, str], datasets) -> Path:
    out = Path(out)
    fig = out / "figures"
    fig.mkdir(parents=True, exist_ok=True)
    lines: list[str] = ["# AutoSynth pipeline report", ""]

    best = aio.read_json(out / "best_policy.json", "best policy")
    pol = best.get("policy", {})
    score = fitness_score(cfg)
    lines += [
        f"Target object: `{opts.target}`, seed {cfg.get('seed')}.",
        "",
        f"- Preset: `{cfg.get('preset')}`",
        f"- Fitness: {fitness_label(score)}",
        f"- Code version: `{aio.code_version()}`",
        "",
    ]
    lines += _networks_section(out, sets)
    lines += [
        "## Searched policy P*",
        "",
        "| " + " | ".join(pol) + f" | fitness ({fitness_unit(cfg)}) |",
        "|" + "---:|" * (len(pol) + 1),
        "| " + " | ".join(str(v) for v in pol.values()) + f" | {_fmt(best.get('fitness'))} |",
        "",
    ]
    js = _journal_stats(out / "search" / "journal.jsonl")
    if js:
        lines += [
            f"Search: {js['trials']} trials ({js['failed']} failed), mean {_fmt(js['mean_trial_s'])} s per "
            f"surrogate trial, best fitness {_fmt(js['best'])}.",
            "",
        ]
    if (out / "search" / "search.png").exists():
        shutil.copyfile(out / "search" / "search.png", fig / "search.png")
        lines += ["![search curve](figures/search.png)", ""]

    for root, name in datasets:
        summary = _read_summary(out / "eval" / name / "summary.json")
        lines += [f"## Registration on `{name}` ({root})", ""]
        rows = []
        for disp, spec in specs.items():
            m = _lookup(summary, spec)
            if m is not None:
                rows.append((DISPLAY.get(disp, disp), m))
        if rows:
            lines += [metrics_table(rows), ""]
            idam = [DISPLAY.get(d, d) for d, spec in specs.items() if spec.startswith("idam:") and _lookup(summary, spec)]
            if idam:
                lines += [f"Note on {', '.join(idam)}: {idam_caveat(name)}", ""]
        else:
            lines += ["(no evaluation results)", ""]
        for png in sorted((out / "eval" / name).glob("*.png")):
            dest = fig / f"{name}-{png.name}"
            shutil.copyfile(png, dest)
            lines += [f"![{png.stem}](figures/{dest.name})", ""]

        if len(sets) > 1 and summary:
            lines += [f"### Effectiveness of the feedback (paper Table 6) on `{name}`", ""]
            abl = []
            for net in ("bpnet", "idam"):
                for s, row in (("full-range", "full-range"), ("random", "no-feedback"),
                               ("designed", "designed meshes"), ("searched", "Surrogate net (AutoSynth)")):
                    m = _lookup(summary, f"{net}:{out / 'models' / f'{net}-{s}'}")
                    if m is not None:
                        label = (m.get("network") or {}).get("name") or net
                        abl.append((f"{label} / {row}", m))
            lines += [metrics_table(abl), ""]

    lines += ["## Training sets", ""]
    for s in sets:
        g = fig / f"gallery-{s}.png"
        if g.exists():
            lines += [f"**{s}**", "", f"![{s}](figures/{g.name})", ""]

    # one row per stage, as its marker timed it (the part of the stage this process ran);
    # a training says its steps and whether it was resumed, from its own metrics.json
    lines += ["## Cost", "", "| stage | seconds | note |", "|---|---:|---|"]
    marked = set()
    for p in sorted((out / "stages").glob("*.json")):
        d = aio.read_json(p, "stage marker")
        if isinstance(d.get("seconds"), (int, float)):
            note = _train_note(_train_log(out / "models" / p.stem.removeprefix("train-"))) if p.stem.startswith("train-") else ""
            lines.append(f"| {p.stem} | {d['seconds']:.1f} | {note} |")
            marked.add(p.stem)
    for net in ("bpnet", "idam"):  # finished trainings whose stage marker is missing (killed in between)
        for s in sets:
            if f"train-{net}-{s}" not in marked and (log := _train_log(out / "models" / f"{net}-{s}")):
                lines.append(f"| train-{net}-{s} | {log['seconds']:.1f} | {'; '.join(filter(None, [_train_note(log), 'training loop only']))} |")
    lines += ["", "Provenance: " + json.dumps(aio.provenance()), ""]
    return aio.write_text(out / "report.md", "\n".join(lines))
