"""``autosynth status RUN``: progress, best policies and ETA of a search run."""

from __future__ import annotations

from pathlib import Path

import typer

from ..search.evolution import DEFAULT_OPS
from ..search.status import summarize
from . import app


def _dur(s) -> str:
    if s is None:
        return "-"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}h{m:02d}m{sec:02d}s" if h else (f"{m}m{sec:02d}s" if m else f"{sec}s")


@app.command("status")
def status_cmd(
    run: Path = typer.Argument(..., help="Search run folder (as given to autosynth search --out)."),
    top: int = typer.Option(5, "--top", help="How many of the best policies to list."),
) -> None:
    """Show a search run's progress, best policies and ETA (while running or after)."""
    from rich.console import Console
    from rich.table import Table

    s = summarize(run, top=top)
    console = Console()
    head = Table(title=f"search run {run}", show_header=False)
    head.add_column("key", style="bold")
    head.add_column("value")
    head.add_row("state", s["state"])
    head.add_row("progress", f"{s['done']}/{s['total']} trials" + (f" ({s['failed']} failed)" if s["failed"] else "")
                 + (f", {s['reevals']} re-evaluations" if s["reevals"] else ""))
    head.add_row("strategy", f"{s['strategy']} (seed {s['seed']})")
    head.add_row("executor", f"{s['executor']} x {s['workers']}")
    head.add_row("elapsed", _dur(s["elapsed_s"]))
    head.add_row("rate", "-" if s["rate_per_h"] is None else f"{s['rate_per_h']:.1f} trials/h")
    head.add_row("ETA", _dur(s["eta_s"]) if s["state"] == "running" else ("done" if s["state"] == "finished" else "-"))
    console.print(head)
    best = Table(title=f"best {len(s['best'])} policies (fitness: lower is better)")
    best.add_column("rank", justify="right")
    best.add_column("trial", justify="right")
    best.add_column("parent", justify="right")
    best.add_column("fitness", justify="right")
    best.add_column("labels (" + ", ".join(DEFAULT_OPS) + ")", overflow="fold")
    for i, r in enumerate(s["best"], 1):
        best.add_row(str(i), str(r["trial"]), "-" if r["parent"] is None else str(r["parent"]),
                     f"{r['fitness']:.6g}", ",".join(str(v) for v in r["labels"]))
    console.print(best)
    for w in s["warnings"]:
        console.print(f"[yellow]warning:[/] {w}")
