"""PillarVFE, PointPillarScatter and BaseBEVBackbone against slow references, plus CONFIG_KEYS.

The references are per-pillar / per-cell loops and functional convolutions written from
OpenPCDet's description (feature order, PFN layer, ZeroPad + conv, deblocks), not from the
module code; the expected state-dict names are written by hand from OpenPCDet's modules.
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from easydict import EasyDict

from pcdet_ev.config import ConfigError
from pcdet_ev.config.keys import Key
from pcdet_ev.models.backbones_2d import BaseBEVBackbone
from pcdet_ev.models.backbones_2d.map_to_bev import PointPillarScatter
from pcdet_ev.models.backbones_3d.vfe import PillarVFE
from pcdet_ev.models.module_config import check_module_cfg
from pcdet_ev.registry import BACKBONE_2D, BACKBONE_3D, IMAGE_BACKBONE, MAP_TO_BEV, VFE

VOXEL_SIZE = [0.4, 0.5, 6.0]  # distinct per axis, so a swapped axis changes f_center
PC_RANGE = [-8.0, -10.0, -2.0, 8.0, 10.0, 4.0]
GRID = [40, 40, 1]  # x, y, z

# OpenPCDet tools/cfgs/waymo_models/centerpoint_pillar_1x.yaml, MODEL sections.
PILLAR_VFE_CFG = {
    "NAME": "PillarVFE",
    "WITH_DISTANCE": False,
    "USE_ABSLOTE_XYZ": True,
    "USE_NORM": True,
    "NUM_FILTERS": [64, 64],
}
PILLAR_SCATTER_CFG = {"NAME": "PointPillarScatter", "NUM_BEV_FEATURES": 64}
PILLAR_BEV_CFG = {
    "NAME": "BaseBEVBackbone",
    "LAYER_NUMS": [3, 5, 5],
    "LAYER_STRIDES": [1, 2, 2],
    "NUM_FILTERS": [64, 128, 256],
    "UPSAMPLE_STRIDES": [1, 2, 4],
    "NUM_UPSAMPLE_FILTERS": [128, 128, 128],
}
# OpenPCDet tools/cfgs/waymo_models/centerpoint.yaml BACKBONE_2D.
CENTERPOINT_BEV_CFG = {
    "NAME": "BaseBEVBackbone",
    "LAYER_NUMS": [5, 5],
    "LAYER_STRIDES": [1, 2],
    "NUM_FILTERS": [128, 256],
    "UPSAMPLE_STRIDES": [1, 2],
    "NUM_UPSAMPLE_FILTERS": [256, 256],
}


# --------------------------------------------------------------------------- inputs


def random_pillars(
    rng: np.random.Generator, counts: Sequence[int], max_points: int, num_features: int
) -> Dict[str, torch.Tensor]:
    """Pillars with distinct cells per sample; points inside their pillar; padding = garbage."""
    coords, num_points = [], []
    for b, n in enumerate(counts):
        cells = rng.choice(GRID[0] * GRID[1], size=n, replace=False)
        for c in cells:
            coords.append([b, 0, c // GRID[0], c % GRID[0]])
        num_points += list(rng.integers(1, max_points + 1, size=n))
    coords_t = torch.tensor(coords, dtype=torch.int32).view(-1, 4)
    m = coords_t.shape[0]
    voxels = torch.from_numpy(rng.normal(0, 1, size=(m, max_points, num_features)).astype("f4"))
    lo = torch.tensor(PC_RANGE[:3])
    size = torch.tensor(VOXEL_SIZE)
    xyz_cell = coords_t[:, [3, 2, 1]].float()
    frac = torch.from_numpy(rng.uniform(0, 1, size=(m, max_points, 3)).astype("f4"))
    voxels[:, :, :3] = lo + (xyz_cell[:, None, :] + frac) * size
    voxels[:, :, 3:] = torch.from_numpy(rng.uniform(0, 1, (m, max_points, num_features - 3)))
    num_points_t = torch.tensor(num_points, dtype=torch.int32)
    # Garbage (large values, NaN, inf) in every padding slot: it must not change the output.
    pad = torch.arange(max_points)[None, :] >= num_points_t[:, None]
    garbage = torch.from_numpy(rng.normal(0, 1e4, size=voxels.shape).astype("f4"))
    garbage[..., 0] = float("nan")
    garbage[..., 1] = float("inf")
    voxels_garbage = torch.where(pad[:, :, None], garbage, voxels)
    voxels_zero = torch.where(pad[:, :, None], torch.zeros(()), voxels)
    return {
        "voxels": voxels_garbage,
        "voxels_zero_padded": voxels_zero,
        "voxel_num_points": num_points_t,
        "voxel_coords": coords_t,
        "batch_size": len(counts),
    }


def randomize_bn(module: torch.nn.Module, gen: torch.Generator) -> None:
    """Non-trivial BN affine and running stats, so eval-mode BN is not an identity."""
    for m in module.modules():
        if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            n = m.num_features
            m.weight.data = torch.rand(n, generator=gen) + 0.5
            m.bias.data = torch.randn(n, generator=gen) * 0.2
            m.running_mean = torch.randn(n, generator=gen) * 0.2
            m.running_var = torch.rand(n, generator=gen) + 0.5


# --------------------------------------------------------------------------- PillarVFE


def reference_pillar_vfe(
    vfe: PillarVFE,
    voxels: torch.Tensor,
    num_points: torch.Tensor,
    coords: torch.Tensor,
    *,
    with_distance: bool,
    use_abs: bool,
    training: bool,
) -> torch.Tensor:
    """Per pillar, per point loop in float64 (OpenPCDet's PillarVFE on zero-padded input)."""
    m_count, t_count, _ = voxels.shape
    rows: List[List[List[float]]] = []
    for m in range(m_count):
        n = int(num_points[m])
        pts = voxels[m, :n].double()
        mean = pts[:, :3].mean(dim=0)
        _, z, y, x = (int(v) for v in coords[m])
        center = torch.tensor(
            [
                x * VOXEL_SIZE[0] + VOXEL_SIZE[0] / 2 + PC_RANGE[0],
                y * VOXEL_SIZE[1] + VOXEL_SIZE[1] / 2 + PC_RANGE[1],
                z * VOXEL_SIZE[2] + VOXEL_SIZE[2] / 2 + PC_RANGE[2],
            ],
            dtype=torch.float64,
        )
        pillar_rows = []
        for t in range(t_count):
            if t >= n:
                pillar_rows.append(None)  # padding slot: all-zero features
                continue
            p = pts[t]
            row = (p.tolist() if use_abs else p[3:].tolist()) + (p[:3] - mean).tolist()
            row += (p[:3] - center).tolist()
            if with_distance:
                row.append(math.sqrt(float((p[:3] ** 2).sum())))
            pillar_rows.append(row)
        width = len(next(r for r in pillar_rows if r is not None))
        rows.append([r if r is not None else [0.0] * width for r in pillar_rows])
    x = torch.tensor(rows, dtype=torch.float64)  # (M, T, D)

    layers = list(vfe.pfn_layers)
    for i, layer in enumerate(layers):
        weight = layer.linear.weight.detach().double()
        bias = layer.linear.bias
        out = torch.zeros(m_count, t_count, weight.shape[0], dtype=torch.float64)
        for m in range(m_count):
            for t in range(t_count):
                out[m, t] = weight @ x[m, t]
                if bias is not None:
                    out[m, t] += bias.detach().double()
        if hasattr(layer, "norm"):
            bn = layer.norm
            if training:  # statistics over every (pillar, slot), padding slots included
                flat = out.reshape(-1, out.shape[2])
                mu, var = flat.mean(dim=0), flat.var(dim=0, unbiased=False)
            else:
                mu, var = bn.running_mean.double(), bn.running_var.double()
            out = (out - mu) / torch.sqrt(var + bn.eps) * bn.weight.detach().double()
            out = out + bn.bias.detach().double()
        out = torch.clamp_min(out, 0.0)
        pooled = torch.stack([out[m].max(dim=0)[0] for m in range(m_count)])  # (M, K)
        if i == len(layers) - 1:
            x = pooled
        else:
            x = torch.cat([out, pooled[:, None, :].expand(-1, t_count, -1)], dim=2)
    return x


@pytest.mark.parametrize(
    "with_distance, use_abs, use_norm, training",
    [
        (False, True, True, False),  # the Waymo CenterPoint-pillar setting
        (True, True, True, True),
        (True, False, True, False),
        (False, False, False, True),
        (True, True, False, False),
    ],
)
def test_pillar_vfe_matches_reference_loop(
    with_distance: bool, use_abs: bool, use_norm: bool, training: bool
) -> None:
    torch.manual_seed(0)
    rng = np.random.default_rng(1)
    data = random_pillars(rng, counts=[7, 5], max_points=6, num_features=5)
    cfg = {
        "WITH_DISTANCE": with_distance,
        "USE_ABSLOTE_XYZ": use_abs,
        "USE_NORM": use_norm,
        "NUM_FILTERS": [8, 6],
    }
    vfe = PillarVFE(
        model_cfg=cfg, num_point_features=5, voxel_size=VOXEL_SIZE, point_cloud_range=PC_RANGE
    )
    randomize_bn(vfe, torch.Generator().manual_seed(2))
    vfe.train(training)
    expected = reference_pillar_vfe(
        vfe,
        data["voxels_zero_padded"],
        data["voxel_num_points"],
        data["voxel_coords"],
        with_distance=with_distance,
        use_abs=use_abs,
        training=training,
    )
    # float coords (as collated) must give the same result as int coords
    batch = {
        "voxels": data["voxels"],
        "voxel_num_points": data["voxel_num_points"],
        "voxel_coords": data["voxel_coords"].float(),
    }
    out = vfe(batch)
    assert out["pillar_features"].shape == (12, 6)
    assert out["voxel_features"] is out["pillar_features"]
    assert vfe.get_output_feature_dim() == 6
    assert torch.isfinite(out["pillar_features"]).all()
    torch.testing.assert_close(out["pillar_features"].double(), expected, rtol=1e-4, atol=1e-4)

    # The same pillars with zero padding (the voxelizer's output) give the same features.
    zero = vfe({**batch, "voxels": data["voxels_zero_padded"]})["pillar_features"]
    torch.testing.assert_close(zero, out["pillar_features"], rtol=1e-5, atol=1e-5)


def test_pillar_vfe_input_width_and_state_dict_names() -> None:
    def build(cfg: dict) -> PillarVFE:
        return PillarVFE(
            model_cfg=cfg, num_point_features=4, voxel_size=VOXEL_SIZE, point_cloud_range=PC_RANGE
        )

    vfe = build({"NUM_FILTERS": [8, 16], "USE_NORM": True, "USE_ABSLOTE_XYZ": True})
    bn = ["weight", "bias", "running_mean", "running_var", "num_batches_tracked"]
    expected = (
        ["pfn_layers.0.linear.weight"]
        + [f"pfn_layers.0.norm.{k}" for k in bn]
        + ["pfn_layers.1.linear.weight"]
        + [f"pfn_layers.1.norm.{k}" for k in bn]
    )
    state = vfe.state_dict()
    assert list(state) == expected
    # 4 point features + 3 cluster + 3 centre = 10 in; a non-last layer computes half (4)
    # per point and appends the max, so layer 1 reads 8.
    assert state["pfn_layers.0.linear.weight"].shape == (4, 10)
    assert state["pfn_layers.1.linear.weight"].shape == (16, 8)
    bn0 = vfe.pfn_layers[0].norm
    assert (bn0.eps, bn0.momentum) == (1e-3, 0.01)

    plain = build(
        {"NUM_FILTERS": [6], "USE_NORM": False, "USE_ABSLOTE_XYZ": False, "WITH_DISTANCE": True}
    )
    assert list(plain.state_dict()) == ["pfn_layers.0.linear.weight", "pfn_layers.0.linear.bias"]
    # 1 extra feature + 3 + 3 + distance = 8 in; the last layer keeps its full width
    assert plain.state_dict()["pfn_layers.0.linear.weight"].shape == (6, 8)

    with pytest.raises(ValueError, match="NUM_FILTERS"):
        build({"NUM_FILTERS": [7, 8]})  # an odd non-last width cannot be split in halves
    with pytest.raises(ValueError, match="NUM_FILTERS"):
        build({"NUM_FILTERS": []})
    with pytest.raises(ValueError, match="USE_NORM"):
        build({"USE_NORM": "yes"})


def test_pillar_vfe_one_and_zero_pillars() -> None:
    torch.manual_seed(0)
    vfe = PillarVFE(
        model_cfg=PILLAR_VFE_CFG,
        num_point_features=4,
        voxel_size=VOXEL_SIZE,
        point_cloud_range=PC_RANGE,
    ).train()
    one = {
        "voxels": torch.rand(1, 5, 4),
        "voxel_num_points": torch.tensor([3]),
        "voxel_coords": torch.tensor([[0, 0, 2, 3]]),
    }
    assert vfe(one)["pillar_features"].shape == (1, 64)  # OpenPCDet's squeeze() gives (64,)
    empty = {
        "voxels": torch.zeros(0, 5, 4, requires_grad=True),
        "voxel_num_points": torch.zeros(0, dtype=torch.int32),
        "voxel_coords": torch.zeros(0, 4, dtype=torch.int32),
    }
    out = vfe(empty)["pillar_features"]
    assert out.shape == (0, 64)
    out.sum().backward()


# --------------------------------------------------------------------------- PointPillarScatter


def test_pointpillar_scatter_matches_loop() -> None:
    rng = np.random.default_rng(3)
    # sample 1 and the last sample have no pillars: batch_size, not max(b) + 1, sets B
    data = random_pillars(rng, counts=[9, 0, 6, 0], max_points=2, num_features=4)
    m = data["voxel_coords"].shape[0]
    feats = torch.randn(m, 5, generator=torch.Generator().manual_seed(4), requires_grad=True)
    scatter = PointPillarScatter(model_cfg={"NUM_BEV_FEATURES": 5}, grid_size=np.array(GRID))
    out = scatter(
        {"pillar_features": feats, "voxel_coords": data["voxel_coords"].float(), "batch_size": 4}
    )
    canvas = out["spatial_features"]
    expected = torch.zeros(4, 5, GRID[1], GRID[0])
    for i in range(m):
        b, _, y, x = (int(v) for v in data["voxel_coords"][i])
        expected[b, :, y, x] = feats[i].detach()
    assert canvas.shape == (4, 5, GRID[1], GRID[0])
    assert scatter.num_bev_features == 5
    torch.testing.assert_close(canvas, expected, rtol=0, atol=0)

    weights = torch.randn(canvas.shape, generator=torch.Generator().manual_seed(5))
    (canvas * weights).sum().backward()
    coords = data["voxel_coords"].long()
    expected_grad = weights[coords[:, 0], :, coords[:, 2], coords[:, 3]]
    torch.testing.assert_close(feats.grad, expected_grad)


def test_pointpillar_scatter_errors_and_zero_pillars() -> None:
    with pytest.raises(ValueError, match="grid_size"):
        PointPillarScatter(model_cfg={"NUM_BEV_FEATURES": 4}, grid_size=[10, 10, 2])
    with pytest.raises(ValueError, match="NUM_BEV_FEATURES"):
        PointPillarScatter(model_cfg={}, grid_size=[10, 10, 1])
    scatter = PointPillarScatter(model_cfg={"NUM_BEV_FEATURES": 4}, grid_size=[10, 8, 1])
    with pytest.raises(ValueError, match="voxel_coords"):
        scatter(
            {
                "pillar_features": torch.zeros(1, 4),
                "voxel_coords": torch.tensor([[0, 0, 8, 0]]),  # y = ny is outside
                "batch_size": 1,
            }
        )
    with pytest.raises(ValueError, match="pillar_features"):
        scatter(
            {
                "pillar_features": torch.zeros(1, 3),
                "voxel_coords": torch.zeros(1, 4),
                "batch_size": 1,
            }
        )
    out = scatter(
        {
            "pillar_features": torch.zeros(0, 4),
            "voxel_coords": torch.zeros(0, 4, dtype=torch.int32),
            "batch_size": 2,
        }
    )
    assert out["spatial_features"].shape == (2, 4, 8, 10)
    assert not out["spatial_features"].any()


def test_pillar_pipeline_with_zero_voxels() -> None:
    """PillarVFE -> PointPillarScatter -> BaseBEVBackbone on a batch without any pillar."""
    torch.manual_seed(0)
    vfe = PillarVFE(
        model_cfg=PILLAR_VFE_CFG,
        num_point_features=4,
        voxel_size=VOXEL_SIZE,
        point_cloud_range=PC_RANGE,
    )
    scatter = PointPillarScatter(model_cfg=PILLAR_SCATTER_CFG, grid_size=[16, 16, 1])
    bev = BaseBEVBackbone(
        model_cfg={**PILLAR_BEV_CFG, "LAYER_NUMS": [1, 1, 1]},
        input_channels=scatter.num_bev_features,
    )
    batch = {
        "voxels": torch.zeros(0, 20, 4),
        "voxel_num_points": torch.zeros(0, dtype=torch.int32),
        "voxel_coords": torch.zeros(0, 4, dtype=torch.int32),
        "batch_size": 2,
    }
    for module in (vfe, scatter, bev):
        batch = module(batch)
    assert not batch["spatial_features"].any()
    assert batch["spatial_features"].shape == (2, 64, 16, 16)
    assert batch["spatial_features_2d"].shape == (2, 384, 16, 16)


# --------------------------------------------------------------------------- BaseBEVBackbone


def test_base_bev_backbone_centerpoint_setting_shapes() -> None:
    torch.manual_seed(0)
    bev = BaseBEVBackbone(model_cfg=EasyDict(CENTERPOINT_BEV_CFG), input_channels=256)
    assert bev.num_bev_features == 512
    out = bev({"spatial_features": torch.randn(1, 256, 12, 16)})["spatial_features_2d"]
    assert out.shape == (1, 512, 12, 16)
    # level 1 (stride 2) is a ConvTranspose2d 2x2 stride 2 back to stride 1
    deconv = bev.deblocks[1][0]
    assert isinstance(deconv, torch.nn.ConvTranspose2d)
    assert deconv.kernel_size == (2, 2) and deconv.stride == (2, 2)
    # ZeroPad + 5 x 3 modules after the first conv triple: 4 + 15 modules
    assert len(bev.blocks[0]) == 19


def test_base_bev_backbone_pillar_setting_backward() -> None:
    torch.manual_seed(0)
    bev = BaseBEVBackbone(model_cfg=PILLAR_BEV_CFG, input_channels=64)
    assert bev.num_bev_features == 384
    x = torch.randn(2, 64, 16, 24, requires_grad=True)
    out = bev({"spatial_features": x})["spatial_features_2d"]
    assert out.shape == (2, 384, 16, 24)
    out.square().mean().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    for name, p in bev.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name


def bn_eval(x: torch.Tensor, state: Dict[str, torch.Tensor], prefix: str) -> torch.Tensor:
    g, b = state[prefix + "weight"], state[prefix + "bias"]
    mu, var = state[prefix + "running_mean"], state[prefix + "running_var"]
    scale = g / torch.sqrt(var + 1e-3)  # OpenPCDet's eps
    return (x - mu[None, :, None, None]) * scale[None, :, None, None] + b[None, :, None, None]


def reference_bev(
    x: torch.Tensor,
    state: Dict[str, torch.Tensor],
    layer_nums: Sequence[int],
    strides: Sequence[int],
    up: Optional[Sequence[float]],
) -> torch.Tensor:
    """OpenPCDet's BaseBEVBackbone in eval mode, from its state dict and layer indices."""
    ups = []
    for i, (n, s) in enumerate(zip(layer_nums, strides)):
        x = F.conv2d(F.pad(x, (1, 1, 1, 1)), state[f"blocks.{i}.1.weight"], stride=s)
        x = torch.relu(bn_eval(x, state, f"blocks.{i}.2."))
        for k in range(n):
            conv, norm = 4 + 3 * k, 5 + 3 * k
            x = F.conv2d(x, state[f"blocks.{i}.{conv}.weight"], padding=1)
            x = torch.relu(bn_eval(x, state, f"blocks.{i}.{norm}."))
        if up is None:
            ups.append(x)
            continue
        w = state[f"deblocks.{i}.0.weight"]
        if up[i] >= 1:
            y = F.conv_transpose2d(x, w, stride=int(up[i]))
        else:
            y = F.conv2d(x, w, stride=round(1 / up[i]))
        ups.append(torch.relu(bn_eval(y, state, f"deblocks.{i}.1.")))
    return torch.cat(ups, dim=1) if up is not None else ups[-1]


@pytest.mark.parametrize(
    "up, up_filters, out_hw",
    [
        ([1, 2], [4, 6], (8, 12)),
        ([0.5, 1], [4, 6], (4, 6)),  # fractional: level 0 goes down by a strided Conv2d
        (None, None, (4, 6)),  # no upsampling: the last level's map
    ],
)
def test_base_bev_backbone_matches_functional_reference(
    up: Optional[List[float]], up_filters: Optional[List[int]], out_hw: tuple
) -> None:
    torch.manual_seed(0)
    cfg = {"LAYER_NUMS": [2, 1], "LAYER_STRIDES": [1, 2], "NUM_FILTERS": [5, 7]}
    if up is not None:
        cfg.update({"UPSAMPLE_STRIDES": up, "NUM_UPSAMPLE_FILTERS": up_filters})
    bev = BaseBEVBackbone(model_cfg=cfg, input_channels=3)
    randomize_bn(bev, torch.Generator().manual_seed(1))
    bev.eval()
    x = torch.randn(2, 3, 8, 12)
    out = bev({"spatial_features": x})["spatial_features_2d"]
    expected = reference_bev(x, bev.state_dict(), [2, 1], [1, 2], up)
    channels = sum(up_filters) if up_filters else 7
    assert bev.num_bev_features == channels
    assert out.shape == (2, channels, *out_hw)
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-5)


def test_base_bev_backbone_state_dict_names() -> None:
    cfg = {
        "LAYER_NUMS": [1, 0],
        "LAYER_STRIDES": [1, 2],
        "NUM_FILTERS": [4, 8],
        "UPSAMPLE_STRIDES": [1, 2],
        "NUM_UPSAMPLE_FILTERS": [4, 4],
    }
    bev = BaseBEVBackbone(model_cfg=cfg, input_channels=3)
    bn = ["weight", "bias", "running_mean", "running_var", "num_batches_tracked"]
    expected = (
        ["blocks.0.1.weight"]
        + [f"blocks.0.2.{k}" for k in bn]
        + ["blocks.0.4.weight"]
        + [f"blocks.0.5.{k}" for k in bn]
        + ["blocks.1.1.weight"]
        + [f"blocks.1.2.{k}" for k in bn]
        + ["deblocks.0.0.weight"]
        + [f"deblocks.0.1.{k}" for k in bn]
        + ["deblocks.1.0.weight"]
        + [f"deblocks.1.1.{k}" for k in bn]
    )
    state = bev.state_dict()
    assert list(state) == expected
    assert state["blocks.0.1.weight"].shape == (4, 3, 3, 3)
    assert state["blocks.1.1.weight"].shape == (8, 4, 3, 3)
    assert state["deblocks.0.0.weight"].shape == (4, 4, 1, 1)  # ConvTranspose2d: (in, out, k, k)
    assert state["deblocks.1.0.weight"].shape == (8, 4, 2, 2)
    norm = bev.blocks[0][2]
    assert (norm.eps, norm.momentum) == (1e-3, 0.01)
    assert bev.blocks[0][1].bias is None and bev.blocks[0][1].padding == (0, 0)

    conv_for_one = BaseBEVBackbone(
        model_cfg={**cfg, "USE_CONV_FOR_NO_STRIDE": True}, input_channels=3
    )
    first = conv_for_one.deblocks[0][0]
    assert type(first) is torch.nn.Conv2d and first.kernel_size == (1, 1)


@pytest.mark.parametrize(
    "change, key",
    [
        ({"LAYER_STRIDES": [1]}, "LAYER_STRIDES"),
        ({"NUM_FILTERS": [4, 8, 16]}, "NUM_FILTERS"),
        ({"UPSAMPLE_STRIDES": [1, 2, 4]}, "UPSAMPLE_STRIDES"),
        ({"NUM_UPSAMPLE_FILTERS": [4]}, "NUM_UPSAMPLE_FILTERS"),
        ({"UPSAMPLE_STRIDES": [0.3, 1]}, "UPSAMPLE_STRIDES"),
        ({"LAYER_NUMS": None}, "LAYER_NUMS"),
    ],
)
def test_base_bev_backbone_config_errors(change: dict, key: str) -> None:
    cfg = {
        "LAYER_NUMS": [1, 1],
        "LAYER_STRIDES": [1, 2],
        "NUM_FILTERS": [4, 8],
        "UPSAMPLE_STRIDES": [1, 2],
        "NUM_UPSAMPLE_FILTERS": [4, 4],
        **change,
    }
    with pytest.raises(ValueError, match=f"BACKBONE_2D.{key}") as info:
        BaseBEVBackbone(model_cfg=cfg, input_channels=3)
    assert "\n" not in str(info.value)


def test_base_bev_backbone_odd_map_error() -> None:
    bev = BaseBEVBackbone(
        model_cfg={**CENTERPOINT_BEV_CFG, "NUM_FILTERS": [4, 8], "NUM_UPSAMPLE_FILTERS": [4, 4]},
        input_channels=3,
    )
    with pytest.raises(ValueError, match="divisible"):
        bev({"spatial_features": torch.zeros(1, 3, 7, 8)})  # 7 -> 4 -> 8 != 7


# --------------------------------------------------------------------------- CONFIG_KEYS


def test_openpcdet_pillar_sections_pass_key_check_and_build() -> None:
    check_module_cfg(PillarVFE, PILLAR_VFE_CFG, "MODEL.VFE")
    check_module_cfg(PointPillarScatter, PILLAR_SCATTER_CFG, "MODEL.MAP_TO_BEV")
    check_module_cfg(BaseBEVBackbone, PILLAR_BEV_CFG, "MODEL.BACKBONE_2D")
    check_module_cfg(BaseBEVBackbone, CENTERPOINT_BEV_CFG, "MODEL.BACKBONE_2D")
    vfe = VFE.build(
        EasyDict(PILLAR_VFE_CFG),
        num_point_features=5,
        voxel_size=[0.32, 0.32, 6.0],
        point_cloud_range=[-75.2, -75.2, -2, 75.2, 75.2, 4],
    )
    assert vfe.get_output_feature_dim() == 64
    assert MAP_TO_BEV.build(EasyDict(PILLAR_SCATTER_CFG), grid_size=[470, 470, 1]).nx == 470
    assert BACKBONE_2D.build(EasyDict(PILLAR_BEV_CFG), input_channels=64).num_bev_features == 384


@pytest.mark.parametrize(
    "cls, section",
    [
        (PillarVFE, "MODEL.VFE"),
        (PointPillarScatter, "MODEL.MAP_TO_BEV"),
        (BaseBEVBackbone, "MODEL.BACKBONE_2D"),
    ],
)
def test_unknown_key_raises_config_error(cls: type, section: str) -> None:
    with pytest.raises(ConfigError, match="NUM_FILTER'") as info:
        check_module_cfg(cls, {"NAME": cls.__name__, "NUM_FILTER": [64]}, section)
    assert section in str(info.value)


def test_every_registered_backbone_declares_config_keys() -> None:
    seen = 0
    for registry in (VFE, BACKBONE_3D, MAP_TO_BEV, BACKBONE_2D, IMAGE_BACKBONE):
        for name, cls in registry.items():
            keys = getattr(cls, "CONFIG_KEYS", None)
            assert isinstance(keys, dict), f"{registry.kind} {name}: no CONFIG_KEYS dict"
            for key, entry in keys.items():
                # typed: the type, the default the code reads and a one-line meaning
                assert isinstance(entry, Key), (name, key, entry)
                assert entry.type.strip() and entry.doc.strip(), (name, key)
                assert "\n" not in str(entry), (name, key)
            seen += 1
    assert seen >= 8  # MeanVFE, PillarVFE, 2 (+alias) 3D backbones, 2 map-to-BEV, BEV, image


def test_existing_modules_declare_the_keys_they_read() -> None:
    from pcdet_ev.models.backbones_2d.map_to_bev import HeightCompression
    from pcdet_ev.models.backbones_3d import VoxelBackBone8x, VoxelResBackBone8x
    from pcdet_ev.models.backbones_3d.vfe import MeanVFE

    assert MeanVFE.CONFIG_KEYS == {}
    assert set(HeightCompression.CONFIG_KEYS) == {"NUM_BEV_FEATURES"}
    base = {"NUM_FILTERS", "CHANNELS", "NUM_OUT_FEATURES", "last_pad"}
    assert set(VoxelBackBone8x.CONFIG_KEYS) == base
    assert set(VoxelResBackBone8x.CONFIG_KEYS) == base | {"USE_BIAS"}
    with pytest.raises(ConfigError, match="USE_BIAS"):
        check_module_cfg(VoxelBackBone8x, {"NAME": "VoxelBackBone8x", "USE_BIAS": True}, "M")
