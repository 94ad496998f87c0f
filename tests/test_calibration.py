"""Calibration: projection by hand, round trips, in-image mask, augmentation and scaling."""

import numpy as np
import pytest
import torch

from pcdet_ev.utils.calibration import WAYMO_TO_OPENCV_AXES, Calibration

K = np.array([[500.0, 0.0, 320.0], [0.0, 400.0, 240.0], [0.0, 0.0, 1.0]])
# LiDAR x forward, y left, z up -> camera x right, y down, z forward, camera 0.5 m ahead
T = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, -0.5], [0, 0, 0, 1]], dtype=float)


def make_calib():
    return Calibration(K, T, image_shape=(480, 640))


def test_projection_by_hand():
    calib = make_calib()
    pts = np.array([[10.5, 1.0, 2.0, 0.7]])  # camera: x = -1, y = -2, z = 10
    uv, depth = calib.lidar_to_img(pts)
    np.testing.assert_allclose(depth, [10.0])
    np.testing.assert_allclose(uv, [[320 - 50, 240 - 80]])


def test_round_trips_numpy_and_torch():
    rng = np.random.default_rng(0)
    calib = make_calib()
    pts = np.concatenate([rng.uniform([2, -10, -2], [60, 10, 3], (100, 3))], axis=1)
    uv, depth = calib.lidar_to_img(pts)
    np.testing.assert_allclose(calib.img_to_lidar(uv, depth), pts, atol=1e-9)
    np.testing.assert_allclose(calib.cam_to_lidar(calib.lidar_to_cam(pts)), pts, atol=1e-12)
    uv_t, depth_t = calib.lidar_to_img(torch.from_numpy(pts).float())
    assert isinstance(uv_t, torch.Tensor) and uv_t.dtype == torch.float32
    np.testing.assert_allclose(uv_t.numpy(), uv, rtol=1e-5)
    uv64, _ = calib.lidar_to_img(torch.from_numpy(pts))
    assert uv64.dtype == torch.float64


def test_in_image_mask_and_points_behind():
    calib = make_calib()
    pts = np.array(
        [
            [10.5, 0.0, 0.0],  # centre of the image
            [-5.0, 0.0, 0.0],  # behind the camera
            [10.5, 100.0, 0.0],  # far left, outside
            [0.5, 0.0, 0.0],  # at the camera centre (depth 0)
        ]
    )
    uv, depth, mask = calib.project(pts)
    np.testing.assert_array_equal(mask, [True, False, False, False])
    assert np.all(np.isnan(uv[1]))  # behind: no pixel, never a mirrored one
    with pytest.raises(ValueError, match="image_shape"):
        Calibration(K, T).in_image(uv, depth)


def test_augmented_calibration_keeps_projections():
    rng = np.random.default_rng(1)
    calib = make_calib()
    pts = rng.uniform([5, -10, -2], [40, 10, 3], (50, 3))
    angle, scale = 0.3, 1.04
    c, s = np.cos(angle), np.sin(angle)
    A = np.diag([scale, scale, scale, 1.0]) @ np.array(
        [[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    )
    A[1] *= -1  # and a flip along y
    aug_pts = (pts @ A[:3, :3].T) + A[:3, 3]
    uv0, d0 = calib.lidar_to_img(pts)
    uv1, d1 = calib.transformed(A).lidar_to_img(aug_pts)
    np.testing.assert_allclose(uv1, uv0, atol=1e-9)
    np.testing.assert_allclose(d1, d0, atol=1e-9)


def test_scaled_image_and_waymo_constructor():
    calib = make_calib().scaled(0.5)
    assert calib.image_shape == (240, 320)
    uv, _ = calib.lidar_to_img(np.array([[10.5, 1.0, 2.0]]))
    np.testing.assert_allclose(uv, [[135.0, 80.0]])
    # a Waymo camera at the vehicle origin looking forward: extrinsic = identity
    w = Calibration.from_waymo([500, 400, 320, 240, 0.1], np.eye(4), (480, 640))
    np.testing.assert_allclose(w.T_cam_lidar, WAYMO_TO_OPENCV_AXES)
    uv, depth = w.lidar_to_img(np.array([[10.0, 0.0, 0.0]]))
    np.testing.assert_allclose(uv, [[320, 240]])
    np.testing.assert_allclose(depth, [10])
    w34 = Calibration.from_waymo(np.hstack([K, np.zeros((3, 1))]), np.eye(4))
    np.testing.assert_allclose(w34.K, K)


@pytest.mark.parametrize(
    "args,match",
    [
        ((np.eye(2), T), "K: expected shape"),
        ((K, np.eye(3)), "T_cam_lidar: expected shape"),
        ((K, np.zeros((4, 4))), "invertible"),
        ((np.diag([0.0, 1.0, 1.0]), T), "positive focal"),
        ((K, np.full((4, 4), np.nan)), "finite"),
    ],
)
def test_bad_calibration(args, match):
    with pytest.raises(ValueError, match=match):
        Calibration(*args)
