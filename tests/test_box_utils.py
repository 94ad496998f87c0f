"""Box geometry helpers: corners, range masks, box-local frames, rotation, angle wrapping."""

import math

import numpy as np
import pytest
import torch

from pcdet_ev.ops.points_in_boxes import remove_points_in_boxes3d
from pcdet_ev.utils import box_utils, common_utils


def random_boxes(rng, n):
    return np.concatenate(
        [
            rng.uniform(-50, 50, (n, 3)),
            rng.uniform(0.5, 5, (n, 3)),
            rng.uniform(-np.pi, np.pi, (n, 1)),
        ],
        axis=1,
    )


def test_corners_match_hand_computed_order():
    box = np.array([[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, np.pi / 2]])
    corners = box_utils.boxes_to_corners_3d(box)[0]
    # heading +90 deg: the box's +x (length 4) points along world +y
    expected = np.array(
        [
            [1 - 1, 2 + 2, 2.5],
            [1 + 1, 2 + 2, 2.5],
            [1 + 1, 2 - 2, 2.5],
            [1 - 1, 2 - 2, 2.5],
            [1 - 1, 2 + 2, 3.5],
            [1 + 1, 2 + 2, 3.5],
            [1 + 1, 2 - 2, 3.5],
            [1 - 1, 2 - 2, 3.5],
        ]
    )
    np.testing.assert_allclose(corners, expected, atol=1e-12)


def test_corners_torch_and_extra_columns():
    rng = np.random.default_rng(0)
    boxes = np.concatenate([random_boxes(rng, 5), rng.normal(size=(5, 2))], axis=1)
    c_np = box_utils.boxes_to_corners_3d(boxes)
    c_t = box_utils.boxes_to_corners_3d(torch.from_numpy(boxes))
    assert isinstance(c_t, torch.Tensor)
    np.testing.assert_allclose(c_t.numpy(), c_np)
    np.testing.assert_allclose(c_np.mean(axis=1), boxes[:, :3], atol=1e-9)
    with pytest.raises(ValueError, match="boxes3d: expected shape"):
        box_utils.boxes_to_corners_3d(np.zeros((2, 6)))


def test_mask_boxes_outside_range():
    boxes = np.array(
        [[1, 1, 0, 2, 2, 2, 0], [-0.5, 1, 0, 2, 2, 2, 0], [-3, 1, 0, 2, 2, 2, 0]], dtype=float
    )
    limit = [0, -10, -5, 10, 10, 5]
    np.testing.assert_array_equal(
        box_utils.mask_boxes_outside_range_numpy(boxes, limit), [True, False, False]
    )
    by_corners = box_utils.mask_boxes_outside_range_numpy(
        boxes, limit, min_num_corners=1, use_center_to_filter=False
    )
    np.testing.assert_array_equal(by_corners, [True, True, False])
    assert box_utils.boxes_in_range_mask(np.zeros((0, 7)), limit).shape == (0,)


def test_enlarge_and_remove_points():
    boxes = np.array([[0, 0, 0, 2, 2, 2, 0.3]], dtype=float)
    large = box_utils.enlarge_box3d(boxes, [1, 2, 3])
    np.testing.assert_allclose(large[0], [0, 0, 0, 3, 4, 5, 0.3])
    np.testing.assert_allclose(boxes[0], [0, 0, 0, 2, 2, 2, 0.3])  # input untouched
    pts = np.array([[0, 0, 0, 1.0], [5, 5, 5, 2.0]])
    np.testing.assert_array_equal(remove_points_in_boxes3d(pts, boxes), pts[1:])
    assert box_utils.remove_points_in_boxes3d is remove_points_in_boxes3d  # OpenPCDet's name


@pytest.mark.parametrize("use_torch", [False, True])
def test_box_frame_round_trips_and_known_values(use_torch):
    rng = np.random.default_rng(1)
    boxes = random_boxes(rng, 6)
    pts = rng.normal(size=(6, 10, 4)) * 5
    conv = torch.from_numpy if use_torch else (lambda x: x)
    local = box_utils.points_to_box_frame(conv(pts), conv(boxes))
    back = box_utils.points_from_box_frame(local, conv(boxes))
    back = back.numpy() if use_torch else back
    np.testing.assert_allclose(back, pts, atol=1e-9)
    local = local.numpy() if use_torch else local
    np.testing.assert_allclose(local[..., 3], pts[..., 3])  # extra columns carried along
    # a point one metre ahead of a box along its heading is (1, 0, 0) in the box frame
    b = np.array([[3.0, -2.0, 1.0, 4, 2, 1.5, 2.0]])
    ahead = b[:, None, :3] + np.array([math.cos(2.0), math.sin(2.0), 0.0])
    np.testing.assert_allclose(box_utils.points_to_box_frame(ahead, b)[0, 0], [1, 0, 0], atol=1e-12)


def test_boxes_box_frame_is_the_motion_update():
    b0 = np.array([[10.0, 5.0, 0.5, 4.5, 1.9, 1.6, np.pi / 2]])
    motion = np.array([[2.0, 0.5, 0.1, 4.5, 1.9, 1.6, 0.2]])  # local (dx, dy, dz, ..., dalpha)
    bt = box_utils.boxes_from_box_frame(motion, b0)
    # heading 90 deg: local +x is world +y, local +y is world -x
    np.testing.assert_allclose(bt[0], [10 - 0.5, 5 + 2, 0.6, 4.5, 1.9, 1.6, np.pi / 2 + 0.2])
    np.testing.assert_allclose(box_utils.boxes_to_box_frame(bt, b0), motion, atol=1e-12)
    # heading wrapped into [-pi, pi)
    b0[0, 6] = 3.0
    bt = box_utils.boxes_from_box_frame(motion, b0)
    assert -np.pi <= bt[0, 6] < np.pi
    np.testing.assert_allclose(bt[0, 6], 3.2 - 2 * np.pi)


def test_limit_period_and_rotation():
    vals = np.array([-3 * np.pi, -np.pi, 0.0, np.pi - 1e-9, np.pi, 7.0])
    wrapped = common_utils.limit_period(vals, 0.5, 2 * np.pi)
    assert np.all(wrapped >= -np.pi) and np.all(wrapped < np.pi)
    np.testing.assert_allclose(np.cos(wrapped), np.cos(vals), atol=1e-12)
    t = common_utils.limit_period(torch.tensor([4.0]), 0.5, np.pi)
    assert isinstance(t, torch.Tensor) and abs(t.item() - (4 - np.pi)) < 1e-6
    pts = np.array([[[1.0, 0.0, 2.0, 9.0]]])
    rot = common_utils.rotate_points_along_z(pts, np.array([np.pi / 2]))
    np.testing.assert_allclose(rot, [[[0.0, 1.0, 2.0, 9.0]]], atol=1e-12)  # counter-clockwise


def test_voxel_centers_seed_and_logger(tmp_path):
    centers = common_utils.get_voxel_centers(
        np.array([[0, 0, 0], [2, 3, 4]]), 2, [0.1, 0.1, 0.15], [0, -10, -2, 10, 10, 4]
    )
    np.testing.assert_allclose(centers, [[0.1, -9.9, -1.85], [0.9, -9.3, -1.25]], atol=1e-6)
    common_utils.set_random_seed(123)
    a = (np.random.rand(), torch.rand(1).item())
    common_utils.set_random_seed(123)
    assert a == (np.random.rand(), torch.rand(1).item())
    log = tmp_path / "log.txt"
    logger = common_utils.create_logger(log, name="pcdet_ev.test")
    common_utils.create_logger(log, name="pcdet_ev.test").info("hello once")
    for h in logger.handlers:
        h.flush()
    assert log.read_text().count("hello once") == 1
    np.testing.assert_array_equal(
        common_utils.keep_arrays_by_name(np.array(["Car", "Vehicle", "Cyclist"]), ["Vehicle"]), [1]
    )
