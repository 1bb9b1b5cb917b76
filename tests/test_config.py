"""Config presets and overrides, atomic writes, explicit seeding."""

import json
import os

import numpy as np
import pytest

from autosynth import config as C
from autosynth import io as aio
from autosynth import seeding
from autosynth.errors import InputError


@pytest.mark.parametrize("preset", C.PRESETS)
def test_presets_load_and_share_keys(preset):
    cfg = C.load_preset(preset)
    quick = C.load_preset("quick")
    assert cfg["preset"] == preset

    def keys(d, p=""):
        out = set()
        for k, v in d.items():
            out.add(p + k)
            if isinstance(v, dict):
                out |= keys(v, p + k + ".")
        return out

    # every preset has the same keys, so --set works the same on all of them
    assert keys(cfg) == keys(quick)


def test_override_parses_yaml_values_and_rejects_unknown_keys():
    cfg = C.load_preset("quick", ["fitness.iterations=7", "fitness.lr=1e-2", "synth.normals=true"])
    assert cfg["fitness"]["iterations"] == 7
    assert cfg["fitness"]["lr"] == pytest.approx(0.01)
    assert cfg["synth"]["normals"] is True
    # words that float() would accept stay words
    assert C.load_preset("quick", ["search.toy.fault=nan"])["search"]["toy"]["fault"] == "nan"
    with pytest.raises(InputError, match="unknown key 'iteratons'.*valid keys"):
        C.load_preset("quick", ["fitness.iteratons=3"])
    with pytest.raises(InputError, match="key.sub=value"):
        C.load_preset("quick", ["fitness.iterations"])
    with pytest.raises(InputError, match="is a section"):
        C.load_preset("quick", ["fitness=3"])


def test_unknown_preset_lists_valid_ones():
    with pytest.raises(InputError, match="valid presets: .*paper.*quick.*smoke"):
        C.load_preset("fast")


def test_config_diff_and_hash():
    a = C.load_preset("quick")
    b = C.apply_overrides(a, ["fitness.iterations=1"])
    assert C.config_hash(a) != C.config_hash(b)
    assert C.config_hash(a) == C.config_hash(C.load_preset("quick"))
    d = C.diff_configs(a, b)
    assert len(d) == 1 and d[0].startswith("fitness.iterations:")


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    dest = tmp_path / "out.json"
    with pytest.raises(RuntimeError):
        with aio.atomic_path(dest) as tmp:
            tmp.write_text("partial")
            raise RuntimeError("boom")
    assert not dest.exists()
    assert list(tmp_path.iterdir()) == []
    aio.write_json(dest, {"x": float("nan"), "a": np.float32(1.5), "v": np.arange(3)})
    assert json.loads(dest.read_text()) == {"x": None, "a": 1.5, "v": [0, 1, 2]}


def test_read_json_errors_name_the_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        aio.read_json(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match=str(bad)):
        aio.read_json(bad)


def test_unwritable_output_is_input_error(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o500)
    try:
        if os.access(ro, os.W_OK):  # running as root: permissions are not enforced
            target = tmp_path / "file_not_dir"
            target.write_text("x")
            with pytest.raises(InputError):
                aio.check_writable(target / "sub" / "out.json")
        else:
            with pytest.raises(InputError, match="not writable"):
                aio.check_writable(ro / "out.json")
    finally:
        os.chmod(ro, 0o700)


def test_seeding_streams_are_independent_and_reproducible():
    a = seeding.rng(3, 1).random(5)
    b = seeding.rng(3, 1).random(5)
    c = seeding.rng(3, 2).random(5)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert seeding.derive_int(3, "x") == seeding.derive_int(3, "x")
    assert seeding.derive_int(3, "x") != seeding.derive_int(3, "y")
    assert 0 <= seeding.derive_int(9, 1) < 2**63
    with pytest.raises(ValueError):
        seeding.rng(-1)
