"""CenterHead: CenterNet targets, loss, decoding and config checks (small maps, CPU)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from pcdet_ev.config import ConfigError
from pcdet_ev.models.dense_heads import CenterHead
from pcdet_ev.models.model_utils import centernet_utils
from pcdet_ev.models.module_config import check_module_cfg
from pcdet_ev.registry import DENSE_HEAD

CLASS_NAMES = ["Vehicle", "Pedestrian", "Cyclist"]

# The DENSE_HEAD section of OpenPCDet's tools/cfgs/waymo_models/centerpoint.yaml, verbatim.
OPENPCDET_CENTERPOINT_DENSE_HEAD = {
    "NAME": "CenterHead",
    "CLASS_AGNOSTIC": False,
    "CLASS_NAMES_EACH_HEAD": [["Vehicle", "Pedestrian", "Cyclist"]],
    "SHARED_CONV_CHANNEL": 64,
    "USE_BIAS_BEFORE_NORM": True,
    "NUM_HM_CONV": 2,
    "SEPARATE_HEAD_CFG": {
        "HEAD_ORDER": ["center", "center_z", "dim", "rot"],
        "HEAD_DICT": {
            "center": {"out_channels": 2, "num_conv": 2},
            "center_z": {"out_channels": 1, "num_conv": 2},
            "dim": {"out_channels": 3, "num_conv": 2},
            "rot": {"out_channels": 2, "num_conv": 2},
        },
    },
    "TARGET_ASSIGNER_CONFIG": {
        "FEATURE_MAP_STRIDE": 8,
        "NUM_MAX_OBJS": 500,
        "GAUSSIAN_OVERLAP": 0.1,
        "MIN_RADIUS": 2,
    },
    "LOSS_CONFIG": {
        "LOSS_WEIGHTS": {
            "cls_weight": 1.0,
            "loc_weight": 2.0,
            "code_weights": [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0],
        }
    },
    "POST_PROCESSING": {
        "SCORE_THRESH": 0.1,
        "POST_CENTER_LIMIT_RANGE": [-75.2, -75.2, -2, 75.2, 75.2, 4],
        "MAX_OBJ_PER_SAMPLE": 500,
        "NMS_CONFIG": {
            "NMS_TYPE": "nms_gpu",
            "NMS_THRESH": 0.7,
            "NMS_PRE_MAXSIZE": 4096,
            "NMS_POST_MAXSIZE": 500,
        },
    },
}
WAYMO_GRID = dict(
    grid_size=[1504, 1504, 40],
    point_cloud_range=[-75.2, -75.2, -2.0, 75.2, 75.2, 4.0],
    voxel_size=[0.1, 0.1, 0.15],
)

# Small test geometry: 0.8 m cells, a 16 x 16 map over x in [0, 12.8), y in [-6.4, 6.4).
PCR = [0.0, -6.4, -2.0, 12.8, 6.4, 4.0]
VOXEL = [0.1, 0.1, 0.15]
GRID = [128, 128, 40]
MAP = 16


@pytest.fixture(autouse=True)
def _one_thread():
    """The maps here are tiny: extra intra-op threads only add contention (15x slower on a busy
    2-core machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def small_cfg(**post) -> dict:
    cfg = copy.deepcopy(OPENPCDET_CENTERPOINT_DENSE_HEAD)
    cfg["CLASS_NAMES_EACH_HEAD"] = [["Vehicle"], ["Pedestrian", "Cyclist"]]
    cfg["SHARED_CONV_CHANNEL"] = 8
    cfg["TARGET_ASSIGNER_CONFIG"]["NUM_MAX_OBJS"] = 6
    cfg["POST_PROCESSING"]["POST_CENTER_LIMIT_RANGE"] = [-1, -8, -3, 14, 8, 5]
    cfg["POST_PROCESSING"]["MAX_OBJ_PER_SAMPLE"] = 20
    cfg["POST_PROCESSING"].update(post)
    return cfg


def build_head(cfg=None, predict_boxes_when_training=False, input_channels=4) -> CenterHead:
    torch.manual_seed(0)
    return CenterHead(
        model_cfg=small_cfg() if cfg is None else cfg,
        input_channels=input_channels,
        num_class=3,
        class_names=CLASS_NAMES,
        grid_size=GRID,
        point_cloud_range=PCR,
        voxel_size=VOXEL,
        predict_boxes_when_training=predict_boxes_when_training,
    )


def radius_by_hand(h: float, w: float, o: float) -> float:
    r1 = ((h + w) + math.sqrt((h + w) ** 2 - 4 * w * h * (1 - o) / (1 + o))) / 2
    r2 = (2 * (h + w) + math.sqrt(4 * (h + w) ** 2 - 16 * (1 - o) * w * h)) / 2
    b3 = -2 * o * (h + w)
    r3 = (b3 + math.sqrt(b3**2 - 4 * (4 * o) * (o - 1) * w * h)) / 2
    return min(r1, r2, r3)


# ---------------------------------------------------------------- gaussians


@pytest.mark.parametrize("h,w,o", [(5.0, 2.5, 0.1), (10.0, 10.0, 0.1), (3.0, 40.0, 0.7)])
def test_gaussian_radius_matches_the_three_formulas(h: float, w: float, o: float) -> None:
    expected = radius_by_hand(h, w, o)
    got_np = centernet_utils.gaussian_radius(np.array([h]), np.array([w]), min_overlap=o)
    got_t = centernet_utils.gaussian_radius(torch.tensor([h]), torch.tensor([w]), min_overlap=o)
    assert got_np[0] == pytest.approx(expected, rel=1e-12)
    assert got_t[0].item() == pytest.approx(expected, rel=1e-6)


def test_gaussian_radius_picks_each_case() -> None:
    # Each of the three roots is the minimum somewhere: check the min really is taken.
    for h, w, o in [(5.0, 2.5, 0.1), (3.0, 40.0, 0.7), (1.0, 1.0, 0.9)]:
        got = centernet_utils.gaussian_radius(h, w, o)
        assert got == pytest.approx(radius_by_hand(h, w, o))


def test_draw_gaussian_hand_case() -> None:
    heat = np.zeros((4, 5), dtype=np.float32)
    heat[0, 0] = 0.9  # kept: max-drawing never lowers a value
    centernet_utils.draw_gaussian_to_heatmap(heat, (1.7, 1.2), 1)  # cell (x=1, y=1)
    # radius 1: sigma = 3 / 6 = 0.5, value exp(-(dx^2 + dy^2) / 0.5)
    edge, corner = math.exp(-2.0), math.exp(-4.0)
    expected = np.zeros((4, 5))
    expected[0:3, 0:3] = [[corner, edge, corner], [edge, 1.0, edge], [corner, edge, corner]]
    expected[0, 0] = 0.9
    np.testing.assert_allclose(heat, expected, rtol=1e-6)
    # Clipped at the border; also works on a tensor.
    heat_t = torch.zeros(4, 5)
    centernet_utils.draw_gaussian_to_heatmap(heat_t, (4.0, 3.0), 1)
    assert heat_t[3, 4].item() == 1.0 and heat_t[2, 3].item() == pytest.approx(corner, rel=1e-6)
    assert heat_t[:2].sum().item() == 0 and heat_t[:, :3].sum().item() == 0


def test_gaussian2d_zeroes_tiny_values() -> None:
    g = centernet_utils.gaussian2D((7, 7), sigma=0.1)
    assert g[3, 3] == 1.0 and g[3, 4] == 0.0  # exp(-50) < eps


# ---------------------------------------------------------------- targets


def test_target_of_one_hand_placed_box() -> None:
    head = build_head()
    # x 3.0 -> cell 3.75, y 1.0 -> cell 9.25; 8 m = 10 cells -> radius int(4.32) = 4.
    box = [3.0, 1.0, 0.5, 8.0, 8.0, 1.5, 0.3, 1.0]
    targets = head.assign_targets(torch.tensor([[box]]), feature_map_size=(MAP, MAP))
    hm, reg = targets["heatmaps"][0][0, 0].numpy(), targets["target_boxes"][0][0].numpy()
    assert targets["inds"][0][0, 0].item() == 9 * MAP + 3
    assert targets["masks"][0][0].tolist() == [1, 0, 0, 0, 0, 0]
    np.testing.assert_allclose(
        reg[0],
        [0.75, 0.25, 0.5, math.log(8), math.log(8), math.log(1.5), math.cos(0.3), math.sin(0.3)],
        atol=1e-5,
    )
    assert np.all(reg[1:] == 0)
    r = radius_by_hand(10.0, 10.0, 0.1)
    assert int(r) == 4
    sigma = (2 * 4 + 1) / 6
    assert hm[9, 3] == 1.0 and hm.max() == 1.0
    assert hm[9, 7] == pytest.approx(math.exp(-16 / (2 * sigma**2)), rel=1e-5)
    assert hm[10, 4] == pytest.approx(math.exp(-2 / (2 * sigma**2)), rel=1e-5)
    assert hm[9, 8] == 0 and hm[4, 3] == 0 and hm[14, 3] == 0
    # The other head has no Vehicle: all empty.
    assert targets["heatmaps"][1].sum().item() == 0 and targets["masks"][1].sum().item() == 0


def test_targets_of_a_padded_batch() -> None:
    head = build_head()
    gt = torch.zeros(2, 6, 8)
    gt[0, 0] = torch.tensor([6.0, -3.0, 0.0, 1.0, 1.0, 1.8, 0.0, 3.0])  # Cyclist
    gt[0, 1] = torch.tensor([2.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.0, 1.0])  # Vehicle
    gt[0, 2] = torch.tensor([10.0, 4.2, 0.0, 0.8, 0.8, 1.8, 0.0, 2.0])  # Pedestrian
    gt[0, 3] = torch.tensor([1.0, 1.0, 0.0, 0.0, 0.8, 1.8, 0.0, 2.0])  # dx = 0: skipped
    gt[0, 4] = torch.tensor([20.0, 0.2, 0.0, 0.8, 0.8, 1.8, 0.0, 2.0])  # outside: clamped
    gt_before = gt.clone()
    t = head.assign_targets(gt, feature_map_size=(MAP, MAP))
    assert torch.equal(gt, gt_before)  # OpenPCDet rewrites the class column; we do not
    assert [tuple(x.shape) for x in t["heatmaps"]] == [(2, 1, MAP, MAP), (2, 2, MAP, MAP)]
    assert tuple(t["target_boxes"][1].shape) == (2, 6, 8)
    # Head 0 (Vehicle): the Vehicle box takes slot 0.
    assert t["masks"][0][0].tolist() == [1, 0, 0, 0, 0, 0]
    assert t["inds"][0][0, 0].item() == int((2.0 + 6.4) / 0.8) * MAP + int(2.0 / 0.8)
    # Head 1: Cyclist, Pedestrian, skipped Pedestrian, clamped Pedestrian, in GT order.
    assert t["masks"][1][0].tolist() == [1, 1, 0, 1, 0, 0]
    hm1 = t["heatmaps"][1][0]
    cyc_y, cyc_x = int((-3.0 + 6.4) / 0.8), int(6.0 / 0.8)
    ped_y, ped_x = int((4.2 + 6.4) / 0.8), int(10.0 / 0.8)
    assert hm1[1, cyc_y, cyc_x].item() == 1.0 and hm1[0, cyc_y, cyc_x].item() < 1
    assert hm1[0, ped_y, ped_x].item() == 1.0 and hm1[1, ped_y, ped_x].item() < 1
    assert t["inds"][1][0, :2].tolist() == [cyc_y * MAP + cyc_x, ped_y * MAP + ped_x]
    assert t["inds"][1][0, 2].item() == 0 and t["target_boxes"][1][0, 2].abs().sum() == 0
    # Clamped to x = W - 0.5 cells: cell W - 1, offset 0.5.
    assert t["inds"][1][0, 3].item() == int((0.2 + 6.4) / 0.8) * MAP + MAP - 1
    assert t["target_boxes"][1][0, 3, 0].item() == pytest.approx(0.5)
    assert (hm1[0] == 1).sum().item() == 2 and (hm1[1] == 1).sum().item() == 1
    # The second sample is all padding.
    for key in ("heatmaps", "target_boxes", "masks"):
        assert all(x[1].abs().sum().item() == 0 for x in t[key])


def test_num_max_objs_truncates() -> None:
    cfg = small_cfg()
    cfg["TARGET_ASSIGNER_CONFIG"]["NUM_MAX_OBJS"] = 2
    head = build_head(cfg)
    gt = torch.tensor([[[x, 0.0, 0.0, 2.0, 2.0, 1.0, 0.0, 1.0] for x in (2.0, 6.0, 10.0)]])
    t = head.assign_targets(gt, feature_map_size=(MAP, MAP))
    assert t["masks"][0].tolist() == [[1, 1]]
    assert (t["heatmaps"][0] == 1).sum().item() == 2


# ---------------------------------------------------------------- decoding


def _perfect_predictions(head: CenterHead, gt: torch.Tensor):
    targets = head.assign_targets(gt, feature_map_size=(MAP, MAP))
    preds = []
    for idx in range(len(head.heads_list)):
        hm_t = targets["heatmaps"][idx]
        b = hm_t.shape[0]
        maps = torch.zeros(b, 8, MAP, MAP)
        for bi in range(b):
            for k in torch.nonzero(targets["masks"][idx][bi])[:, 0].tolist():
                y, x = divmod(targets["inds"][idx][bi, k].item(), MAP)
                maps[bi, :, y, x] = targets["target_boxes"][idx][bi, k, :8]
        preds.append(
            {
                "hm": torch.where(hm_t == 1, torch.tensor(8.0), torch.tensor(-8.0)),
                "center": maps[:, 0:2],
                "center_z": maps[:, 2:3],
                "dim": maps[:, 3:6],
                "rot": maps[:, 6:8],
            }
        )
    return preds


def test_perfect_predictions_decode_to_the_gt_boxes() -> None:
    head = build_head().eval()
    gt = torch.zeros(2, 4, 8)
    gt[0, 0] = torch.tensor([3.1, -2.3, 0.4, 4.2, 1.9, 1.6, 2.5, 1.0])
    gt[0, 1] = torch.tensor([9.3, 3.7, -0.2, 0.7, 0.9, 1.8, -1.2, 2.0])
    gt[0, 2] = torch.tensor([6.2, 1.1, 0.1, 1.8, 0.6, 1.7, 0.4, 3.0])
    gt[1, 0] = torch.tensor([11.0, -5.0, 0.3, 0.8, 0.8, 1.7, -3.0, 2.0])
    preds = _perfect_predictions(head, gt)
    final = head.generate_predicted_boxes(2, preds)
    for bi, n in ((0, 3), (1, 1)):
        out = final[bi]
        assert out["pred_boxes"].shape == (n, 7) and out["pred_labels"].dtype == torch.long
        order = torch.argsort(out["pred_boxes"][:, 0])
        exp = gt[bi, :n][torch.argsort(gt[bi, :n, 0])]
        torch.testing.assert_close(out["pred_boxes"][order], exp[:, :7], atol=1e-4, rtol=0)
        assert out["pred_labels"][order].tolist() == exp[:, 7].long().tolist()
        assert torch.all(out["pred_scores"] > 0.99)
    # Head order: Vehicle (head 0) first, then head 1's classes.
    assert final[0]["pred_labels"][0].item() == 1


def test_score_and_range_filters_and_zero_detections() -> None:
    head = build_head(small_cfg(POST_CENTER_LIMIT_RANGE=[0, -8, -3, 5, 8, 5])).eval()
    gt = torch.zeros(1, 2, 8)
    gt[0, 0] = torch.tensor([3.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0, 1.0])
    gt[0, 1] = torch.tensor([9.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0, 1.0])  # outside x <= 5
    preds = _perfect_predictions(head, gt)
    final = head.generate_predicted_boxes(1, preds)
    assert final[0]["pred_boxes"].shape == (1, 7)
    assert final[0]["pred_boxes"][0, 0].item() == pytest.approx(3.0, abs=1e-4)
    head = build_head(small_cfg(SCORE_THRESH=0.9999)).eval()
    final = head.generate_predicted_boxes(1, preds)
    assert final[0]["pred_boxes"].shape == (0, 7) and final[0]["pred_labels"].shape == (0,)


@pytest.mark.parametrize("multi_classes, expected", [(False, 1), (True, 2)])
def test_nms_class_agnostic_or_per_class(multi_classes: bool, expected: int) -> None:
    cfg = small_cfg()
    cfg["POST_PROCESSING"]["NMS_CONFIG"]["MULTI_CLASSES_NMS"] = multi_classes
    head = build_head(cfg).eval()
    # A Pedestrian and a Cyclist at the same place: one box per class of head 1.
    gt = torch.zeros(1, 2, 8)
    gt[0, 0] = torch.tensor([6.0, 0.0, 0.0, 1.0, 1.0, 1.7, 0.0, 2.0])
    gt[0, 1] = torch.tensor([6.0, 0.0, 0.0, 1.0, 1.0, 1.7, 0.0, 3.0])
    final = head.generate_predicted_boxes(1, _perfect_predictions(head, gt))
    assert final[0]["pred_boxes"].shape[0] == expected
    if multi_classes:
        assert sorted(final[0]["pred_labels"].tolist()) == [2, 3]


def test_topk_caps_k_at_the_number_of_cells() -> None:
    scores = torch.rand(2, 3, 2, 2)
    s, inds, cls, ys, xs = centernet_utils._topk(scores, K=100)
    assert s.shape == (2, 12)
    flat = scores.flatten(1)
    torch.testing.assert_close(s, torch.sort(flat, dim=1, descending=True).values)
    assert torch.equal(scores[0, cls[0, 0].long(), ys[0, 0].long(), xs[0, 0].long()], s[0, 0])


# ---------------------------------------------------------------- forward / loss


def _batch(gt: torch.Tensor, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    feats = torch.randn(gt.shape[0], 4, MAP, MAP, generator=g)
    return {"spatial_features_2d": feats, "gt_boxes": gt, "batch_size": gt.shape[0]}


def _one_box_gt() -> torch.Tensor:
    gt = torch.zeros(1, 3, 8)
    gt[0, 0] = torch.tensor([4.0, 1.0, 0.2, 4.0, 2.0, 1.5, 0.5, 1.0])
    gt[0, 1] = torch.tensor([9.0, -3.0, 0.0, 0.8, 0.8, 1.8, 0.0, 2.0])
    return gt


def test_loss_composition_matches_reference() -> None:
    cfg = small_cfg()
    weights = cfg["LOSS_CONFIG"]["LOSS_WEIGHTS"]
    weights.update(cls_weight=0.5, loc_weight=3.0, code_weights=[0.25 * (i + 1) for i in range(8)])
    head = build_head(cfg).train()
    head(_batch(_one_box_gt()))
    loss, tb = head.get_loss()
    total = 0.0
    for idx, pred in enumerate(head.forward_ret_dict["pred_dicts"]):
        t = head.forward_ret_dict["target_dicts"]
        p = pred["hm"].detach().sigmoid().clamp(1e-4, 1 - 1e-4).double()
        g = t["heatmaps"][idx].double()
        pos = g.eq(1)
        num_pos = max(pos.sum().item(), 1)
        hm = (
            -(
                (torch.log(p) * (1 - p) ** 2)[pos].sum()
                + (torch.log(1 - p) * p**2 * (1 - g) ** 4)[~pos].sum()
            ).item()
            / num_pos
        )
        boxes = torch.cat([pred[k].detach() for k in ("center", "center_z", "dim", "rot")], 1)
        loc = 0.0
        mask = t["masks"][idx][0]
        for k in torch.nonzero(mask)[:, 0].tolist():
            y, x = divmod(t["inds"][idx][0, k].item(), MAP)
            diff = (boxes[0, :, y, x] - t["target_boxes"][idx][0, k]).abs()
            loc += float((diff * torch.tensor(weights["code_weights"])).sum())
        loc = loc / max(mask.sum().item(), 1) * 3.0
        assert tb[f"hm_loss_head_{idx}"] == pytest.approx(hm * 0.5, rel=1e-5)
        assert tb[f"loc_loss_head_{idx}"] == pytest.approx(loc, rel=1e-5)
        total += hm * 0.5 + loc
    assert tb["rpn_loss"] == pytest.approx(total, rel=1e-5)
    assert loss.item() == pytest.approx(total, rel=1e-5)
    assert all(isinstance(v, float) for v in tb.values())


def test_tiny_overfit_lowers_the_loss() -> None:
    head = build_head().train()
    batch = _batch(_one_box_gt())
    opt = torch.optim.Adam(head.parameters(), lr=0.01)
    losses = []
    for _ in range(40):
        opt.zero_grad()
        head(dict(batch))
        loss, _ = head.get_loss()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.25 * losses[0], losses


@pytest.mark.parametrize("num_gt", [0, 3])
def test_empty_gt_gives_finite_loss_and_gradients(num_gt: int) -> None:
    head = build_head().train()
    head(_batch(torch.zeros(2, num_gt, 8)))
    loss, tb = head.get_loss()
    assert torch.isfinite(loss)
    assert tb["loc_loss_head_0"] == 0.0 and tb["loc_loss_head_1"] == 0.0
    loss.backward()
    grads = [p.grad for p in head.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert head.heads_list[0].hm[-1].bias.grad.abs().sum() > 0


def test_predict_boxes_when_training_writes_rois() -> None:
    head = build_head(small_cfg(SCORE_THRESH=0.0, MAX_OBJ_PER_SAMPLE=5), True).train()
    batch = head(_batch(torch.zeros(2, 1, 8)))
    rois, scores, labels = batch["rois"], batch["roi_scores"], batch["roi_labels"]
    assert rois.shape[0] == 2 and rois.shape[2] == 7 and 1 <= rois.shape[1] <= 10
    assert scores.shape == rois.shape[:2] and labels.shape == rois.shape[:2]
    assert labels.dtype == torch.long
    assert "final_box_dicts" not in batch
    valid = labels > 0
    assert valid.any() and set(labels[valid].tolist()) <= {1, 2, 3}
    assert torch.all(rois[~valid] == 0) and torch.all(scores[~valid] == 0)
    assert not rois.requires_grad
    head.get_loss()[0].backward()
    # Zero detections: one all-zero roi per sample.
    head = build_head(small_cfg(SCORE_THRESH=1.0), True).train()
    batch = head(_batch(torch.zeros(2, 1, 8)))
    assert batch["rois"].shape == (2, 1, 7) and torch.all(batch["roi_labels"] == 0)


def test_eval_forward_writes_final_box_dicts() -> None:
    head = build_head(small_cfg(SCORE_THRESH=0.0)).eval()
    batch = _batch(torch.zeros(2, 0, 8))
    del batch["gt_boxes"]
    with torch.no_grad():
        out = head(batch)["final_box_dicts"]
    assert len(out) == 2
    for d in out:
        n = d["pred_boxes"].shape[0]
        assert n > 0 and d["pred_boxes"].shape == (n, 7)
        assert d["pred_scores"].shape == (n,) and d["pred_labels"].dtype == torch.long
        assert set(d["pred_labels"].tolist()) <= {1, 2, 3}


def test_feature_map_of_the_wrong_stride_is_refused() -> None:
    head = build_head().eval()
    with pytest.raises(ValueError, match="FEATURE_MAP_STRIDE"):
        head({"spatial_features_2d": torch.zeros(1, 4, 2 * MAP, 2 * MAP)})


# ---------------------------------------------------------------- building and config


def test_build_from_openpcdet_centerpoint_section() -> None:
    cfg = copy.deepcopy(OPENPCDET_CENTERPOINT_DENSE_HEAD)
    check_module_cfg(CenterHead, cfg, "MODEL.DENSE_HEAD")
    head = DENSE_HEAD.build(
        cfg,
        key_path="MODEL.DENSE_HEAD",
        input_channels=512,
        num_class=3,
        class_names=CLASS_NAMES,
        predict_boxes_when_training=False,
        **WAYMO_GRID,
    )
    assert isinstance(head, CenterHead) and len(head.heads_list) == 1
    keys = set(head.state_dict())
    for key in (
        "shared_conv.0.weight",
        "shared_conv.0.bias",
        "shared_conv.1.running_var",
        "heads_list.0.center.0.0.weight",
        "heads_list.0.center.0.0.bias",
        "heads_list.0.center.0.1.running_mean",
        "heads_list.0.center.1.weight",
        "heads_list.0.center_z.1.bias",
        "heads_list.0.dim.1.weight",
        "heads_list.0.rot.1.bias",
        "heads_list.0.hm.0.0.weight",
        "heads_list.0.hm.1.weight",
        "heads_list.0.hm.1.bias",
    ):
        assert key in keys, key
    assert head.shared_conv[0].weight.shape == (64, 512, 3, 3)
    assert head.heads_list[0].hm[1].weight.shape == (3, 64, 3, 3)
    assert torch.all(head.heads_list[0].hm[1].bias == -2.19)
    assert torch.all(head.heads_list[0].center[1].bias == 0)
    assert head.heads_list[0].center[0][0].bias is not None  # USE_BIAS_BEFORE_NORM
    assert len(keys) == 7 + 5 * 9  # shared conv + 5 branches (conv, BN, conv)


def _set(cfg: dict, path: str, value) -> dict:
    node = cfg
    parts = path.split(".")
    for p in parts[:-1]:
        node = node[p]
    if value is KeyError:
        del node[parts[-1]]
    else:
        node[parts[-1]] = value
    return cfg


@pytest.mark.parametrize(
    "path, value, message",
    [
        ("SHARED_CONV_CHANEL", 64, "unknown key 'SHARED_CONV_CHANEL'"),
        (
            "POST_PROCESSING.SCORE_THRES",
            0.1,
            "MODEL.DENSE_HEAD.POST_PROCESSING: unknown key 'SCORE_THRES' (allowed: ",
        ),
        ("POST_PROCESSING.NMS_CONFIG.NMS_TRESH", 0.7, "NMS_CONFIG: unknown key 'NMS_TRESH'"),
        (
            "TARGET_ASSIGNER_CONFIG.MIN_RADUIS",
            2,
            "TARGET_ASSIGNER_CONFIG: unknown key 'MIN_RADUIS'",
        ),
        ("LOSS_CONFIG.LOSS_WEIGHTS.cls_weigth", 1.0, "LOSS_WEIGHTS: unknown key 'cls_weigth'"),
        ("SEPARATE_HEAD_CFG.HEAD_DICT.dim.num_convs", 2, "dim: unknown key 'num_convs'"),
        ("SEPARATE_HEAD_CFG.HEAD_DICT.iou", {"out_channels": 1, "num_conv": 2}, "'iou' not sup"),
        ("SEPARATE_HEAD_CFG.HEAD_DICT.iou", {"out_channels": 1, "num_conv": 2}, "'iou' not sup"),
        ("NUM_HM_CONV", KeyError, "missing required key(s) NUM_HM_CONV"),
        ("TARGET_ASSIGNER_CONFIG.MIN_RADIUS", KeyError, "missing required key(s) MIN_RADIUS"),
        ("POST_PROCESSING.NMS_CONFIG.NMS_TYPE", "circle_nms", "'circle_nms' not supported"),
        ("IOU_REG_LOSS", True, "IOU_REG_LOSS: not supported"),
        ("POST_PROCESSING.USE_IOU_TO_RECTIFY_SCORE", True, "not supported"),
        ("CLASS_AGNOSTIC", True, "CLASS_AGNOSTIC"),
        ("CLASS_NAMES_EACH_HEAD", [["Vehicle", "Pedestrian"]], "CLASS_NAMES_EACH_HEAD"),
        ("LOSS_CONFIG.LOSS_WEIGHTS.code_weights", [1.0] * 7, "code_weights"),
        ("SEPARATE_HEAD_CFG.HEAD_DICT.dim.out_channels", 4, "dim.out_channels: must be 3"),
        ("SEPARATE_HEAD_CFG.HEAD_ORDER", ["center", "dim", "center_z", "rot"], "HEAD_ORDER"),
    ],
)
def test_bad_config_raises_config_error(path: str, value, message: str) -> None:
    cfg = _set(copy.deepcopy(OPENPCDET_CENTERPOINT_DENSE_HEAD), path, value)
    with pytest.raises(ConfigError) as info:
        DENSE_HEAD.build(
            cfg,
            key_path="MODEL.DENSE_HEAD",
            input_channels=8,
            num_class=3,
            class_names=CLASS_NAMES,
            **WAYMO_GRID,
        )
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_config_keys_cover_the_openpcdet_section() -> None:
    top = set(OPENPCDET_CENTERPOINT_DENSE_HEAD) - {"NAME"}
    assert top <= set(CenterHead.CONFIG_KEYS)
    assert {"BN_EPS", "BN_MOM"} <= set(CenterHead.CONFIG_KEYS)


def vel_cfg() -> dict:
    cfg = small_cfg()
    sep = cfg["SEPARATE_HEAD_CFG"]
    sep["HEAD_ORDER"] = ["center", "center_z", "dim", "rot", "vel"]
    sep["HEAD_DICT"]["vel"] = {"out_channels": 2, "num_conv": 2}
    cfg["LOSS_CONFIG"]["LOSS_WEIGHTS"]["code_weights"] = [1.0] * 8 + [0.2, 0.2]
    return cfg


def test_vel_head_regresses_and_decodes_the_velocity() -> None:
    """OpenPCDet's vel branch (centerpoint_4frames): (vx, vy) after the 8 codes in the targets,
    appended to the decoded boxes; 10 code weights; 10-column gt boxes required."""
    head = build_head(vel_cfg()).eval()
    gt = torch.zeros(1, 3, 10)
    gt[0, 0] = torch.tensor([3.1, -2.3, 0.4, 4.2, 1.9, 1.6, 2.5, 4.5, -1.5, 1.0])
    gt[0, 1] = torch.tensor([9.3, 3.7, -0.2, 0.7, 0.9, 1.8, -1.2, 0.3, 1.1, 2.0])
    targets = head.assign_targets(gt, feature_map_size=(MAP, MAP))
    assert targets["target_boxes"][0].shape[-1] == 10
    torch.testing.assert_close(targets["target_boxes"][0][0, 0, 8:], gt[0, 0, 7:9])
    torch.testing.assert_close(targets["target_boxes"][1][0, 0, 8:], gt[0, 1, 7:9])
    preds = _perfect_predictions(head, gt)  # the 8 codes; add the velocity maps
    for idx, pred in enumerate(preds):
        vel = torch.zeros(1, 2, MAP, MAP)
        for k in torch.nonzero(targets["masks"][idx][0])[:, 0].tolist():
            y, x = divmod(targets["inds"][idx][0, k].item(), MAP)
            vel[0, :, y, x] = targets["target_boxes"][idx][0, k, 8:]
        pred["vel"] = vel
    final = head.generate_predicted_boxes(1, preds)[0]
    order = torch.argsort(final["pred_boxes"][:, 0])
    assert final["pred_boxes"].shape == (2, 9)
    torch.testing.assert_close(final["pred_boxes"][order], gt[0, :2, :9], atol=1e-4, rtol=0)
    head.train()
    batch = {"spatial_features_2d": torch.randn(1, 4, MAP, MAP), "gt_boxes": gt}
    head(batch)
    loss, _ = head.get_loss()
    assert torch.isfinite(loss)
    with pytest.raises(ValueError, match="TRAIN_WITH_SPEED"):
        head(
            {
                "spatial_features_2d": torch.randn(1, 4, MAP, MAP),
                "gt_boxes": gt[..., [*range(7), 9]],
            }
        )
    bad = vel_cfg()
    bad["LOSS_CONFIG"]["LOSS_WEIGHTS"]["code_weights"] = [1.0] * 8
    with pytest.raises(ConfigError, match="code_weights"):
        build_head(bad)
