"""``autosynth fitness``: the fitness of one policy (train the surrogate, score on the target)."""

from __future__ import annotations

from pathlib import Path

import typer

from ..errors import InputError
from ..io import check_new_output, check_not_input, write_json
from ..paths import require_data_path
from . import app
from .common import PresetOpt, SetOpt, load_config


@app.command("fitness")
def fitness_cmd(
    policy: Path | None = typer.Option(None, "--policy", help="Policy JSON ({operation: label 0..8}); a trial or best_policy.json works too."),
    labels: str | None = typer.Option(None, "--labels", help="The policy as 11 comma-separated labels (instead of --policy)."),
    target: str | None = typer.Option(None, "--target", help="Target object (mesh or point cloud; any units, it is normalised). Default: the preset's target.path (the Stanford bunny)."),
    preset: str = PresetOpt,
    seed: int | None = typer.Option(None, "--seed", help="Trial seed (default: the preset's seed). D_syn, initialisation and batches derive from it."),
    out: Path = typer.Option(..., "--out", help="Trial JSON to write (fitness: the preset's fitness.score, the mean "
                             "Chamfer on the target x 10^3 or its ratio to held-out shapes'; lower is better); an "
                             "existing file is refused unless --force."),
    force: bool = typer.Option(False, "--force", help="Replace --out if it exists."),
    device: str | None = typer.Option(None, "--device", help="auto | cpu | cuda | cuda:N (default: the preset's device)."),
    sets: list[str] | None = SetOpt,
) -> None:
    """Train the surrogate autoencoder on D_syn(POLICY) and report its fitness on the target
    (its Chamfer distance there, or with fitness.score: relative that over the Chamfer of
    held-out shapes of the policy).

    Sizes come from the preset's synth, target, surrogate and fitness sections. Threads:
    the preset's ``threads`` (0 = all cores); override with --set threads=N.
    """
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from ..fitness import run_trial  # lazy: loads torch, trimesh
    from ..labels import fitness_unit
    from ..policy import Policy  # lazy: loads trimesh
    from ..target import make_target  # lazy: loads trimesh

    if (policy is None) == (labels is None):
        raise InputError("give exactly one of --policy POLICY.json or --labels L1,...,L11")
    pol = Policy.load(policy) if policy is not None else Policy.from_labels(labels)
    cfg = load_config(preset, sets)
    if device is not None:
        cfg["device"] = device
    seed_v = int(cfg.get("seed", 0) if seed is None else seed)
    if seed_v < 0:
        raise InputError(f"--seed must be >= 0, got {seed_v}")
    if target is None:
        tgt = str(require_data_path(cfg["target"]["path"], "target object", "--target MESH"))
    else:
        tgt = target
    check_not_input(out, {"--policy": policy, "--target": tgt})
    check_new_output(out, force)
    # validate the target before any long work (cached for the trial)
    make_target(tgt, int(cfg["target"]["rotations"]), int(cfg["target"]["points"]), int(cfg["target"].get("seed", 0) or 0))

    console = Console(stderr=True)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=False) as bar:
        tasks: dict[str, int] = {}

        def progress(phase: str, done: int, total: int, info: dict) -> None:
            if phase not in tasks:
                tasks[phase] = bar.add_task(phase, total=total, info="")
            text = " ".join(f"{k}={v:.3f}" for k, v in info.items())
            bar.update(tasks[phase], completed=done, info=text)

        result = run_trial(pol, tgt, cfg, seed_v, progress=progress)
    write_json(out, result)
    typer.echo(
        f"fitness {result['fitness']:.4f} ({fitness_unit(cfg)} on {result['target']['rotations']} rotations of "
        f"{Path(str(result['target']['path'])).name}; policy {result['labels']}, seed {seed_v}, "
        f"{result['seconds']:.1f} s, {result['iters_per_s']:.2f} it/s) -> {out}"
    )
