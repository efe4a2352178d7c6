"""PointCloudCamera on a tiny real MuJoCo scene: geometry, crop, determinism, padding, RGB."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from koopmanflow.envs.camera import PointCloudCamera, farthest_point_indices  # noqa: E402

SCENE = """
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1" rgba="0.5 0.5 0.5 1"/>
    <geom name="box" type="box" pos="0.1 -0.05 0.1" size="0.05 0.05 0.1" rgba="1 0 0 1"/>
    <camera name="top" pos="0 0 1.0" xyaxes="1 0 0 0 1 0" fovy="60"/>
    <camera name="side" pos="1.0 0 0.3" xyaxes="0 1 0 -0.3 0 1" fovy="50"/>
  </worldbody>
</mujoco>
"""


@pytest.fixture()
def scene():
    model = mujoco.MjModel.from_xml_string(SCENE)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def test_points_lie_on_the_surfaces(scene):
    model, data = scene
    with PointCloudCamera(model, ["top"], workspace=((-0.4, -0.4, -0.01), (0.4, 0.4, 0.5))) as cam:
        p = cam.world_points(data)
        pts = cam.points(data)
    assert p.shape[1] == 3 and len(p) > 1000
    on_floor = np.abs(p[:, 2]) < 2e-3
    on_box_top = (np.abs(p[:, 2] - 0.2) < 2e-3) & (np.abs(p[:, 0] - 0.1) <= 0.051) & (np.abs(p[:, 1] + 0.05) <= 0.051)
    # the camera sits at x = 0, so it also sees the box's -x face (x = 0.05)
    on_box_side = (np.abs(p[:, 0] - 0.05) < 2e-3) & (p[:, 2] <= 0.2 + 2e-3)
    assert np.all(on_floor | on_box_top | on_box_side), "every point is on the floor or on the box"
    assert on_box_top.sum() > 20
    assert pts.shape == (512, 3) and pts.dtype == np.float32
    # FPS spreads points: the box top (a small patch) gets few but not zero of them
    assert 0 < (np.abs(pts[:, 2] - 0.2) < 2e-3).sum() < 200


def test_crop_determinism_and_two_cameras(scene):
    model, data = scene
    lo, hi = np.array([0.0, -0.2, 0.05]), np.array([0.3, 0.2, 0.4])
    with PointCloudCamera(model, ["top", "side"], num_points=256, workspace=(lo, hi)) as cam:
        a, b = cam.points(data), cam.points(data)
        only_top = PointCloudCamera(model, ["top"], num_points=256, workspace=(lo, hi))
        n_top = len(only_top.world_points(data))
        only_top.close()
        n_both = len(cam.world_points(data))
    assert np.array_equal(a, b)
    assert np.all(a >= lo.astype(np.float32)) and np.all(a <= hi.astype(np.float32))
    assert n_both > n_top, "the side camera adds the box's side face"


def test_padding_and_empty_crop(scene):
    model, data = scene
    # a box around the box top only: few points, padded by repetition
    with PointCloudCamera(model, [0], num_points=512, workspace=((0.05, -0.1, 0.19), (0.15, 0.0, 0.21))) as cam:
        n = len(cam.world_points(data))
        pts = cam.points(data)
    assert 0 < n < 512 and pts.shape == (512, 3)
    assert len(np.unique(pts, axis=0)) == n
    with PointCloudCamera(model, ["top"], num_points=64, workspace=((5, 5, 5), (6, 6, 6))) as cam:
        pts = cam.points(data)
    assert np.allclose(pts, 5.5)


def test_rgb_and_errors(scene):
    model, data = scene
    cam = PointCloudCamera(model, ["top"], rgb=True)
    img = cam.rgb(data)
    cam.close()
    cam.close()  # twice is fine
    assert img.shape == (84, 84, 3) and img.dtype == np.uint8
    # the red box is in the middle-right of the top view
    assert img[..., 0].max() > 150 and (img[..., 0].astype(int) - img[..., 1]).max() > 100
    with pytest.raises(ValueError, match="no camera named"):
        PointCloudCamera(model, ["nope"])
    with pytest.raises(ValueError, match="lo must be < hi"):
        PointCloudCamera(model, ["top"], workspace=((0, 0, 0), (0, 1, 1)))
    no_rgb = PointCloudCamera(model, ["top"])
    with pytest.raises(RuntimeError, match="rgb=True"):
        no_rgb.rgb(data)
    no_rgb.close()


def test_fps_indices_deterministic_and_spread():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(3000, 3))
    i1, i2 = farthest_point_indices(p, 128), farthest_point_indices(p.copy(), 128)
    assert np.array_equal(i1, i2) and len(np.unique(i1)) == 128
    # spread: the sampled points' nearest-neighbour gaps are far larger than a random subset's
    def min_gap(q):
        dist = np.linalg.norm(q[:, None] - q[None], axis=-1) + np.eye(len(q)) * 1e9
        return dist.min(axis=1).mean()
    assert min_gap(p[i1]) > 1.5 * min_gap(p[:128])
    assert np.array_equal(farthest_point_indices(p[:3], 7), [0, 1, 2, 0, 1, 2, 0])
