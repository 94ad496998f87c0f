"""RoI grid pooling, ResidualCoder, ProposalTargetLayer and RGBLiDARRoIHead / VoxelRCNNHead.

The head runs on a small synthetic batch built here: points on two boxes per sample plus a
ground plane, voxelized with points_to_voxels and run through a narrow VoxelBackBone8x.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pcdet_ev.config import ConfigError
from pcdet_ev.models.backbones_3d import VoxelBackBone8x
from pcdet_ev.models.model_utils.roi_grid_pool import (
    NeighborVoxelSAModuleMSG,
    StackSAModuleMSG,
    get_global_grid_points_of_roi,
    sample_image_features,
)
from pcdet_ev.models.roi_heads import ProposalTargetLayer, RGBLiDARRoIHead, VoxelRCNNHead
from pcdet_ev.models.roi_heads.roi_head_template import TARGET_DEFAULTS
from pcdet_ev.ops.roi_query import ball_query_centroids
from pcdet_ev.ops.sparse import SparseConvTensor
from pcdet_ev.ops.voxelize import points_to_voxels
from pcdet_ev.registry import ROI_HEAD
from pcdet_ev.utils.box_coder_utils import ResidualCoder

PC_RANGE = [0.0, -10.0, -2.0, 17.6, 10.0, 4.0]
VOXEL_SIZE = [0.1, 0.1, 0.15]
GRID = [176, 200, 40]
SMALL_HEAD = {
    "SHARED_FC": [32, 32],
    "CLS_FC": [16],
    "REG_FC": [16],
    "DP_RATIO": 0.0,
    "TARGET_CONFIG": {"ROI_PER_IMAGE": 8},
}
# LiDAR x forward, y left, z up -> OpenCV camera x right, y down, z forward.
T_CAM_LIDAR = [[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]]
K = [[40.0, 0.0, 48.0], [0.0, 40.0, 32.0], [0.0, 0.0, 1.0]]


# --------------------------------------------------------------------------- synthetic batch


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    # The pooling runs many small ops; on a busy 2-core machine two OpenMP threads made them
    # 5-15x slower. Results do not depend on it.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _box_surface_points(rng, box, n):
    x, y, z, dx, dy, dz, h = box
    local = rng.uniform(-0.5, 0.5, (n, 3)) * [dx, dy, dz]
    c, s = math.cos(h), math.sin(h)
    return np.c_[
        local[:, 0] * c - local[:, 1] * s + x,
        local[:, 0] * s + local[:, 1] * c + y,
        local[:, 2] + z,
    ]


def make_raw_batch(seed=0, batch_size=2, with_gt=True):
    rng = np.random.default_rng(seed)
    voxels, coords, nums, points, gts = [], [], [], [], []
    for b in range(batch_size):
        boxes = np.array(
            [[5.0 + b, -2, -0.5, 4.0, 1.8, 1.6, 0.3], [11, 3 - b, -0.6, 4.2, 1.9, 1.5, -1.0]]
        )
        ground = np.c_[
            rng.uniform(0, 17, 600), rng.uniform(-9, 9, 600), rng.uniform(-1.9, -1.7, 600)
        ]
        p = np.concatenate([_box_surface_points(rng, bx, 300) for bx in boxes] + [ground])
        p = np.c_[p, rng.uniform(0, 1, len(p))].astype(np.float32)
        v, c, n = points_to_voxels(p, VOXEL_SIZE, PC_RANGE, 5, 20000)
        voxels.append(v)
        coords.append(np.c_[np.full(len(c), b), c])
        nums.append(n)
        points.append(np.c_[np.full(len(p), b), p])
        gts.append(np.c_[boxes, np.ones(2)])
    v = torch.from_numpy(np.concatenate(voxels))
    n = torch.from_numpy(np.concatenate(nums))
    batch = {
        "batch_size": batch_size,
        "voxels": v,
        "voxel_num_points": n,
        "voxel_coords": torch.from_numpy(np.concatenate(coords).astype(np.int32)),
        "voxel_features": v.sum(1) / n.clamp(min=1)[:, None].float(),
        "points": torch.from_numpy(np.concatenate(points).astype(np.float32)),
    }
    if with_gt:
        batch["gt_boxes"] = torch.from_numpy(np.stack(gts).astype(np.float32))
    return batch


@pytest.fixture(scope="module")
def backbone_batch():
    """(batch after a narrow VoxelBackBone8x with detached level features, backbone_channels)."""
    torch.manual_seed(0)
    backbone = VoxelBackBone8x(
        {"NUM_FILTERS": [4, 8, 8, 8], "NUM_OUT_FEATURES": 8}, input_channels=4, grid_size=GRID
    )
    backbone.eval()
    with torch.no_grad():
        batch = backbone(make_raw_batch())
    return batch, dict(backbone.backbone_channels)


def with_rois(batch, seed=0, rois_per_gt=6, image=False):
    """A shallow copy with jittered-GT RoIs (fresh leaf level features that require grad)."""
    out = dict(batch)
    out["multi_scale_3d_features"] = {
        k: sp.replace_feature(sp.features.detach().clone().requires_grad_(True))
        for k, sp in batch["multi_scale_3d_features"].items()
    }
    g = torch.Generator().manual_seed(seed)
    gt = batch["gt_boxes"][:, :, :7]
    b, n = gt.shape[0], gt.shape[1] * rois_per_gt
    jitter = torch.randn(b, n, 7, generator=g) * torch.tensor([0.4, 0.4, 0.1, 0.3, 0.1, 0.1, 0.15])
    rois = gt.repeat(1, rois_per_gt, 1) + jitter
    rois[..., 3:6] = rois[..., 3:6].abs() + 0.3
    out["rois"] = rois
    out["roi_scores"] = torch.rand(b, n, generator=g)
    out["roi_labels"] = torch.ones(b, n, dtype=torch.long)
    if image:
        out["image_features"] = torch.randn(b, 4, 16, 24, generator=g).requires_grad_(True)
        out["image_features_stride"] = 4
        out["calib_K"] = torch.tensor(K).expand(b, 3, 3).clone()
        out["T_cam_lidar"] = torch.tensor(T_CAM_LIDAR, dtype=torch.float32).expand(b, 4, 4).clone()
        out["image_shape"] = torch.tensor([[64, 96]] * b)
    return out


def build_head(channels, image_channels=0, cls=RGBLiDARRoIHead, **overrides):
    cfg = {"NAME": cls.__name__, **SMALL_HEAD, **overrides}
    return cls(
        model_cfg=cfg,
        input_channels=8,
        backbone_channels=channels,
        point_cloud_range=PC_RANGE,
        voxel_size=VOXEL_SIZE,
        image_channels=image_channels,
    )


# --------------------------------------------------------------------------- grid points, coder


def test_grid_points_of_rotated_roi_by_hand():
    roi = torch.tensor([[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, math.pi / 2]])
    glob, local = get_global_grid_points_of_roi(roi, 2)
    # Local cell centres: x in {-1, 1}, y in {-0.5, 0.5}, z in {-0.25, 0.25}; x slowest.
    expected_local = [[x, y, z] for x in (-1, 1) for y in (-0.5, 0.5) for z in (-0.25, 0.25)]
    torch.testing.assert_close(local[0], torch.tensor(expected_local))
    # Heading +90 degrees: (x, y) -> (-y, x), then + centre (1, 2, 3).
    expected = [[1 - y, 2 + x, 3 + z] for x, y, z in expected_local]
    torch.testing.assert_close(glob[0], torch.tensor(expected), atol=1e-6, rtol=0)
    glob6, _ = get_global_grid_points_of_roi(roi, 6)
    assert glob6.shape == (1, 216, 3)
    # The first point of a 6-grid: local ((0.5 / 6) * size - size / 2).
    lx, ly, lz = 0.5 / 6 * 4 - 2, 0.5 / 6 * 2 - 1, 0.5 / 6 * 1 - 0.5
    torch.testing.assert_close(glob6[0, 0], torch.tensor([1 - ly, 2 + lx, 3 + lz]))


def test_residual_coder_hand_value_and_round_trip():
    coder = ResidualCoder()
    anchor = torch.tensor([[0.0, 0.0, 0.0, 3.0, 4.0, 1.0, 0.0]])
    box = torch.tensor([[5.0, -10.0, 2.0, 6.0, 4.0, 2.0, 0.3]])
    code = coder.encode_torch(box, anchor)
    torch.testing.assert_close(
        code, torch.tensor([[1.0, -2.0, 2.0, math.log(2), 0.0, math.log(2), 0.3]])
    )
    g = torch.Generator().manual_seed(0)
    boxes = torch.randn(50, 7, generator=g, dtype=torch.float64)
    anchors = torch.randn(50, 7, generator=g, dtype=torch.float64)
    boxes[:, 3:6] = boxes[:, 3:6].abs() + 0.1
    anchors[:, 3:6] = anchors[:, 3:6].abs() + 0.1
    before = boxes.clone()
    torch.testing.assert_close(
        coder.decode_torch(coder.encode_torch(boxes, anchors), anchors), boxes
    )
    assert torch.equal(boxes, before)  # inputs are not modified (OpenPCDet clamps in place)
    sincos = ResidualCoder(encode_angle_by_sincos=True)
    assert sincos.code_size == 8
    boxes[:, 6] = boxes[:, 6].remainder(2 * math.pi) - math.pi
    torch.testing.assert_close(
        sincos.decode_torch(sincos.encode_torch(boxes, anchors), anchors), boxes
    )


# --------------------------------------------------------------------------- target layer


def _target_cfg(**kw):
    return {**TARGET_DEFAULTS, "ROI_PER_IMAGE": 8, **kw}


def _hand_case():
    """One GT [0, 0, 0, 4, 2, 2, 0]; RoIs shifted by d along x: 3D IoU (4 - d) / (4 + d)."""
    shifts = [0.0, 0.4, 1.0, 2.0, 3.0, 5.0]
    rois = torch.tensor([[[d, 0.0, 0.0, 4.0, 2.0, 2.0, 0.0] for d in shifts]])
    gt = torch.tensor([[[0.0, 0.0, 0.0, 4.0, 2.0, 2.0, 0.0, 1.0], [0.0] * 8]])  # padded row
    ious = [max(0.0, (4 - d) / (4 + d)) for d in shifts]
    batch = {
        "batch_size": 1,
        "rois": rois,
        "roi_scores": torch.arange(6.0)[None],
        "roi_labels": torch.ones(1, 6, dtype=torch.long),
        "gt_boxes": gt,
    }
    return batch, ious


def test_proposal_target_layer_hand_case():
    batch, ious = _hand_case()  # [1, .818, .6, .333, .143, 0]
    layer = ProposalTargetLayer(
        roi_sampler_cfg=_target_cfg(), generator=torch.Generator().manual_seed(0)
    )
    out = layer(batch)
    iou = out["gt_iou_of_rois"][0]
    # 3 fg candidates (IoU >= 0.55) < 4 fg slots: all three, without replacement, first.
    assert sorted(iou[:3].tolist()) == pytest.approx(sorted(ious[:3]), abs=1e-5)
    # 5 bg: min(int(5 * 0.8), 2 hard) = 2 hard (IoU in [0.1, 0.55)), then 3 easy (IoU < 0.1).
    assert all(0.1 <= v < 0.55 for v in iou[3:5].tolist())
    assert iou[5:].tolist() == [0.0, 0.0, 0.0]
    assert out["reg_valid_mask"][0].tolist() == [1, 1, 1, 0, 0, 0, 0, 0]
    # roi_iou: 1 above 0.75, linear ramp between 0.25 and 0.75, 0 below.
    expected = [1.0 if v > 0.75 else 0.0 if v < 0.25 else (v - 0.25) / 0.5 for v in iou.tolist()]
    assert out["rcnn_cls_labels"][0].tolist() == pytest.approx(expected, abs=1e-6)
    assert any(0.0 < v < 1.0 for v in expected)  # the ramp is exercised (IoU 0.6 -> 0.7)
    assert torch.equal(out["gt_of_rois"][0], batch["gt_boxes"][0, :1].expand(8, 8))
    # Scores and labels follow their RoIs.
    picked = [torch.nonzero(batch["rois"][0, :, 0] == r[0]).item() for r in out["rois"][0]]
    assert out["roi_scores"][0].tolist() == [float(p) for p in picked]
    # Seeded: the same generator seed draws the same RoIs.
    again = ProposalTargetLayer(
        roi_sampler_cfg=_target_cfg(), generator=torch.Generator().manual_seed(0)
    )
    assert torch.equal(again(batch)["rois"], out["rois"])


def test_proposal_target_layer_cls_type_per_class_and_empty_cases():
    batch, _ = _hand_case()
    out = ProposalTargetLayer(roi_sampler_cfg=_target_cfg(CLS_SCORE_TYPE="cls"))(batch)
    iou, lab = out["gt_iou_of_rois"][0], out["rcnn_cls_labels"][0]
    assert torch.all(lab[(iou > 0.25) & (iou < 0.75)] == -1)
    assert torch.all(lab[iou > 0.75] == 1) and torch.all(lab[iou <= 0.25] == 0)
    # A RoI of another class does not overlap the GT (SAMPLE_ROI_BY_EACH_CLASS).
    other = dict(batch, roi_labels=torch.full((1, 6), 2, dtype=torch.long))
    assert ProposalTargetLayer(roi_sampler_cfg=_target_cfg())(other)["gt_iou_of_rois"].max() == 0
    # No GT: all background; no RoIs: ROI_PER_IMAGE zero RoIs.
    no_gt = dict(batch, gt_boxes=torch.zeros(1, 0, 8))
    res = ProposalTargetLayer(roi_sampler_cfg=_target_cfg())(no_gt)
    assert res["reg_valid_mask"].sum() == 0 and res["rcnn_cls_labels"].sum() == 0
    no_rois = dict(
        batch,
        rois=torch.zeros(1, 0, 7),
        roi_scores=torch.zeros(1, 0),
        roi_labels=torch.zeros(1, 0, dtype=torch.long),
    )
    res = ProposalTargetLayer(roi_sampler_cfg=_target_cfg())(no_rois)
    assert res["rois"].shape == (1, 8, 7) and res["rois"].abs().sum() == 0
    assert res["roi_labels"].sum() == 0 and res["rcnn_cls_labels"].sum() == 0


# --------------------------------------------------------------------------- pooling modules


def _naive_stack_sa(module, q, qb, s, sb, f):
    """OpenPCDet's StackSAModuleMSG written out: group, concat, Conv2d/BN2d on (1, C, P, ns)."""
    outs = []
    for radius, nsample, mlp in zip(module.radii, module.nsamples, module.mlps):
        idx, count = ball_query_centroids(q, qb, s, sb, radius, nsample, True)
        idx, empty = idx.long().clamp(min=0), count == 0
        grouped = torch.cat((s[idx] - q[:, None], f[idx]), dim=-1)  # (P, ns, 3 + C)
        grouped[empty] = 0
        x = grouped.permute(2, 0, 1).unsqueeze(0)  # (1, 3 + C, P, ns)
        x = mlp(x)
        pooled = F.max_pool2d(x, kernel_size=[1, x.shape[3]]).squeeze(-1).squeeze(0).t()
        pooled[empty] = 0
        outs.append(pooled)
    return torch.cat(outs, dim=-1)


def _naive_neighbor_voxel(module, q, qb, s, sb, f):
    """OpenPCDet's NeighborVoxelSAModuleMSG.forward written out on (1, C, P, ns) tensors."""
    outs = []
    for k, (radius, nsample) in enumerate(zip(module.radii, module.nsamples)):
        f_in = module.mlps_in[k](f.t().unsqueeze(0)).squeeze(0).t()
        idx, count = ball_query_centroids(q, qb, s, sb, radius, nsample, True)
        idx, empty = idx.long().clamp(min=0), count == 0
        grouped = f_in[idx]
        grouped[empty] = 0
        rel = s[idx] - q[:, None]
        rel[empty] = 0
        pos = module.mlps_pos[k](rel.permute(2, 0, 1).unsqueeze(0))  # (1, C, P, ns)
        x = F.relu(grouped.permute(2, 0, 1).unsqueeze(0) + pos)
        pooled = F.max_pool2d(x, kernel_size=[1, x.shape[3]]).squeeze(-1)
        outs.append(module.mlps_out[k](pooled).squeeze(0).t())
    return torch.cat(outs, dim=-1)


def _randomise_bn(module):
    for m in module.modules():
        if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)


@pytest.mark.parametrize("block", ["stack", "neighbor_voxel"])
@pytest.mark.parametrize("training", [False, True])
def test_pooling_matches_naive_openpcdet_form(block, training):
    """The fused first layer, the BN folding (eval) and the zero row for empty balls give
    OpenPCDet's outputs and, in training, its gradients."""
    g = torch.Generator().manual_seed(0)
    s = torch.rand(300, 3, generator=g) * 4 + 40.0  # far from the origin: float32 cancellation
    f = torch.randn(300, 5, generator=g, requires_grad=True)
    q = torch.rand(80, 3, generator=g) * 5 + 39.5  # some queries far from every source
    sb, qb = torch.randint(0, 2, (300,), generator=g), torch.randint(0, 2, (80,), generator=g)
    torch.manual_seed(0)
    if block == "stack":
        module = StackSAModuleMSG(
            in_channels=5, radii=[0.5, 1.0], nsamples=[4, 8], mlps=[[6, 7], [8]]
        )
        naive = _naive_stack_sa
    else:
        module = NeighborVoxelSAModuleMSG(
            in_channels=5, radii=[0.5, 1.0], nsamples=[4, 8], mlps=[[6, 7], [8, 3]]
        )
        naive = _naive_neighbor_voxel
    _randomise_bn(module)
    module.train(training)
    out = module(q, qb, s, sb, f)
    assert out.shape == (80, 7 + (8 if block == "stack" else 3))
    weights = torch.randn(out.shape, generator=g)
    (out * weights).sum().backward()
    grads = [f.grad.clone()] + [p.grad.clone() for p in module.parameters()]
    f.grad = None
    module.zero_grad()
    ref = naive(module, q, qb, s, sb, f)
    torch.testing.assert_close(out, ref, atol=5e-5, rtol=1e-4)
    if training:
        (ref * weights).sum().backward()
        ref_grads = [f.grad] + [p.grad for p in module.parameters()]
        for got, want in zip(grads, ref_grads):
            torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-3)
    if block == "stack":
        empty = ball_query_centroids(q, qb, s, sb, 0.5, 4)[1] == 0
        assert empty.any() and torch.all(out[empty, :7] == 0)  # empty neighbourhood -> zeros


def test_planned_pooling_equals_the_naive_form_for_new_features():
    """A plan made once (test time: the same points, new event features per blind time) pools
    as OpenPCDet's form, empty balls to zeros; with autograd or in training there is none."""
    g = torch.Generator().manual_seed(1)
    s = torch.rand(300, 3, generator=g) * 4 + 40.0
    q = torch.rand(80, 3, generator=g) * 5 + 39.5
    sb, qb = torch.randint(0, 2, (300,), generator=g), torch.randint(0, 2, (80,), generator=g)
    torch.manual_seed(0)
    module = StackSAModuleMSG(in_channels=5, radii=[0.5, 1.0], nsamples=[4, 8], mlps=[[6, 7], [8]])
    _randomise_bn(module)
    module.eval()
    with torch.no_grad():
        plan = module.plan(q, qb, s, sb)
        for _ in range(2):
            f = torch.randn(300, 5, generator=g)
            got = module.forward_planned(plan, f)
            torch.testing.assert_close(got, _naive_stack_sa(module, q, qb, s, sb, f), atol=5e-5,
                                       rtol=1e-4)  # fmt: skip
            torch.testing.assert_close(got, module(q, qb, s, sb, f), atol=5e-5, rtol=1e-4)
        none = module.plan(q, qb, torch.zeros(0, 3), torch.zeros(0, dtype=torch.long))
        assert torch.equal(module.forward_planned(none, torch.zeros(0, 5)), torch.zeros(80, 15))
    assert module.plan(q, qb, s, sb) is None  # autograd on: the features may need gradients
    with torch.no_grad():
        assert module.train().plan(q, qb, s, sb) is None  # batch statistics


def test_pooling_modules_handle_empty_sources_and_queries():
    for cls in (StackSAModuleMSG, NeighborVoxelSAModuleMSG):
        module = cls(in_channels=3, radii=[1.0], nsamples=[4], mlps=[[4, 4]])
        module.eval()
        out = module(
            torch.zeros(5, 3),
            torch.zeros(5, dtype=torch.long),
            torch.zeros(0, 3),
            torch.zeros(0, dtype=torch.long),
            torch.zeros(0, 3),
        )
        assert out.shape == (5, 4) and torch.isfinite(out).all()
        out = module(
            torch.zeros(0, 3),
            torch.zeros(0, dtype=torch.long),
            torch.zeros(4, 3),
            torch.zeros(4, dtype=torch.long),
            torch.zeros(4, 3),
        )
        assert out.shape == (0, 4)


def test_sample_image_features_projection():
    # A feature map whose value is the feature column: the sample equals u / stride - 0.5
    # (bilinear between cell centres at j + 0.5).
    hf, wf, stride = 16, 24, 4
    fmap = torch.arange(wf, dtype=torch.float32).view(1, 1, 1, wf).expand(1, 1, hf, wf).clone()
    # LiDAR points ahead (x = 5) at lateral offsets -> pixel u = 48 - 40 * y / 5.
    pts = torch.tensor([[[5.0, 0.0, 0.0], [5.0, -1.0, 0.0], [-5.0, 0.0, 0.0], [5.0, 10.0, 0.0]]])
    feats, valid = sample_image_features(
        pts,
        fmap,
        stride,
        torch.tensor([K]),
        torch.tensor([T_CAM_LIDAR], dtype=torch.float32),
        torch.tensor([[64, 96]]),
    )
    assert valid[0].tolist() == [True, True, False, False]  # behind the camera / left of image
    torch.testing.assert_close(feats[0, :2, 0], torch.tensor([48 / 4 - 0.5, 56 / 4 - 0.5]))
    assert torch.all(feats[0, 2:] == 0)


# --------------------------------------------------------------------------- the head


def test_registered_under_both_names():
    assert ROI_HEAD.get("RGBLiDARRoIHead") is RGBLiDARRoIHead
    assert ROI_HEAD.get("VoxelRCNNHead") is VoxelRCNNHead


@pytest.mark.parametrize("image_pool", [None, "concat", "max"])
def test_head_forward_backward(backbone_batch, image_pool):
    batch, channels = backbone_batch
    image = image_pool is not None
    torch.manual_seed(0)
    extra = {"IMAGE_FUSION": {"MLPS": [6], "POOL": image_pool}} if image else {}
    head = build_head(channels, image_channels=4 if image else 0, **extra)
    assert head.use_image is image
    if image_pool == "max":
        assert head.shared_fc_layer[0].in_features == 216 * head.lidar_channels + 6
    head.train()
    data = with_rois(batch, image=image)
    out = head(data)
    assert out["batch_cls_preds"].shape == (2, 8, 1) and out["batch_box_preds"].shape == (2, 8, 7)
    assert out["rois"].shape == (2, 8, 7) and out["cls_preds_normalized"] is False
    loss, tb = head.get_loss()
    assert set(tb) >= {"rcnn_loss_cls", "rcnn_loss_reg", "rcnn_loss_corner", "rcnn_loss"}
    assert all(isinstance(v, float) for v in tb.values()) and math.isfinite(loss.item())
    loss.backward()
    for name in ("x_conv3", "x_conv4"):  # the pooled levels
        sp = data["multi_scale_3d_features"][name]
        assert sp.features.grad is not None and sp.features.grad.abs().sum() > 0
    if image:
        assert data["image_features"].grad.abs().sum() > 0
    centroids = out["voxel_centroids"]["x_conv3"]
    sp3 = data["multi_scale_3d_features"]["x_conv3"]
    # Every kept centroid sits in the voxel of its site (coordinate -> row lookup).
    vox = ((centroids["xyz"] - torch.tensor(PC_RANGE[:3])) / (torch.tensor(VOXEL_SIZE) * 4)).floor()
    site = sp3.indices[centroids["site_index"]].long()
    assert torch.equal(vox.long()[:, [2, 1, 0]], site[:, 1:]) and torch.equal(
        site[:, 0], centroids["batch_idx"]
    )
    head.eval()
    with torch.no_grad():
        pred = head(with_rois(batch, image=image))
    assert pred["batch_box_preds"].shape == (2, 12, 7)


def test_eval_boxes_are_decoded_rois_at_init(backbone_batch):
    # The box output starts near 0 (N(0, 0.001)), so the decoded boxes are close to the RoIs.
    batch, channels = backbone_batch
    head = build_head(channels).eval()
    data = with_rois(batch)
    with torch.no_grad():
        out = head(data)
    torch.testing.assert_close(out["batch_box_preds"], data["rois"], atol=0.05, rtol=0.05)


def _train(channels, batch, steps, seed=0):
    torch.manual_seed(seed)
    head = build_head(channels)
    head.proposal_target_layer.generator = torch.Generator().manual_seed(seed)
    head.train()
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    losses = []
    data = with_rois(batch, rois_per_gt=8)
    for _ in range(steps):
        opt.zero_grad()
        head(dict(data))
        loss, tb = head.get_loss()
        loss.backward()
        opt.step()
        losses.append(tb)
    return losses


def test_tiny_overfit_lowers_the_loss_and_seeded_runs_repeat(backbone_batch):
    batch, channels = backbone_batch
    history = _train(channels, batch, 30)

    def mean(key, part):
        return float(np.mean([tb[key] for tb in part]))

    # BCE against the soft IoU targets has an entropy floor; the box terms can go near zero.
    assert mean("rcnn_loss", history[-3:]) < 0.75 * mean("rcnn_loss", history[:3]), history
    assert mean("rcnn_loss_reg", history[-3:]) < 0.5 * mean("rcnn_loss_reg", history[:3])
    assert _train(channels, batch, 3) == history[:3]  # two seeded runs give identical losses


def test_empty_gt_zero_rois_and_zero_points(backbone_batch):
    batch, channels = backbone_batch
    torch.manual_seed(0)
    head = build_head(channels).train()
    data = with_rois(batch)
    data["gt_boxes"] = torch.zeros(2, 0, 8)
    head(data)
    loss, tb = head.get_loss()
    assert math.isfinite(loss.item()) and tb["rcnn_loss_reg"] == 0.0 and tb["rcnn_loss_corner"] == 0
    loss.backward()
    # Zero RoIs in every sample (training samples ROI_PER_IMAGE zero RoIs; eval gives none).
    data = with_rois(batch)
    data.update(
        rois=torch.zeros(2, 0, 7),
        roi_scores=torch.zeros(2, 0),
        roi_labels=torch.zeros(2, 0, dtype=torch.long),
    )
    head(dict(data))
    assert math.isfinite(head.get_loss()[0].item())
    head.eval()
    out = head(dict(data))
    assert out["batch_box_preds"].shape == (2, 0, 7) and out["batch_cls_preds"].shape == (2, 0, 1)
    # Zero points and empty sparse levels.
    empty = {
        k: SparseConvTensor(
            torch.zeros(0, sp.features.shape[1]),
            torch.zeros(0, 4, dtype=torch.int32),
            sp.spatial_shape,
            2,
        )
        for k, sp in batch["multi_scale_3d_features"].items()
    }
    data = with_rois(batch)
    data.update(points=torch.zeros(0, 5), multi_scale_3d_features=empty)
    out = head(data)
    assert (
        out["batch_box_preds"].shape == (2, 12, 7) and torch.isfinite(out["batch_box_preds"]).all()
    )


def test_proposal_layer_runs_only_without_rois(backbone_batch):
    batch, channels = backbone_batch
    head = build_head(channels, NMS_CONFIG={"TEST": {"NMS_POST_MAXSIZE": 5, "NMS_THRESH": 0.5}})
    head.eval()
    g = torch.Generator().manual_seed(0)
    data = with_rois(batch)
    boxes = data.pop("rois").repeat(1, 2, 1)
    for key in ("roi_scores", "roi_labels"):
        data.pop(key)
    data["batch_box_preds"] = boxes
    data["batch_cls_preds"] = torch.rand(2, boxes.shape[1], 3, generator=g)
    with torch.no_grad():
        out = head(data)
    assert out["rois"].shape == (2, 5, 7) and out["batch_box_preds"].shape == (2, 5, 7)
    labels = out["roi_labels"]
    assert (labels > 0).sum() >= 2 and labels.max() <= 3  # 1-based; 0 pads after NMS
    assert torch.all(out["rois"][labels == 0] == 0)
    given = with_rois(batch)
    rois = given["rois"].clone()
    with torch.no_grad():
        assert torch.equal(head(given)["rois"], rois)


def test_voxel_rcnn_head_accepts_openpcdet_config(backbone_batch):
    # MODEL.ROI_HEAD of OpenPCDet's waymo_models/voxel_rcnn_with_centerhead_dyn_voxel.yaml.
    layer = {"QUERY_RANGES": [[3, 3, 2]], "NSAMPLE": [16], "POOL_METHOD": "max_pool"}
    cfg = {
        "NAME": "VoxelRCNNHead",
        "CLASS_AGNOSTIC": True,
        "SHARED_FC": [256, 256],
        "CLS_FC": [256, 256],
        "REG_FC": [256, 256],
        "DP_RATIO": 0.3,
        "NMS_CONFIG": {
            "TRAIN": {
                "NMS_TYPE": "nms_gpu",
                "MULTI_CLASSES_NMS": False,
                "NMS_PRE_MAXSIZE": 9000,
                "NMS_POST_MAXSIZE": 512,
                "NMS_THRESH": 0.8,
            },
            "TEST": {
                "NMS_TYPE": "nms_gpu",
                "MULTI_CLASSES_NMS": False,
                "NMS_PRE_MAXSIZE": 1024,
                "NMS_POST_MAXSIZE": 100,
                "NMS_THRESH": 0.7,
            },
        },
        "ROI_GRID_POOL": {
            "FEATURES_SOURCE": ["x_conv2", "x_conv3", "x_conv4"],
            "PRE_MLP": True,
            "GRID_SIZE": 6,
            "POOL_LAYERS": {
                "x_conv2": {"MLPS": [[64, 64]], "POOL_RADIUS": [0.4], **layer},
                "x_conv3": {"MLPS": [[64, 64]], "POOL_RADIUS": [0.8], **layer},
                "x_conv4": {"MLPS": [[64, 64]], "POOL_RADIUS": [1.6], **layer},
            },
        },
        "TARGET_CONFIG": {
            "BOX_CODER": "ResidualCoder",
            "ROI_PER_IMAGE": 128,
            "FG_RATIO": 0.5,
            "SAMPLE_ROI_BY_EACH_CLASS": True,
            "CLS_SCORE_TYPE": "roi_iou",
            "CLS_FG_THRESH": 0.75,
            "CLS_BG_THRESH": 0.25,
            "CLS_BG_THRESH_LO": 0.1,
            "HARD_BG_RATIO": 0.8,
            "REG_FG_THRESH": 0.55,
        },
        "LOSS_CONFIG": {
            "CLS_LOSS": "BinaryCrossEntropy",
            "REG_LOSS": "smooth-l1",
            "CORNER_LOSS_REGULARIZATION": True,
            "GRID_3D_IOU_LOSS": False,
            "LOSS_WEIGHTS": {
                "rcnn_cls_weight": 1.0,
                "rcnn_reg_weight": 1.0,
                "rcnn_corner_weight": 1.0,
                "code_weights": [1.0] * 7,
            },
        },
    }
    batch, channels = backbone_batch
    head = ROI_HEAD.get(cfg["NAME"])(
        model_cfg=cfg,
        input_channels=8,
        backbone_channels=channels,
        point_cloud_range=PC_RANGE,
        voxel_size=VOXEL_SIZE,
    )
    assert isinstance(head.roi_grid_pool_layers[0], NeighborVoxelSAModuleMSG)
    assert head.pool_cfg["QUERY_POINTS"] == "voxel_centers"
    assert head.shared_fc_layer[0].in_features == 216 * 192
    head.eval()
    with torch.no_grad():
        out = head(with_rois(batch))
    assert out["batch_box_preds"].shape == (2, 12, 7)
    # A window narrower than the radius needs would change the neighbours: refused.
    narrow = {**cfg["ROI_GRID_POOL"]["POOL_LAYERS"]["x_conv2"], "QUERY_RANGES": [[1, 1, 1]]}
    bad = {
        **cfg,
        "ROI_GRID_POOL": {
            **cfg["ROI_GRID_POOL"],
            "POOL_LAYERS": {**cfg["ROI_GRID_POOL"]["POOL_LAYERS"], "x_conv2": narrow},
        },
    }
    with pytest.raises(ConfigError, match="QUERY_RANGES: not supported"):
        VoxelRCNNHead(
            model_cfg=bad,
            input_channels=8,
            backbone_channels=channels,
            point_cloud_range=PC_RANGE,
            voxel_size=VOXEL_SIZE,
        )


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"SHARED_FCC": [8]}, "MODEL.ROI_HEAD: unknown key 'SHARED_FCC'"),
        (
            {"ROI_GRID_POOL": {"GRID_SZE": 4}},
            "MODEL.ROI_HEAD.ROI_GRID_POOL: unknown key 'GRID_SZE'",
        ),
        (
            {"ROI_GRID_POOL": {"POOL_LAYERS": {"x_conv3": {"NSAMPLES": [8]}, "x_conv4": {}}}},
            "MODEL.ROI_HEAD.ROI_GRID_POOL.POOL_LAYERS.x_conv3: unknown key 'NSAMPLES'",
        ),
        (
            {"LOSS_CONFIG": {"LOSS_WEIGHTS": {"rcnn_cls_weigth": 1.0}}},
            "LOSS_CONFIG.LOSS_WEIGHTS: unknown key 'rcnn_cls_weigth'",
        ),
        ({"NMS_CONFIG": {"TEST": {"NMS_THRES": 0.7}}}, "NMS_CONFIG.TEST: unknown key 'NMS_THRES'"),
        ({"TARGET_CONFIG": {"ROI_PER_IMG": 8}}, "TARGET_CONFIG: unknown key 'ROI_PER_IMG'"),
        ({"IMAGE_FUSION": {"ENABLE": True}}, "IMAGE_FUSION: unknown key 'ENABLE'"),
        ({"IMAGE_FUSION": {"ENABLED": True}}, "no image backbone"),
        ({"LOSS_CONFIG": {"GRID_3D_IOU_LOSS": True}}, "GRID_3D_IOU_LOSS: not supported"),
        ({"CLASS_AGNOSTIC": False}, "CLASS_AGNOSTIC: not supported"),
        ({"ROI_GRID_POOL": {"FEATURES_SOURCE": ["x_conv9"]}}, "no entry for FEATURES_SOURCE"),
        (
            {"ROI_GRID_POOL": {"POOL_LAYERS": {"x_conv3": {"USE_DENSITY": True}, "x_conv4": {}}}},
            "USE_DENSITY: not supported",
        ),
    ],
)
def test_bad_config_raises_one_line_config_error(backbone_batch, overrides, match):
    _, channels = backbone_batch
    with pytest.raises(ConfigError, match=match) as err:
        build_head(channels, **overrides)
    assert "\n" not in str(err.value)
