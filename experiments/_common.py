"""Shared helpers of the experiment scripts: machine facts, tables, results.md sections."""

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
RESULTS_MD = ROOT / "docs" / "results.md"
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


def write_section(key: str, text: str) -> Path:
    """Replace (or append) the section between ``<!-- KEY -->`` markers of docs/results.md."""
    RESULTS_MD.parent.mkdir(parents=True, exist_ok=True)
    doc = RESULTS_MD.read_text() if RESULTS_MD.exists() else "# Measured results\n\n"
    start, end = f"<!-- {key} -->", f"<!-- /{key} -->"
    block = f"{start}\n{text.rstrip()}\n{end}"
    if start in doc:
        doc = re.sub(re.escape(start) + r".*?" + re.escape(end), lambda _: block, doc, flags=re.S)
    else:
        doc = doc.rstrip() + "\n\n" + block + "\n"
    from autosynth.io import write_text

    write_text(RESULTS_MD, doc)
    return RESULTS_MD


def save_json(name: str, obj: Any) -> Path:
    """Write ``experiments/results/NAME.json``; paths in it relative to the repository."""
    from autosynth.io import relative_paths, write_json

    return write_json(RESULTS_DIR / f"{name}.json", relative_paths(obj))


def spearman(a: Sequence[float], b: Sequence[float]) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


def run_cli(*args: str) -> None:
    """Run an autosynth command, streaming its output; raise on failure."""
    cmd = [sys.executable, "-m", "autosynth", *args]
    print("$", "autosynth", *args, flush=True)
    subprocess.run(cmd, check=True)


def summary_of(report_dir: Path) -> dict[str, Any]:
    return json.loads((Path(report_dir) / "summary.json").read_text())
