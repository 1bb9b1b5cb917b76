"""The package's import graph: no cycles, and evaluation uses registration, never the reverse.

The graph is read from the source with `ast` (every ``import`` / ``from ... import``,
at module level or inside functions, since a lazy import is still a dependency).
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
PKG = SRC / "autosynth"


def _module_name(path: Path) -> str:
    rel = path.relative_to(SRC).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def import_graph(modules: dict[str, Path] | None = None) -> dict[str, set[str]]:
    """``{module: modules of this package it imports}`` (dotted names)."""
    modules = _modules() if modules is None else modules
    graph: dict[str, set[str]] = {}

    def resolve(name: str) -> str | None:
        # the longest prefix of ``name`` that is a module of the package
        parts = name.split(".")
        for i in range(len(parts), 0, -1):
            cand = ".".join(parts[:i])
            if cand in modules:
                return cand
        return None

    for mod, path in modules.items():
        is_pkg = path.name == "__init__.py"
        here = mod.split(".") if is_pkg else mod.split(".")[:-1]
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = here[: len(here) - (node.level - 1)]
                    stem = ".".join(base + ([node.module] if node.module else []))
                else:
                    stem = node.module or ""
                targets = [stem] + [f"{stem}.{a.name}" for a in node.names]
            for t in targets:
                r = resolve(t)
                if r is not None and r != mod:
                    deps.add(r)
        graph[mod] = deps
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle ``[a, b, ..., a]``, or None (iterative depth-first search)."""
    WHITE, GREY, BLACK = 0, 1, 2
    colour = dict.fromkeys(graph, WHITE)
    for start in sorted(graph):
        if colour[start] != WHITE:
            continue
        stack = [(start, iter(sorted(graph[start])))]
        path = [start]
        colour[start] = GREY
        while stack:
            node, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                colour[node] = BLACK
                stack.pop()
                path.pop()
            elif colour.get(nxt, BLACK) == GREY:
                return path[path.index(nxt):] + [nxt]
            elif colour.get(nxt) == WHITE:
                colour[nxt] = GREY
                stack.append((nxt, iter(sorted(graph[nxt]))))
                path.append(nxt)
    return None


def test_the_graph_is_read_correctly():
    g = import_graph()
    assert "autosynth.registration.base" in g["autosynth.registration"]  # from .base import ...
    assert "autosynth.registration.learned.models" in g["autosynth.registration.learned.bpnet"]  # from . import models
    assert "autosynth.errors" in g["autosynth.registration.learned.bpnet"]  # from ...errors import
    assert "autosynth.registration.base" in g["autosynth.eval.estimates"]  # a lazy import inside a function


def test_find_cycle_finds_a_planted_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_registration_does_not_import_eval():
    g = import_graph()
    bad = sorted(f"{m} -> {d}" for m, deps in g.items() if m.startswith("autosynth.registration")
                 for d in deps if d.startswith("autosynth.eval"))
    assert not bad, "evaluation uses registration, not the reverse: " + "; ".join(bad)


def reachable(graph: dict[str, set[str]], start: str) -> dict[str, str]:
    """Every module reachable from ``start``, each with the module it was reached from."""
    seen, todo = {start: ""}, [start]
    while todo:
        m = todo.pop()
        for d in sorted(graph.get(m, ())):
            if d not in seen:
                seen[d] = m
                todo.append(d)
    return seen


def test_registration_does_not_reach_eval_through_other_modules():
    """Not even through the BOP reader (which training uses) or any other shared module."""
    g = import_graph()
    for m in sorted(x for x in g if x.startswith("autosynth.registration")):
        via = reachable(g, m)
        bad = sorted(d for d in via if d.startswith("autosynth.eval"))
        assert not bad, f"{m} reaches {bad[0]} via {via[bad[0]]}"


def test_reachability_sees_an_indirect_import():
    g = {"a": {"b"}, "b": {"c"}, "c": set()}
    assert reachable(g, "a") == {"a": "", "b": "a", "c": "b"}


# ----------------------------------------------------------------------------- layer rules
GEOMETRY = sorted(m for m in _modules() if m == "autosynth.geometry" or m.startswith("autosynth.geometry."))
#: the search core: it decides what to evaluate and records it (docs/search.md); the
#: runner, executors and plots around it may use heavy libraries, the core may not
SEARCH_CORE = ["autosynth.search.evolution", "autosynth.search.strategies", "autosynth.search.journal",
               "autosynth.policy"]


def _first_importer(modules: list[str], banned: tuple[str, ...]) -> dict[str, list[str]]:
    """Import ``modules`` one by one in a fresh interpreter; for each banned library that
    ends up in ``sys.modules``, the module whose import brought it in, and the rest."""
    import json
    import os
    import subprocess
    import sys

    code = (
        "import importlib, json, sys\n"
        f"banned = {list(banned)!r}\n"
        "seen = {b: [] for b in banned}\n"
        f"for m in {modules!r}:\n"
        "    importlib.import_module(m)\n"
        "    for b in banned:\n"
        "        if b in sys.modules and not seen[b]:\n"
        "            seen[b].append(m)\n"
        "print(json.dumps(seen))\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def _imports_in_source(module: str, banned: tuple[str, ...]) -> list[str]:
    """``import X`` / ``from X ...`` statements of a banned library anywhere in the module's
    source (module level or inside a function: a lazy import still runs when called)."""
    path = _modules()[module]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                 else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
        found += [f"{module}:{node.lineno} imports {n}" for n in names if n.split(".")[0] in banned]
    return found


def test_geometry_imports_no_torch():
    assert "autosynth.geometry.rotations" in GEOMETRY and len(GEOMETRY) >= 8  # the list is read, not empty
    loaded = _first_importer(GEOMETRY, ("torch",))
    assert not loaded["torch"], f"importing {loaded['torch'][0]} loads torch; geometry/ must not"
    bad = [s for m in GEOMETRY for s in _imports_in_source(m, ("torch",))]
    assert not bad, "; ".join(bad)


def test_search_core_imports_neither_torch_nor_ray():
    assert all(m in _modules() for m in SEARCH_CORE)
    loaded = _first_importer(SEARCH_CORE, ("torch", "ray"))
    for lib, by in loaded.items():
        assert not by, f"importing {by[0]} loads {lib}; the search core must not"
    bad = [s for m in SEARCH_CORE for s in _imports_in_source(m, ("torch", "ray"))]
    assert not bad, "; ".join(bad)


def test_the_layer_check_sees_a_module_that_loads_torch():
    """The subprocess check itself: a module known to load torch is reported as the culprit."""
    loaded = _first_importer(["autosynth.errors", "autosynth.nn.chamfer"], ("torch",))
    assert loaded["torch"] == ["autosynth.nn.chamfer"]


#: most lines a module of the package has without saying why at its top
LONG = 600


def test_a_long_module_says_why_it_is_long():
    long = {m: len(p.read_text().splitlines()) for m, p in _modules().items() if len(p.read_text().splitlines()) > LONG}
    bad = [f"{m} ({n} lines)" for m, n in long.items()
           if not any(line.startswith("# long because:") for line in _modules()[m].read_text().splitlines()[:3])]
    assert not bad, "over 600 lines without a '# long because:' line at the top: " + ", ".join(bad)


def _calls_in_source(attr: str) -> list[str]:
    """``module:line`` of every call of ``<something>.attr(...)`` in the package."""
    out = []
    for m, p in _modules().items():
        for node in ast.walk(ast.parse(p.read_text(), str(p))):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == attr:
                out.append(f"{m}:{node.lineno}")
    return out


def test_the_search_space_file_is_parsed_in_one_place():
    """Every reader of ``synth.space`` goes through `autosynth.policy.load_space`."""
    calls = _calls_in_source("from_yaml")
    assert calls and all(c.startswith("autosynth.policy:") for c in calls), calls
    assert len(calls) == 1, calls


def test_a_fitness_trial_reads_its_config_in_one_place():
    """Past `autosynth.fitness.settings.read_settings` no module of the trial indexes the raw
    config: the trial modules take the typed settings."""
    for m in ("autosynth.fitness.trial", "autosynth.fitness.registration", "autosynth.fitness.scoring",
              "autosynth.fitness.training", "autosynth.fitness.checkpoints"):
        tree = ast.parse(_modules()[m].read_text())
        reads = [n.lineno for n in ast.walk(tree)
                 if (isinstance(n, ast.Subscript) and isinstance(n.value, ast.Name) and n.value.id == "config")
                 or (isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id == "config")]
        assert not reads, f"{m} reads the raw config at lines {reads}"


# ----------------------------------------------------------------------------- one home per shared op
def test_idam_does_not_import_bpnet():
    """IDAM's kNN graph and descriptors are shared ops (`nn.knn`, `descriptors`), not BPNet's."""
    g = import_graph()
    assert "autosynth.registration.learned.bpnet" not in g["autosynth.registration.learned.idam"]
    assert "autosynth.nn.knn" in g["autosynth.registration.learned.idam"]


def test_fpfh_has_one_implementation_module():
    """Only `autosynth.geometry.fpfh` calls Open3D's FPFH or estimates normals through Open3D for
    it; nobody chooses the implementation through a module global."""
    mods = _modules()
    calls = sorted(m for m, p in mods.items() if "compute_fpfh_feature(" in p.read_text() and m != "autosynth.geometry.fpfh")
    assert not calls, f"FPFH computed outside autosynth.geometry.fpfh: {calls}"
    globals_ = sorted(m for m, p in mods.items() if "FPFH_IMPL" in p.read_text())
    assert not globals_, f"an FPFH implementation chosen by a module global in {globals_}"


def test_compiled_kernels_have_one_home():
    """The compiled loops are imported from `nn.compiled` only, and the old module is gone."""
    mods = _modules()
    assert "autosynth.nn._kernels" not in mods
    for m in ("autosynth.nn.compiled.check", "autosynth.nn.compiled.search", "autosynth.nn.compiled.layers",
              "autosynth.nn.compiled.ops"):
        assert m in mods
    g = import_graph()
    users = sorted(m for m, deps in g.items() if "autosynth.nn.compiled.layers" in deps)
    assert users == ["autosynth.nn.compiled.ops"], users
