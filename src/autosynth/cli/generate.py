"""``autosynth generate``: write a synthetic dataset D_syn(P) to HDF5."""

from __future__ import annotations

from pathlib import Path

import typer

from ..errors import InputError
from ..io import check_new_output, check_not_input, check_png_output
from ..paths import resolve_data_path
from ..viz import gallery as draw
from . import app
from .common import PresetOpt, SetOpt, load_config


def resolve_policy(policy: Path | None, labels: str | None):
    """The policy from ``--policy FILE`` or ``--labels L1,...,L11`` (exactly one)."""
    from ..policy import Policy  # lazy: loads trimesh

    if (policy is None) == (labels is None):
        raise InputError("give exactly one of --policy POLICY.json or --labels L1,...,L11")
    return Policy.load(policy) if policy is not None else Policy.from_labels(labels)


def resolve_space(space: str | None):
    from ..policy import load_space  # lazy: loads trimesh

    return load_space(space)


@app.command("generate")
def generate(
    policy: Path | None = typer.Option(None, "--policy", help="Policy JSON: {operation: label 0..8} for the 11 operations."),
    labels: str | None = typer.Option(
        None, "--labels",
        help="11 comma-separated labels 0..8 in canonical order: rotation, translation, scale, shear_x, "
        "shear_y, shear_z, stretch_x, stretch_y, stretch_z, num_primitives, truncation."),
    num_shapes: int | None = typer.Option(None, "--num-shapes", help="Number of shapes N [default: synth.num_shapes]."),
    points: int | None = typer.Option(None, "--points", help="Points per shape P [default: synth.points]."),
    seed: int | None = typer.Option(None, "--seed", help="Dataset seed (>= 0) [default: preset seed]."),
    workers: int | None = typer.Option(None, "--workers", help="Generation processes [default: synth.workers]; the output does not depend on it."),
    normals: bool | None = typer.Option(None, "--normals/--no-normals", help="Also store unit normals [default: synth.normals]."),
    union: str | None = typer.Option(None, "--union", help="fast (merge meshes, the paper's) | boolean (manifold3d) [default: synth.union]."),
    space: str | None = typer.Option(None, "--space", help="Search-space YAML (label -> magnitude table) [default: synth.space or built-in]."),
    gallery: Path | None = typer.Option(None, "--gallery", help="Also write a PNG gallery of the first shapes."),
    out: Path = typer.Option(..., "--out", help="Output HDF5 file (points (N, P, 3) float32, unit sphere); "
                             "an existing file is refused unless --force."),
    force: bool = typer.Option(False, "--force", help="Replace --out (and --gallery) if they exist."),
    preset: str = PresetOpt,
    sets: list[str] | None = SetOpt,
) -> None:
    """Generate D_syn(P): N shapes from a policy, P area-uniform points each, normalised to the unit sphere."""

    cfg = load_config(preset, sets)
    sc = cfg["synth"]
    pol = resolve_policy(policy, labels)
    space = space if space is not None else sc.get("space")
    sp = resolve_space(space)
    n = int(num_shapes if num_shapes is not None else sc["num_shapes"])
    p = int(points if points is not None else sc["points"])
    s = int(seed if seed is not None else cfg.get("seed", 0))
    w = int(workers if workers is not None else sc.get("workers", 1))
    nrm = bool(normals if normals is not None else sc.get("normals", False))
    un = str(union if union is not None else sc.get("union", "fast"))
    inputs = {"--policy": policy, "--space": resolve_data_path(space) if space else None}
    check_not_input(out, {**inputs, "--gallery": gallery})  # before anything is written
    check_new_output(out, force)
    if gallery is not None:
        check_not_input(gallery, inputs, "--gallery")
        check_new_output(gallery, force, "--gallery")
        check_png_output(gallery, "--gallery")
    if n < 1 or p < 1 or w < 1 or s < 0:
        raise InputError(f"need --num-shapes >= 1, --points >= 1, --workers >= 1 and --seed >= 0; "
                         f"got {n}, {p}, {w}, {s}")
    from ..geometry.compose import UNIONS  # lazy: loads trimesh

    if un not in UNIONS:
        raise InputError(f"unknown union {un!r}; valid: {', '.join(UNIONS)}")
    from ..synth import generate_dataset, write_generated  # heavy imports only after validation

    data = generate_dataset(pol, n, p, s, workers=w, space=sp, normals=nrm, union=un, progress=True)
    write_generated(out, data, pol, s, config=cfg, space=sp, union=un)
    if gallery is not None:
        k = min(n, int(sc.get("gallery_shapes", 16)))
        draw(data.points[:k], gallery, title=f"D_syn({pol})  seed {s}")
    typer.echo(f"wrote {out}: {n} shapes x {p} points, policy {pol}, seed {s}")
