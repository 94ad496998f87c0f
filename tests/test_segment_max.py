"""ops.segment_max against a plain loop over the segments, on random and edge-case inputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pcdet_ev.ops.segment_max import segment_max


def _reference(values: np.ndarray, starts: np.ndarray) -> np.ndarray:
    out = np.zeros((len(starts) - 1, values.shape[1]), dtype=values.dtype)
    for p in range(len(starts) - 1):
        rows = values[starts[p] : starts[p + 1]]
        if len(rows):
            out[p] = rows.max(axis=0)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_segment_max_equals_the_loop(seed):
    rng = np.random.default_rng(seed)
    counts = rng.integers(0, 9, size=500)
    counts[:3] = 0  # empty segments first, and a run of them
    counts[-1] = 0
    starts = np.concatenate([[0], np.cumsum(counts)])
    values = rng.normal(size=(int(starts[-1]), 7)).astype(np.float32)
    want = _reference(values, starts)
    np.testing.assert_array_equal(segment_max(values, starts), want)
    got = segment_max(torch.from_numpy(values), torch.from_numpy(starts))
    assert isinstance(got, torch.Tensor) and got.dtype == torch.float32
    np.testing.assert_array_equal(got.numpy(), want)
    # equal to the scatter it replaces
    rows = torch.repeat_interleave(torch.arange(len(counts)), torch.from_numpy(counts))
    scatter = torch.zeros(len(counts), 7).scatter_reduce_(
        0, rows[:, None].expand(-1, 7), torch.from_numpy(values), "amax", include_self=False
    )
    assert torch.equal(got, scatter)


def test_segment_max_edge_cases():
    assert segment_max(np.zeros((0, 3), np.float32), np.zeros(5, np.int64)).shape == (4, 3)
    assert segment_max(np.zeros((0, 3)), np.zeros(1, np.int64)).shape == (0, 3)
    one = np.array([[-2.0, 3.0]])  # a single negative row stays negative (no zero floor)
    np.testing.assert_array_equal(segment_max(one, [0, 1]), one)
    f64 = segment_max(np.array([[1.0], [5.0], [2.0]]), [0, 2, 3])
    assert f64.dtype == np.float64 and f64.tolist() == [[5.0], [2.0]]


@pytest.mark.parametrize(
    "values, starts, match",
    [
        (np.zeros((4, 2)), [0, 2, 3], "from 0 to N = 4"),
        (np.zeros((4, 2)), [1, 4], "from 0 to N = 4"),
        (np.zeros((4, 2)), [0, 3, 2, 4], "non-decreasing"),
        (np.zeros(4), [0, 4], "values: expected \\(N, C\\)"),
        (np.zeros((4, 2), np.int32), [0, 4], "expected a float array"),
    ],
)
def test_segment_max_bad_input(values, starts, match):
    with pytest.raises(ValueError, match=match):
        segment_max(values, np.asarray(starts))
