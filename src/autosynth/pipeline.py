"""The whole method end to end: search -> D_syn(P*) -> BPNet/IDAM -> BOP evaluation -> report.

Each stage writes its outputs into the run folder and then a marker
``stages/<stage>.json`` (atomically, last), so a rerun skips finished stages and a
killed run resumed with ``--resume`` continues where it stopped: the search resumes
from its journal, training from its last checkpoint, everything else is redone only
if its marker is missing. A run folder remembers the configuration it was made with
(``pipeline.json``); reusing it with another configuration is refused unless
``--force`` (which removes what a pipeline wrote there, `PIPELINE_ENTRIES`, and refuses a
folder no pipeline made).

Run folder layout::

    RUN/pipeline.json            configuration, target, options, provenance
    RUN/search/                  search run (journal.jsonl, best_policy.json, search.png, ...)
    RUN/best_policy.json         the searched policy P* (``policy``, ``fitness``)
    RUN/policies/<set>.json      policies of the training sets (searched, random, full-range)
    RUN/data/<set>.h5            D_syn of each policy set (meshes rebuilt from stored specs)
    RUN/models/<net>-<set>/      one training run per network and training set
    RUN/bop/<dataset>/           BOP-format scenes rendered from real object models (default)
    RUN/eval/<dataset>/          evaluation report (summary.json, tables, CSVs, plots)
    RUN/figures/                 galleries used by the report
    RUN/report.md                the tables in the paper's layout, figures, provenance
    RUN/stages/<stage>.json      completion markers with timings
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from . import io as aio
from . import seeding
from .bop import check_bop_root
from .config import config_hash, diff_configs
from .errors import InputError
from .eval.evaluate import evaluate
from .eval.render_bop import scene_kwargs, validation_scene_renderer, write_scenes
from .geometry.meshio import load_object
from .labels import network_name
from .paths import resolve_data_path
from .pipeline_summary import write_report
from .policy import Policy, space_from_config
from .registration.learned.train import train
from .runfolder import KINDS, MARKER, RunLock, folder_kind, write_marker
from .search.driver import run_search
from .synth import generate_dataset, write_generated
from .target import check_target
from .viz import gallery

NETS = ("bpnet", "idam")
SETS = ("searched", "random", "full-range", "designed")

#: rough share of the run's wall time taken by each stage (for the ETA of the stage bar)
_STAGE_WEIGHTS = {"search": 4.0, "data": 0.3, "train": 6.0, "bop": 0.5, "evaluate": 2.0, "report": 0.2}


@dataclasses.dataclass
class PipelineOptions:
    """What the command line decides beyond the preset.

    Attributes:
        target: the real object the search adapts to (mesh or point cloud file).
        out: run folder.
        bop_root / dataset: a real BOP dataset to evaluate on (``ROOT/DATASET``); when
            None, scenes are rendered from the real object models in the shared data.
        ablations: also train on the no-feedback random policy, the full-range policy and
            the designed mesh set (paper Tables 1-3 "MN40" rows and Table 6).
        designed: folder of meshes standing in for ModelNet40 (the designed dataset).
        resume: continue a run folder made with the same configuration.
        force: clear a run folder holding another run's results.
    """

    target: Path
    out: Path
    bop_root: Path | None = None
    dataset: str | None = None
    split: str = "test"
    ablations: bool = False
    designed: Path | None = None
    resume: bool = False
    force: bool = False


def _identity(cfg: dict[str, Any], opts: PipelineOptions) -> dict[str, Any]:
    return {
        "config": cfg,
        "target": str(Path(opts.target).resolve()),
        "bop_root": None if opts.bop_root is None else str(Path(opts.bop_root).resolve()),
        "dataset": opts.dataset,
        "split": opts.split,
        "ablations": bool(opts.ablations),
        "designed": None if opts.designed is None else str(Path(opts.designed).resolve()),
    }


def prepare_run_folder(cfg: dict[str, Any], opts: PipelineOptions) -> dict[str, Any]:
    """Create or validate ``opts.out``; returns the identity recorded in ``pipeline.json``.

    A folder holding another run's results is refused unless ``resume`` (same
    configuration) or ``force`` (cleared first). Enabling ablations on a finished run
    with otherwise identical settings is allowed with ``resume``: the extra stages run.
    """
    out = Path(opts.out)
    ident = _identity(cfg, opts)
    meta_path = out / "pipeline.json"
    if out.exists() and not out.is_dir():
        raise InputError("output path exists and is not a folder", out)

    if out.is_dir() and any(out.iterdir()):
        kind = folder_kind(out)
        if opts.force and kind is None:  # --force clears what autosynth wrote, never a folder it did not make
            rest = sorted(p.name for p in out.iterdir())
            shown = ", ".join(rest[:5]) + (", ..." if len(rest) > 5 else "")
            raise InputError(f"--out folder was not made by autosynth pipeline (it holds {shown}); --force clears "
                             "only a pipeline run folder and never deletes other files: choose another --out", out)
        if kind not in (None, "pipeline"):  # --force clears pipeline runs only, never a search or a training
            raise InputError(f"output folder is a {KINDS.get(kind, kind)} written by `autosynth {kind}`, not a "
                             "pipeline run; choose another --out", out)
        if opts.force:
            clear_pipeline_folder(out)
        elif not meta_path.exists():
            raise InputError(
                "output folder is not empty and holds no autosynth pipeline run; choose another --out"
                + (" or pass --force to clear it" if kind == "pipeline" else " (--force clears only a folder "
                   "autosynth pipeline made)"),
                out,
            )
        else:
            old = aio.read_json(meta_path, "pipeline run file")
            old_ident = old.get("identity", {})
            cmp_old = dict(old_ident, ablations=None)
            cmp_new = dict(ident, ablations=None)
            if not opts.resume:
                raise InputError(
                    "output folder holds another pipeline run; pass --resume to continue it "
                    "or --force to start over",
                    out,
                )
            if config_hash(cmp_old) != config_hash(cmp_new):
                diff = "\n  ".join(diff_configs(cmp_old, cmp_new)) or "(options differ)"
                raise InputError(
                    f"cannot resume: the run was made with a different configuration:\n  {diff}\n"
                    "use another --out, or --force to start over",
                    out,
                )
            if old_ident.get("ablations") and not opts.ablations:
                ident["ablations"] = True  # never forget stages an earlier run asked for
    out.mkdir(parents=True, exist_ok=True)
    if not (out / MARKER).exists():
        write_marker(out, "pipeline")
    aio.write_json(meta_path, {"identity": ident, "config_hash": config_hash(ident), "provenance": aio.provenance()})
    return ident


#: what a pipeline writes at the top of its run folder (the layout above): all `--force` removes
PIPELINE_ENTRIES = ("pipeline.json", "search", "best_policy.json", "policies", "data", "models", "bop", "eval",
                    "figures", "report.md", "stages", MARKER)


def clear_pipeline_folder(out: Path) -> list[str]:
    """Remove what a pipeline wrote in ``out`` (`PIPELINE_ENTRIES`, and the hidden temporary
    files and folders of its atomic writers, ``.NAME.*``), nothing else: a file the user put
    in the folder stays. Returns the names removed."""
    removed = []
    for p in sorted(out.iterdir()):
        ours = p.name in PIPELINE_ENTRIES or any(p.name.startswith(f".{e}.") for e in PIPELINE_ENTRIES)
        if not ours:
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
        removed.append(p.name)
    return removed


class Stages:
    """Completion markers: ``done(name)`` / ``mark(name, **info)`` / ``info(name)``."""

    def __init__(self, out: Path):
        self.dir = Path(out) / "stages"
        self.dir.mkdir(parents=True, exist_ok=True)

    def path(self, name: str) -> Path:
        return self.dir / f"{name}.json"

    def done(self, name: str) -> bool:
        return self.path(name).exists()

    def info(self, name: str) -> dict[str, Any]:
        return aio.read_json(self.path(name), "stage marker")

    def mark(self, name: str, **info: Any) -> None:
        aio.write_json(self.path(name), {"stage": name, **info, "provenance": aio.provenance()})


def _hms(seconds: float) -> str:
    m, sec = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


def training_sets(ablations: bool) -> list[str]:
    return list(SETS) if ablations else ["searched"]


def run_pipeline(
    cfg: dict[str, Any],
    opts: PipelineOptions,
    log: Callable[[str], None] = print,
) -> Path:
    """Run (or resume) every stage; returns the path of ``report.md``."""

    target = Path(opts.target)
    if not target.exists():
        raise InputError("target object not found", target)
    # load once up front: a target that does not load fails before any work is done

    load_object(target)

    check_target(target)  # a flat or collinear target would fail every search trial
    if opts.bop_root is not None:

        check_bop_root(Path(opts.bop_root), opts.dataset or "", opts.split)
    designed = Path(opts.designed) if opts.designed else resolve_data_path(cfg["pipeline"]["designed"])
    if opts.ablations and not designed.is_dir():
        raise InputError("designed mesh folder not found", designed)
    opts = dataclasses.replace(opts, designed=designed)


    # one writer at a time; a lock left by a killed pipeline is taken over by --resume (and
    # the locks of its stages' folders with it: they are below this one)
    with RunLock(opts.out, "pipeline", takeover=opts.resume):
        return _run_stages(cfg, opts, log)


def _run_stages(cfg: dict[str, Any], opts: PipelineOptions, log: Callable[[str], None]) -> Path:
    """`run_pipeline` once the run folder is locked."""
    ident = prepare_run_folder(cfg, opts)
    opts = dataclasses.replace(opts, ablations=ident["ablations"])
    out = Path(opts.out)
    stages = Stages(out)
    sets = training_sets(opts.ablations)
    plan = ["search", "data", "train", "bop", "evaluate", "report"]
    total = sum(_STAGE_WEIGHTS[s] for s in plan)

    t_run = time.perf_counter()
    done_w = 0.0
    for i, name in enumerate(plan, 1):
        elapsed = time.perf_counter() - t_run
        eta = "" if done_w == 0 else f", eta {_hms(elapsed * (total - done_w) / done_w)}"
        log(f"[{i}/{len(plan)}] {name} (elapsed {_hms(elapsed)}{eta})")
        # search and bop have one marker each; the other stages check per-item markers
        if name not in ("search", "bop") or not stages.done(name):
            t0 = time.perf_counter()
            _STAGE_FUNCS[name](cfg, opts, out, stages, sets, log)
            log(f"stage {name}: {time.perf_counter() - t0:.1f} s")
        else:
            log(f"stage {name}: cached")
        done_w += _STAGE_WEIGHTS[name]
    log(f"pipeline finished in {time.perf_counter() - t_run:.1f} s: {out / 'report.md'}")
    return out / "report.md"


# --------------------------------------------------------------------------- stages


def _stage_search(cfg, opts, out, stages, sets, log) -> None:

    search_dir = out / "search"
    t0 = time.perf_counter()
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("  search"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                  TimeElapsedColumn()) as bar:
        task = bar.add_task("search", total=int(cfg["search"]["trials"]), info="")

        def on_progress(p: dict[str, Any]) -> None:
            best = p.get("best")
            eta = p.get("eta_s")
            info = (f"best {best:.3f}" if isinstance(best, (int, float)) else "") + (
                f"  eta {_hms(eta)}" if isinstance(eta, (int, float)) else "")
            bar.update(task, completed=int(p.get("done", 0)), total=int(p.get("total", 0)) or None, info=info)

        res = run_search(cfg, target=opts.target, out=search_dir, strategy="evolution",
                         resume=(search_dir / "journal.jsonl").exists(), progress=on_progress)
    for w in res.warnings:
        log(f"  warning: {w}")
    best = aio.read_json(search_dir / "best_policy.json", "best policy")
    aio.write_json(out / "best_policy.json", best)
    stages.mark("search", best=best, seconds=time.perf_counter() - t0)


def _policy_for(set_name: str, out: Path, cfg: dict[str, Any]):

    if set_name == "searched":
        return Policy.from_dict(aio.read_json(out / "best_policy.json", "best policy")["policy"])
    if set_name == "full-range":
        return Policy.full_range()
    if set_name == "random":  # no-feedback: one uniformly random policy from the run seed
        return Policy.random(seeding.rng(int(cfg["seed"]), "no-feedback"))
    raise ValueError(set_name)


def _stage_data(cfg, opts, out, stages, sets, log) -> None:

    space = space_from_config(cfg)
    for s in sets:
        key = f"data-{s}"
        if s == "designed" or stages.done(key):
            continue
        t0 = time.perf_counter()
        pol = _policy_for(s, out, cfg)
        pol.save(out / "policies" / f"{s}.json")
        n = int(cfg["registration"]["train"]["num_shapes"])
        seed = seeding.derive_int(int(cfg["seed"]), "data", s) % (2**31)
        data = generate_dataset(
            pol, n, int(cfg["synth"]["points"]), seed,
            workers=int(cfg["synth"]["workers"]), space=space, union=cfg["synth"]["union"], progress=True,
        )
        write_generated(out / "data" / f"{s}.h5", data, pol, seed, config=cfg, space=space, union=cfg["synth"]["union"])
        gallery(data.points[:16], out / "figures" / f"gallery-{s}.png", title=f"D_syn({s}): {pol}")
        stages.mark(key, policy=pol.to_dict(), seed=seed, num_shapes=n, seconds=time.perf_counter() - t0)
        log(f"  dataset {s}: {n} shapes, policy {pol}")


def _stage_train(cfg, opts, out, stages, sets, log) -> None:

    for s in sets:
        data = opts.designed if s == "designed" else out / "data" / f"{s}.h5"
        for net in NETS:
            key = f"train-{net}-{s}"
            if stages.done(key):
                continue
            run_dir = out / "models" / f"{net}-{s}"
            seed = seeding.derive_int(int(cfg["seed"]), "train", net) % (2**31)  # same init for every set
            log(f"  training {net} on {s}")
            t0 = time.perf_counter()
            resume = (run_dir / "last.pt").exists()
            if run_dir.exists() and not resume:  # killed before its first checkpoint
                shutil.rmtree(run_dir)
            train(net, data, cfg, run_dir, seed=seed, resume=resume,
                  val_scenes=validation_scene_renderer(cfg, seed, progress=False))
            stages.mark(key, run=str(run_dir), data=str(data), seconds=time.perf_counter() - t0)


def _bop_datasets(cfg, opts, out) -> list[tuple[Path, str]]:
    """(root, dataset) pairs to evaluate on."""
    if opts.bop_root is not None:
        return [(Path(opts.bop_root), opts.dataset)]
    return [(out / "bop", name) for name in cfg["pipeline"]["render"]]


def _stage_bop(cfg, opts, out, stages, sets, log) -> None:
    if opts.bop_root is not None:
        stages.mark("bop", root=str(opts.bop_root), datasets=[opts.dataset])
        return

    r = cfg["eval"]["render"]
    t0 = time.perf_counter()
    for name, models in cfg["pipeline"]["render"].items():
        seed = seeding.derive_int(int(cfg["seed"]), "bop", name) % (2**31)
        write_scenes(
            out / "bop",
            name,
            resolve_data_path(models),
            num_scenes=int(r["scenes"]),
            images_per_scene=int(r["images_per_scene"]),
            seed=seed,
            overwrite=True,  # a run killed mid-way left no marker: render again
            **scene_kwargs(cfg, name),
        )
        log(f"  rendered BOP scenes {name} from {models}")
    stages.mark("bop", root=str(out / "bop"), datasets=list(cfg["pipeline"]["render"]), seconds=time.perf_counter() - t0)


#: the paper's names of the training sets in row labels (BPNet-AutoSynth, IDAM-MN40 there)
SET_LABELS = {"searched": "AutoSynth", "random": "no-feedback", "full-range": "full-range", "designed": "designed"}


def network_of(cfg, out: Path, net: str, set_name: str) -> str:
    """The short name of the network in ``RUN/models/NET-SET`` (`autosynth.labels.network_name`):
    read from its checkpoint (what ran), or, before it is trained, from ``cfg``'s section."""
    from .registration.learned.describe import describe_spec

    desc = describe_spec(f"{net}:{out / 'models' / f'{net}-{set_name}'}")
    if desc is not None:
        return desc["name"]
    return network_name(net, (cfg.get("registration") or {}).get(net))


def method_specs(cfg, out: Path, sets: list[str]) -> dict[str, str]:
    """Display name -> method spec for every evaluated method, in the report's row order.

    A network's row is ``NETWORK-SET`` (``BPNet-AutoSynth``, ``FPFH-metric-AutoSynth``,
    ``IDAM(FPFH)-AutoSynth``): the network its run folder holds, the paper's name of its
    training set."""
    specs = {m: m for m in cfg["pipeline"]["classical"]}
    for net in ("idam", "bpnet"):
        for s in reversed(sets):
            specs[f"{network_of(cfg, out, net, s)}-{SET_LABELS[s]}"] = f"{net}:{out / 'models' / f'{net}-{s}'}"
    return specs


def _stage_evaluate(cfg, opts, out, stages, sets, log) -> None:

    specs = method_specs(cfg, out, sets)
    for root, name in _bop_datasets(cfg, opts, out):
        key = f"evaluate-{name}-" + config_hash(specs)
        if stages.done(key):
            continue
        t0 = time.perf_counter()
        evaluate(
            methods=list(specs.values()),
            bop_root=root,
            dataset=name,
            split=opts.split,
            out=out / "eval" / name,
            max_instances=cfg["eval"]["max_instances"] or None,
            config=cfg,
            progress=True,
        )
        stages.mark(key, dataset=name, methods=specs, seconds=time.perf_counter() - t0)


def _stage_report(cfg, opts, out, stages, sets, log) -> None:

    write_report(cfg, opts, out, sets, method_specs(cfg, out, sets), _bop_datasets(cfg, opts, out))
    stages.mark("report")


_STAGE_FUNCS = {
    "search": _stage_search,
    "data": _stage_data,
    "train": _stage_train,
    "bop": _stage_bop,
    "evaluate": _stage_evaluate,
    "report": _stage_report,
}
