"""``autosynth register (--model CKPT | --method NAME) --source A --target B``: print the pose."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer

from ..errors import InputError
from ..io import check_not_input, check_writable, write_json
from ..registration.base import get_method
from . import app

#: fewest points a cloud given to `register` may have, whatever the method: the networks
#: need 8 (their kNN graphs), and a pose from fewer says little with any method
MIN_POINTS = 8
#: largest ratio of the two clouds' extents (bounding-box diagonals) `register` accepts: a
#: rigid pose needs both in the same units, and a factor of 500 or more is a unit mistake
#: (millimetres against metres is 1000), not a partial view or a cloud around the object
MAX_SCALE_RATIO = 500.0


def read_cloud(path: Path, what: str) -> np.ndarray:
    """(N, 3) float64 points of a point-cloud or mesh file (a mesh gives its vertices), metres.

    Read by the one validated loader (`autosynth.geometry.meshio.load_object`, not
    normalised), so a missing file, a folder, a symbolic-link loop, an empty or truncated
    file and NaN coordinates get the same messages as everywhere else; fewer than
    `MIN_POINTS` points, or a degenerate cloud (all points equal, collinear or coplanar:
    `autosynth.target.check_not_degenerate`), is an `InputError` naming the file.
    """
    from ..geometry.meshio import load_object  # lazy: loads trimesh
    from ..target import check_not_degenerate  # lazy: loads trimesh

    obj = load_object(path, normalise=False)
    pts = np.asarray(obj.points, dtype=np.float64)
    if len(pts) < MIN_POINTS:
        raise InputError(f"{what} has {len(pts)} points, at least {MIN_POINTS} needed", obj.path)
    # all equal, collinear or flat: no pose is determined (`fitness` and `search` refuse it too)
    check_not_degenerate(pts, obj.path)
    return pts


def check_same_scale(src: np.ndarray, tgt: np.ndarray, source: Path, target: Path) -> None:
    """`InputError` naming both files when the clouds' extents differ by `MAX_SCALE_RATIO`
    or more (every method would fail or return nonsense: FGR's voxel, a fraction of the
    source's size, is then too small for Open3D on the target)."""
    ds = float(np.linalg.norm(np.ptp(src, axis=0)))
    dt = float(np.linalg.norm(np.ptp(tgt, axis=0)))
    ratio = max(ds, dt) / max(min(ds, dt), np.finfo(float).tiny)
    if ratio >= MAX_SCALE_RATIO:
        raise InputError(f"scale mismatch: --source {source} spans {ds:.4g} and --target {target} spans {dt:.4g} "
                         f"(a factor of {ratio:.3g}); registration finds a rigid pose, so both clouds must be in "
                         "the same units (metres)", source)


@app.command("register")
def register_cmd(
    source: Path = typer.Option(..., "--source", help="Source cloud (the model), metres: PLY/OBJ/OFF/STL mesh "
                                "(its vertices) or PLY/PCD/XYZ/PTS/NPY cloud; at least 8 points."),
    target: Path = typer.Option(..., "--target", help="Target cloud (the observation), metres; at least 8 points."),
    model: Path | None = typer.Option(None, "--model", help="A training run folder (its best.pt) or a checkpoint file."),
    method: str | None = typer.Option(None, "--method", help="A registration method by name: icp, fgr, ransac, "
                                         "teaser, bpnet:RUN, idam:RUN, ..."),
    refine: bool = typer.Option(False, "--refine", help="With --model: refine the network's pose by ICP (Open3D)."),
    json_out: Path | None = typer.Option(None, "--json", help="Also write the full result (pose, score, timings) as JSON."),
    device: str = typer.Option("auto", "--device", help="auto, cpu, cuda or cuda:N (learned models)."),
) -> None:
    """Register --source onto --target; prints the 4x4 pose T_target_from_source."""

    if (model is None) == (method is None):
        raise InputError("give exactly one of --model CKPT and --method NAME")
    if json_out is not None:  # before the clouds are read: nothing is worth doing if the result cannot be kept
        check_not_input(json_out, {"--source": source, "--target": target, "--model": model}, "--json")
        check_writable(json_out)
    src = read_cloud(source, "source")
    tgt = read_cloud(target, "target")
    check_same_scale(src, tgt, source, target)
    if model is not None:
        from ..registration.learned.models import load_model  # lazy: loads numba, torch

        reg = load_model(model, device=device, refine=refine or None)
    else:
        reg = get_method(method)
    res = reg.register(src, tgt)
    for row in res.pose:
        typer.echo(" ".join(f"{v: .8f}" for v in row))
    if res.failed:
        typer.echo(f"warning: {reg.name} reports failure (score {res.score:.3f}); the pose is a best guess", err=True)
    if json_out is not None:
        write_json(json_out, {"method": getattr(reg, "name", str(method)), **res.to_dict()})
