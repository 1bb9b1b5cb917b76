"""Summary of a run folder (for ``autosynth status RUN``), during or after a search."""

from __future__ import annotations

import datetime
import os
from pathlib import Path
from typing import Any

import yaml

from ..config import strict_yaml
from ..errors import InputError
from ..io import read_json
from ..runfolder import KINDS, folder_kind
from .journal import JOURNAL_NAME, read_journal


def _pid_alive(pid: Any) -> bool:
    try:
        os.kill(int(pid), 0)
    except (OSError, TypeError, ValueError):
        return False
    return True


def _ts(s: str | None) -> float | None:
    if not s:
        return None
    try:
        return datetime.datetime.fromisoformat(s).timestamp()
    except ValueError:
        return None


def summarize(run: str | os.PathLike, top: int = 5) -> dict[str, Any]:
    """Progress, best policies and ETA of the run folder ``run``.

    Returns a dict: ``state`` (running | finished | stopped), ``done``, ``total``,
    ``failed``, ``reevals``, ``best`` (list of up to ``top`` records, best first),
    ``elapsed_s`` (first start to last finish), ``rate_per_h``, ``eta_s`` (while running:
    remaining trials x seconds per trial of the current session, else of the journal's
    mean trial time / workers; None if unknown), ``strategy``, ``executor``, ``workers``, ``seed``, ``warnings``.
    """
    folder = Path(run)
    if isinstance(top, bool) or not isinstance(top, int) or top < 0:
        raise InputError(f"--top must be an integer >= 0 (how many of the best policies to list), got {top!r}")
    if folder.exists() and not folder.is_dir():
        raise InputError("not a run folder: it is a file (give the folder a search wrote, its --out)", folder)
    if not folder.is_dir():
        raise InputError("run folder not found", folder)

    kind = folder_kind(folder)
    if kind not in (None, "search"):  # a training run also has a config.yaml
        hint = f"; its search run is {folder / 'search'}" if kind == "pipeline" and (folder / "search").is_dir() else ""
        raise InputError(f"not a search run folder: it is a {KINDS.get(kind, kind)} written by `autosynth {kind}`"
                         f"{hint}", folder)
    jpath = folder / JOURNAL_NAME
    cfg_path = folder / "config.yaml"
    if not jpath.exists() and not cfg_path.exists():
        raise InputError(f"not a search run folder (no {JOURNAL_NAME} or config.yaml)", folder)
    cfg: dict[str, Any] = {}
    if cfg_path.exists():
        try:
            cfg = strict_yaml(cfg_path.read_text()) or {}
        except yaml.YAMLError as e:
            raise InputError(f"malformed run config: {e}", cfg_path) from None
    info = read_json(folder / "run.json", "run info") if (folder / "run.json").exists() else {}
    jr = read_journal(jpath)
    recs = jr.records
    s = cfg.get("search") or {}
    total = int(s.get("trials", 0) or 0)
    ind = [r for r in recs if r.get("kind") not in ("reeval", "promote")]
    ok = sorted((r for r in ind if r.get("fitness") is not None), key=lambda r: (r["fitness"], r["trial"]))
    done = len(ind)
    alive = _pid_alive(info.get("pid")) and info.get("host", None) in (None, os.uname().nodename)
    state = "finished" if total and done >= total else ("running" if alive else "stopped")
    starts = [t for t in (_ts(r.get("started")) for r in recs) if t is not None]
    ends = [t for t in (_ts(r.get("finished")) for r in recs) if t is not None]
    elapsed = (max(ends) - min(starts)) if starts and ends else None
    eta = None
    rate = None
    if elapsed and elapsed > 0 and done:
        rate = done / elapsed * 3600.0
    if state == "running" and total > done:
        # rate of the current session (a resumed run may have been stopped for a while)
        import time

        restart = _ts(info.get("created"))
        since = [r for r in ind if restart is not None and (_ts(r.get("finished")) or 0) >= restart]
        if restart is not None and since:
            per_trial = (time.time() - restart) / len(since)
        else:
            secs = [r["seconds"] for r in ind if r.get("seconds")]
            per_trial = (sum(secs) / len(secs) / max(1, int(info.get("workers") or 1))) if secs else None
        if per_trial is not None:
            eta = per_trial * (total - done)
    return {
        "state": state, "done": done, "total": total,
        "failed": sum(r.get("status") == "failed" for r in ind),
        "reevals": len(recs) - done, "best": ok[:top], "elapsed_s": elapsed, "rate_per_h": rate,
        "eta_s": eta, "strategy": s.get("strategy"), "executor": info.get("executor", s.get("executor")),
        "workers": info.get("workers", s.get("workers")), "seed": cfg.get("seed"),
        "warnings": jr.warnings,
    }
