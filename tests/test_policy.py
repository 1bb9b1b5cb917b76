"""Policy and search space: the table, validation, JSON round trip, search moves."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autosynth.errors import InputError
from autosynth.policy import OPS, Policy, SearchSpace, as_policy
from autosynth.seeding import rng


def test_ops_canonical_order_and_size():
    assert OPS == ("rotation", "translation", "scale", "shear_x", "shear_y", "shear_z",
                   "stretch_x", "stretch_y", "stretch_z", "num_primitives", "truncation")
    assert SearchSpace().size == 9 ** 11 == 31_381_059_609


def test_default_table_matches_design():
    sp = SearchSpace.default()
    for l in range(9):
        assert sp.magnitude("rotation", l) == pytest.approx(l * math.pi / 8)
        assert sp.magnitude("translation", l) == pytest.approx(0.1 * l)
        assert sp.magnitude("scale", l) == pytest.approx(0.1 * l)
        for a in "xyz":
            assert sp.magnitude(f"shear_{a}", l) == pytest.approx(0.1 * l)
            assert sp.magnitude(f"stretch_{a}", l) == pytest.approx(0.125 * l)
        assert sp.magnitude("num_primitives", l) == l + 1
        assert sp.magnitude("truncation", l) == pytest.approx(l / 8)
    assert len(sp.primitives) == 9


@pytest.mark.parametrize("bad", [9, -1, 2.5, "3", True, None])
def test_label_out_of_range_or_wrong_type(bad):
    labels = [0] * 11
    labels[4] = bad
    with pytest.raises(InputError, match="shear_y"):
        Policy(tuple(labels))


@pytest.mark.parametrize("n", [0, 10, 12])
def test_wrong_number_of_labels(n):
    with pytest.raises(InputError, match="11 labels"):
        Policy((1,) * n)
    with pytest.raises(InputError, match="11 comma-separated"):
        Policy.from_labels(",".join(["1"] * n) if n else "")


def test_from_labels_string_errors():
    with pytest.raises(InputError, match="rotation"):
        Policy.from_labels("a,1,1,1,1,1,1,1,1,1,1")
    with pytest.raises(InputError, match="0..8"):
        Policy.from_labels("1,1,1,1,1,1,1,1,1,1,9")


def test_dict_validation():
    d = Policy.full_range().to_dict()
    d["rotaton"] = d.pop("rotation")
    with pytest.raises(InputError, match="unknown operation 'rotaton'"):
        Policy.from_dict(d)
    d = Policy.full_range().to_dict()
    del d["truncation"]
    with pytest.raises(InputError, match="lacks"):
        Policy.from_dict(d)
    with pytest.raises(InputError):
        Policy.from_dict([1, 2, 3])


def test_json_round_trip(tmp_path):
    p = Policy.random(rng(3))
    f = p.save(tmp_path / "p.json")
    assert json.loads(f.read_text()) == p.to_dict()
    assert list(json.loads(f.read_text())) == list(OPS)
    assert Policy.load(f) == p
    assert Policy.from_labels(str(p)) == p
    assert as_policy(p.to_dict()) == p and as_policy(str(p)) == p and as_policy(list(p.labels)) == p
    # wrapper files (trial.json / best_policy.json) are accepted
    assert Policy.from_dict({"policy": p.to_dict(), "fitness": 1.0}) == p


def test_load_errors_name_the_file(tmp_path):
    f = tmp_path / "bad.json"
    f.write_text("{not json")
    with pytest.raises(InputError, match="bad.json"):
        Policy.load(f)
    with pytest.raises(InputError, match="not found"):
        Policy.load(tmp_path / "missing.json")
    g = tmp_path / "range.json"
    d = Policy.full_range().to_dict()
    d["scale"] = 11
    g.write_text(json.dumps(d))
    with pytest.raises(InputError, match="range.json.*scale"):
        Policy.load(g)


def test_random_full_range():
    assert Policy.full_range().labels == (8,) * 11
    a, b = Policy.random(rng(0, 1)), Policy.random(rng(0, 1))
    assert a == b
    seen = np.array([Policy.random(rng(0, i)).labels for i in range(300)])
    assert seen.min() == 0 and seen.max() == 8
    assert len({tuple(r) for r in seen}) == 300


def test_mutate_changes_exactly_one_label():
    ops_hit, labels_hit = set(), set()
    p = Policy.random(rng(7))
    for i in range(500):
        c = p.mutate(rng(7, i))
        diff = [k for k in range(11) if c.labels[k] != p.labels[k]]
        assert len(diff) == 1
        ops_hit.add(diff[0])
        labels_hit.add(c.labels[diff[0]])
        assert p.labels[diff[0]] != c.labels[diff[0]]
    assert ops_hit == set(range(11))
    assert labels_hit == set(range(9))


def test_space_from_yaml(tmp_path):
    f = tmp_path / "space.yaml"
    f.write_text("ops:\n  rotation: [0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]\nprimitives: [sphere, cuboid]\n"
                 "truncation_depth: [0.1, 0.3]\n")
    sp = SearchSpace.from_yaml(f)
    assert sp.magnitude("rotation", 8) == pytest.approx(0.8)
    assert sp.magnitude("translation", 8) == pytest.approx(0.8)  # untouched default
    assert sp.primitives == ("sphere", "cuboid")
    assert sp.truncation_depth == (0.1, 0.3)
    assert SearchSpace.from_dict(sp.to_dict()) == sp


@pytest.mark.parametrize("text,match", [
    ("ops:\n  rotation: [0, 1, 2]\n", "9 magnitudes"),
    ("ops:\n  twist: [0, 1, 2, 3, 4, 5, 6, 7, 8]\n", "unknown operation 'twist'"),
    ("ops:\n  truncation: [0, 1, 2, 3, 4, 5, 6, 7, 8]\n", "probabilities"),
    ("ops:\n  num_primitives: [0.5, 1, 2, 3, 4, 5, 6, 7, 8]\n", "integers"),
    ("ops:\n  scale: [0, 1, 2, 3, 4, 5, 6, 7, .nan]\n", "finite"),
    ("primitives: [sphere, blob]\n", "unknown primitives"),
    ("bogus: 1\n", "unknown search-space keys"),
    (": : :\n", "malformed"),
])
def test_space_yaml_errors(tmp_path, text, match):
    f = tmp_path / "space.yaml"
    f.write_text(text)
    with pytest.raises(InputError, match=match) as e:
        SearchSpace.from_yaml(f)
    assert "space.yaml" in str(e.value)


def test_space_is_hashable_and_comparable():
    a, b = SearchSpace(), SearchSpace.default()
    assert a == b and hash(a) == hash(b)
    assert {a: 1}[b] == 1
    assert SearchSpace(primitives=("sphere",)) != a



@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 8), min_size=11, max_size=11), st.integers(0, 2**32 - 1))
def test_property_round_trip_and_mutation(labels, seed):
    p = Policy(tuple(labels))
    assert Policy.from_dict(json.loads(json.dumps(p.to_dict()))) == p
    assert Policy.from_labels(str(p)) == p
    c = p.mutate(np.random.default_rng(seed))
    assert sum(a != b for a, b in zip(p.labels, c.labels)) == 1
