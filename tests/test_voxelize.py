"""Voxelization and voxel-point centroids vs slow, obviously-correct Python references."""

import math

import numpy as np
import pytest
import torch

from pcdet_ev.ops.voxelize import (
    VoxelGenerator,
    compute_grid_size,
    points_to_voxels,
    voxel_point_centroids,
)
from pcdet_ev.ops.voxelize.kernels import (
    MAX_SPECIALISED_VOXEL_FLOATS,
    _generic_points_to_voxels_kernel,
    points_to_voxels_kernel_for,
)

VOXEL = [0.1, 0.1, 0.15]
PCR = [0.0, -4.0, -2.0, 4.0, 4.0, 4.0]


def reference_voxel_of(p, voxel_size, pc_range, dtype):
    """Voxel (x, y, z) of one point with the arithmetic done in `dtype` scalars, or None."""
    grid = [round((pc_range[3 + a] - pc_range[a]) / voxel_size[a]) for a in range(3)]
    idx = []
    for a in range(3):
        f = np.floor((dtype(p[a]) - dtype(pc_range[a])) / dtype(voxel_size[a]))
        if not (f >= 0 and f < grid[a]):  # NaN fails both comparisons
            return None
        idx.append(int(f))
    return tuple(idx)


def reference_voxelize(points, voxel_size, pc_range, max_points, max_voxels):
    """spconv PointToVoxel semantics, one point at a time."""
    dtype = points.dtype.type
    order, members = [], {}
    for i, p in enumerate(points):
        v = reference_voxel_of(p, voxel_size, pc_range, dtype)
        if v is None:
            continue
        if v not in members:
            if len(order) >= max_voxels:
                continue
            order.append(v)
            members[v] = []
        if len(members[v]) < max_points:
            members[v].append(i)
    c = points.shape[1]
    voxels = np.zeros((len(order), max_points, c), dtype=points.dtype)
    coords = np.zeros((len(order), 3), dtype=np.int32)
    num = np.zeros(len(order), dtype=np.int32)
    for k, v in enumerate(order):
        voxels[k, : len(members[v])] = points[members[v]]
        coords[k] = (v[2], v[1], v[0])
        num[k] = len(members[v])
    return voxels, coords, num


def random_points(rng, n, c=4, dtype=np.float32, spread=1.2):
    lo = np.array(PCR[:3]) - 0.1 * spread
    hi = np.array(PCR[3:]) + 0.1 * spread
    xyz = rng.uniform(lo, hi, size=(n, 3))
    # clusters so that voxels hold several points and max_points matters
    xyz[: n // 2] = np.round(xyz[: n // 2] * 4) / 4 + rng.normal(0, 0.02, size=(n // 2, 3))
    extra = rng.uniform(0, 1, size=(n, c - 3))
    return np.concatenate([xyz, extra], axis=1).astype(dtype)


def assert_same_voxels(ours, ref):
    for a, b, name in zip(ours, ref, ("voxels", "coords", "num_points")):
        assert a.dtype == b.dtype, name
        assert a.shape == b.shape, name
        np.testing.assert_array_equal(a, b, err_msg=name)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_matches_reference_random(seed, dtype):
    rng = np.random.default_rng(seed)
    pts = random_points(rng, 3000, c=5, dtype=dtype)
    ours = points_to_voxels(pts, VOXEL, PCR, 4, 100000)
    assert_same_voxels(ours, reference_voxelize(pts, VOXEL, PCR, 4, 100000))


@pytest.mark.parametrize("max_points,c", [(5, 3), (5, 4), (17, 4), (3, 7)])
def test_specialised_and_generic_kernels_match_reference(max_points, c):
    """Voxel sizes up to MAX_SPECIALISED_VOXEL_FLOATS get a kernel compiled for them, larger
    ones (17 x 4) the generic one; non-contiguous points (a column slice) work too."""
    rng = np.random.default_rng(max_points * 10 + c)
    wide = random_points(rng, 2500, c=c + 2)
    pts = wide[:, :c]  # a strided view
    assert not pts.flags.c_contiguous
    ours = points_to_voxels(pts, VOXEL, PCR, max_points, 100000)
    assert_same_voxels(
        ours, reference_voxelize(np.ascontiguousarray(pts), VOXEL, PCR, max_points, 100000)
    )
    assert (max_points * c > MAX_SPECIALISED_VOXEL_FLOATS) == (
        points_to_voxels_kernel_for(max_points, c) is _generic_points_to_voxels_kernel
    )


@pytest.mark.parametrize("max_points,max_voxels", [(1, 50), (3, 200), (5, 1), (2, 0)])
def test_limits_drop_points_and_voxels_like_spconv(max_points, max_voxels):
    rng = np.random.default_rng(3)
    pts = random_points(rng, 2000)
    ours = points_to_voxels(pts, VOXEL, PCR, max_points, max_voxels)
    ref = reference_voxelize(pts, VOXEL, PCR, max_points, max_voxels)
    assert_same_voxels(ours, ref)
    assert ours[0].shape[0] == min(max_voxels, ref[0].shape[0])


def test_existing_voxels_keep_filling_after_max_voxels():
    pts = np.array(
        [[0.05, 0.05, 0.05], [1.05, 0.05, 0.05], [0.06, 0.05, 0.05], [2.05, 0.0, 0.0]],
        dtype=np.float32,
    )
    voxels, coords, num = points_to_voxels(pts, VOXEL, PCR, 5, 1)
    assert voxels.shape == (1, 5, 3)
    np.testing.assert_array_equal(num, [2])
    np.testing.assert_array_equal(voxels[0, :2], pts[[0, 2]])
    np.testing.assert_array_equal(voxels[0, 2:], 0)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_points_on_voxel_borders_and_range_bounds(dtype):
    # every grid line of x (k * 0.1), both ends of the range, and just inside / outside them
    xs = [PCR[0] + k * 0.1 for k in range(0, 41)]
    xs += [PCR[3], np.nextafter(dtype(PCR[3]), dtype(0)), np.nextafter(dtype(PCR[0]), dtype(-1))]
    zs = [PCR[2], PCR[2] + 0.15, PCR[5], 3.9999]
    pts = np.array([[x, y, z] for x in xs for y in (-4.0, 0.0, 3.95) for z in zs], dtype=dtype)
    ours = points_to_voxels(pts, VOXEL, PCR, 5, 100000)
    assert_same_voxels(ours, reference_voxelize(pts, VOXEL, PCR, 5, 100000))
    # the upper bound is exclusive, the lower one inclusive
    _, coords, _ = points_to_voxels(
        np.array([[PCR[3], 0, 0], [PCR[0], 0, 0]], dtype=dtype), VOXEL, PCR, 5, 10
    )
    np.testing.assert_array_equal(coords[:, 2], [0])


def test_nan_inf_and_out_of_range_points_are_dropped():
    pts = np.array(
        [
            [np.nan, 0, 0],
            [0.5, np.inf, 0],
            [-np.inf, 0, 0],
            [0.5, 0.5, np.nan],
            [100.0, 0, 0],
            [0.5, -4.01, 0],
            [0.5, 0.5, 4.0],
            [0.5, 0.5, 0.5],
        ],
        dtype=np.float32,
    )
    voxels, coords, num = points_to_voxels(pts, VOXEL, PCR, 5, 10)
    assert voxels.shape == (1, 5, 3)
    np.testing.assert_array_equal(voxels[0, 0], pts[-1])
    np.testing.assert_array_equal(num, [1])


def test_a_point_with_a_non_finite_feature_is_dropped_as_a_non_finite_coordinate_is():
    pts = np.array(
        [
            [0.5, 0.5, 0.5, np.nan],
            [0.6, 0.5, 0.5, 0.3],
            [0.5, 0.6, 0.5, np.inf],
            [1.5, 0.5, 0.5, 0.1],
        ],
        dtype=np.float32,
    )
    voxels, coords, num = points_to_voxels(pts, VOXEL, PCR, 5, 10)
    assert np.isfinite(voxels).all()
    np.testing.assert_array_equal(num.sum(), 2)
    ref, ref_coords, ref_num = points_to_voxels(pts[[1, 3]], VOXEL, PCR, 5, 10)
    np.testing.assert_array_equal(voxels, ref)
    np.testing.assert_array_equal(coords, ref_coords)


def test_empty_input():
    voxels, coords, num = points_to_voxels(np.zeros((0, 4), np.float32), VOXEL, PCR, 5, 100)
    assert voxels.shape == (0, 5, 4) and voxels.dtype == np.float32
    assert coords.shape == (0, 3) and coords.dtype == np.int32
    assert num.shape == (0,) and num.dtype == np.int32


def test_torch_in_torch_out():
    rng = np.random.default_rng(4)
    pts = random_points(rng, 500)
    voxels, coords, num = points_to_voxels(torch.from_numpy(pts), VOXEL, PCR, 5, 1000)
    assert isinstance(voxels, torch.Tensor) and voxels.dtype == torch.float32
    assert coords.dtype == torch.int32 and num.dtype == torch.int32
    ref = points_to_voxels(pts, VOXEL, PCR, 5, 1000)
    np.testing.assert_array_equal(voxels.numpy(), ref[0])


def test_input_not_mutated_and_integer_points_accepted():
    rng = np.random.default_rng(5)
    pts = random_points(rng, 300)
    copy = pts.copy()
    points_to_voxels(pts, VOXEL, PCR, 5, 1000)
    np.testing.assert_array_equal(pts, copy)
    ints = np.array([[1, 1, 1, 7]], dtype=np.int64)
    voxels, _, _ = points_to_voxels(ints, [1, 1, 1], [0, 0, 0, 4, 4, 4], 2, 4)
    assert voxels.dtype == np.float32 and voxels[0, 0, 3] == 7


def test_voxel_generator_and_grid_size():
    gen = VoxelGenerator(VOXEL, [0, -75.2, -2, 75.2, 75.2, 4], 5, 150000, num_point_features=4)
    np.testing.assert_array_equal(gen.grid_size, [752, 1504, 40])
    rng = np.random.default_rng(6)
    pts = rng.uniform([0, -75.2, -2, 0], [75.2, 75.2, 4, 1], (1000, 4)).astype(np.float32)
    out = gen.generate(pts)
    ref = points_to_voxels(pts, VOXEL, [0, -75.2, -2, 75.2, 75.2, 4], 5, 150000)
    for a, b in zip(out, ref):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="expected 4 features"):
        gen(pts[:, :3])
    assert "grid_size=[752, 1504, 40]" in repr(gen)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(points=np.zeros((5, 2))), "points: expected shape"),
        (dict(points=np.zeros(5)), "points: expected shape"),
        (dict(voxel_size=[0.1, 0.1]), "voxel_size: expected 3"),
        (dict(voxel_size=[0.1, 0.0, 0.1]), "voxel_size: expected 3 positive"),
        (dict(point_cloud_range=[0, 0, 0, -1, 1, 1]), "point_cloud_range: expected"),
        (dict(point_cloud_range=[0, 0, 0, 1, 1, float("nan")]), "point_cloud_range"),
        (dict(max_points_per_voxel=0), "max_points_per_voxel"),
    ],
)
def test_bad_arguments_name_the_field(kwargs, match):
    args = dict(
        points=np.zeros((5, 4), np.float32),
        voxel_size=VOXEL,
        point_cloud_range=PCR,
        max_points_per_voxel=5,
        max_voxels=10,
    )
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        points_to_voxels(**args)


def test_compute_grid_size_rounds_like_openpcdet():
    np.testing.assert_array_equal(
        compute_grid_size(VOXEL, [0, -75.2, -2, 75.2, 75.2, 4]), [752, 1504, 40]
    )
    np.testing.assert_array_equal(
        compute_grid_size([0.8, 0.8, 1.2], [0, -52.8, -2, 52.8, 52.8, 4]), [66, 132, 5]
    )


def test_matches_spconv_when_installed():
    spconv_utils = pytest.importorskip("spconv.pytorch.utils")
    rng = np.random.default_rng(7)
    pcr = [0, -75.2, -2, 75.2, 75.2, 4]
    pts = rng.uniform([0, -75.2, -2, 0], [75.2, 75.2, 4, 1], (20000, 4)).astype(np.float32)
    pts[:5000, :3] = np.round(pts[:5000, :3], 1)  # many points exactly on voxel borders
    gen = spconv_utils.PointToVoxel(
        vsize_xyz=VOXEL,
        coors_range_xyz=pcr,
        num_point_features=4,
        max_num_voxels=15000,
        max_num_points_per_voxel=3,
    )
    theirs = [t.numpy() for t in gen(torch.from_numpy(pts))]
    ours = points_to_voxels(pts, VOXEL, pcr, 3, 15000)
    for a, b in zip(ours, theirs):
        np.testing.assert_array_equal(a, b)


# --- voxel-point centroids ----------------------------------------------------------------------


def reference_centroids(points, voxel_size, pc_range, stride, batch_idx):
    dtype = points.dtype.type
    order, acc = [], {}
    for i, p in enumerate(points):
        v = reference_voxel_of(p, voxel_size, pc_range, dtype)
        if v is None:
            continue
        key = (int(batch_idx[i]), v[2] // stride, v[1] // stride, v[0] // stride)
        if key not in acc:
            order.append(key)
            acc[key] = []
        acc[key].append(np.asarray(p[:3], dtype=np.float64))
    coords = np.array(order, dtype=np.int32).reshape(-1, 4)
    cents = np.array([np.mean(acc[k], axis=0) for k in order]).reshape(-1, 3)
    counts = np.array([len(acc[k]) for k in order], dtype=np.int32)
    return coords, cents, counts


@pytest.mark.parametrize("stride", [1, 2, 4, 8])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_centroids_match_reference(stride, dtype):
    rng = np.random.default_rng(10 + stride)
    pts = random_points(rng, 2000, dtype=dtype)
    pts[5] = np.nan
    bidx = rng.integers(0, 3, size=pts.shape[0])
    coords, cents, counts = voxel_point_centroids(pts, VOXEL, PCR, stride, batch_idx=bidx)
    rc, rce, rco = reference_centroids(pts, VOXEL, PCR, stride, bidx)
    np.testing.assert_array_equal(coords, rc)
    np.testing.assert_array_equal(counts, rco)
    assert cents.dtype == dtype
    np.testing.assert_allclose(cents, rce, rtol=0, atol=1e-6 if dtype == np.float32 else 1e-12)


def test_centroids_agree_with_voxelization_and_strided_grid():
    rng = np.random.default_rng(20)
    pts = random_points(rng, 1500)
    _, vcoords, vnum = points_to_voxels(pts, VOXEL, PCR, len(pts), len(pts))
    coords, _, counts = voxel_point_centroids(pts, VOXEL, PCR, 1)
    np.testing.assert_array_equal(coords[:, 1:], vcoords)
    np.testing.assert_array_equal(counts, vnum)
    # strided coords are the stride-1 coords integer-divided; counts add up
    coords4, _, counts4 = voxel_point_centroids(pts, VOXEL, PCR, 4)
    assert counts4.sum() == counts.sum()
    assert set(map(tuple, coords4[:, 1:])) == set(map(tuple, vcoords // 4))
    grid = compute_grid_size(VOXEL, PCR)
    assert coords4[:, 3].max() < math.ceil(grid[0] / 4)


def test_centroids_lie_inside_their_voxel_and_empty_input():
    rng = np.random.default_rng(21)
    pts = random_points(rng, 800, dtype=np.float64)
    coords, cents, _ = voxel_point_centroids(pts, VOXEL, PCR, 2)
    lo = np.array(PCR[:3]) + coords[:, [3, 2, 1]] * np.array(VOXEL) * 2
    assert np.all(cents >= lo - 1e-9) and np.all(cents <= lo + np.array(VOXEL) * 2 + 1e-9)
    c, ce, co = voxel_point_centroids(np.zeros((0, 3), np.float32), VOXEL, PCR, 2)
    assert c.shape == (0, 4) and ce.shape == (0, 3) and co.shape == (0,)
    t = voxel_point_centroids(torch.from_numpy(pts), VOXEL, PCR, 2)
    assert all(isinstance(x, torch.Tensor) for x in t)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(stride=0), "stride"),
        (dict(batch_idx=np.zeros(3)), "batch_idx: expected 10"),
        (dict(batch_idx=-np.ones(10)), "batch_idx: expected non-negative"),
        (dict(batch_idx=np.full(10, 0.5)), "batch_idx: expected non-negative integers"),
    ],
)
def test_centroid_bad_arguments(kwargs, match):
    args = dict(points=np.zeros((10, 3), np.float32), voxel_size=VOXEL, point_cloud_range=PCR)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        voxel_point_centroids(**args)
