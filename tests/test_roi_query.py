"""ball_query_centroids against a brute-force reference written here from the contract.

Reference: for each query, every centroid of the same sample with d^2 < r^2 (float64 from the
input values), in increasing index order, the first nsample kept, -1 after them.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pcdet_ev.ops.roi_query import ball_query_centroids


def brute_force(q, qb, s, sb, radius, nsample):
    idx = np.full((len(q), nsample), -1, dtype=np.int32)
    count = np.zeros(len(q), dtype=np.int32)
    s64 = s.astype(np.float64)
    for i in range(len(q)):
        d2 = ((s64 - q[i].astype(np.float64)) ** 2).sum(axis=1)
        hits = np.nonzero((d2 < radius * radius) & (sb == qb[i]))[0][:nsample]
        idx[i, : len(hits)] = hits
        count[i] = len(hits)
    return idx, count


def check(q, qb, s, sb, radius, nsample):
    idx, count = ball_query_centroids(q, qb, s, sb, radius, nsample)
    ref_idx, ref_count = brute_force(q, qb, s, sb, radius, nsample)
    assert idx.dtype == np.int32 and count.dtype == np.int32
    np.testing.assert_array_equal(count, ref_count)
    np.testing.assert_array_equal(idx, ref_idx)
    return idx, count


@pytest.mark.parametrize("seed", range(6))
def test_random_against_brute_force(seed):
    rng = np.random.default_rng(seed)
    m, p = int(rng.integers(50, 400)), int(rng.integers(20, 200))
    nb = int(rng.integers(1, 4))
    # Clustered centroids (as on object surfaces) so that balls often hold more than nsample.
    centres = rng.uniform(-5, 5, (5, 3))
    s = (centres[rng.integers(0, 5, m)] + rng.normal(0, 0.7, (m, 3))).astype(np.float32)
    q = (centres[rng.integers(0, 5, p)] + rng.normal(0, 1.0, (p, 3))).astype(np.float32)
    sb, qb = rng.integers(0, nb, m), rng.integers(0, nb, p)
    radius, nsample = float(rng.uniform(0.6, 2.0)), int(rng.integers(1, 13))
    idx, count = check(q, qb, s, sb, radius, nsample)
    assert count.max() == nsample  # the truncation to nsample was exercised


def test_several_batches_never_mix():
    rng = np.random.default_rng(1)
    s = rng.uniform(-1, 1, (300, 3)).astype(np.float32)
    sb = np.repeat(np.arange(3), 100)
    q = rng.uniform(-1, 1, (90, 3)).astype(np.float32)
    qb = np.repeat(np.array([2, 0, 1]), 30)
    idx, count = check(q, qb, s, sb, 0.6, 32)
    valid = idx >= 0
    assert np.all(sb[idx[valid]] == np.broadcast_to(qb[:, None], idx.shape)[valid])
    # A query of a sample without centroids finds nothing.
    idx, count = check(q, np.full(90, 5), s, sb, 0.6, 4)
    assert count.sum() == 0


def test_empty_centroids_and_empty_queries():
    q = np.zeros((4, 3), np.float32)
    idx, count = check(
        q, np.zeros(4, np.int64), np.zeros((0, 3), np.float32), np.zeros(0, int), 1.0, 3
    )
    assert idx.shape == (4, 3) and np.all(idx == -1) and np.all(count == 0)
    s = np.ones((5, 3), np.float32)
    idx, count = check(np.zeros((0, 3), np.float32), np.zeros(0, int), s, np.zeros(5, int), 1.0, 3)
    assert idx.shape == (0, 3) and count.shape == (0,)


def test_radius_zero_gives_no_hits():
    s = np.zeros((3, 3), np.float32)  # coincident with the query
    idx, count = check(np.zeros((2, 3), np.float32), np.zeros(2, int), s, np.zeros(3, int), 0.0, 2)
    assert np.all(count == 0) and np.all(idx == -1)


def test_nsample_larger_than_hits_pads():
    s = np.array([[0, 0, 0], [0.1, 0, 0], [5, 5, 5]], np.float32)
    idx, count = check(np.zeros((1, 3), np.float32), np.zeros(1, int), s, np.zeros(3, int), 1.0, 6)
    np.testing.assert_array_equal(idx[0], [0, 1, -1, -1, -1, -1])
    assert count[0] == 2
    padded, count2 = ball_query_centroids(
        np.zeros((2, 3), np.float32), np.array([0, 1]), s, np.zeros(3, int), 1.0, 4, True
    )
    np.testing.assert_array_equal(padded, [[0, 1, 0, 0], [-1, -1, -1, -1]])
    np.testing.assert_array_equal(count2, [2, 0])


def test_points_exactly_on_the_radius_are_outside():
    # 0.5 and 0.25 are exact in float32 and float64: d^2 == r^2 exactly, and the test is strict.
    s = np.array([[0.5, 0, 0], [0, -0.5, 0], [0, 0, 0.25], [0.49, 0, 0], [0, 0, 0.5]], np.float32)
    idx, count = check(np.zeros((1, 3), np.float32), np.zeros(1, int), s, np.zeros(5, int), 0.5, 8)
    np.testing.assert_array_equal(idx[0, :2], [2, 3])
    assert count[0] == 2


def test_index_order_across_cells():
    # Hits spread over several grid cells must still come out in increasing index order.
    rng = np.random.default_rng(3)
    s = rng.uniform(-1, 1, (2000, 3)).astype(np.float32)
    q = np.zeros((1, 3), np.float32)
    idx, _ = check(q, np.zeros(1, int), s, np.zeros(2000, int), 1.0, 20)
    assert np.all(np.diff(idx[0]) > 0)


def test_far_apart_and_tiny_radius():
    # A huge extent with a tiny radius forces the coarser cell fallback; results stay exact.
    s = np.array([[-1e5, 0, 0], [1e5, 0, 0], [1e5, 1e-4, 0], [0, 0, 1e4]], np.float32)
    q = np.array([[1e5, 0, 0], [-1e5, 1e-4, 0]], np.float32)
    check(q, np.zeros(2, int), s, np.zeros(4, int), 1e-3, 4)


def test_hash_table_path_for_large_extents():
    # 2 km x 2 km x 20 m at r = 0.5 is 8e7 cells: too many for the direct cell array.
    rng = np.random.default_rng(5)
    s = np.concatenate(
        [rng.uniform([-1000, -1000, -10], [1000, 1000, 10], (500, 3)), rng.normal(0, 0.5, (300, 3))]
    ).astype(np.float32)
    q = np.concatenate([s[:50] + rng.normal(0, 0.3, (50, 3)), rng.normal(0, 0.5, (50, 3))])
    check(q.astype(np.float32), np.zeros(100, int), s, np.zeros(800, int), 0.5, 8)


def test_torch_in_torch_out():
    rng = np.random.default_rng(4)
    s = torch.from_numpy(rng.uniform(-1, 1, (50, 3)).astype(np.float32))
    q = torch.from_numpy(rng.uniform(-1, 1, (10, 3)).astype(np.float32))
    idx, count = ball_query_centroids(
        q, torch.zeros(10, dtype=torch.long), s, torch.zeros(50, dtype=torch.int32), 0.5, 4
    )
    assert isinstance(idx, torch.Tensor) and idx.dtype == torch.int32 and idx.shape == (10, 4)
    ref_idx, ref_count = brute_force(q.numpy(), np.zeros(10), s.numpy(), np.zeros(50), 0.5, 4)
    np.testing.assert_array_equal(idx.numpy(), ref_idx)
    np.testing.assert_array_equal(count.numpy(), ref_count)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"grid_points": np.zeros((3, 2), np.float32)}, "grid_points"),
        ({"grid_points": np.zeros((3, 3), np.int32)}, "grid_points"),
        ({"centroids": np.full((2, 3), np.nan, np.float32)}, "centroids"),
        ({"grid_batch": np.zeros(4, int)}, "grid_batch"),
        ({"centroid_batch": np.zeros(2, np.float32)}, "centroid_batch"),
        ({"centroid_batch": np.array([0, -1])}, "centroid_batch"),
        ({"radius": -1.0}, "radius"),
        ({"radius": float("inf")}, "radius"),
        ({"nsample": 0}, "nsample"),
        ({"nsample": 2.5}, "nsample"),
    ],
)
def test_bad_input_raises_one_line_value_error(kwargs, match):
    args = {
        "grid_points": np.zeros((3, 3), np.float32),
        "grid_batch": np.zeros(3, int),
        "centroids": np.zeros((2, 3), np.float32),
        "centroid_batch": np.zeros(2, int),
        "radius": 1.0,
        "nsample": 4,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=match) as err:
        ball_query_centroids(**args)
    assert "\n" not in str(err.value)
