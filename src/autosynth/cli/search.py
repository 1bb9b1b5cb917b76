"""``autosynth search``: evolutionary policy search (Algorithm 1) into a run folder."""

from __future__ import annotations

from pathlib import Path

import typer

from . import app
from .common import PresetOpt, SetOpt, load_config


@app.command("search")
def search_cmd(
    out: Path = typer.Option(..., "--out", help="Run folder (journal.jsonl, config.yaml, best_policy.json, "
                             "search.png, gallery.png)."),
    target: Path | None = typer.Option(None, "--target", help="Target object (PLY/OBJ/OFF/STL/PCD, any "
                                          "unit: it is normalised to the unit sphere), or a folder of them (D_tgt's rotations "
                                          "are spread over its objects). Default: target.path."),
    preset: str = PresetOpt,
    strategy: str | None = typer.Option(None, "--strategy", help="evolution (Algorithm 1) | random "
                                           "(no-feedback baseline) | full-range. Default: search.strategy."),
    trials: int | None = typer.Option(None, "--trials", help="M: individuals evaluated in all, the initial "
                                         "population included. Default: search.trials."),
    population: int | None = typer.Option(None, "--population", help="k: population size (>= 2). "
                                             "Default: search.population."),
    workers: int | None = typer.Option(None, "--workers", help="Trials run at once. Default: search.workers."),
    executor: str | None = typer.Option(None, "--executor", help="serial (in process) | local (worker "
                                           "processes) | ray (Ray tasks). Default: search.executor."),
    ray_address: str | None = typer.Option(None, "--ray-address", help="With --executor ray: 'auto' or "
                                              "HOST:PORT of a running cluster; unset starts a local Ray."),
    fitness: str | None = typer.Option(None, "--fitness", help="Fitness function as module:function "
                                          "(policy, target, config, seed) -> {'fitness': loss, ...}. "
                                          "Default: search.fitness (the surrogate autoencoder)."),
    seed: int | None = typer.Option(None, "--seed", help="Run seed (every trial's seed derives from it). "
                                       "Default: the preset's seed."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its journal "
                                "(refused if the configuration differs)."),
    sets: list[str] | None = SetOpt,
) -> None:
    """Search the policy whose synthetic shapes best train the surrogate for TARGET.

    Fitness is the surrogate's mean Chamfer distance on the target (x 1e3), or with
    fitness.score: relative its ratio to the Chamfer of held-out shapes of the
    policy; lower is better.

    Ctrl-C stops after recording the finished trials; --resume continues the run.
    """
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from ..search.driver import run_search  # lazy: loads trimesh

    cfg = load_config(preset, sets)
    console = Console(stderr=True)
    prog = Progress(TextColumn("[bold]search"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("best {task.fields[best]}  failed {task.fields[failed]}  ETA {task.fields[eta]}"),
                    TimeElapsedColumn(), console=console, transient=False)
    task = prog.add_task("search", total=None, best="-", failed=0, eta="-")

    def on_progress(p):
        eta = "-" if p["eta_s"] is None else f"{p['eta_s']:.0f}s"
        best = "-" if p["best"] is None else f"{p['best']:.4g}"
        prog.update(task, total=p["total"], completed=p["done"], best=best, failed=p["failed"], eta=eta)

    with prog:
        res = run_search(cfg, target=target, out=out, strategy=strategy, executor=executor, resume=resume,
                         fitness_fn=fitness, workers=workers, trials=trials, population=population, seed=seed,
                         ray_address=ray_address, progress=on_progress)
    for w in res.warnings:
        console.print(f"[yellow]warning:[/] {w}")
    if res.best is None:
        console.print(f"every trial failed; see {out / 'journal.jsonl'}")
        raise typer.Exit(1)
    labels = ",".join(str(v) for v in res.best["labels"])
    typer.echo(f"best fitness {res.best['fitness']:.6g} (trial {res.best['trial']}), labels {labels}")
    typer.echo(f"run folder: {out}")
