"""The two results pages: docs/results.md (the current answers) and docs/results_log.md (the
dated log), and how the experiment scripts find the section they rewrite
(`experiments/_common.write_section`)."""

from __future__ import annotations

import json
import re
import sys

import pytest

from autosynth.paths import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "experiments"))
import _common  # noqa: E402

DOCS = REPO_ROOT / "docs"
MARKER = re.compile(r"<!-- (/?)([A-Za-z0-9_.-]+) -->")
#: the sections the experiment scripts write under their default keys
SCRIPT_KEYS = ("cost", "table4", "table5", "table6", "table7", "table7-it1000", "ladder", "idam_basin",
               "table4_fitness", "table4_known", "table4_fresh", "table6_cpu", "table6_scales", "learned_metric",
               "recipe_cpu", "fpfh_scales", "fpfh_scales_paired", "fpfh_scales_replicate")


def _keys(text: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for close, key in MARKER.findall(text):
        out.setdefault(key, []).append(close)
    return out


def test_write_section_rewrites_the_page_that_holds_the_markers_and_appends_new_keys_to_the_log(tmp_path, monkeypatch):
    page, log = tmp_path / "results.md", tmp_path / "results_log.md"
    page.write_text("# Results\n\nkept\n<!-- a -->\nold a\n<!-- /a -->\ntail\n")
    log.write_text("# Log\n\n<!-- b -->\nold b\n<!-- /b -->\nafter b\n")
    monkeypatch.setattr(_common, "RESULTS_MD", page)
    assert _common.results_log() == log
    assert _common.write_section("a", "new a") == page
    assert _common.write_section("b", "new b") == log
    assert _common.write_section("c", "new c") == log
    assert page.read_text() == "# Results\n\nkept\n<!-- a -->\nnew a\n<!-- /a -->\ntail\n"
    assert log.read_text() == "# Log\n\n<!-- b -->\nnew b\n<!-- /b -->\nafter b\n\n<!-- c -->\nnew c\n<!-- /c -->\n"
    assert _common.section_page("c") == log  # a rerun now finds it there


def test_the_shipped_pages_hold_each_script_section_once_between_balanced_markers():
    pages = {p.name: p.read_text() for p in (DOCS / "results.md", DOCS / "results_log.md")}
    seen: dict[str, str] = {}
    for name, text in pages.items():
        for key, marks in _keys(text).items():
            assert marks == ["", "/"], f"{name}: markers of {key!r} are not one open and one close: {marks}"
            assert text.index(f"<!-- {key} -->") < text.index(f"<!-- /{key} -->"), f"{name}: {key} closes before it opens"
            assert key not in seen, f"{key!r} is on both {seen.get(key)} and {name}"
            seen[key] = name
    for key in SCRIPT_KEYS:
        assert key in seen, f"no page holds the markers of {key!r}: a rerun of its script would append a duplicate"
        assert _common.section_page(key).name == seen[key]


def test_the_results_page_is_short_and_every_result_file_it_cites_exists():
    text = (DOCS / "results.md").read_text()
    assert len(text.splitlines()) < 600
    cited = set(re.findall(r"(?:benchmarks|experiments)/results/[\w.-]+\.json", text))
    bare = set(re.findall(r"`([\w.-]+\.json)`", text)) - {p.rsplit("/", 1)[-1] for p in cited}
    for name in bare:  # a JSON named without its folder: one of the two results folders holds it
        hits = [d for d in ("benchmarks/results", "experiments/results") if (REPO_ROOT / d / name).is_file()]
        if hits:
            cited.add(f"{hits[0]}/{name}")
        else:
            assert name in ("pipeline.json", "summary.json"), f"results.md cites {name}, which no results folder holds"
    assert cited
    for rel in sorted(cited):
        path = REPO_ROOT / rel
        assert path.is_file(), f"results.md cites {rel}, which does not exist"
        if rel.startswith("benchmarks/"):
            doc = json.loads(path.read_text())
            assert "machine_limit" in doc, f"{rel} carries no matmul reference (machine_limit)"


@pytest.mark.parametrize("page", ["results.md", "results_log.md"])
def test_links_between_the_results_pages_point_at_headings_that_exist(page):
    text = (DOCS / page).read_text()
    for target, anchor in re.findall(r"\]\((results(?:_log)?\.md)#([^)]+)\)", text):
        headings = (DOCS / target).read_text()
        slugs = {re.sub(r"[^\w\- ]", "", h.strip().lower().replace("`", "")).replace(" ", "-")
                 for h in re.findall(r"^#+ (.+)$", headings, flags=re.M)}
        assert anchor in slugs, f"{page}: link to {target}#{anchor} has no heading"
