"""ResNetFPN image backbone: output shapes for sizes not divisible by 32, normalisation,
PRETRAINED loading and its errors, config checks."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from easydict import EasyDict

from pcdet_ev.config import ROOT_DIR, ConfigError
from pcdet_ev.models.backbones_image import ResNetFPN
from pcdet_ev.models.backbones_image.resnet_fpn import resolve_pretrained_path
from pcdet_ev.models.module_config import check_module_cfg
from pcdet_ev.registry import IMAGE_BACKBONE

SMALL = {
    "STEM_CHANNELS": 4,
    "LAYER_NUMS": [1, 1, 1],
    "NUM_FILTERS": [4, 8, 8],
    "FPN_CHANNELS": 8,
    "OUT_CHANNELS": 6,
}


def test_default_output_shape_and_backward_240x320() -> None:
    torch.manual_seed(0)
    model = IMAGE_BACKBONE.build(EasyDict({"NAME": "ResNetFPN"}), input_channels=3)
    assert isinstance(model, ResNetFPN)
    assert model.num_image_features == 32
    images = torch.rand(2, 3, 240, 320, requires_grad=True)
    out = model({"images": images})
    feats = out["image_features"]
    assert feats.shape == (2, 32, 60, 80)
    assert out["image_features_stride"] == 4
    feats.square().mean().backward()
    assert images.grad is not None and images.grad.abs().sum() > 0
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name


@pytest.mark.parametrize("hw", [(100, 150), (33, 47), (7, 5), (1, 1)])
@pytest.mark.parametrize("stages", [1, 2, 4])
def test_output_is_ceil_quarter_for_any_size(hw: tuple, stages: int) -> None:
    torch.manual_seed(0)
    cfg = {**SMALL, "LAYER_NUMS": [1] * stages, "NUM_FILTERS": [4, 8, 8, 16][:stages]}
    model = ResNetFPN(model_cfg=cfg).eval()
    with torch.no_grad():
        feats = model({"images": torch.rand(1, 3, *hw)})["image_features"]
    assert feats.shape == (1, 6, math.ceil(hw[0] / 4), math.ceil(hw[1] / 4))


def test_every_stage_reaches_the_output() -> None:
    """The FPN top-down path must carry the coarsest stage: zeroing it changes the output."""
    torch.manual_seed(0)
    model = ResNetFPN(
        model_cfg={**SMALL, "LAYER_NUMS": [1, 1, 1, 1], "NUM_FILTERS": [4, 8, 8, 16]}
    ).eval()
    images = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        ref = model({"images": images})["image_features"]
        model.lateral_convs[-1].weight.zero_()
        model.lateral_convs[-1].bias.zero_()
        changed = model({"images": images})["image_features"]
    assert not torch.allclose(ref, changed)


def test_normalisation_is_imagenet_by_default() -> None:
    torch.manual_seed(0)
    normalised = ResNetFPN(model_cfg=SMALL).eval()
    raw = ResNetFPN(model_cfg={**SMALL, "NORMALIZE_MEAN": None, "NORMALIZE_STD": None}).eval()
    raw.load_state_dict(normalised.state_dict())
    images = torch.rand(2, 3, 20, 24)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        a = normalised({"images": images})["image_features"]
        b = raw({"images": (images - mean) / std})["image_features"]
        c = raw({"images": images})["image_features"]
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(a, c)
    # normalisation is config, not weights: no buffer of it in the state dict
    assert not any("pixel" in k for k in normalised.state_dict())


def test_pretrained_round_trip(tmp_path: Path) -> None:
    torch.manual_seed(0)
    source = ResNetFPN(model_cfg=SMALL)
    source({"images": torch.rand(2, 3, 32, 40)})  # training step: non-trivial BN running stats
    path = tmp_path / "image_backbone.pth"
    torch.save(source.state_dict(), path)

    torch.manual_seed(1)  # a different random init, so an ignored PRETRAINED would show
    loaded = ResNetFPN(model_cfg={**SMALL, "PRETRAINED": str(path)})
    fresh = ResNetFPN(model_cfg=SMALL)
    images = torch.rand(1, 3, 30, 41)
    with torch.no_grad():
        expected = source.eval()({"images": images})["image_features"]
        got = loaded.eval()({"images": images})["image_features"]
        other = fresh.eval()({"images": images})["image_features"]
    torch.testing.assert_close(got, expected, rtol=0, atol=0)
    assert not torch.allclose(other, expected)


def test_pretrained_errors(tmp_path: Path) -> None:
    missing = tmp_path / "nope.pth"
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        ResNetFPN(model_cfg={**SMALL, "PRETRAINED": str(missing)})

    # a state dict of another config: one stage more, wider stage 0
    other = ResNetFPN(model_cfg={**SMALL, "LAYER_NUMS": [1, 1, 1, 1], "NUM_FILTERS": [6, 8, 8, 8]})
    path = tmp_path / "other.pth"
    torch.save(other.state_dict(), path)
    with pytest.raises(ValueError, match="unexpected") as info:
        ResNetFPN(model_cfg={**SMALL, "PRETRAINED": str(path)})
    message = str(info.value)
    assert "unexpected (26)" in message and "lateral_convs.3.weight" in message  # extra stage
    assert "shape mismatch (13)" in message
    assert "stages.0.0.conv1.weight (6, 4, 3, 3) vs (4, 4, 3, 3)" in message
    assert str(path) in message

    torch.save({"model_state": other.state_dict()}, path)  # not a plain state dict
    with pytest.raises(ValueError, match="missing"):
        ResNetFPN(model_cfg={**SMALL, "PRETRAINED": str(path)})


def test_relative_pretrained_resolves_against_repo_root() -> None:
    assert resolve_pretrained_path("ckpt/x.pth") == ROOT_DIR / "ckpt" / "x.pth"
    assert resolve_pretrained_path("/abs/x.pth") == Path("/abs/x.pth")


def test_config_errors_and_keys() -> None:
    with pytest.raises(ValueError, match="IMAGE_BACKBONE.NUM_FILTERS"):
        ResNetFPN(model_cfg={"LAYER_NUMS": [1, 1], "NUM_FILTERS": [8]})
    with pytest.raises(ValueError, match="IMAGE_BACKBONE.LAYER_NUMS"):
        ResNetFPN(model_cfg={"LAYER_NUMS": [1] * 5, "NUM_FILTERS": [8] * 5})
    with pytest.raises(ValueError, match="IMAGE_BACKBONE.NORMALIZE_MEAN"):
        ResNetFPN(model_cfg={"NORMALIZE_MEAN": [0.5, 0.5]})
    with pytest.raises(ConfigError, match="'OUT_CHANNEL'"):
        check_module_cfg(
            ResNetFPN, {"NAME": "ResNetFPN", "OUT_CHANNEL": 32}, "MODEL.IMAGE_BACKBONE"
        )
    check_module_cfg(
        ResNetFPN, {"NAME": "ResNetFPN", **SMALL, "PRETRAINED": None}, "MODEL.IMAGE_BACKBONE"
    )
    model = ResNetFPN(model_cfg={})
    with pytest.raises(ValueError, match="images"):
        model({"images": torch.zeros(1, 4, 8, 8)})


def test_other_input_channels_have_no_default_normalisation() -> None:
    torch.manual_seed(0)
    model = ResNetFPN(model_cfg=SMALL, input_channels=5).eval()  # e.g. 5 event voxel bins
    with torch.no_grad():
        out = model({"images": torch.rand(1, 5, 16, 16)})["image_features"]
    assert out.shape == (1, 6, 4, 4)
    assert torch.equal(model.pixel_mean, torch.zeros(1, 5, 1, 1))
