"""Anchors and their targets (OpenPCDet's AnchorGenerator and AxisAlignedTargetAssigner):
hand-made cases and a per-anchor reference of the assignment rules."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pcdet_ev.models.dense_heads.anchor_generator import AnchorClassConfig, generate_anchors
from pcdet_ev.models.dense_heads.axis_aligned_target_assigner import (
    assign_anchor_targets,
    nearest_bev_iou,
)
from pcdet_ev.utils.box_coder_utils import ResidualCoder

CLASSES = ["Vehicle", "Pedestrian", "Cyclist"]


def vehicle(align=False, heights=-0.6):
    return AnchorClassConfig("Vehicle", ((4.7, 2.1, 1.7),), (0.0, 1.57), heights, align)


def test_anchor_centres_span_the_range_edge_to_edge_or_sit_at_cell_centres():
    rng = [-10.0, -6.0, -2.0, 10.0, 6.0, 4.0]
    (a,) = generate_anchors(rng, (5, 4), [vehicle()])
    assert a.shape == (1, 4, 5, 1, 2, 7)
    np.testing.assert_allclose(a[0, 0, :, 0, 0, 0], [-10, -5, 0, 5, 10])
    np.testing.assert_allclose(a[0, :, 0, 0, 0, 1], [-6, -2, 2, 6])
    np.testing.assert_allclose(a[0, 0, 0, 0, :, 6], [0.0, 1.57])
    assert a[0, 0, 0, 0, 0, 2] == pytest.approx(-0.6 + 1.7 / 2)  # bottom -> centre
    (c,) = generate_anchors(rng, (5, 4), [vehicle(align=True)])
    np.testing.assert_allclose(c[0, 0, :, 0, 0, 0], [-8, -4, 0, 4, 8])
    np.testing.assert_allclose(c[0, :, 0, 0, 0, 1], [-4.5, -1.5, 1.5, 4.5])


def reference_nearest_iou(a, b):
    def aligned(box):
        r = abs((box[6] + math.pi / 2) % math.pi - math.pi / 2)
        sx, sy = (box[4], box[3]) if r >= math.pi / 4 else (box[3], box[4])
        return box[0] - sx / 2, box[1] - sy / 2, box[0] + sx / 2, box[1] + sy / 2

    out = np.zeros((len(a), len(b)))
    for i, p in enumerate(a):
        for j, q in enumerate(b):
            p0, p1, p2, p3 = aligned(p)
            q0, q1, q2, q3 = aligned(q)
            inter = max(0.0, min(p2, q2) - max(p0, q0)) * max(0.0, min(p3, q3) - max(p1, q1))
            union = (p2 - p0) * (p3 - p1) + (q2 - q0) * (q3 - q1) - inter
            out[i, j] = inter / max(union, 1e-6)
    return out


def test_nearest_bev_iou_turns_boxes_to_their_nearest_axis():
    rng = np.random.default_rng(0)
    a = np.column_stack(
        [rng.uniform(-3, 3, (40, 3)), rng.uniform(0.5, 4, (40, 3)), rng.uniform(-7, 7, 40)]
    )
    b = np.column_stack(
        [rng.uniform(-3, 3, (9, 3)), rng.uniform(0.5, 4, (9, 3)), rng.uniform(-7, 7, 9)]
    )
    b[0, 6], b[1, 6] = math.pi / 4 - 1e-3, math.pi / 4 + 1e-3  # either side of the swap
    got = nearest_bev_iou(torch.tensor(a), torch.tensor(b)).numpy()
    np.testing.assert_allclose(got, reference_nearest_iou(a, b), atol=1e-9)
    # a box turned by 90 degrees is its own swapped axis-aligned twin
    box = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, math.pi / 2]])
    twin = torch.tensor([[0.0, 0.0, 0.0, 2.0, 4.0, 1.5, 0.0]])
    assert nearest_bev_iou(box, twin).item() == pytest.approx(1.0)


def reference_assign(anchors, gts, classes, names, thresholds, anchor_names):
    """Per anchor, in OpenPCDet's order of rules: (labels, best gt index or -1)."""
    labels, best = [], []
    for a_set, name, (matched, unmatched) in zip(anchors, anchor_names, thresholds):
        flat = a_set.reshape(-1, 7).numpy()
        mine = [k for k in range(len(gts)) if names[classes[k] - 1] == name]
        lab = np.full(len(flat), -1)
        arg = np.full(len(flat), -1)
        if not mine:
            lab[:] = 0
        else:
            iou = reference_nearest_iou(flat, gts[mine])
            for i in range(len(flat)):
                j = int(np.argmax(iou[i]))
                arg[i] = mine[j]
                if iou[i, j] < unmatched:
                    lab[i] = 0
                if iou[i, j] >= matched:
                    lab[i] = classes[mine[j]]
            for j in range(len(mine)):
                top = iou[:, j].max()
                if top > 0:
                    for i in np.flatnonzero(iou[:, j] == top):
                        lab[i] = classes[arg[i]]
        h, w = a_set.shape[1], a_set.shape[2]
        labels.append(lab.reshape(h, w, -1))
        best.append(arg.reshape(h, w, -1))
    return np.concatenate(labels, axis=2).reshape(-1), np.concatenate(best, axis=2).reshape(-1)


def test_assignment_matches_a_per_anchor_reference_with_ties_and_an_empty_class():
    rng_ = [-8.0, -8.0, -2.0, 8.0, 8.0, 4.0]
    cfgs = [
        vehicle(),
        AnchorClassConfig("Pedestrian", ((0.9, 0.9, 1.7),), (0.0, 1.57), -0.6, False),
        AnchorClassConfig("Cyclist", ((1.8, 0.8, 1.7),), (0.0, 1.57), -0.6, False),
    ]
    anchors = generate_anchors(rng_, (9, 9), cfgs)
    thresholds = [(0.55, 0.4), (0.5, 0.35), (0.5, 0.35)]
    gts = np.array(
        [
            [0.0, 0.0, 0.2, 4.7, 2.1, 1.7, 0.0, 1],  # on an anchor: IoU 1
            [4.0, -4.0, 0.2, 4.0, 2.0, 1.6, 1.2, 1],  # turned: nearest axis swaps sizes
            [-3.0, 3.0, 0.2, 0.8, 0.8, 1.7, 0.3, 2],
            [-5.0, -5.0, 0.2, 0.3, 0.3, 1.7, 0.0, 2],  # tiny: only its forced anchors
            [1.0, 1.0, 0.2, 2.0, 2.0, 1.7, 0.0, 1],  # equidistant from 4 anchors: a tie
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0],  # padding
        ]
    )
    coder = ResidualCoder()
    got = assign_anchor_targets(
        anchors,
        torch.tensor(gts)[None].float(),
        CLASSES,
        [c.class_name for c in cfgs],
        thresholds,
        coder,
    )
    real = gts[:5]
    lab, arg = reference_assign(
        anchors,
        real[:, :7],
        real[:, 7].astype(int),
        CLASSES,
        thresholds,
        [c.class_name for c in cfgs],
    )
    np.testing.assert_array_equal(got["box_cls_labels"][0].numpy(), lab)
    assert (lab == 3).sum() == 0 and (lab == 0).sum() > 0 and (lab == -1).sum() > 0
    # the tie: several anchors forced by the 2 x 2 box
    assert (lab == 1).sum() >= 4
    flat = torch.cat([a.reshape(9, 9, -1, 7) for a in anchors], dim=2).reshape(-1, 7)
    fg = lab > 0
    want = coder.encode_torch(torch.tensor(real[arg[fg], :7]).float(), flat[fg])
    torch.testing.assert_close(got["box_reg_targets"][0][torch.tensor(fg)], want)
    assert torch.all(got["box_reg_targets"][0][torch.tensor(~fg)] == 0)
    np.testing.assert_array_equal(got["reg_weights"][0].numpy(), fg.astype(np.float32))
    # the flat order: location-major, then the classes' anchors (the head's channels)
    assert got["box_cls_labels"].shape == (1, 9 * 9 * 6)


def test_no_boxes_makes_every_anchor_negative():
    anchors = generate_anchors([-4, -4, -2, 4, 4, 4], (3, 3), [vehicle()])
    got = assign_anchor_targets(
        anchors, torch.zeros(2, 1, 8), CLASSES, ["Vehicle"], [(0.6, 0.45)], ResidualCoder()
    )
    assert torch.all(got["box_cls_labels"] == 0) and torch.all(got["reg_weights"] == 0)


def _head_cfg(stride=1):
    import yaml
    from easydict import EasyDict

    return EasyDict(
        yaml.safe_load(
            f"""
NAME: AnchorHeadSingle
USE_DIRECTION_CLASSIFIER: True
DIR_OFFSET: 0.78539
DIR_LIMIT_OFFSET: 0.0
NUM_DIR_BINS: 2
ANCHOR_GENERATOR_CONFIG:
  - {{class_name: Vehicle, anchor_sizes: [[4.7, 2.1, 1.7]], anchor_rotations: [0, 1.57],
      anchor_bottom_heights: [0], feature_map_stride: {stride}, matched_threshold: 0.55,
      unmatched_threshold: 0.4}}
  - {{class_name: Pedestrian, anchor_sizes: [[0.91, 0.86, 1.73]], anchor_rotations: [0, 1.57],
      anchor_bottom_heights: [0], feature_map_stride: {stride}, matched_threshold: 0.5,
      unmatched_threshold: 0.35}}
TARGET_ASSIGNER_CONFIG: {{NAME: AxisAlignedTargetAssigner, POS_FRACTION: -1.0}}
LOSS_CONFIG:
  LOSS_WEIGHTS: {{cls_weight: 1.0, loc_weight: 2.0, dir_weight: 0.2,
                  code_weights: [1, 1, 1, 1, 1, 1, 1]}}
"""
        )
    )


def _head(cfg=None, grid=(8, 6, 1), **kwargs):
    from pcdet_ev.models.dense_heads import AnchorHeadSingle

    rng_ = [0.0, -6.0, -2.0, 16.0, 6.0, 4.0]
    cfg = _head_cfg() if cfg is None else cfg
    return AnchorHeadSingle(cfg, 5, 3, CLASSES, grid, rng_, (2.0, 2.0, 6.0), **kwargs)


def test_decoding_puts_the_heading_into_the_predicted_direction_bin():
    head = _head()
    n = head.flat_anchors(torch.device("cpu")).shape[0]
    assert n == 6 * 8 * 4
    codes = torch.zeros(1, 6, 8, 4 * 7)
    codes[..., 6::7] = 2.5  # every anchor's heading + 2.5 rad
    dir_logits = torch.zeros(1, 6, 8, 4 * 2)
    dir_logits[..., 0::2] = 1.0  # bin 0 everywhere
    cls, boxes = head.generate_predicted_boxes(1, torch.zeros(1, 6, 8, 12), codes, dir_logits)
    anchors = head.flat_anchors(torch.device("cpu"))
    raw = anchors[:, 6] + 2.5
    # bin 0 covers [DIR_OFFSET, DIR_OFFSET + pi): the heading there or turned by pi into it
    want = (raw - 0.78539) % math.pi + 0.78539
    torch.testing.assert_close(boxes[0, :, 6], want)
    assert cls.shape == (1, n, 3)
    dir_logits = dir_logits.flip(-1)  # bin 1: the other half turn
    _, boxes = head.generate_predicted_boxes(1, torch.zeros(1, 6, 8, 12), codes, dir_logits)
    torch.testing.assert_close(boxes[0, :, 6], want + math.pi)


def test_losses_match_a_direct_computation():
    torch.manual_seed(0)
    head = _head()
    head.train()
    gt = torch.tensor(
        [[[6.0, 1.0, 0.8, 4.5, 2.0, 1.6, 2.9, 1], [10.0, -3.0, 0.9, 0.9, 0.8, 1.7, -0.4, 2]]]
    )
    feats = torch.randn(1, 5, 6, 8)
    head({"spatial_features_2d": feats, "gt_boxes": gt})
    loss, tb = head.get_loss()
    ret = {k: v.detach() for k, v in head.forward_ret_dict.items()}
    labels = ret["box_cls_labels"][0].long()
    pos = labels > 0
    n_pos = max(int(pos.sum()), 1)
    assert int(pos.sum()) >= 2
    logits = ret["cls_preds"].reshape(-1, 3)
    target = torch.zeros_like(logits)
    target[pos, labels[pos] - 1] = 1.0
    p = torch.sigmoid(logits)
    focal = []
    for t, q in zip(target.flatten().tolist(), p.flatten().tolist()):
        alpha = 0.25 if t == 1 else 0.75
        pt = 1 - q if t == 1 else q
        bce = -math.log(q) if t == 1 else -math.log(1 - q)
        focal.append(alpha * pt**2 * bce)
    w = (labels >= 0).float().repeat_interleave(3)
    assert tb["rpn_loss_cls"] == pytest.approx(
        float((torch.tensor(focal) * w).sum()) / n_pos, rel=1e-4
    )
    codes = ret["box_preds"].reshape(-1, 7)[pos]
    tgt = ret["box_reg_targets"][0][pos]
    diff = torch.cat([codes[:, :6] - tgt[:, :6], torch.sin(codes[:, 6:] - tgt[:, 6:])], dim=1)
    beta = 1 / 9
    sl1 = torch.where(diff.abs() < beta, 0.5 * diff**2 / beta, diff.abs() - 0.5 * beta)
    assert tb["rpn_loss_loc"] == pytest.approx(2.0 * float(sl1.sum()) / n_pos, rel=1e-4)
    anchors = head.flat_anchors(torch.device("cpu"))[pos]
    heading = tgt[:, 6] + anchors[:, 6]
    bins = (((heading - 0.78539) % (2 * math.pi)) // math.pi).long()
    ce = torch.nn.functional.cross_entropy(
        ret["dir_cls_preds"].reshape(-1, 2)[pos], bins, reduction="sum"
    )
    assert tb["rpn_loss_dir"] == pytest.approx(0.2 * float(ce) / n_pos, rel=1e-4)
    assert loss.item() == pytest.approx(
        tb["rpn_loss_cls"] + tb["rpn_loss_loc"] + tb["rpn_loss_dir"], rel=1e-6
    )


def test_anchor_head_refuses_what_it_does_not_do():
    from pcdet_ev.config import ConfigError

    cfg = _head_cfg()
    cfg.TARGET_ASSIGNER_CONFIG.POS_FRACTION = 0.5
    with pytest.raises(ConfigError, match="POS_FRACTION: anchor sampling is not supported"):
        _head(cfg)
    cfg = _head_cfg()
    cfg.ANCHOR_GENERATOR_CONFIG[1].feature_map_stride = 2
    with pytest.raises(ConfigError, match="same feature_map_stride"):
        _head(cfg)
    cfg = _head_cfg()
    cfg.ANCHOR_GENERATOR_CONFIG[0].class_name = "Truck"
    with pytest.raises(ConfigError, match=r"\[0\]\.class_name: 'Truck' is not in"):
        _head(cfg)
    with pytest.raises(ConfigError, match="before a RoI head"):
        _head(_head_cfg(), predict_boxes_when_training=True)
    head = _head(_head_cfg())
    with pytest.raises(ValueError, match=r"expected \(B, C, 6, 8\)"):
        head.eval()({"spatial_features_2d": torch.zeros(1, 5, 6, 9)})
