"""points_in_boxes kernels vs a per-point, per-box Python reference."""

import math

import numpy as np
import pytest
import torch

from pcdet_ev.ops.points_in_boxes import (
    num_points_in_boxes,
    points_in_boxes,
    points_in_boxes_cpu,
    points_in_boxes_gpu,
    points_in_boxes_mask,
)


def reference_inside(p, box):
    """OpenPCDet check_pt_in_box3d: inclusive in z, strict in the box's x and y."""
    x, y, z, dx, dy, dz, h = (float(v) for v in box[:7])
    px, py, pz = (float(v) for v in p[:3])
    if not abs(pz - z) <= dz / 2:
        return False
    c, s = math.cos(h), math.sin(h)
    lx = (px - x) * c + (py - y) * s
    ly = -(px - x) * s + (py - y) * c
    return -dx / 2 < lx < dx / 2 and -dy / 2 < ly < dy / 2


def reference_mask(points, boxes):
    return np.array([[reference_inside(p, b) for p in points] for b in boxes], dtype=bool).reshape(
        len(boxes), len(points)
    )


def random_scene(rng, n_points=3000, n_boxes=40):
    boxes = np.concatenate(
        [
            rng.uniform([-20, -20, -1], [20, 20, 1], (n_boxes, 3)),
            rng.uniform(0.3, 6, (n_boxes, 3)),
            rng.uniform(-np.pi, np.pi, (n_boxes, 1)),
        ],
        axis=1,
    )
    # half the points inside or near boxes, so overlaps and borders matter
    near = boxes[rng.integers(0, n_boxes, n_points // 2), :3] + rng.normal(
        0, 1.5, (n_points // 2, 3)
    )
    far = rng.uniform([-25, -25, -3], [25, 25, 3], (n_points - n_points // 2, 3))
    return np.concatenate([near, far]), boxes


@pytest.mark.parametrize("seed", range(3))
def test_mask_index_and_counts_match_reference(seed):
    rng = np.random.default_rng(seed)
    pts, boxes = random_scene(rng)
    ref = reference_mask(pts, boxes)
    np.testing.assert_array_equal(points_in_boxes_mask(pts, boxes), ref)
    first = np.where(ref.any(0), ref.argmax(0), -1)
    np.testing.assert_array_equal(points_in_boxes(pts, boxes), first)
    np.testing.assert_array_equal(num_points_in_boxes(pts, boxes), ref.sum(1))
    assert ref.sum() > 100  # the scene really exercises the kernels


def test_borders_inclusive_in_z_strict_in_xy():
    box = np.array([[0.0, 0.0, 0.0, 2.0, 4.0, 2.0, 0.0]])
    pts = np.array(
        [
            [0.0, 0.0, 1.0],  # top face: inside (z inclusive)
            [0.0, 0.0, -1.0],  # bottom face: inside
            [1.0, 0.0, 0.0],  # x face: outside (strict)
            [0.0, 2.0, 0.0],  # y face: outside
            [0.999, 1.999, 0.999],
            [0.0, 0.0, 1.0001],
        ]
    )
    np.testing.assert_array_equal(points_in_boxes(pts, box), [0, 0, -1, -1, 0, -1])


def test_rotation_and_heading_pi():
    box = np.array([[5.0, 5.0, 0.0, 4.0, 1.0, 1.0, np.pi / 2]])
    # rotated by 90 degrees: long side along y
    pts = np.array([[5.0, 6.5, 0.0], [6.5, 5.0, 0.0]])
    np.testing.assert_array_equal(points_in_boxes(pts, box), [0, -1])
    flipped = box.copy()
    flipped[0, 6] = -np.pi / 2
    np.testing.assert_array_equal(points_in_boxes(pts, flipped), [0, -1])


def test_overlapping_boxes_first_index_wins():
    boxes = np.array([[0, 0, 0, 2, 2, 2, 0], [0, 0, 0, 4, 4, 4, 0.3]], dtype=np.float64)
    pts = np.array([[0.0, 0.0, 0.0], [1.5, 0.0, 0.0]])
    np.testing.assert_array_equal(points_in_boxes(pts, boxes), [0, 1])
    np.testing.assert_array_equal(num_points_in_boxes(pts, boxes), [1, 2])


def test_empty_nan_and_zero_size():
    pts = np.array([[0.0, 0.0, 0.0], [np.nan, 0, 0], [0, np.nan, 0], [0, 0, np.nan]])
    boxes = np.array([[0, 0, 0, 1, 1, 1, 0], [0, 0, 0, 0, 0, 0, 0]], dtype=np.float64)
    np.testing.assert_array_equal(points_in_boxes(pts, boxes), [0, -1, -1, -1])
    assert points_in_boxes(np.zeros((0, 3)), boxes).shape == (0,)
    np.testing.assert_array_equal(points_in_boxes(pts, np.zeros((0, 7))), [-1] * 4)
    assert points_in_boxes_mask(pts, np.zeros((0, 7))).shape == (0, 4)
    assert num_points_in_boxes(np.zeros((0, 3)), boxes).tolist() == [0, 0]


def test_torch_openpcdet_aliases_and_errors():
    rng = np.random.default_rng(9)
    pts, boxes = random_scene(rng, 500, 10)
    out = points_in_boxes(torch.from_numpy(pts).float(), torch.from_numpy(boxes).float())
    assert isinstance(out, torch.Tensor) and out.dtype == torch.int64
    np.testing.assert_array_equal(points_in_boxes_cpu(pts, boxes), points_in_boxes_mask(pts, boxes))
    batched = points_in_boxes_gpu(np.stack([pts, pts]), np.stack([boxes, boxes]))
    assert batched.shape == (2, 500)
    np.testing.assert_array_equal(batched[1], points_in_boxes(pts, boxes))
    with pytest.raises(ValueError, match="boxes: expected shape"):
        points_in_boxes(pts, boxes[:, :6])
    with pytest.raises(ValueError, match="points: expected shape"):
        points_in_boxes(pts[:, :2], boxes)
    with pytest.raises(ValueError, match="boxes: expected finite"):
        points_in_boxes(pts, np.full((1, 7), np.nan))
    # a box of 1e155 m used to hold no point (its squared radius overflowed): refused
    huge = np.array([[0.0, 0.0, 0.0, 1e155, 1e155, 1e155, 0.0]])
    for fn in (points_in_boxes, points_in_boxes_mask, num_points_in_boxes):
        with pytest.raises(ValueError, match=r"boxes: box 0 has a centre or size beyond 1e\+06 m"):
            fn(pts, huge)
