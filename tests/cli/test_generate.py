"""`autosynth generate` and `autosynth show` through the real console entry point."""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest

from autosynth.policy import Policy
from autosynth.synth import generate_points, read_dataset
from tests.support.common import run_cli, run_here
from tests.support.gallery import gallery_cells

LABELS = "3,3,3,3,3,3,3,3,3,2,4"


def coloured(cell) -> float:
    """Fraction of a cell's pixels in colour (the viridis points, the blue shaded meshes),
    not white, grey or black (background, title, captions)."""
    return float(((cell.max(axis=2) - cell.min(axis=2)) > 0.2).mean())


def assert_gallery_shows(png, n: int, titled: bool = True) -> None:
    """Each of the ``n`` cells draws a shape (some colour), the empty cells of the last row
    draw nothing, and no two shapes' cells are the same picture (random shapes differ)."""
    cells = gallery_cells(png, n, titled)
    fill = [coloured(c) for c in cells]
    assert all(f > 0.002 for f in fill[:n]), fill
    assert all(f < 1e-4 for f in fill[n:]), fill
    for i in range(n):
        for j in range(i):
            a, b = cells[i], cells[j]
            k = (min(len(a), len(b)), min(a.shape[1], b.shape[1]))
            assert not np.array_equal(a[:k[0], :k[1]], b[:k[0], :k[1]]), f"cells {j} and {i} show the same image"


def test_generate_labels_and_show(tmp_path):
    out = tmp_path / "d.h5"
    gal = tmp_path / "g.png"
    r = run_cli("generate", "--labels", LABELS, "--num-shapes", "6", "--points", "128", "--seed", "5",
                "--workers", "1", "--out", str(out), "--gallery", str(gal), "--normals", "--preset", "smoke")
    assert r.returncode == 0, r.stderr
    ds = read_dataset(out)
    assert ds.points.shape == (6, 128, 3) and ds.normals.shape == (6, 128, 3)
    assert ds.attrs["labels"] == LABELS and ds.attrs["seed"] == 5 and ds.attrs["config"]["preset"] == "smoke"
    # the library with the same arguments gives the same bytes
    assert ds.points.tobytes() == generate_points(Policy.from_labels(LABELS), 6, 128, 5).tobytes()
    assert gal.read_bytes()[:4] == b"\x89PNG"
    assert_gallery_shows(gal, 6)  # 6 shapes in a 3 x 2 grid
    png = tmp_path / "s.png"
    r = run_cli("show", str(out), "--out", str(png), "--meshes", "--num", "3", "--preset", "smoke")
    assert r.returncode == 0, r.stderr
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert_gallery_shows(png, 3)  # 3 meshes in a 2 x 2 grid, the last cell empty


def test_generate_policy_file_workers_and_show_policy(tmp_path):
    pol = tmp_path / "p.json"
    Policy.from_labels(LABELS).save(pol)
    out = tmp_path / "d.h5"
    r = run_cli("generate", "--policy", str(pol), "--num-shapes", "5", "--points", "64", "--seed", "5",
                "--workers", "2", "--out", str(out), "--set", "synth.union=fast", "--preset", "smoke")
    assert r.returncode == 0, r.stderr
    assert read_dataset(out).points.tobytes() == generate_points(Policy.from_labels(LABELS), 5, 64, 5).tobytes()
    png = tmp_path / "p.png"
    r = run_cli("show", str(pol), "--out", str(png), "--num", "3", "--preset", "smoke")
    assert r.returncode == 0, r.stderr
    assert_gallery_shows(png, 3)


def _bad_policy(tmp_path, kind):
    p = tmp_path / f"{kind}.json"
    d = Policy.full_range().to_dict()
    if kind == "unknown_op":
        d["twist"] = d.pop("rotation")
    elif kind == "range":
        d["scale"] = 9
    p.write_text(json.dumps(d) if kind != "corrupt" else "{oops")
    return p


@pytest.mark.parametrize("args,match", [
    (["--labels", "3,3,3,3,3,3,3,3,3,3,9"], "0..8"),
    (["--labels", "3,3,3"], "11 comma-separated"),
    ([], "exactly one"),
    (["--policy", "P:unknown_op"], "unknown operation 'twist'"),
    (["--policy", "P:range"], "scale"),
    (["--policy", "P:corrupt"], "malformed"),
    (["--policy", "P:missing"], "not found"),
    (["--labels", LABELS, "--union", "blend"], "unknown union"),
])
def test_generate_bad_input(tmp_path, args, match, capsys):
    args = [str(_bad_policy(tmp_path, a[2:])) if a.startswith("P:") and a != "P:missing"
            else (str(tmp_path / "missing.json") if a == "P:missing" else a) for a in args]
    out = tmp_path / "d.h5"
    # the first case through a real subprocess, the others through the entry point in-process
    run = run_cli if match == "0..8" else functools.partial(run_here, capsys)
    r = run("generate", *args, "--points", "16", "--num-shapes" if "--num-shapes" not in args else "--seed",
            "2" if "--num-shapes" not in args else "0", "--out", str(out), "--preset", "smoke")
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert match in r.stderr
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.suffix in (".h5", ".tmp")]


def test_generate_unwritable_output(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    out = blocker / "sub" / "d.h5"  # a folder under a regular file cannot be created
    r = run_cli("generate", "--labels", LABELS, "--num-shapes", "2", "--points", "16", "--out", str(out),
                "--preset", "smoke")
    assert r.returncode == 2 and "cannot create output folder" in r.stderr
    assert not out.exists()


def test_show_bad_input(tmp_path, capsys):
    png = tmp_path / "x.png"
    r = run_cli("show", str(tmp_path / "none.h5"), "--out", str(png), "--preset", "smoke")
    assert r.returncode == 2 and "not found" in r.stderr
    txt = tmp_path / "d.h5"
    txt.write_text("not hdf5")
    r = run_here(capsys, "show", str(txt), "--out", str(png), "--preset", "smoke")  # in-process: no new start
    assert r.returncode == 2 and "d.h5" in r.stderr and "HDF5" in r.stderr
    assert not png.exists()


def test_help_documents_units():
    r = run_cli("generate", "--help")
    assert r.returncode == 0 and "unit sphere" in r.stdout and "--labels" in r.stdout


def test_show_real_object(tmp_path, data_dir):
    png = tmp_path / "bunny.png"
    r = run_cli("show", str(data_dir / "stanford_bunny" / "bun_zipper_res4.ply"), "--out", str(png), "--meshes",
                "--preset", "smoke")
    assert r.returncode == 0, r.stderr
    assert_gallery_shows(png, 1)
    # the bunny shaded as a mesh, not its vertices as points: a solid region (most of its
    # cell's coloured pixels have coloured neighbours on both sides), not scattered dots
    (cell,) = gallery_cells(png, 1)
    on = (cell.max(axis=2) - cell.min(axis=2)) > 0.2
    inner = on[:, 1:-1] & on[:, :-2] & on[:, 2:]
    assert inner.sum() > 0.8 * on[:, 1:-1].sum()


@pytest.mark.parametrize("name,content,match", [
    ("missing.ply", None, "not found"),
    ("corrupt.stl", b"\x00garbage" * 10, "corrupt.stl"),
    ("nan.xyz", b"0 0 0\nnan 1 2\n1 1 1\n", "NaN"),
    ("empty_mesh.ply", b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                       b"property float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n",
     "empty_mesh.ply"),
])
def test_show_bad_objects(tmp_path, name, content, match, capsys):
    f = tmp_path / name
    if content is not None:
        f.write_bytes(content)
    png = tmp_path / "o.png"
    run = run_cli if name == "missing.ply" else functools.partial(run_here, capsys)  # one real subprocess
    r = run("show", str(f), "--out", str(png), "--preset", "smoke")
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert match in r.stderr
    assert not png.exists()
