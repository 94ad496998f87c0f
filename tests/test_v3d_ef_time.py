"""The V3D-EF head's window-length switches: TIME_INPUT (the head is told t) and MOTION_PARAM
rate (M = t * rate, the loss on the rate), on the head alone (lidar_only: no event path, so
the outputs differ across t only through these switches)."""

from __future__ import annotations

import pytest
import torch

from pcdet_ev.config import ConfigError
from pcdet_ev.models.model_utils.motion_coding import encode_motion
from pcdet_ev.models.roi_heads.v3d_ef_head import V3DEFHead
from pcdet_ev.utils import loss_utils

CHANNELS = {"x_conv3": 32, "x_conv4": 64}


def _head(**keys) -> V3DEFHead:
    torch.manual_seed(0)
    cfg = {"FUSION": "lidar_only", "SHARED_FC": [16], "REG_FC": [16], "CLS_FC": [16], **keys}
    head = V3DEFHead(model_cfg=cfg, backbone_channels=CHANNELS, event_channels=8)
    # a visible motion output (init_weights starts it at ~0, 'no motion')
    torch.nn.init.normal_(head.reg_pred.weight, 0.0, 0.5)
    return head.eval()


def _ctx(head: V3DEFHead, batch_size: int = 2, num_rois: int = 3) -> dict:
    gen = torch.Generator().manual_seed(1)
    width = head.lidar_fc0.out_features
    return {"batch_size": batch_size, "num_rois": num_rois, "query_xyz": torch.zeros(1, 3),
            "lidar_fc": torch.randn(batch_size * num_rois, width, generator=gen)}  # fmt: skip


def _blind(head: V3DEFHead, times: torch.Tensor):
    cam = torch.eye(3).expand(2, 3, 3), torch.eye(4).expand(2, 4, 4), torch.ones(2, 2)
    with torch.no_grad():
        return head.blind(_ctx(head), None, 4.0, *cam, times)


def test_paper_head_cannot_tell_the_window_length():
    codes, logits = _blind(_head(), torch.tensor([[0.1, 0.5, 0.9]] * 2))
    assert codes.shape == (2, 3, 3, 4) and logits.shape == (2, 3, 3)
    # equal up to float rounding (rows of one matmul): the head sees the same input for each t
    assert torch.allclose(codes[:, 0], codes[:, 2], atol=1e-6)
    assert torch.allclose(logits[:, 0], logits[:, 2], atol=1e-6)


def test_time_input_makes_the_outputs_depend_on_t():
    codes, logits = _blind(_head(TIME_INPUT=True), torch.tensor([[0.1, 0.5, 0.9]] * 2))
    assert not torch.allclose(codes[:, 0], codes[:, 2], atol=1e-4)
    assert not torch.allclose(logits[:, 0], logits[:, 2], atol=1e-4)


def test_rate_motion_is_linear_in_t_and_zero_at_t0():
    times = torch.tensor([[0.0, 0.2, 0.4], [0.0, 0.3, 0.9]])
    codes, _ = _blind(_head(MOTION_PARAM="rate"), times)
    assert torch.equal(codes[:, 0], torch.zeros_like(codes[:, 0]))
    assert codes[:, 1].abs().min() > 0
    assert torch.allclose(codes[0, 2], 2 * codes[0, 1], atol=1e-6)
    assert torch.allclose(codes[1, 2], 3 * codes[1, 1], atol=1e-6)


def test_rate_loss_is_on_the_rate_and_skips_t0():
    head = _head(MOTION_PARAM="rate", MOTION_CONFIDENCE=False, LOSS_CONFIG={"CORNER_WEIGHT": 0})
    gen = torch.Generator().manual_seed(2)
    rois = torch.tensor(
        [[[10.0, 2.0, 0.5, 4.0, 2.0, 1.5, 0.3], [5.0, -3.0, 0.4, 1.0, 0.8, 1.7, 1]]]
    )
    times = torch.tensor([[0.0, 0.5]])
    target = rois[:, None].repeat(1, 2, 1, 1)
    target[..., 0:2] += torch.randn(1, 2, 2, 2, generator=gen)
    codes = torch.randn(1, 2, 2, 4, generator=gen) * times[..., None, None]
    head.forward_ret_dict = {
        "codes": codes, "logits": torch.zeros(1, 2, 2), "rois": rois, "times": times,
        "gt_of_rois": target, "reg_valid": torch.ones(1, 2, 2, dtype=torch.bool),
        "valid": torch.ones(1, 2, 2, dtype=torch.bool),
    }  # fmt: skip
    loss, tb = head.get_loss()
    # at t = 0.5 the rate codes / t meets the motion target / t; t = 0 adds nothing
    diff = (codes[0, 1] - encode_motion(target[0, 1], rois[0])) / 0.5
    expect = loss_utils.WeightedSmoothL1Loss.smooth_l1_loss(diff, 1.0 / 9.0).sum() / 4
    assert torch.allclose(loss, expect, atol=1e-6) and tb["ev_num_fg"] == 4


def test_unknown_motion_param_is_a_config_error():
    with pytest.raises(ConfigError, match="MOTION_PARAM: expected one of"):
        V3DEFHead.check_config({"MOTION_PARAM": "velocity"}, {})
