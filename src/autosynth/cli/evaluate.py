"""``autosynth evaluate`` and ``autosynth render-bop``: BOP evaluation from the shell."""

from __future__ import annotations

from pathlib import Path

import typer

from ..errors import InputError
from ..eval.evaluate import evaluate
from ..eval.render_bop import check_dataset_name, render_from_config
from ..io import check_folder_writable, check_not_inside
from ..runfolder import KINDS, folder_kind
from . import app
from .common import PresetOpt, SetOpt, load_config


@app.command("evaluate")
def evaluate_cmd(
    method: list[str] = typer.Option(..., "--method", help="icp | fgr | ransac | bpnet:CKPT | idam:CKPT | "
                                     "file:POSES.csv (a BOP'19 results CSV). Repeatable."),
    bop_root: Path = typer.Option(..., "--bop-root", help="BOP root folder holding DATASET/ (models/, test/, ...)."),
    dataset: str = typer.Option(..., "--dataset", help="Dataset folder under the root: lm, lmo, tudl or any other."),
    split: str = typer.Option("test", "--split", help="Split folder (test, test_primesense, ...)."),
    out: Path = typer.Option(..., "--out", help="Report folder (summary.json, table.md/csv, instances.csv, "
                             "results/*.csv, recall_*.png)."),
    max_instances: int | None = typer.Option(None, "--max-instances", help="Score only the first N target "
                                                "instances (default: eval.max_instances of the preset; 0 = all)."),
    seed: int | None = typer.Option(None, "--seed", help="Seed for point sampling (default: the preset's seed)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    preset: str = PresetOpt,
    sets: list[str] | None = SetOpt,
) -> None:
    """Register every BOP target instance with each method and score it (Table-1 metrics, BOP'19 AR).

    Metrics: rotation mAP at 5/10/20 deg, translation mAP at 1/2/5 cm, ADD(-S) at 0.1 d,
    BOP'19 VSD/MSSD/MSPD recalls and AR. Lengths in the report are metres unless the
    column says otherwise (_cm, _mm); the BOP results CSVs use mm, as BOP does.
    Visible masks come from the split's mask_visib/ folders; --set eval.masks=render
    renders them from the ground-truth poses and the models instead (BOP's z-buffer test,
    15 mm). results/METHOD_DATASET-SPLIT.csv is the file the BOP server accepts.
    """

    # the report folder is replaced whole: it may hold none of the inputs (a results CSV, a checkpoint, the BOP root)
    inputs = {f"--method {m}": m.split(":", 1)[1] for m in method if ":" in m and m.split(":", 1)[1]}
    check_not_inside(out, {"--bop-root": bop_root, **inputs})
    cfg = load_config(preset, sets)
    n = cfg.get("eval", {}).get("max_instances", 0) if max_instances is None else max_instances
    res = evaluate(method, bop_root, dataset, split, out=out, max_instances=n, config=cfg, seed=seed,
                   progress=progress)
    typer.echo((Path(out) / "table.md").read_text())
    n = max((m["n"] for m in res.values()), default=0)
    typer.echo(f"report: {out} ({n} instances)")


@app.command("render-bop")
def render_bop_cmd(
    out: Path = typer.Option(..., "--out", help="BOP root to write (DATASET/ goes inside)."),
    models: Path | None = typer.Option(None, "--models", help="A BOP models/ folder (mm). Default: every "
                                          "folder in eval.render.objects of the preset."),
    dataset: str | None = typer.Option(None, "--dataset", help="Dataset name (default: from the models "
                                          "folder, bop_lmo/models -> lmo)."),
    scenes: int | None = typer.Option(None, "--scenes", help="Scenes (default eval.render.scenes)."),
    images_per_scene: int | None = typer.Option(None, "--images-per-scene", help="Images per scene "
                                                   "(default eval.render.images_per_scene)."),
    split: str = typer.Option("test", "--split", help="Split folder to write: test (default; with "
                              "test_targets_bop19.json) or a training split such as train, train_real, train_pbr, "
                              "train_primesense (no targets file). A split can be added to an existing "
                              "OUT/DATASET rendered from the same models."),
    seed: int | None = typer.Option(None, "--seed", help="Seed (default: the preset's seed). Splits other than "
                                       "test draw their scenes from (seed, split), so a train split never repeats "
                                       "the test scenes; use a different seed as well."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing split folder (other splits "
                                   "are kept)."),
    preset: str = PresetOpt,
    sets: list[str] | None = SetOpt,
) -> None:
    """Render BOP-format scenes (test or training split) of real object models at known poses.

    Ray-cast depth with the sensor noise of eval.render (noise_std_mm at 1 m growing with
    z^2, edge_dropout, dropout), masks, scene_camera/scene_gt/scene_gt_info.json,
    test_targets_bop19.json (test split only) and the models, under OUT/DATASET/SPLIT
    (mm, as BOP). A training split feeds `autosynth train NET --data bop:OUT/DATASET/SPLIT`.
    """

    kind = folder_kind(out)
    if kind is not None:  # a BOP root is no command's run folder: never write scenes into one
        raise InputError(f"--out is a {KINDS.get(kind, kind)} written by `autosynth {kind}`, not a BOP root; "
                         "choose another --out", out)
    if dataset is not None:
        check_dataset_name(dataset)  # before anything is created under --out
    check_folder_writable(out)
    cfg = load_config(preset, sets)
    paths = render_from_config(cfg, out, models=models, dataset=dataset, scenes=scenes,
                               images_per_scene=images_per_scene, seed=seed, overwrite=overwrite, split=split)
    for p in paths:
        typer.echo(f"wrote {p}")
