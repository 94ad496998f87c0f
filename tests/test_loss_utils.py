"""Losses of pcdet_ev.utils.loss_utils against slow hand-written references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pcdet_ev.utils.loss_utils import (
    FocalLossCenterNet,
    RegLossCenterNet,
    WeightedSmoothL1Loss,
    get_corner_loss_lidar,
)


def _focal_reference(pred: np.ndarray, gt: np.ndarray, mask=None) -> float:
    pos = neg = 0.0
    num_pos = 0
    for idx in np.ndindex(pred.shape):
        if mask is not None and not mask[idx[0], idx[2], idx[3]]:
            continue
        p, g = float(pred[idx]), float(gt[idx])
        if g == 1:
            pos += math.log(p) * (1 - p) ** 2
            num_pos += 1
        else:
            neg += math.log(1 - p) * p**2 * (1 - g) ** 4
    return -(pos + neg) / num_pos if num_pos else -neg


def _heatmap_case(seed: int, with_peaks: bool):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(0, 0.95, (2, 3, 5, 6))
    if with_peaks:
        gt[0, 1, 2, 3] = gt[1, 0, 4, 5] = gt[1, 2, 0, 0] = 1.0
    pred = np.clip(rng.uniform(0, 1, gt.shape), 1e-4, 1 - 1e-4)
    return pred, gt


@pytest.mark.parametrize("with_peaks", [True, False])
def test_focal_loss_matches_reference(with_peaks: bool) -> None:
    pred, gt = _heatmap_case(0, with_peaks)
    got = FocalLossCenterNet()(torch.from_numpy(pred), torch.from_numpy(gt))
    assert got.item() == pytest.approx(_focal_reference(pred, gt), rel=1e-10)


def test_focal_loss_with_mask_matches_reference() -> None:
    pred, gt = _heatmap_case(1, True)
    mask = np.random.default_rng(2).uniform(size=(2, 5, 6)) > 0.3
    mask[0, 2, 3] = True
    got = FocalLossCenterNet()(
        torch.from_numpy(pred), torch.from_numpy(gt), mask=torch.from_numpy(mask)
    )
    assert got.item() == pytest.approx(_focal_reference(pred, gt, mask), rel=1e-10)


def test_reg_loss_matches_reference() -> None:
    rng = np.random.default_rng(3)
    b, d, h, w, m = 2, 4, 3, 5, 6
    output = rng.normal(size=(b, d, h, w))
    ind = rng.integers(0, h * w, size=(b, m))
    mask = np.array([[1, 1, 0, 1, 0, 0], [0, 1, 1, 0, 0, 0]])
    target = rng.normal(size=(b, m, d))
    target[1, 2, 3] = np.nan  # ignored: no loss for that code
    expected = np.zeros(d)
    for bi in range(b):
        for k in range(m):
            if not mask[bi, k]:
                continue
            y, x = divmod(int(ind[bi, k]), w)
            for c in range(d):
                if not np.isnan(target[bi, k, c]):
                    expected[c] += abs(output[bi, c, y, x] - target[bi, k, c])
    expected /= mask.sum()
    got = RegLossCenterNet()(
        torch.from_numpy(output),
        torch.from_numpy(mask),
        torch.from_numpy(ind),
        torch.from_numpy(target),
    )
    assert got.shape == (d,)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12)


def test_reg_loss_without_objects_is_zero_with_gradient() -> None:
    output = torch.randn(1, 2, 3, 3, requires_grad=True)
    loss = RegLossCenterNet()(
        output,
        torch.zeros(1, 4, dtype=torch.long),
        torch.zeros(1, 4, dtype=torch.long),
        torch.randn(1, 4, 2),
    )
    loss.sum().backward()
    assert torch.equal(loss, torch.zeros(2)) and output.grad is not None


def _smooth_l1_ref(x: float, beta: float) -> float:
    if beta < 1e-5:
        return abs(x)
    return 0.5 * x * x / beta if abs(x) < beta else abs(x) - 0.5 * beta


def test_weighted_smooth_l1_matches_reference() -> None:
    rng = np.random.default_rng(4)
    inp = rng.normal(size=(2, 3, 4))
    tgt = inp + rng.normal(scale=0.2, size=inp.shape)
    tgt[0, 1, 2] = np.nan
    weights = rng.uniform(size=(2, 3))
    code_weights = [1.0, 0.5, 2.0, 0.0]
    beta = 1.0 / 9.0
    loss_fn = WeightedSmoothL1Loss(beta=beta, code_weights=code_weights)
    got = loss_fn(torch.from_numpy(inp), torch.from_numpy(tgt), torch.from_numpy(weights))
    assert got.shape == (2, 3, 4)
    for idx in np.ndindex(inp.shape):
        t = inp[idx] if np.isnan(tgt[idx]) else tgt[idx]
        diff = (inp[idx] - t) * code_weights[idx[2]]
        expected = _smooth_l1_ref(diff, beta) * weights[idx[0], idx[1]]
        assert got[idx].item() == pytest.approx(expected, rel=1e-6, abs=1e-12)
    assert got[0, 1, 2].item() == 0.0  # the NaN target
    # OpenPCDet keeps code_weights out of the state dict; so must we (checkpoints load).
    assert list(loss_fn.state_dict()) == []


def test_weighted_smooth_l1_plain_l1_and_no_weights() -> None:
    inp = torch.tensor([[[0.05, -2.0]]])
    tgt = torch.zeros(1, 1, 2)
    got = WeightedSmoothL1Loss(beta=0.0)(inp, tgt)
    assert torch.allclose(got, torch.tensor([[[0.05, 2.0]]]))
    got = WeightedSmoothL1Loss()(inp, tgt)  # beta 1/9: quadratic below, linear above
    assert got[0, 0, 0].item() == pytest.approx(0.5 * 0.05**2 * 9)
    assert got[0, 0, 1].item() == pytest.approx(2.0 - 0.5 / 9)


def _corners_ref(box: np.ndarray) -> np.ndarray:
    x, y, z, dx, dy, dz, h = box
    out = []
    for sz in (-1, 1):
        for sx, sy in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
            lx, ly = sx * dx / 2, sy * dy / 2
            out.append(
                [
                    x + lx * math.cos(h) - ly * math.sin(h),
                    y + lx * math.sin(h) + ly * math.cos(h),
                    z + sz * dz / 2,
                ]
            )
    return np.array(out)


def _corner_loss_ref(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    res = []
    for p, g in zip(pred, gt):
        g_flip = g.copy()
        g_flip[6] += math.pi
        cp, cg, cf = _corners_ref(p), _corners_ref(g), _corners_ref(g_flip)
        dist = np.minimum(np.linalg.norm(cp - cg, axis=1), np.linalg.norm(cp - cf, axis=1))
        res.append(np.mean([_smooth_l1_ref(d, 1.0) for d in dist]))
    return np.array(res)


def _random_boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    boxes = np.concatenate(
        [rng.normal(size=(n, 3)) * 5, rng.uniform(0.5, 4, (n, 3)), rng.uniform(-3, 3, (n, 1))],
        axis=1,
    )
    return boxes


def test_corner_loss_matches_reference_and_backward() -> None:
    rng = np.random.default_rng(5)
    gt = _random_boxes(rng, 6)
    pred = gt + rng.normal(scale=0.5, size=gt.shape)
    pred[:, 6] += np.array([0, 0, math.pi, 0, 0.2, -math.pi])  # flipped predictions too
    pred_t = torch.from_numpy(pred).requires_grad_(True)
    got = get_corner_loss_lidar(pred_t, torch.from_numpy(gt))
    assert got.shape == (6,)
    np.testing.assert_allclose(got.detach().numpy(), _corner_loss_ref(pred, gt), rtol=1e-9)
    got.sum().backward()
    assert torch.isfinite(pred_t.grad).all() and pred_t.grad.abs().sum() > 0


def test_corner_loss_equal_for_flipped_gt() -> None:
    rng = np.random.default_rng(6)
    gt = torch.from_numpy(_random_boxes(rng, 5))
    pred = gt + torch.from_numpy(rng.normal(scale=0.3, size=(5, 7)))
    flipped = gt.clone()
    flipped[:, 6] += math.pi
    a, b = get_corner_loss_lidar(pred, gt), get_corner_loss_lidar(pred, flipped)
    assert torch.allclose(a, b, atol=1e-9)
    assert (a > 0).all()
    # A perfect prediction (or its flip) costs nothing.
    assert torch.allclose(get_corner_loss_lidar(flipped, gt), torch.zeros_like(a), atol=1e-9)
