"""MeanVFE, the sparse 3D backbones and HeightCompression against plain references.

The backbone reference is dense: SubM = dense conv3d at the input sites, strided SparseConv =
dense conv3d at every output whose window holds an active input, BatchNorm over the active
sites only. It is written from OpenPCDet's layer list and parameter names (the tables below),
not from the module code, so it also checks the names, the wiring and the weight layout.
"""

from __future__ import annotations

from typing import Dict, List, Sequence, Tuple

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from easydict import EasyDict
from helpers import WHOLE_BATCH_KINDS

from pcdet_ev.models.backbones_2d.map_to_bev import HeightCompression
from pcdet_ev.models.backbones_3d import VoxelBackBone8x, VoxelResBackBone8x
from pcdet_ev.models.backbones_3d.spconv_backbone import sparse_shape_from_grid
from pcdet_ev.models.backbones_3d.vfe import MeanVFE
from pcdet_ev.ops.sparse import SparseConvTensor
from pcdet_ev.registry import BACKBONE_3D, MAP_TO_BEV, REGISTRIES, VFE

PC_RANGE = [0.0, -10.0, -2.0, 17.6, 10.0, 4.0]
VOXEL_SIZE = [0.1, 0.1, 0.15]
GRID = [176, 200, 40]  # x, y, z -> sparse shape [41, 200, 176]
SMALL_FILTERS = {"NUM_FILTERS": [4, 8, 8, 8], "NUM_OUT_FEATURES": 8}
LEVELS = ("x_conv1", "x_conv2", "x_conv3", "x_conv4")
LEVEL_STRIDES_ITEMS = [("x_conv1", 1), ("x_conv2", 2), ("x_conv3", 4), ("x_conv4", 8)]


# --------------------------------------------------------------------------- inputs


def random_voxels(
    rng: np.random.Generator,
    grid: Sequence[int],
    counts: Sequence[int],
    num_features: int = 4,
    max_points: int = 5,
    window: Tuple[int, int, int] = (10, 40, 40),
) -> Dict[str, torch.Tensor]:
    """A collated voxel batch: distinct voxels per sample, packed in a z/y/x window so that
    neighbours exist (SubM kernels see more than their centre), zero padding after the points."""
    gx, gy, gz = grid
    wz, wy, wx = min(window[0], gz), min(window[1], gy), min(window[2], gx)
    coords = []
    for b, n in enumerate(counts):
        oz, oy, ox = (
            rng.integers(0, gz - wz + 1),
            rng.integers(0, gy - wy + 1),
            rng.integers(0, gx - wx + 1),
        )
        flat = rng.choice(wz * wy * wx, size=n, replace=False)
        z, rem = np.divmod(flat, wy * wx)
        y, x = np.divmod(rem, wx)
        coords.append(np.stack([np.full(n, b), z + oz, y + oy, x + ox], axis=1))
    coords = np.concatenate(coords).astype(np.int32) if coords else np.zeros((0, 4), np.int32)
    m = len(coords)
    num_points = rng.integers(1, max_points + 1, m)
    voxels = rng.normal(size=(m, max_points, num_features)).astype(np.float32)
    voxels[np.arange(max_points)[None, :] >= num_points[:, None]] = 0.0
    return {
        "voxels": torch.from_numpy(voxels),
        "voxel_num_points": torch.from_numpy(num_points.astype(np.int32)),
        "voxel_coords": torch.from_numpy(coords),
        "batch_size": len(counts),
    }


def with_mean_features(batch: Dict) -> Dict:
    batch = dict(batch)
    n = batch["voxel_num_points"].clamp(min=1).float()[:, None]
    batch["voxel_features"] = batch["voxels"].sum(1) / n
    return batch


def sites(t: SparseConvTensor) -> set:
    return {tuple(r) for r in t.indices.tolist()}


# --------------------------------------------------------------------------- registry smoke test


def _collect_float_tensors(value) -> List[torch.Tensor]:
    if isinstance(value, SparseConvTensor):
        return [value.features]
    if isinstance(value, torch.Tensor):
        return [value] if value.is_floating_point() else []
    if isinstance(value, dict):
        return [t for v in value.values() for t in _collect_float_tensors(v)]
    if isinstance(value, (list, tuple)):
        return [t for v in value for t in _collect_float_tensors(v)]
    return []


def _pillar_batch(rng):
    grid = [GRID[0], GRID[1], 1]
    batch = random_voxels(rng, grid, [300, 200], window=(1, 40, 40))
    points = batch["voxels"].reshape(-1, 4)[:50]
    batch["points"] = torch.cat([torch.zeros(len(points), 1), points], dim=1)
    return batch, grid


def _voxel_batch(rng):
    batch = random_voxels(rng, GRID, [2000, 1500])
    points = batch["voxels"].reshape(-1, 4)[:50]
    batch["points"] = torch.cat([torch.zeros(len(points), 1), points], dim=1)
    return batch, GRID


def _vfe_inputs(rng, pillars=False):
    batch, grid = _pillar_batch(rng) if pillars else _voxel_batch(rng)
    batch["voxels"].requires_grad_(True)
    return batch, grid, [batch["voxels"]]


def _backbone_inputs(rng):
    batch, grid = _voxel_batch(rng)
    batch = with_mean_features(batch)
    batch["voxel_features"].requires_grad_(True)
    return batch, grid, [batch["voxel_features"]]


def _bev_inputs(rng):
    batch, grid = _voxel_batch(rng)
    backbone = VoxelBackBone8x(SMALL_FILTERS, input_channels=4, grid_size=grid)
    with torch.no_grad():
        batch = backbone(with_mean_features(batch))
    enc = batch["encoded_spconv_tensor"]
    leaf = enc.features.detach().clone().requires_grad_(True)
    batch["encoded_spconv_tensor"] = enc.replace_feature(leaf)
    return batch, grid, [leaf]


def _pillar_scatter_inputs(rng):
    batch, grid = _pillar_batch(rng)
    leaf = torch.randn(len(batch["voxel_coords"]), 16, requires_grad=True)
    batch["pillar_features"] = leaf
    return batch, grid, [leaf]


def _point_inputs(rng, pillars=False):
    """Raw points [b, x, y, z, f] inside PC_RANGE for the dynamic VFEs (they bin them)."""
    grid = [GRID[0], GRID[1], 1] if pillars else GRID
    lo, hi = np.asarray(PC_RANGE[:3]), np.asarray(PC_RANGE[3:])
    xyz = rng.uniform(lo, hi, (400, 3))
    pts = np.column_stack([rng.integers(0, 2, 400), xyz, rng.uniform(0, 1, 400)])
    points = torch.tensor(pts, dtype=torch.float32, requires_grad=True)
    return {"points": points, "batch_size": 2}, grid, [points]


# name -> (config keys besides NAME, input maker); a registered name without an entry gets its
# registry's generic inputs and an empty config. Entries for modules not registered are unused.
CASES = {
    "MeanVFE": ({}, _vfe_inputs),
    "PillarVFE": (
        {"WITH_DISTANCE": False, "USE_ABSLOTE_XYZ": True, "USE_NORM": True, "NUM_FILTERS": [16]},
        lambda rng: _vfe_inputs(rng, pillars=True),
    ),
    "DynMeanVFE": ({}, _point_inputs),
    "DynPillarVFE": ({"NUM_FILTERS": [16]}, lambda rng: _point_inputs(rng, pillars=True)),
    "VoxelBackBone8x": (SMALL_FILTERS, _backbone_inputs),
    "VoxelResBackBone8x": (SMALL_FILTERS, _backbone_inputs),
    "Backbone3D_align": ({"CHANNELS": [4, 8, 8, 8]}, _backbone_inputs),
    "HeightCompression": ({"NUM_BEV_FEATURES": 16}, _bev_inputs),
    "PointPillarScatter": ({"NUM_BEV_FEATURES": 16}, _pillar_scatter_inputs),
}


def _bev_2d_inputs(rng):
    leaf = torch.randn(2, 8, 20, 24, requires_grad=True)
    return {"spatial_features": leaf, "batch_size": 2}, GRID, [leaf]


def _image_inputs(rng):
    leaf = torch.rand(2, 3, 33, 47, requires_grad=True)
    return {"images": leaf, "batch_size": 2}, GRID, [leaf]


def _event_inputs(rng):
    leaf = torch.randn(3, 5, 33, 47, requires_grad=True)  # (windows, bins, H, W)
    return {"event_voxels": leaf}, GRID, [leaf]


CASES.update(
    {
        "BaseBEVBackbone": (
            {
                "LAYER_NUMS": [1, 1],
                "LAYER_STRIDES": [1, 2],
                "NUM_FILTERS": [8, 8],
                "UPSAMPLE_STRIDES": [1, 2],
                "NUM_UPSAMPLE_FILTERS": [8, 8],
            },
            _bev_2d_inputs,
        ),
        "ResNetFPN": (
            {
                "STEM_CHANNELS": 4,
                "LAYER_NUMS": [1, 1, 1],
                "NUM_FILTERS": [4, 8, 8],
                "FPN_CHANNELS": 8,
                "OUT_CHANNELS": 6,
            },
            _image_inputs,
        ),
        "EventSmallConv": ({"NUM_FILTERS": [4, 8, 8], "OUT_CHANNELS": 8}, _event_inputs),
    }
)
# Registry kind -> generic input maker. Every kind in pcdet_ev.registry.REGISTRIES needs an entry
# here or in helpers.WHOLE_BATCH_KINDS (kinds whose input is a whole collated batch: targets,
# RoIs, calibration, a dataset on disk; test_batch_contract runs and trains every registered
# module of them on real batches of both loaders): a new kind fails
# test_every_registry_kind_has_an_input_recipe.
GENERIC = {
    "VFE": _vfe_inputs,
    "BACKBONE_3D": _backbone_inputs,
    "MAP_TO_BEV": _bev_inputs,
    "BACKBONE_2D": _bev_2d_inputs,
    "IMAGE_BACKBONE": _image_inputs,
    "EVENT_BACKBONE": _event_inputs,
}
REGISTRY_OF = dict(REGISTRIES)


def _builder_kwargs(kind: str, grid) -> Dict:
    """What OpenPCDet's build_<kind> passes (REFERENCE_NOTES, "Layout and model assembly")."""
    grid = np.asarray(grid, dtype=np.int64)
    if kind == "VFE":
        return dict(
            num_point_features=4,
            point_cloud_range=np.asarray(PC_RANGE),
            voxel_size=np.asarray(VOXEL_SIZE),
            grid_size=grid,
            depth_downsample_factor=None,
        )
    if kind == "BACKBONE_3D":
        return dict(
            input_channels=4,
            grid_size=grid,
            voxel_size=np.asarray(VOXEL_SIZE),
            point_cloud_range=np.asarray(PC_RANGE),
        )
    if kind == "BACKBONE_2D":
        return dict(input_channels=8)
    if kind == "IMAGE_BACKBONE":
        return dict(input_channels=3)
    if kind == "EVENT_BACKBONE":
        return dict(input_channels=5)
    return dict(grid_size=grid)


def _forward(kind: str, module, batch: Dict) -> Dict:
    """The module's call contract (pcdet_ev.registry): a batch_dict in and out, except the
    event backbones, which map a tensor to a tensor."""
    if kind == "EVENT_BACKBONE":
        return {**batch, "event_features": module(batch["event_voxels"])}
    return module(batch)


REGISTERED = [
    (kind, name)
    for kind, reg in REGISTRY_OF.items()
    if kind not in WHOLE_BATCH_KINDS
    for name in reg.names()
]


def test_every_registry_kind_has_an_input_recipe():
    missing = sorted(set(REGISTRIES) - set(GENERIC) - WHOLE_BATCH_KINDS)
    assert not missing, (
        f"registry kinds without an input recipe in {__file__}: {missing}; add one to GENERIC "
        "(and _builder_kwargs) so every registered module is built, run and backpropagated"
    )
    assert not set(GENERIC) & WHOLE_BATCH_KINDS


def test_the_shipped_modules_are_registered():
    assert {"MeanVFE"} <= set(VFE.names())
    assert {"VoxelBackBone8x", "VoxelResBackBone8x", "Backbone3D_align"} <= set(BACKBONE_3D.names())
    assert BACKBONE_3D.get("Backbone3D_align") is VoxelResBackBone8x
    assert "HeightCompression" in MAP_TO_BEV.names()


@pytest.mark.parametrize("kind,name", REGISTERED, ids=[f"{k}-{n}" for k, n in REGISTERED])
def test_every_registered_module_builds_from_config_and_backprops(kind, name):
    torch.manual_seed(0)
    rng = np.random.default_rng(1)
    extra_cfg, make_inputs = CASES.get(name, ({}, GENERIC[kind]))
    batch, grid, leaves = make_inputs(rng)
    cfg = EasyDict({"NAME": name, **extra_cfg})
    module = REGISTRY_OF[kind].build(cfg, key_path=f"MODEL.{kind}", **_builder_kwargs(kind, grid))
    module.train()
    before = set(batch)
    out = _forward(kind, module, batch)
    added = set(out) - before
    assert added, f"{name} added no batch_dict keys"
    tensors = [t for key in sorted(added) for t in _collect_float_tensors(out[key])]
    tensors = [t for t in tensors if t.requires_grad]
    assert tensors, f"{name}: no output depends on the inputs {[tuple(t.shape) for t in leaves]}"
    gen = torch.Generator().manual_seed(2)
    loss = sum((t * torch.randn(t.shape, generator=gen, dtype=t.dtype)).sum() for t in tensors)
    loss.backward()
    for leaf in leaves:
        assert leaf.grad is not None and torch.isfinite(leaf.grad).all()
        assert leaf.grad.abs().sum() > 0
    params = list(module.named_parameters())
    for pname, p in params:
        assert p.grad is not None, f"{name}.{pname} got no gradient"
        assert torch.isfinite(p.grad).all(), pname
    if params:
        assert any(p.grad.abs().sum() > 0 for _, p in params)
    if kind == "VFE":
        assert module.get_output_feature_dim() == out["voxel_features"].shape[1]
    if kind == "BACKBONE_3D":
        assert out["encoded_spconv_tensor"].features.shape[1] == module.num_point_features
        for level in LEVELS:
            feats = out["multi_scale_3d_features"][level].features
            assert feats.shape[1] == module.backbone_channels[level]
    if kind == "MAP_TO_BEV":
        assert out["spatial_features"].shape[1] == module.num_bev_features
    if kind == "BACKBONE_2D":
        assert out["spatial_features_2d"].shape[1] == module.num_bev_features
    if kind == "IMAGE_BACKBONE":
        assert out["image_features"].shape[1] == module.num_image_features
    if kind == "EVENT_BACKBONE":
        feats, (height, width) = out["event_features"], batch["event_voxels"].shape[-2:]
        assert module.feature_stride == 4
        assert feats.shape == (len(batch["event_voxels"]), module.num_event_features,
                               -(-height // 4), -(-width // 4))  # fmt: skip


# --------------------------------------------------------------------------- MeanVFE


def test_mean_vfe_against_hand_computation():
    voxels = torch.tensor(
        [
            [[1.0, 2.0, 3.0], [3.0, 4.0, 5.0], [0.0, 0.0, 0.0]],
            [[6.0, -6.0, 1.0], [7.0, 7.0, 7.0], [9.0, 9.0, 9.0]],  # 1 point: the rest is garbage
            [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],  # 0 points: guarded
            [[1.0, 1.0, 1.0], [2.0, 2.0, 2.0], [6.0, 3.0, float("nan")]],
        ],
        requires_grad=True,
    )
    num = torch.tensor([2, 1, 0, 3], dtype=torch.int32)
    vfe = MeanVFE(EasyDict(NAME="MeanVFE"), num_point_features=3)
    assert vfe.get_output_feature_dim() == 3
    out = vfe({"voxels": voxels, "voxel_num_points": num})["voxel_features"]
    expected = torch.tensor(
        [[2.0, 3.0, 4.0], [6.0, -6.0, 1.0], [0.0, 0.0, 0.0], [3.0, 2.0, float("nan")]]
    )
    assert out.dtype == torch.float32 and out.shape == (4, 3)
    torch.testing.assert_close(out[:, :2], expected[:, :2])
    torch.testing.assert_close(out[:3], expected[:3])
    assert torch.isnan(out[3, 2])  # a NaN in a valid point is kept, not hidden
    out[:3].sum().backward()
    grad = voxels.grad
    torch.testing.assert_close(grad[0, :2], torch.full((2, 3), 0.5))
    assert grad[0, 2].abs().sum() == 0 and grad[1, 1:].abs().sum() == 0
    torch.testing.assert_close(grad[1, 0], torch.ones(3))
    assert grad[2].abs().sum() == 0


def test_mean_vfe_float64_empty_and_bad_shapes():
    vfe = MeanVFE(None, num_point_features=4)
    out = vfe(
        {"voxels": torch.zeros(0, 5, 4, dtype=torch.float64), "voxel_num_points": torch.zeros(0)}
    )["voxel_features"]
    assert out.shape == (0, 4) and out.dtype == torch.float64
    with pytest.raises(ValueError, match="voxels"):
        vfe({"voxels": torch.zeros(3, 5, 3), "voxel_num_points": torch.ones(3)})
    with pytest.raises(ValueError, match="voxel_num_points"):
        vfe({"voxels": torch.zeros(3, 5, 4), "voxel_num_points": torch.ones(2)})
    with pytest.raises(ValueError, match="num_point_features"):
        MeanVFE(None, num_point_features=0)


# --------------------------------------------------------------------------- shapes and configs


def ref_out_sites(in_sites, in_shape, kernel, stride, padding):
    """Plain-loop strided SparseConv output sites: o with o * s - p + k = i for an active i."""
    out_shape = [(n + 2 * p - k) // s + 1 for n, k, s, p in zip(in_shape, kernel, stride, padding)]
    out = set()
    for b, *pos in in_sites:
        for dz in range(kernel[0]):
            for dy in range(kernel[1]):
                for dx in range(kernel[2]):
                    o = []
                    for i, d, s, p, n in zip(pos, (dz, dy, dx), stride, padding, out_shape):
                        q, r = divmod(i + p - d, s)
                        if r or not 0 <= q < n:
                            break
                        o.append(q)
                    else:
                        out.add((b, *o))
    return out, out_shape


def test_level_shapes_sites_strides_and_channels_on_41x64x64():
    rng = np.random.default_rng(3)
    grid = [64, 64, 40]
    batch = with_mean_features(random_voxels(rng, grid, [700, 500], window=(40, 20, 20)))
    model = VoxelBackBone8x(EasyDict(NAME="VoxelBackBone8x"), input_channels=4, grid_size=grid)
    assert model.sparse_shape == [41, 64, 64]
    assert model.num_point_features == 128
    assert model.backbone_channels == {"x_conv1": 16, "x_conv2": 32, "x_conv3": 64, "x_conv4": 64}
    with torch.no_grad():
        out = model(batch)
    feats = out["multi_scale_3d_features"]
    assert out["multi_scale_3d_strides"] == {"x_conv1": 1, "x_conv2": 2, "x_conv3": 4, "x_conv4": 8}
    shapes = [list(feats[k].spatial_shape) for k in LEVELS]
    assert shapes == [[41, 64, 64], [21, 32, 32], [11, 16, 16], [5, 8, 8]]
    enc = out["encoded_spconv_tensor"]
    assert list(enc.spatial_shape) == [2, 8, 8] and enc.batch_size == 2
    assert enc.features.shape == (len(enc.indices), 128)
    # SubM keeps the input sites in input order; strided convs activate every touched output
    torch.testing.assert_close(feats["x_conv1"].indices, batch["voxel_coords"])
    expected = sites(feats["x_conv1"])
    steps = [
        ("x_conv2", (3, 3, 3), (2, 2, 2), (1, 1, 1)),
        ("x_conv3", (3, 3, 3), (2, 2, 2), (1, 1, 1)),
        ("x_conv4", (3, 3, 3), (2, 2, 2), (0, 1, 1)),
        ("out", (3, 1, 1), (2, 1, 1), (0, 0, 0)),
    ]
    shape = [41, 64, 64]
    for level, k, s, p in steps:
        expected, shape = ref_out_sites(expected, shape, k, s, p)
        got = enc if level == "out" else feats[level]
        assert sites(got) == expected, level
        assert list(got.spatial_shape) == shape, level
        assert len(got.indices) == len(expected)  # no duplicated sites


def test_waymo_sparse_shape_goes_41_21_11_5_2():
    grid = [1504, 1504, 40]  # Ev-Waymo / Waymo: 150.4 m / 0.1 m, 6 m / 0.15 m
    assert sparse_shape_from_grid(np.array(grid)) == [41, 1504, 1504]
    model = VoxelBackBone8x(None, input_channels=4, grid_size=np.array(grid), **{})
    assert model.sparse_shape == [41, 1504, 1504]
    # a few voxels at the grid's corners: the shapes come from the layer arithmetic alone
    coords = torch.tensor(
        [[0, 0, 0, 0], [0, 39, 1503, 1503], [1, 20, 700, 3], [1, 39, 0, 1503]], dtype=torch.int32
    )
    batch = {"voxel_features": torch.randn(4, 4), "voxel_coords": coords, "batch_size": 2}
    model.eval()
    with torch.no_grad():
        out = model(batch)
    shapes = [list(out["multi_scale_3d_features"][k].spatial_shape) for k in LEVELS]
    assert shapes == [[41, 1504, 1504], [21, 752, 752], [11, 376, 376], [5, 188, 188]]
    assert list(out["encoded_spconv_tensor"].spatial_shape) == [2, 188, 188]
    # z 0 -> 0 -> 0 -> 0 -> 0; z 20 -> 10 -> 5 -> 2 -> {0, 1}; z 39 -> {19, 20} -> {9, 10} -> 4
    # -> 1 (conv4 has no z padding)
    top = out["encoded_spconv_tensor"].indices
    assert set(map(tuple, top[:, :2].tolist())) == {(0, 0), (0, 1), (1, 0), (1, 1)}


def test_configurable_widths_and_config_errors():
    small = VoxelBackBone8x(
        {"NUM_FILTERS": [8, 16, 32, 64], "NUM_OUT_FEATURES": 64}, input_channels=5, grid_size=GRID
    )
    assert small.backbone_channels == {"x_conv1": 8, "x_conv2": 16, "x_conv3": 32, "x_conv4": 64}
    assert small.num_point_features == 64
    shapes = {k: tuple(v.shape) for k, v in small.state_dict().items() if k.endswith("weight")}
    assert shapes["conv_input.0.weight"] == (8, 3, 3, 3, 5)
    assert shapes["conv2.0.0.weight"] == (16, 3, 3, 3, 8)
    assert shapes["conv4.0.0.weight"] == (64, 3, 3, 3, 32)
    assert shapes["conv_out.0.weight"] == (64, 3, 1, 1, 64)
    # LoGoNet / Ev-3DOD small: Backbone3D_align with CHANNELS, conv_out keeps the x_conv4 width
    res = BACKBONE_3D.build(
        EasyDict(NAME="Backbone3D_align", CHANNELS=[8, 16, 32, 64]),
        input_channels=4,
        grid_size=GRID,
    )
    assert res.num_point_features == 64 and res.backbone_channels["x_conv4"] == 64
    assert tuple(res.conv4.state_dict()["1.conv1.weight"].shape) == (64, 3, 3, 3, 64)
    default_res = VoxelResBackBone8x(None, input_channels=4, grid_size=GRID)
    assert default_res.num_point_features == 128
    assert default_res.backbone_channels == {
        "x_conv1": 16,
        "x_conv2": 32,
        "x_conv3": 64,
        "x_conv4": 128,
    }
    no_bias = VoxelResBackBone8x({"USE_BIAS": False}, input_channels=4, grid_size=GRID)
    assert not any(k.endswith("conv1.bias") for k in no_bias.state_dict())
    with pytest.raises(ValueError, match="disagree"):
        VoxelBackBone8x({"NUM_FILTERS": [8, 16, 32, 64], "CHANNELS": [16] * 4}, 4, GRID)
    with pytest.raises(ValueError, match="NUM_FILTERS"):
        VoxelBackBone8x({"NUM_FILTERS": [8, 16, 32]}, 4, GRID)
    with pytest.raises(ValueError, match="NUM_OUT_FEATURES"):
        VoxelBackBone8x({"NUM_OUT_FEATURES": 0}, 4, GRID)
    with pytest.raises(ValueError, match="grid_size"):
        VoxelBackBone8x(None, 4, [176, 200])
    with pytest.raises(ValueError, match="input_channels"):
        VoxelBackBone8x(None, 0, GRID)


def test_forward_checks_inputs_and_accepts_float_coords():
    rng = np.random.default_rng(4)
    batch = with_mean_features(random_voxels(rng, GRID, [300, 200]))
    model = VoxelBackBone8x(SMALL_FILTERS, input_channels=4, grid_size=GRID).eval()
    with torch.no_grad():
        ref = model(dict(batch))["encoded_spconv_tensor"]
        as_float = dict(batch, voxel_coords=batch["voxel_coords"].float())  # as collated
        got = model(as_float)["encoded_spconv_tensor"]
    torch.testing.assert_close(got.indices, ref.indices)
    torch.testing.assert_close(got.features, ref.features)
    with pytest.raises(ValueError, match="voxel_features"):
        model(dict(batch, voxel_features=batch["voxel_features"][:, :3]))
    with pytest.raises(ValueError, match="voxel_coords"):
        model(dict(batch, voxel_coords=batch["voxel_coords"][:, 1:]))


# --------------------------------------------------------------------------- state dicts

BN_SUFFIXES = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def openpcdet_voxel_backbone_8x_keys(c_in: int) -> Dict[str, Tuple[int, ...]]:
    """OpenPCDet VoxelBackBone8x (spconv 2.x) parameter names and shapes, written out."""
    keys: Dict[str, Tuple[int, ...]] = {}

    def conv_bn(conv: str, bn: str, c_out: int, kernel: Tuple[int, int, int], c: int) -> None:
        keys[f"{conv}.weight"] = (c_out, *kernel, c)
        for suffix in BN_SUFFIXES:
            keys[f"{bn}.{suffix}"] = () if suffix == "num_batches_tracked" else (c_out,)

    conv_bn("conv_input.0", "conv_input.1", 16, (3, 3, 3), c_in)
    conv_bn("conv1.0.0", "conv1.0.1", 16, (3, 3, 3), 16)
    for stage, c_prev, c in (("conv2", 16, 32), ("conv3", 32, 64), ("conv4", 64, 64)):
        conv_bn(f"{stage}.0.0", f"{stage}.0.1", c, (3, 3, 3), c_prev)
        conv_bn(f"{stage}.1.0", f"{stage}.1.1", c, (3, 3, 3), c)
        conv_bn(f"{stage}.2.0", f"{stage}.2.1", c, (3, 3, 3), c)
    conv_bn("conv_out.0", "conv_out.1", 128, (3, 1, 1), 64)
    return keys


def test_state_dict_names_and_shapes_equal_openpcdet():
    model = VoxelBackBone8x(None, input_channels=4, grid_size=GRID)
    got = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert got == openpcdet_voxel_backbone_8x_keys(4)

    res = VoxelResBackBone8x(None, input_channels=4, grid_size=GRID)
    names = set(res.state_dict())
    for key in (
        "conv_input.0.weight",
        "conv_input.1.running_var",
        "conv1.0.conv1.weight",
        "conv1.0.conv1.bias",
        "conv1.1.bn2.weight",
        "conv2.0.0.weight",
        "conv2.0.1.running_mean",
        "conv2.2.conv2.bias",
        "conv4.0.0.weight",
        "conv4.2.bn1.bias",
        "conv_out.0.weight",
        "conv_out.1.weight",
    ):
        assert key in names, key
    assert "conv2.0.0.bias" not in names and "conv_out.0.bias" not in names
    assert tuple(res.state_dict()["conv4.0.0.weight"].shape) == (128, 3, 3, 3, 64)
    assert tuple(res.state_dict()["conv_out.0.weight"].shape) == (128, 3, 1, 1, 128)
    block = 2 * 2 + 2 * len(BN_SUFFIXES)  # two convs with bias, two BNs
    conv_bn = 1 + len(BN_SUFFIXES)
    assert len(names) == conv_bn + 2 * block + 3 * (conv_bn + 2 * block) + conv_bn


@pytest.mark.parametrize("cls", [VoxelBackBone8x, VoxelResBackBone8x])
def test_state_dict_round_trip(cls):
    rng = np.random.default_rng(5)
    batch = with_mean_features(random_voxels(rng, GRID, [400, 300]))
    torch.manual_seed(0)
    a = cls(SMALL_FILTERS, input_channels=4, grid_size=GRID)
    _randomize_bn(a, torch.Generator().manual_seed(1))
    torch.manual_seed(1)
    b = cls(SMALL_FILTERS, input_channels=4, grid_size=GRID)
    b.load_state_dict(a.state_dict())
    a.eval()
    b.eval()
    with torch.no_grad():
        fa = a(dict(batch))["encoded_spconv_tensor"]
        fb = b(dict(batch))["encoded_spconv_tensor"]
    torch.testing.assert_close(fa.features, fb.features, rtol=0, atol=0)
    for key, value in a.state_dict().items():
        assert torch.equal(value, b.state_dict()[key]), key


# --------------------------------------------------------------------------- dense reference

# (kind, conv prefix, bn prefix, stride, padding); kind "res" = SparseBasicBlock at the prefix.
PLAIN_LAYERS = {
    "conv_input": [("subm", "conv_input.0", "conv_input.1", 1, 1)],
    "conv1": [("subm", "conv1.0.0", "conv1.0.1", 1, 1)],
    "conv2": [("sp", "conv2.0.0", "conv2.0.1", 2, 1)]
    + [("subm", f"conv2.{i}.0", f"conv2.{i}.1", 1, 1) for i in (1, 2)],
    "conv3": [("sp", "conv3.0.0", "conv3.0.1", 2, 1)]
    + [("subm", f"conv3.{i}.0", f"conv3.{i}.1", 1, 1) for i in (1, 2)],
    "conv4": [("sp", "conv4.0.0", "conv4.0.1", 2, (0, 1, 1))]
    + [("subm", f"conv4.{i}.0", f"conv4.{i}.1", 1, 1) for i in (1, 2)],
    "conv_out": [("sp", "conv_out.0", "conv_out.1", (2, 1, 1), 0)],
}
RES_LAYERS = {
    "conv_input": PLAIN_LAYERS["conv_input"],
    "conv1": [("res", "conv1.0", None, 1, 1), ("res", "conv1.1", None, 1, 1)],
    **{
        stage: [PLAIN_LAYERS[stage][0]] + [("res", f"{stage}.{i}", None, 1, 1) for i in (1, 2)]
        for stage in ("conv2", "conv3", "conv4")
    },
    "conv_out": PLAIN_LAYERS["conv_out"],
}


def _bn(x, mask, p, prefix, train):
    """BatchNorm1d over the active sites of a dense (B, C, D, H, W) tensor."""
    if train:
        n = mask.sum()
        mean = (x * mask).sum(dim=(0, 2, 3, 4)) / n
        var = (((x - mean.view(1, -1, 1, 1, 1)) * mask) ** 2).sum(dim=(0, 2, 3, 4)) / n
    else:
        mean, var = p[f"{prefix}.running_mean"], p[f"{prefix}.running_var"]
    shape = (1, -1, 1, 1, 1)
    y = (x - mean.view(shape)) / torch.sqrt(var.view(shape) + 1e-3)
    return (y * p[f"{prefix}.weight"].view(shape) + p[f"{prefix}.bias"].view(shape)) * mask


def _subm(x, mask, p, prefix):
    w = p[f"{prefix}.weight"].permute(0, 4, 1, 2, 3)
    y = F.conv3d(x, w, p.get(f"{prefix}.bias"), padding=[k // 2 for k in w.shape[2:]])
    return y * mask


def _spconv(x, mask, p, prefix, stride, padding):
    w = p[f"{prefix}.weight"].permute(0, 4, 1, 2, 3)
    y = F.conv3d(x, w, stride=stride, padding=padding)
    hits = F.conv3d(
        mask, torch.ones(1, 1, *w.shape[2:], dtype=x.dtype), stride=stride, padding=padding
    )
    out_mask = (hits > 0).to(x.dtype)
    return y * out_mask, out_mask


def dense_reference(params, layers, x, mask, train):
    """The backbone on dense tensors: {stage name: (features, mask)} after each stage."""
    out = {}
    for stage, steps in layers.items():
        for kind, conv, bn, stride, padding in steps:
            if kind == "subm":
                x = torch.relu(_bn(_subm(x, mask, params, conv), mask, params, bn, train))
            elif kind == "sp":
                x, mask = _spconv(x, mask, params, conv, stride, padding)
                x = torch.relu(_bn(x, mask, params, bn, train))
            else:
                y = torch.relu(
                    _bn(_subm(x, mask, params, f"{conv}.conv1"), mask, params, f"{conv}.bn1", train)
                )
                y = _bn(_subm(y, mask, params, f"{conv}.conv2"), mask, params, f"{conv}.bn2", train)
                x = torch.relu(y + x)
        out[stage] = (x, mask)
    return out


def _randomize_bn(model, gen):
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                c = m.num_features
                m.weight.copy_(torch.rand(c, generator=gen) + 0.5)
                m.bias.copy_(torch.randn(c, generator=gen) * 0.2)
                m.running_mean.copy_(torch.randn(c, generator=gen) * 0.1)
                m.running_var.copy_(torch.rand(c, generator=gen) + 0.5)
            elif hasattr(m, "bias") and isinstance(m.bias, torch.nn.Parameter) and m.bias.dim():
                m.bias.copy_(torch.randn(m.bias.shape, generator=gen) * 0.1)


def _to_dense(indices, features, shape, batch_size):
    b, z, y, x = indices.long().unbind(1)
    dense = features.new_zeros(batch_size, features.shape[1], *shape)
    dense[b, :, z, y, x] = features
    mask = features.new_zeros(batch_size, 1, *shape)
    mask[b, 0, z, y, x] = 1
    return dense, mask


@pytest.mark.parametrize("train", [False, True], ids=["eval", "train"])
@pytest.mark.parametrize(
    "cls,layers",
    [(VoxelBackBone8x, PLAIN_LAYERS), (VoxelResBackBone8x, RES_LAYERS)],
    ids=["VoxelBackBone8x", "VoxelResBackBone8x"],
)
def test_backbone_matches_dense_reference(cls, layers, train):
    rng = np.random.default_rng(6)
    grid = [16, 16, 40]  # sparse shape [41, 16, 16]; levels [21, 8, 8], [11, 4, 4], [5, 2, 2]
    batch = with_mean_features(random_voxels(rng, grid, [900, 600], window=(40, 16, 16)))
    torch.manual_seed(7)
    model = cls(
        {"NUM_FILTERS": [4, 6, 8, 8], "NUM_OUT_FEATURES": 5}, input_channels=4, grid_size=grid
    )
    _randomize_bn(model, torch.Generator().manual_seed(8))
    model.train(train)
    params = {
        k: v.detach().clone().requires_grad_(v.is_floating_point())
        for k, v in model.state_dict().items()
    }
    feats = batch["voxel_features"].clone().requires_grad_(True)
    out = model(dict(batch, voxel_features=feats))

    ref_in = feats.detach().clone().requires_grad_(True)
    x, mask = _to_dense(batch["voxel_coords"], ref_in, [41, 16, 16], 2)
    ref = dense_reference(params, layers, x, mask, train)

    got = dict(out["multi_scale_3d_features"])
    got["conv_out"] = out["encoded_spconv_tensor"]
    gen = torch.Generator().manual_seed(9)
    loss_got, loss_ref = 0.0, 0.0
    for ours, stage in zip(
        LEVELS + ("conv_out",), ("conv1", "conv2", "conv3", "conv4", "conv_out")
    ):
        ref_x, ref_mask = ref[stage]
        t = got[ours]
        ours_dense, ours_mask = _to_dense(t.indices, t.features, list(ref_x.shape[2:]), 2)
        assert list(t.spatial_shape) == list(ref_x.shape[2:]), stage
        assert torch.equal(ours_mask, ref_mask), stage
        torch.testing.assert_close(ours_dense, ref_x, rtol=1e-4, atol=1e-4, msg=stage)
        weight = torch.randn(ref_x.shape, generator=gen)
        loss_got = loss_got + (ours_dense * weight).sum()
        loss_ref = loss_ref + (ref_x * weight).sum()
    loss_got.backward()
    loss_ref.backward()
    torch.testing.assert_close(feats.grad, ref_in.grad, rtol=1e-3, atol=1e-4)
    for name, p in model.named_parameters():
        torch.testing.assert_close(p.grad, params[name].grad, rtol=1e-3, atol=1e-3, msg=name)


# --------------------------------------------------------------------------- HeightCompression


def test_height_compression_channel_index_is_c_times_d_plus_d():
    rng = np.random.default_rng(10)
    shape, batch_size, c = [2, 3, 4], 2, 3
    flat = rng.choice(batch_size * 2 * 3 * 4, size=11, replace=False)
    b, rem = np.divmod(flat, 24)
    z, rem = np.divmod(rem, 12)
    y, x = np.divmod(rem, 4)
    indices = torch.from_numpy(np.stack([b, z, y, x], 1).astype(np.int32))
    features = torch.randn(11, c)
    tensor = SparseConvTensor(features, indices, shape, batch_size)
    module = HeightCompression(
        EasyDict(NAME="HeightCompression", NUM_BEV_FEATURES=6), grid_size=None
    )
    assert module.num_bev_features == 6
    out = module({"encoded_spconv_tensor": tensor})
    bev = out["spatial_features"]
    assert bev.shape == (2, 6, 3, 4)
    expected = torch.zeros(2, 6, 3, 4)
    for i in range(11):
        for ch in range(c):
            expected[b[i], ch * 2 + z[i], y[i], x[i]] = features[i, ch]
    torch.testing.assert_close(bev, expected, rtol=0, atol=0)


def test_height_compression_config_errors():
    with pytest.raises(ValueError, match="NUM_BEV_FEATURES"):
        HeightCompression(EasyDict(NAME="HeightCompression"))
    module = HeightCompression({"NUM_BEV_FEATURES": 7})
    tensor = SparseConvTensor(torch.zeros(1, 3), torch.zeros(1, 4, dtype=torch.int32), [2, 2, 2], 1)
    with pytest.raises(ValueError, match="3 channels x depth 2 = 6"):
        module({"encoded_spconv_tensor": tensor})


# --------------------------------------------------------------------------- empty samples


def _pipeline(cls):
    torch.manual_seed(11)
    vfe = VFE.build(EasyDict(NAME="MeanVFE"), num_point_features=4)
    backbone = BACKBONE_3D.build(
        EasyDict(NAME=cls.__name__, **SMALL_FILTERS), input_channels=4, grid_size=GRID
    )
    _randomize_bn(backbone, torch.Generator().manual_seed(12))
    bev = MAP_TO_BEV.build(EasyDict(NAME="HeightCompression", NUM_BEV_FEATURES=16), grid_size=GRID)
    modules = [vfe, backbone.eval(), bev]

    def run(batch):
        batch = dict(batch)
        with torch.no_grad():
            for m in modules:
                batch = m(batch)
        return batch

    return run


@pytest.mark.parametrize("cls", [VoxelBackBone8x, VoxelResBackBone8x])
def test_an_empty_sample_inside_a_batch(cls):
    rng = np.random.default_rng(13)
    batch = random_voxels(rng, GRID, [500, 0, 400])
    run = _pipeline(cls)
    out = run(batch)
    bev = out["spatial_features"]
    assert bev.shape == (3, 16, 25, 22)  # (41, 200, 176) / 8 -> (2, 25, 22), 8 ch x 2
    assert bev[1].abs().sum() == 0 and bev[0].abs().sum() > 0 and bev[2].abs().sum() > 0
    for level in LEVELS:
        assert 1 not in out["multi_scale_3d_features"][level].indices[:, 0].tolist()
    # in eval mode a sample's result does not depend on the others in its batch
    coords = batch["voxel_coords"]
    for b in (0, 2):
        keep = coords[:, 0] == b
        alone = {
            "voxels": batch["voxels"][keep],
            "voxel_num_points": batch["voxel_num_points"][keep],
            "voxel_coords": torch.cat([torch.zeros_like(coords[keep, :1]), coords[keep, 1:]], 1),
            "batch_size": 1,
        }
        torch.testing.assert_close(run(alone)["spatial_features"][0], bev[b], rtol=1e-5, atol=1e-5)


def test_an_all_empty_batch():
    batch = random_voxels(np.random.default_rng(14), GRID, [0, 0])
    out = _pipeline(VoxelBackBone8x)(batch)
    assert out["spatial_features"].shape == (2, 16, 25, 22)
    assert out["spatial_features"].abs().sum() == 0
    assert out["encoded_spconv_tensor"].features.shape == (0, 8)


# --------------------------------------------------------------------------- large grids


def _translated_scene(rng):
    """A scene on a 41 x 32 x 32 grid with its voxels in y, x in [8, 24), and the same scene as
    sample 1 of 2 on the Waymo grid [41, 1504, 1504], shifted by a multiple of the total stride 8
    (so every level is the same, shifted): no output of the small grid falls off its border."""
    small = random_voxels(rng, [16, 16, 40], [1500], window=(40, 16, 16))
    small["voxel_coords"][:, 2:] += 8
    small = with_mean_features(small)
    shift = torch.tensor([1, 0, 1000, 1400], dtype=torch.int32)
    other = random_voxels(rng, [1504, 1504, 40], [300], window=(40, 30, 30))
    other_features = with_mean_features(other)["voxel_features"]
    big = {
        "voxel_features": torch.cat([other_features, small["voxel_features"]]),
        "voxel_coords": torch.cat([other["voxel_coords"], small["voxel_coords"] + shift]),
        "batch_size": 2,
    }
    return small, big, shift


def _rows_by_site(t: SparseConvTensor, shift=(0, 0, 0, 0), stride=1, batch=None):
    idx = t.indices.long()
    if batch is not None:
        keep = idx[:, 0] == batch
        idx, feats = idx[keep], t.features[keep]
    else:
        feats = t.features
    s = torch.tensor(shift)
    idx = idx - torch.tensor([s[0], 0, s[2] // stride, s[3] // stride])
    order = np.lexsort(idx.numpy().T[::-1])
    return idx[order], feats[order]


@pytest.mark.parametrize("cls", [VoxelBackBone8x, VoxelResBackBone8x])
def test_waymo_sized_grid_gives_the_small_grid_result_shifted(cls):
    small, big, shift = _translated_scene(np.random.default_rng(15))
    torch.manual_seed(16)
    model = cls(SMALL_FILTERS, input_channels=4, grid_size=[32, 32, 40])
    _randomize_bn(model, torch.Generator().manual_seed(17))
    big_model = cls(SMALL_FILTERS, input_channels=4, grid_size=[1504, 1504, 40])
    big_model.load_state_dict(model.state_dict())
    model.eval()
    big_model.eval()
    with torch.no_grad():
        a, b = model(dict(small)), big_model(dict(big))
    pairs = [
        (a["multi_scale_3d_features"][k], b["multi_scale_3d_features"][k], s)
        for k, s in LEVEL_STRIDES_ITEMS
    ]
    pairs.append((a["encoded_spconv_tensor"], b["encoded_spconv_tensor"], 8))
    for ta, tb, stride in pairs:
        ia, fa = _rows_by_site(ta)
        ib, fb = _rows_by_site(tb, shift.tolist(), stride, batch=1)
        assert torch.equal(ia, ib), stride
        torch.testing.assert_close(fb, fa, rtol=1e-5, atol=1e-5)


def test_same_outputs_as_spconv_with_an_openpcdet_state_dict():
    """Where spconv (CPU wheel, comparison only) is installed: the OpenPCDet network built from
    spconv modules loads our state dict (strict) and gives the same sites and features."""
    sp = pytest.importorskip("spconv.pytorch")
    from functools import partial

    from torch import nn

    norm = partial(nn.BatchNorm1d, eps=1e-3, momentum=0.01)

    def block(cin, cout, key, stride=None, padding=1):
        if stride is None:
            conv = sp.SubMConv3d(cin, cout, 3, bias=False, indice_key=key)
        else:
            conv = sp.SparseConv3d(cin, cout, 3, stride, padding, bias=False, indice_key=key)
        return sp.SparseSequential(conv, norm(cout), nn.ReLU())

    ref = nn.Module()
    ref.conv_input = sp.SparseSequential(
        sp.SubMConv3d(4, 16, 3, padding=1, bias=False, indice_key="subm1"), norm(16), nn.ReLU()
    )
    ref.conv1 = sp.SparseSequential(block(16, 16, "subm1"))
    stages = (("2", 16, 32, 1), ("3", 32, 64, 1), ("4", 64, 64, (0, 1, 1)))
    for i, cin, c, pad in stages:
        down = block(cin, c, f"spconv{i}", stride=2, padding=pad)
        subm = [block(c, c, f"subm{i}"), block(c, c, f"subm{i}")]
        setattr(ref, f"conv{i}", sp.SparseSequential(down, *subm))
    ref.conv_out = sp.SparseSequential(
        sp.SparseConv3d(64, 128, (3, 1, 1), (2, 1, 1), 0, bias=False, indice_key="spconv_down2"),
        norm(128),
        nn.ReLU(),
    )
    torch.manual_seed(18)
    ours = VoxelBackBone8x(None, input_channels=4, grid_size=[1504, 1504, 40])
    _randomize_bn(ours, torch.Generator().manual_seed(19))
    ref.load_state_dict(ours.state_dict(), strict=True)
    ours.eval()
    ref.eval()
    _, big, _ = _translated_scene(np.random.default_rng(20))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # spconv's CPU scatter-add races with more threads
    try:
        with torch.no_grad():
            out = ours(dict(big))
            x = sp.SparseConvTensor(
                big["voxel_features"], big["voxel_coords"], ours.sparse_shape, 2
            )
            theirs = {}
            x = ref.conv_input(x)
            for stage, level in zip(("conv1", "conv2", "conv3", "conv4"), LEVELS):
                x = getattr(ref, stage)(x)
                theirs[level] = x
            theirs["out"] = ref.conv_out(x)
    finally:
        torch.set_num_threads(threads)
    got = dict(out["multi_scale_3d_features"], out=out["encoded_spconv_tensor"])
    for level, t in theirs.items():
        assert list(t.spatial_shape) == list(got[level].spatial_shape), level
        ia, fa = _rows_by_site(got[level])
        ib, fb = _rows_by_site(t)
        assert torch.equal(ia, ib), level
        torch.testing.assert_close(fa, fb, rtol=1e-5, atol=1e-5)
