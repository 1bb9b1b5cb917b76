"""``autosynth pipeline``: the whole method end to end (see `autosynth.pipeline`)."""

from __future__ import annotations

from pathlib import Path

import typer

from ..errors import InputError
from ..io import check_not_inside
from ..paths import require_data_path
from . import app
from .common import PresetOpt, SetOpt, load_config


@app.command("pipeline")
def pipeline_cmd(
    target: Path | None = typer.Option(
        None, "--target", help="Real object to adapt to (PLY/OBJ/OFF/STL mesh or PLY/PCD/XYZ/NPY cloud). "
        "Default: the preset's target.path (the Stanford bunny)."
    ),
    out: Path = typer.Option(..., "--out", help="Run folder (created)."),
    preset: str = PresetOpt,
    sets: list[str] | None = SetOpt,
    bop_root: Path | None = typer.Option(
        None, "--bop-root", help="Root of a real BOP dataset collection (ROOT/DATASET/...). "
        "Default: render BOP scenes from the real object models in the shared data."
    ),
    dataset: str | None = typer.Option(None, "--dataset", help="BOP dataset name under --bop-root (lm, lmo, tudl, ...)."),
    split: str = typer.Option("test", "--split", help="BOP split to evaluate."),
    ablations: bool = typer.Option(
        False, "--ablations", help="Also train on the no-feedback random policy, the full-range policy "
        "and the designed mesh set (paper Tables 1-3 and 6)."
    ),
    designed: Path | None = typer.Option(
        None, "--designed", help="ModelNet-style mesh folder for the designed training set "
        "(default: pipeline.designed, the curated common meshes)."
    ),
    seed: int | None = typer.Option(None, "--seed", help="Run seed (default: the preset's seed)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out (same configuration); cached stages are skipped."),
    force: bool = typer.Option(False, "--force", help="Clear --out if it holds another run's results."),
) -> None:
    """Search the best policy on TARGET, train BPNet and IDAM on its data, evaluate on BOP scenes, write RUN/report.md."""
    from ..pipeline import PipelineOptions, run_pipeline  # lazy: loads numba, torch, trimesh

    cfg = load_config(preset, sets)
    if seed is not None:
        cfg["seed"] = int(seed)
    if ablations:
        cfg["pipeline"]["ablations"] = True
    if (bop_root is None) != (dataset is None):
        raise InputError("--bop-root and --dataset go together")
    # preset defaults point into the checkout's shared data: say what to pass without it
    tgt = target if target is not None else require_data_path(cfg["target"]["path"], "target object", "--target MESH")
    if bop_root is None:
        for name, models in cfg["pipeline"]["render"].items():
            require_data_path(models, f"object models for the rendered {name} scenes",
                              "--bop-root ROOT --dataset NAME (a BOP dataset to evaluate on)")
    if cfg["pipeline"]["ablations"] and designed is None:
        require_data_path(cfg["pipeline"]["designed"], "designed mesh folder", "--designed MESH_DIR")
    if force:  # --force clears what a pipeline wrote in --out: none of the inputs may be there
        check_not_inside(out, {"--target": tgt, "--bop-root": bop_root, "--designed": designed})
    cfg["target"]["path"] = str(Path(tgt).resolve())
    opts = PipelineOptions(
        target=Path(tgt),
        out=out,
        bop_root=bop_root,
        dataset=dataset,
        split=split,
        ablations=bool(cfg["pipeline"]["ablations"]),
        designed=designed,
        resume=resume,
        force=force,
    )
    report = run_pipeline(cfg, opts, log=lambda m: typer.echo(m, err=True))
    typer.echo(str(report))
