"""``autosynth show``: render a gallery of a dataset file or of a policy's shapes."""

from __future__ import annotations

from pathlib import Path

import typer

from ..errors import InputError
from ..io import check_new_output, check_not_input, check_png_output
from ..viz import gallery
from . import app
from .common import PresetOpt, SetOpt, load_config
from .generate import resolve_space


@app.command("show")
def show(
    source: Path = typer.Argument(..., help="A dataset D.h5 (from `autosynth generate`), a policy JSON, or a real "
                                  "object (mesh PLY/OBJ/OFF/STL or cloud PLY/PCD/XYZ/NPY), shown normalised."),
    out: Path = typer.Option(..., "--out", help="Output PNG (the name must end in .png); an existing file is "
                             "refused unless --force."),
    force: bool = typer.Option(False, "--force", help="Replace --out if it exists."),
    num: int | None = typer.Option(None, "--num", help="Shapes to draw [default: synth.gallery_shapes]."),
    seed: int | None = typer.Option(None, "--seed", help="Seed for a policy's shapes [default: preset seed]."),
    meshes: bool = typer.Option(False, "--meshes/--points", help="Draw meshes (rebuilt from the stored specs) or points."),
    preset: str = PresetOpt,
    sets: list[str] | None = SetOpt,
) -> None:
    """Draw a grid of shapes, in the unit sphere, to a PNG a person can look at.

    A dataset shows its first shapes (points, or meshes rebuilt from the stored specs with
    --meshes); a policy shows freshly generated shapes; a real object shows itself.
    """
    import h5py

    cfg = load_config(preset, sets)
    sc = cfg["synth"]
    k = int(num if num is not None else sc.get("gallery_shapes", 16))
    if k < 1:
        raise InputError(f"--num must be >= 1, got {k}")
    if not source.exists():
        raise InputError("file not found", source)
    check_not_input(out, {"the shown file": source})
    check_new_output(out, force)
    check_png_output(out)
    if source.suffix.lower() == ".json":
        from ..policy import Policy  # lazy: loads trimesh
        from ..synth import generate_meshes, generate_points  # lazy: loads trimesh

        pol = Policy.load(source)
        sp = resolve_space(sc.get("space"))
        s = int(seed if seed is not None else cfg.get("seed", 0))
        if meshes:
            items = list(generate_meshes(pol, k, s, space=sp, union=sc.get("union", "fast")))
        else:
            items = generate_points(pol, k, int(sc["points"]), s, space=sp, union=sc.get("union", "fast"))
        title = f"policy {pol}  seed {s}"
    elif h5py.is_hdf5(source) or source.suffix.lower() in (".h5", ".hdf5"):
        from ..synth import read_dataset  # lazy: loads trimesh

        ds = read_dataset(source)
        k = min(k, len(ds))
        items = [ds.mesh(i, union=ds.attrs.get("union", "fast")) for i in range(k)] if meshes else ds.points[:k]
        title = f"{source.name}" + (f"  policy {ds.attrs.get('labels')}" if "labels" in ds.attrs else "")
    else:
        from ..geometry.meshio import CLOUD_EXTS, MESH_EXTS, load_object  # lazy: loads trimesh

        if source.suffix.lower() not in MESH_EXTS + CLOUD_EXTS:
            raise InputError("expected a dataset (.h5), a policy (.json) or a mesh / point cloud file", source)
        obj = load_object(source)
        items = [obj.mesh if (meshes and obj.mesh is not None) else obj.points]
        title = f"{source.name} (normalised to the unit sphere)"
    gallery(items, out, title=title)
    typer.echo(f"wrote {out} ({len(items)} shapes)")
