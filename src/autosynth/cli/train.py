"""``autosynth train (bpnet|idam) --data ... --out RUN``: train a registration network."""

from __future__ import annotations

from pathlib import Path

import typer

from ..errors import InputError
from ..eval.render_bop import validation_scene_renderer
from ..paths import require_data_path, resolve_data_path
from ..registration.pairs.bop_items import BOP_PREFIX
from ..runfolder import owned_folder, write_marker
from . import app
from .common import PresetOpt, SetOpt, load_config


@app.command("train")
def train_cmd(
    net: str = typer.Argument(..., help="Network to train: bpnet or idam."),
    data: str = typer.Option(..., "--data", help="Training data: a D.h5 from `autosynth generate`, a folder of "
                             "meshes (*.off/*.obj/*.ply/*.stl, searched recursively), a POLICY.json, or a BOP split "
                             "bop:ROOT/DATASET/SPLIT (e.g. from `autosynth render-bop --split train`; a plain path to "
                             "a split folder works too): real depth crops in the visible masks, the dataset's models, "
                             "GT poses. data:REL = the shared data folder."),
    out: Path = typer.Option(..., "--out", help="Run folder to create (best.pt, last.pt, log.csv, metrics.json, config.yaml)."),
    preset: str = PresetOpt,
    seed: int | None = typer.Option(None, "--seed", help="Run seed (default: the preset's seed)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last.pt."),
    init: Path | None = typer.Option(None, "--init", help="Fine-tune: start from the weights of this run folder's "
                                        "best.pt (or this checkpoint file), with a fresh optimizer, in a new --out; the "
                                        "checkpoint must hold the same network and registration.NET config. The "
                                        "provenance records its path and SHA-256. Not with --resume."),
    device: str | None = typer.Option(None, "--device", help="auto, cpu, cuda or cuda:N (default: the preset's)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
    sets: list[str] | None = SetOpt,
) -> None:
    """Train BPNet or IDAM on registration pairs rendered from --data.

    Synthetic objects are scaled to 0.05-0.3 m (registration.pairs.object_size); BOP
    objects keep their real size and poses (instances at least
    registration.pairs.min_visib_fract visible). The iteration budget is
    registration.train.iterations. Prints the run folder and the best validation rotation
    metrics (R@10deg = fraction of held-out pairs under 10 degrees).
    """
    from ..registration.learned.models import get_net  # lazy: loads numba, torch
    from ..registration.learned.train import train  # lazy: loads numba, torch, trimesh

    if net not in ("bpnet", "idam"):
        get_net(net)  # raises InputError listing the valid names for unknown ones

    cfg = load_config(preset, sets)
    if device is not None:
        cfg["device"] = device
    if not data.startswith(BOP_PREFIX):  # bop:... is checked by the BOP reader, with its own messages
        if data.startswith("data:"):  # "data:common_meshes" = the shared data folder
            require_data_path(data, "training data", "--data D.h5|MESH_DIR|POLICY.json")
        data = resolve_data_path(data)
        if not data.exists():
            raise InputError("training data not found (expected D.h5, a mesh folder, POLICY.json or "
                             "bop:ROOT/DATASET/SPLIT)", data)

    with owned_folder(out, "train", resume=resume):  # one writer; refused: a search run or a report
        run_seed = int(cfg.get("seed", 0) if seed is None else seed)
        if resume:
            check_resume_data(out, data, run_seed)
        try:
            run = train(net, data, cfg, out, seed=run_seed, resume=resume, progress=not quiet, init=init,
                        val_scenes=validation_scene_renderer(cfg, run_seed, progress=not quiet))
        finally:
            if out.is_dir() and any(out.iterdir()):  # what made it, for the next command given this folder
                write_marker(out, "train")
    import json

    m = json.loads((run / "metrics.json").read_text())
    b, u = m.get("best") or {}, m.get("untrained") or {}
    typer.echo(f"{run}")
    typer.echo(f"steps {m['steps']}, {m['iters_per_s'] or 0:.2f} it/s; validation R@10deg untrained "
               f"{u.get('R@10deg', float('nan')):.3f} -> best {b.get('R@10deg', float('nan')):.3f}, median rotation error "
               f"{u.get('rot_median_deg', float('nan')):.1f} -> {b.get('rot_median_deg', float('nan')):.1f} deg")


def _data_key(data) -> str:
    """``--data`` as compared on ``--resume``: an absolute path (``bop:`` kept as a prefix)."""
    import os

    text = os.fspath(data)
    if text.startswith(BOP_PREFIX):
        return BOP_PREFIX + os.path.abspath(text[len(BOP_PREFIX):]).rstrip("/")
    return os.path.abspath(text).rstrip("/")


def saved_provenance(out: Path) -> dict:
    """What a training run folder records of how it was made (``config.yaml``'s provenance
    line, else ``metrics.json``): ``data``, ``seed``, ... ({} when it records nothing)."""
    import json

    cfg = out / "config.yaml"
    if cfg.is_file():
        try:
            first = cfg.read_text().splitlines()[:1]
            if first and first[0].startswith("# "):
                prov = json.loads(first[0][2:])
                if isinstance(prov, dict):
                    return prov
        except (OSError, UnicodeDecodeError, ValueError):
            pass
    m = out / "metrics.json"
    if m.is_file():
        try:
            d = json.loads(m.read_text())
            return d if isinstance(d, dict) else {}
        except (OSError, UnicodeDecodeError, ValueError):
            return {}
    return {}


def check_resume_data(out: Path, data, seed: int) -> None:
    """``--resume`` continues weights trained on the run's data with the run's seed (the pair
    stream is a function of it): refuse another ``--data`` or ``--seed`` (``metrics.json`` and
    ``config.yaml`` would name data or a seed the weights were not trained with)."""

    prov = saved_provenance(out)
    old = prov.get("data")
    if isinstance(old, str) and _data_key(old) != _data_key(data):
        raise InputError(f"--resume: the run was trained on --data {old}, not {data}; resume with the same "
                         f"--data or train into another --out", out)
    old_seed = prov.get("seed")
    if isinstance(old_seed, int) and not isinstance(old_seed, bool) and old_seed != int(seed):
        raise InputError(f"--resume: the run was trained with --seed {old_seed}, not {seed}; resume with the same "
                         f"--seed or train into another --out", out)
