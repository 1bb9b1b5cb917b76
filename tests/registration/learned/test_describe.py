"""Reports name what ran (issue 41): learned rows by the network their checkpoint holds, not by
the evaluating preset; fitness definitions by readable labels; a code version that follows the
code; IDAM rows with their caveat and the paper's numbers."""

import csv
import json
import re

import pytest
import trimesh

from autosynth import io as aio
from autosynth.config import load_preset
from autosynth.eval.evaluate import evaluate
from autosynth.eval.report import table_text
from autosynth.labels import FITNESS_LABELS, fitness_label, idam_caveat, network_name
from autosynth.pipeline import method_specs
from autosynth.registration.learned.describe import describe_run
from autosynth.registration.learned.train import train
from autosynth.registration.pairs.meshes import normalise_mesh


def test_fitness_labels_name_every_score_and_fall_back_to_the_raw_value():
    for score in ("target", "relative", "holdout", "registration"):
        assert fitness_label(score) == f"{FITNESS_LABELS[score]} (fitness.score: {score})"
    assert "paper" in fitness_label("target") and "held-out" in fitness_label("relative")
    assert "target-free" in fitness_label("holdout") and "eq. 1" in fitness_label("registration")
    assert fitness_label("something_new") == "something_new"


def test_network_names_keep_bpnet_for_its_own_network():
    assert network_name("bpnet", {"learned": "dgcnn"}) == "BPNet"
    assert network_name("bpnet", {}) == "BPNet"  # a checkpoint from before `learned` existed: dgcnn
    assert network_name("bpnet", {"learned": "fpfh_metric"}) == "FPFH-metric"
    assert network_name("bpnet", {"learned": "metric_dgcnn"}) == "FPFH-metric+BPNet"
    assert network_name("idam", {"features": "gnn"}) == "IDAM"
    assert network_name("idam", {"features": "fpfh"}) == "IDAM(FPFH)"
    for p in ("quick", "cpu"):  # what these presets train: the metric, and IDAM on FPFH
        cfg = load_preset(p)["registration"]
        assert (network_name("bpnet", cfg["bpnet"]), network_name("idam", cfg["idam"])) == ("FPFH-metric", "IDAM(FPFH)")
    cfg = load_preset("paper")["registration"]
    assert (network_name("bpnet", cfg["bpnet"]), network_name("idam", cfg["idam"])) == ("BPNet", "IDAM")


def test_code_version_is_the_commit_of_the_checkout():
    v = aio.code_version()
    assert re.fullmatch(r"[0-9a-f]{7,40}(\+dirty)?|\d+\.\d+\.\d+.*", v), v
    assert aio.provenance()["code_version"] == v


def test_idam_caveat_quotes_the_papers_numbers():
    assert "R@5deg 0.40, AR 0.474 on TUD-L, Table 1" in idam_caveat("tudl")
    assert "R@5deg 0.14, AR 0.303 on LM-O, Table 3" in idam_caveat("lmo")
    both = idam_caveat("other")
    assert "TUD-L" in both and "LM-O" in both and "local method" in both
    md, _ = table_text({"idam-x": _row(), "icp": _row()}, "tudl/test", {"idam-x": "IDAM(FPFH)"})
    assert "| idam-x (IDAM(FPFH)) |" in md and idam_caveat("tudl") in md
    md, _ = table_text({"icp": _row()}, "tudl/test", {})
    assert "local method" not in md


def _row():
    from autosynth.eval.score import SUMMARY_KEYS

    return {**dict.fromkeys(SUMMARY_KEYS, 0.5), "n": 2, "seconds_per_instance": 0.1}


def _meshes():
    return [normalise_mesh(trimesh.creation.box(extents=(1.0, 0.6, 0.3))), normalise_mesh(trimesh.creation.cone(0.5, 1.0)),
            normalise_mesh(trimesh.creation.cylinder(0.3, 1.0, sections=16))]


@pytest.fixture(scope="module")
def metric_pipeline(tmp_path_factory):
    """A pipeline-like run folder whose bpnet run is an fpfh_metric (trained under `smoke` with
    the metric), evaluated under the plain `smoke` preset, whose own bpnet is `learned: dgcnn`."""
    out = tmp_path_factory.mktemp("labels") / "run"
    sets = ["registration.train.iterations=2", "registration.train.val_every=2", "registration.train.checkpoint_every=2",
            "registration.train.val_pairs=2", "threads=1", "device=cpu", "registration.bpnet.features=fpfh_dense",
            "registration.bpnet.learned=fpfh_metric", "fitness.score=relative"]
    train("bpnet", "shapes", load_preset("smoke", sets), out / "models" / "bpnet-searched", seed=0, progress=False,
          meshes=_meshes())
    return out


def test_labels_come_from_the_checkpoint_not_the_evaluating_preset(metric_pipeline, bop_scenes):
    smoke = load_preset("smoke", ["device=cpu", "eval.workers=1"])
    assert smoke["registration"]["bpnet"]["learned"] == "dgcnn"
    d = describe_run(metric_pipeline / "models" / "bpnet-searched")
    assert d["name"] == "FPFH-metric" and d["learned"] == "fpfh_metric" and 0 < d["parameters"] < 10_000
    assert (d["preset"], d["fitness"]) == ("smoke", "relative") and "relative" in d["fitness_label"]
    specs = method_specs(smoke, metric_pipeline, ["searched"])
    spec = f"bpnet:{metric_pipeline / 'models' / 'bpnet-searched'}"
    assert specs["FPFH-metric-AutoSynth"] == spec and "BPNet-AutoSynth" not in specs
    assert specs["IDAM-AutoSynth"].startswith("idam:")  # not trained yet: named from the preset (gnn)
    # `evaluate --method bpnet:RUN` still takes the run; its report names the network
    rep = metric_pipeline / "eval"
    s = evaluate(["icp", spec], bop_scenes, "lmo", out=rep, max_instances=1, config=smoke)
    assert s[spec]["label"] == "bpnet-searched" and s[spec]["network"]["name"] == "FPFH-metric"
    assert s[spec]["network"]["parameters"] == d["parameters"] and "network" not in s["icp"]
    assert s[spec]["provenance"]["code_version"] == aio.code_version()
    assert s[spec]["provenance"]["preset"] == "smoke" and s[spec]["provenance"]["fitness"] == "target"
    assert s[spec]["provenance"]["fitness_label"] == fitness_label("target")
    meta = json.loads((rep / "report.json").read_text())
    assert meta["networks"][spec]["learned"] == "fpfh_metric" and list(meta["networks"]) == [spec]
    assert "| bpnet-searched (FPFH-metric) |" in (rep / "table.md").read_text()
    with open(rep / "table.csv") as fh:
        rows = {r["method"]: r for r in csv.DictReader(fh)}
    assert rows["bpnet-searched"]["network"] == "FPFH-metric" and rows["icp"]["network"] == ""
    assert (rep / "results" / "bpnet-searched_lmo-test.csv").is_file()  # result file names keep the label
