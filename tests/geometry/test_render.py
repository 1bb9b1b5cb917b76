"""Depth rendering on analytic scenes whose answer is known in closed form."""

import numpy as np
import pytest
import trimesh

from autosynth.errors import InputError
from autosynth.geometry.render import Camera, backproject, project, render_depth


def _pose(t):
    T = np.eye(4)
    T[:3, 3] = t
    return T


def test_plane_at_known_distance_gives_that_depth():
    cam = Camera.from_fov(64, 48, 60.0)
    plane = trimesh.creation.box(extents=(50.0, 50.0, 0.01))  # faces at z = +-0.005
    depth, ids = render_depth([plane], [_pose([0, 0, 2.0])], cam)
    assert depth.shape == (48, 64) and ids.shape == (48, 64)
    np.testing.assert_allclose(depth, 2.0 - 0.005, atol=1e-5)
    assert (ids == 0).all()


def test_box_front_face_and_misses():
    cam = Camera(np.array([[100.0, 0, 31.5], [0, 100.0, 31.5], [0, 0, 1]]), 64, 64)
    box = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    depth, ids = render_depth([box], [_pose([0, 0, 1.0])], cam)
    hit = depth > 0
    # the front face sits at z = 0.9 and spans |x| <= 0.1 -> |u - cx| <= 100 * 0.1 / 0.9
    np.testing.assert_allclose(depth[hit], 0.9, atol=1e-5)
    u = np.arange(64) - 31.5
    expect_cols = np.abs(u) <= 100 * 0.1 / 0.9
    assert (hit[32] == expect_cols).all()
    assert (ids[~hit] == -1).all() and (ids[hit] == 0).all()


def test_occlusion_ids_and_backprojection_roundtrip():
    cam = Camera.from_fov(40, 40, 50.0)
    near = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    far = trimesh.creation.box(extents=(2.0, 2.0, 0.1))
    depth, ids = render_depth([far, near], [_pose([0, 0, 3.0]), _pose([0, 0, 1.0])], cam)
    assert ids[20, 20] == 1 and ids[10, 10] == 0 and ids[0, 0] == -1
    pts = backproject(depth, cam, mask=ids == 1)
    np.testing.assert_allclose(pts[:, 2], 0.95, atol=1e-5)
    uv = project(pts, cam)
    v, u = np.nonzero(ids == 1)
    np.testing.assert_allclose(uv, np.stack([u, v], 1), atol=1e-6)


def test_bad_camera_and_shapes():
    with pytest.raises(InputError):
        Camera(np.eye(3) * 0, 10, 10)
    with pytest.raises(InputError):
        render_depth([trimesh.creation.box()], [], Camera.from_fov(8, 8))
    with pytest.raises(InputError):
        backproject(np.zeros((3, 3)), Camera.from_fov(8, 8))


def test_windowed_cast_gives_the_bytes_of_the_full_image():
    """Casting only the rays inside the projected geometry's box is exact: random scenes of
    several meshes (in view, partly outside the image, entirely outside, behind the camera,
    straddling the camera plane) give the depth and ids of the full-image reference."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(7)
    cam = Camera.from_fov(160, 120, 55.0)
    shapes = [trimesh.creation.icosphere(2, 0.05), trimesh.creation.box((0.08, 0.03, 0.05)),
              trimesh.creation.cylinder(0.02, 0.1, sections=12), trimesh.creation.box((2.0, 2.0, 0.01))]
    hits = 0
    for case in range(40):
        meshes, poses = [], []
        for _ in range(int(rng.integers(1, 4))):
            T = np.eye(4)
            T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
            T[:3, 3] = [rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(-0.05, 0.8)]
            meshes.append(shapes[int(rng.integers(len(shapes) - (case % 2 == 0)))])  # a large plane in odd cases
            poses.append(T)
        d, i = render_depth(meshes, poses, cam)
        d_ref, i_ref = render_depth(meshes, poses, cam, full_image=True)
        assert d.tobytes() == d_ref.tobytes() and i.tobytes() == i_ref.tobytes(), case
        hits += int((i_ref >= 0).any())
    assert hits >= 20  # the cases do show geometry
    empty = render_depth([], [], cam)
    assert not empty[0].any() and (empty[1] == -1).all()
