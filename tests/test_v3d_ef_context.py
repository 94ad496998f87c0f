"""The V3D-EF head's context switches (not in the paper): ROI_GEOMETRY_INPUT (the head is told
where its box is) and SCENE_CONTEXT (the whole window's events, pooled to a coarse grid)."""

from __future__ import annotations

import math

import pytest
import torch

from pcdet_ev.config import ConfigError
from pcdet_ev.models.model_utils.motion_coding import roi_geometry_features
from pcdet_ev.models.roi_heads.v3d_ef_head import V3DEFHead

CHANNELS = {"x_conv3": 32, "x_conv4": 64}
EVENT_CHANNELS = 8


def _head(**keys) -> V3DEFHead:
    torch.manual_seed(0)
    cfg = {"SHARED_FC": [16], "REG_FC": [16], "CLS_FC": [16], "ROI_GRID_POOL": {"GRID_SIZE": 2},
           **keys}  # fmt: skip
    head = V3DEFHead(model_cfg=cfg, backbone_channels=CHANNELS, event_channels=EVENT_CHANNELS)
    torch.nn.init.normal_(head.reg_pred.weight, 0.0, 0.5)  # a visible motion output
    return head.eval()


def _ctx(head: V3DEFHead, rois: torch.Tensor) -> dict:
    """A context whose V0 term is the same for every RoI and whose grid points lie behind the
    camera (so the RoIs sample no events): the RoIs differ only by what the switches add."""
    batch_size, num_rois = rois.shape[:2]
    g3 = head.grid_size**3
    width = head.lidar_fc0.out_features
    ctx = {"batch_size": batch_size, "num_rois": num_rois,
           "grid_xyz": torch.zeros(batch_size, num_rois * g3, 3),
           "query_xyz": torch.zeros(1, 3),
           "lidar_fc": torch.ones(batch_size * num_rois, width)}  # fmt: skip
    if head.geometry_fc is not None:
        ctx["geometry_fc"] = head.geometry_fc(roi_geometry_features(rois.reshape(-1, 7)))
    return ctx


def _blind(head: V3DEFHead, rois: torch.Tensor, events: torch.Tensor):
    batch_size = rois.shape[0]
    cam = (torch.eye(3).expand(batch_size, 3, 3), torch.eye(4).expand(batch_size, 4, 4),
           torch.full((batch_size, 2), 16.0))  # fmt: skip
    times = torch.full((batch_size, events.shape[1]), 0.5)
    with torch.no_grad():
        return head.blind(_ctx(head, rois), events, 4.0, *cam, times)


ROIS = torch.tensor([[[10.0, 2.0, -1.0, 4.5, 1.9, 1.6, 0.0],
                      [30.0, -6.0, -1.0, 4.5, 1.9, 1.6, math.pi / 2]]])  # fmt: skip


def test_roi_geometry_features_by_hand():
    feats = roi_geometry_features(ROIS[0])
    assert feats.shape == (2, 8)
    expected = [30.0 / 50, -6.0 / 50, -1.0 / 5, math.log(4.5), math.log(1.9), math.log(1.6), 0.0,
                1.0]  # fmt: skip
    assert torch.allclose(feats[1], torch.tensor(expected), atol=1e-6)


def test_geometry_input_tells_boxes_apart():
    events = torch.zeros(1, 2, EVENT_CHANNELS, 4, 4)
    keys = {"NONEMPTY_MASK": False}
    codes, _ = _blind(_head(**keys), ROIS, events)
    # the paper's head: box-local features only, so two boxes that pool the same see the same
    assert torch.allclose(codes[0, :, 0], codes[0, :, 1], atol=1e-6)
    codes, _ = _blind(_head(ROI_GEOMETRY_INPUT=True, **keys), ROIS, events)
    assert not torch.allclose(codes[0, :, 0], codes[0, :, 1], atol=1e-4)


def test_scene_context_sees_events_away_from_the_boxes():
    quiet = torch.zeros(1, 2, EVENT_CHANNELS, 4, 4)
    busy = torch.randn(1, 2, EVENT_CHANNELS, 4, 4, generator=torch.Generator().manual_seed(2))
    keys = {"NONEMPTY_MASK": False}
    head = _head(**keys)
    assert torch.allclose(_blind(head, ROIS, quiet)[0], _blind(head, ROIS, busy)[0], atol=1e-6)
    head = _head(SCENE_CONTEXT=[2, 2], **keys)
    assert head.scene_fc.in_features == EVENT_CHANNELS * 4
    codes_quiet, _ = _blind(head, ROIS, quiet)
    codes_busy, logits_busy = _blind(head, ROIS, busy)
    assert not torch.allclose(codes_quiet, codes_busy, atol=1e-4)
    # one term per window: the two windows of `busy` differ, and each moves every RoI
    assert not torch.allclose(codes_busy[0, 0], codes_busy[0, 1], atol=1e-4)
    assert logits_busy.shape == (1, 2, 2)


def test_scene_context_gets_gradients():
    head = _head(SCENE_CONTEXT=[2, 2], NONEMPTY_MASK=False).train()
    events = torch.randn(1, 2, EVENT_CHANNELS, 4, 4, requires_grad=True)
    rois = ROIS.expand(2, -1, -1)
    cam = torch.eye(3).expand(2, 3, 3), torch.eye(4).expand(2, 4, 4), torch.full((2, 2), 16.0)
    codes, logits = head.blind(_ctx(head, rois), events.expand(2, -1, -1, -1, -1), 4.0, *cam,
                               torch.full((2, 2), 0.5))  # fmt: skip
    (codes.sum() + logits.sum()).backward()
    assert events.grad is not None and events.grad.abs().sum() > 0
    assert head.scene_fc.weight.grad.abs().sum() > 0


@pytest.mark.parametrize(
    "keys, match",
    [
        ({"SCENE_CONTEXT": [3]}, "rows, cols"),
        ({"SCENE_CONTEXT": [0, 4]}, "rows, cols"),
        ({"SCENE_CONTEXT": [3, 4], "FUSION": "lidar_only"}, "event path"),
    ],
)
def test_scene_context_config_errors(keys, match):
    """Bad SCENE_CONTEXT values are refused; [] is off (the value --set can give a list)."""
    with pytest.raises(ConfigError, match=match):
        V3DEFHead(model_cfg=keys, backbone_channels=CHANNELS, event_channels=EVENT_CHANNELS)


def test_empty_scene_context_is_off():
    head = V3DEFHead(model_cfg={"SCENE_CONTEXT": [], "FUSION": "lidar_only"},
                     backbone_channels=CHANNELS, event_channels=EVENT_CHANNELS)  # fmt: skip
    assert head.scene_fc is None and head.scene_grid is None
