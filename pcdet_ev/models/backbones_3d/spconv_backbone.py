"""Sparse 3D backbones at stride 8: VoxelBackBone8x and VoxelResBackBone8x (OpenPCDet).

Same layers, submodule names and parameter shapes as OpenPCDet's ``spconv_backbone.py`` (spconv
2.x weight layout ``(out, kD, kH, kW, in)``), so an OpenPCDet state dict loads unchanged; the
convolutions come from ``pcdet_ev.ops.sparse`` instead of spconv.

Channel widths are configurable (OpenPCDet hard-codes them; the defaults are OpenPCDet's):

- ``NUM_FILTERS`` (or ``CHANNELS``, the key of LoGoNet / Ev-3DOD's ``Backbone3D_align``):
  4 ints, the widths of x_conv1..x_conv4 (conv_input has the width of x_conv1).
- ``NUM_OUT_FEATURES``: the width of conv_out (``encoded_spconv_tensor``).
- ``last_pad``: conv_out's padding (OpenPCDet's key, default 0).
- ``USE_BIAS`` (VoxelResBackBone8x): bias of the convs inside SparseBasicBlock; unset means
  True, as in OpenPCDet.
"""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Sequence, Union

import numpy as np
from torch import nn

from ...config import values
from ...config.keys import OPTIONAL, Key, read
from ...ops.sparse import SparseConv3d, SparseConvTensor, SparseModule, SparseSequential, SubMConv3d
from ...registry import BACKBONE_3D

__all__ = [
    "SparseBasicBlock",
    "VoxelBackBone8x",
    "VoxelResBackBone8x",
    "norm_fn_1d",
    "post_act_block",
    "sparse_shape_from_grid",
]

IntOr3 = Union[int, Sequence[int]]

LEVELS = ("x_conv1", "x_conv2", "x_conv3", "x_conv4")
LEVEL_STRIDES = {"x_conv1": 1, "x_conv2": 2, "x_conv3": 4, "x_conv4": 8}


def norm_fn_1d(channels: int) -> nn.BatchNorm1d:
    """OpenPCDet's sparse-backbone norm: BatchNorm1d(eps=1e-3, momentum=0.01)."""
    return nn.BatchNorm1d(channels, eps=1e-3, momentum=0.01)


def post_act_block(
    in_channels: int,
    out_channels: int,
    kernel_size: IntOr3,
    indice_key: Optional[str] = None,
    stride: IntOr3 = 1,
    padding: IntOr3 = 0,
    conv_type: str = "subm",
    norm_fn=norm_fn_1d,
) -> SparseSequential:
    """Bias-free sparse conv (``subm`` or ``spconv``), norm, ReLU: names ``0``, ``1``, ``2``."""
    if conv_type == "subm":
        # SubM keeps the input sites, so stride is meaningless and padding only documents the
        # kernel centre (OpenPCDet passes neither).
        conv = SubMConv3d(in_channels, out_channels, kernel_size, bias=False, indice_key=indice_key)
    elif conv_type == "spconv":
        conv = SparseConv3d(
            in_channels,
            out_channels,
            kernel_size,
            stride=stride,
            padding=padding,
            bias=False,
            indice_key=indice_key,
        )
    else:
        raise ValueError(f"conv_type: expected 'subm' or 'spconv', got {conv_type!r}")
    return SparseSequential(conv, norm_fn(out_channels), nn.ReLU())


class SparseBasicBlock(SparseModule):
    """ResNet basic block on a sparse tensor: SubM-BN-ReLU-SubM-BN, + identity, ReLU.

    Parameter names as OpenPCDet: ``conv1``, ``bn1``, ``conv2``, ``bn2`` (``downsample``
    when given). ``bias=None`` means a conv bias (OpenPCDet's default when a norm is used).
    Input and output sites are the same (SubM), so the residual is a row-wise add.
    """

    expansion = 1

    def __init__(
        self,
        inplanes: int,
        planes: int,
        stride: int = 1,
        bias: Optional[bool] = None,
        norm_fn=norm_fn_1d,
        downsample: Optional[nn.Module] = None,
        indice_key: Optional[str] = None,
    ) -> None:
        super().__init__()
        if norm_fn is None:
            raise ValueError("norm_fn: SparseBasicBlock needs a norm layer factory")
        if bias is None:
            bias = True
        if downsample is None and inplanes != planes:
            raise ValueError(
                f"SparseBasicBlock({inplanes}, {planes}): the residual needs inplanes == planes "
                "or a downsample module"
            )
        self.conv1 = SubMConv3d(
            inplanes, planes, 3, stride=stride, padding=1, bias=bias, indice_key=indice_key
        )
        self.bn1 = norm_fn(planes)
        self.relu = nn.ReLU()
        self.conv2 = SubMConv3d(
            planes, planes, 3, stride=stride, padding=1, bias=bias, indice_key=indice_key
        )
        self.bn2 = norm_fn(planes)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: SparseConvTensor) -> SparseConvTensor:
        """x: sparse tensor with (N, inplanes) features -> same sites, (N, planes) features."""
        identity = x
        out = self.conv1(x)
        out = out.replace_feature(self.relu(self.bn1(out.features)))
        out = self.conv2(out)
        out = out.replace_feature(self.bn2(out.features))
        if self.downsample is not None:
            identity = self.downsample(x)
        return out.replace_feature(self.relu(out.features + identity.features))


# --------------------------------------------------------------------------- config parsing


def _channel_list(model_cfg: Optional[Mapping[str, Any]], keys: Mapping[str, Any]) -> List[int]:
    """NUM_FILTERS / CHANNELS -> 4 positive ints (x_conv1..x_conv4); NUM_FILTERS' declared
    default when neither is given."""
    given = {} if model_cfg is None else model_cfg
    filters, channels = given.get("NUM_FILTERS", None), given.get("CHANNELS", None)
    if filters is not None and channels is not None and list(filters) != list(channels):
        raise ValueError(
            f"BACKBONE_3D: NUM_FILTERS {list(filters)} and CHANNELS {list(channels)} disagree "
            "(they are two names for the same setting; give one)"
        )
    value = filters if filters is not None else channels
    key = "NUM_FILTERS" if filters is not None else "CHANNELS"
    if value is None:
        return list(read(None, keys, "NUM_FILTERS"))
    expected = "4 ints >= 1 (x_conv1..x_conv4)"
    return values.int_list(value, f"BACKBONE_3D.{key}", length=4, low=1, expected=expected)


LAST_PAD_KEY = Key("int or list of 3 int", 0, "padding of conv_out (OpenPCDet's key)")


def sparse_shape_from_grid(grid_size: Sequence[int]) -> List[int]:
    """grid_size (3,) int in x, y, z order -> [D, H, W] = [z + 1, y, x] (OpenPCDet's
    ``grid_size[::-1] + [1, 0, 0]``: the extra z layer lets D reach 2 after four z strides)."""
    grid = np.asarray(grid_size)
    if grid.shape != (3,) or not np.all(np.equal(np.mod(grid, 1), 0)) or np.any(grid < 1):
        raise ValueError(f"grid_size: expected 3 positive ints in x, y, z order, got {grid_size}")
    x, y, z = (int(v) for v in grid)
    return [z + 1, y, x]


# --------------------------------------------------------------------------- backbones


class _SparseBackbone8xBase(nn.Module):
    """Shared forward of the stride-8 backbones (the submodules are built by the subclasses)."""

    # the batch_dict keys forward reads / adds or replaces (docs/BATCH_DICT.md)
    BATCH_READS = ("batch_size", "voxel_coords", "voxel_features")
    BATCH_WRITES = (
        "encoded_spconv_tensor",
        "multi_scale_3d_features",
        "multi_scale_3d_strides",
    )

    conv_input: SparseSequential
    conv1: SparseSequential
    conv2: SparseSequential
    conv3: SparseSequential
    conv4: SparseSequential
    conv_out: SparseSequential

    def _init_common(
        self,
        model_cfg: Optional[Mapping[str, Any]],
        input_channels: int,
        grid_size: Sequence[int],
    ) -> None:
        if not (values.is_int(input_channels) and input_channels > 0):
            raise ValueError(f"input_channels: expected a positive int, got {input_channels!r}")
        self.model_cfg = {} if model_cfg is None else model_cfg
        self.input_channels = int(input_channels)
        self.sparse_shape = sparse_shape_from_grid(grid_size)

    def forward(self, batch_dict: dict) -> dict:
        """Runs the backbone on the voxels of a batch.

        batch_dict keys:
            required: ``voxel_features`` (M, C_in) float, ``voxel_coords`` (M, 4) [b, z, y, x]
            (int, or float as collated: cast with .int()), ``batch_size`` int.
            added: ``encoded_spconv_tensor`` (SparseConvTensor, ``num_point_features``
            channels, spatial shape [2, H/8, W/8] for D = 41: stride 8),
            ``multi_scale_3d_features`` {x_conv1..x_conv4: SparseConvTensor with
            ``backbone_channels`` channels}, ``multi_scale_3d_strides`` {x_conv1: 1, x_conv2:
            2, x_conv3: 4, x_conv4: 8}.
        """
        voxel_features = batch_dict["voxel_features"]
        voxel_coords = batch_dict["voxel_coords"]
        batch_size = batch_dict["batch_size"]
        if voxel_features.dim() != 2 or voxel_features.shape[1] != self.input_channels:
            raise ValueError(
                f"voxel_features: expected shape (M, {self.input_channels}), "
                f"got {tuple(voxel_features.shape)}"
            )
        if voxel_coords.dim() != 2 or voxel_coords.shape != (voxel_features.shape[0], 4):
            raise ValueError(
                f"voxel_coords: expected shape ({voxel_features.shape[0]}, 4) [b, z, y, x] to "
                f"match voxel_features, got {tuple(voxel_coords.shape)}"
            )
        x = SparseConvTensor(
            features=voxel_features,
            indices=voxel_coords.int(),
            spatial_shape=self.sparse_shape,
            batch_size=int(batch_size),
        )
        x = self.conv_input(x)
        x_conv1 = self.conv1(x)
        x_conv2 = self.conv2(x_conv1)
        x_conv3 = self.conv3(x_conv2)
        x_conv4 = self.conv4(x_conv3)
        out = self.conv_out(x_conv4)  # z: 5 -> 2 for the usual D = 41
        batch_dict["encoded_spconv_tensor"] = out
        batch_dict["multi_scale_3d_features"] = {
            "x_conv1": x_conv1,
            "x_conv2": x_conv2,
            "x_conv3": x_conv3,
            "x_conv4": x_conv4,
        }
        batch_dict["multi_scale_3d_strides"] = dict(LEVEL_STRIDES)
        return batch_dict


def _conv_out(c_in: int, c_out: int, last_pad) -> SparseSequential:
    """OpenPCDet's conv_out: SparseConv k(3,1,1) s(2,1,1) + BN + ReLU ('spconv_down2'), D 5 -> 2."""
    return SparseSequential(
        SparseConv3d(
            c_in,
            c_out,
            (3, 1, 1),
            stride=(2, 1, 1),
            padding=last_pad,
            bias=False,
            indice_key="spconv_down2",
        ),
        norm_fn_1d(c_out),
        nn.ReLU(),
    )


@BACKBONE_3D.register
class VoxelBackBone8x(_SparseBackbone8xBase):
    """OpenPCDet's VoxelBackBone8x: SubM stem, three stride-2 stages, conv_out down in z.

    Widths default to OpenPCDet's: ``NUM_FILTERS [16, 32, 64, 64]``, ``NUM_OUT_FEATURES 128``.
    Sparse shape [D, H, W] = [z + 1, y, x] of ``grid_size``; D goes 41 -> 21 -> 11 -> 5 -> 2
    (conv4 has no z padding, conv_out is k (3, 1, 1) s (2, 1, 1)). Attributes:
    ``num_point_features`` (conv_out width), ``backbone_channels`` {x_conv1..x_conv4: width},
    ``sparse_shape``.
    """

    CONFIG_KEYS = {
        "NUM_FILTERS": Key("list of 4 int >= 1", [16, 32, 64, 64], "widths of x_conv1..x_conv4"),
        "CHANNELS": Key(
            "list of 4 int >= 1",
            None,
            "another name for NUM_FILTERS (LoGoNet / Ev-3DOD configs); must agree with it when "
            "both are given",
        ),
        "NUM_OUT_FEATURES": Key("int >= 1", 128, "width of conv_out (the encoded tensor)"),
        "last_pad": LAST_PAD_KEY,
    }

    def __init__(
        self,
        model_cfg: Optional[Mapping[str, Any]],
        input_channels: int,
        grid_size: Sequence[int],
        **kwargs: Any,
    ) -> None:
        super().__init__()
        self._init_common(model_cfg, input_channels, grid_size)
        keys = VoxelBackBone8x.CONFIG_KEYS
        c1, c2, c3, c4 = _channel_list(model_cfg, keys)
        c_out = values.integer(
            read(model_cfg, keys, "NUM_OUT_FEATURES"), "BACKBONE_3D.NUM_OUT_FEATURES", low=1
        )
        last_pad = read(model_cfg, keys, "last_pad")
        block = post_act_block

        self.conv_input = SparseSequential(
            SubMConv3d(input_channels, c1, 3, padding=1, bias=False, indice_key="subm1"),
            norm_fn_1d(c1),
            nn.ReLU(),
        )
        self.conv1 = SparseSequential(block(c1, c1, 3, padding=1, indice_key="subm1"))
        self.conv2 = SparseSequential(
            block(c1, c2, 3, stride=2, padding=1, indice_key="spconv2", conv_type="spconv"),
            block(c2, c2, 3, padding=1, indice_key="subm2"),
            block(c2, c2, 3, padding=1, indice_key="subm2"),
        )
        self.conv3 = SparseSequential(
            block(c2, c3, 3, stride=2, padding=1, indice_key="spconv3", conv_type="spconv"),
            block(c3, c3, 3, padding=1, indice_key="subm3"),
            block(c3, c3, 3, padding=1, indice_key="subm3"),
        )
        self.conv4 = SparseSequential(
            # no z padding: 11 -> 5 in z, so that conv_out brings it to 2
            block(c3, c4, 3, stride=2, padding=(0, 1, 1), indice_key="spconv4", conv_type="spconv"),
            block(c4, c4, 3, padding=1, indice_key="subm4"),
            block(c4, c4, 3, padding=1, indice_key="subm4"),
        )
        self.conv_out = _conv_out(c4, c_out, last_pad)
        self.num_point_features = c_out
        self.backbone_channels: Dict[str, int] = dict(zip(LEVELS, (c1, c2, c3, c4)))


@BACKBONE_3D.register
# LoGoNet / Ev-3DOD configs name the same network Backbone3D_align (with CHANNELS).
@BACKBONE_3D.register(name="Backbone3D_align")
class VoxelResBackBone8x(_SparseBackbone8xBase):
    """OpenPCDet's VoxelResBackBone8x: as VoxelBackBone8x with 2 SparseBasicBlocks per stage.

    Widths default to OpenPCDet's: ``NUM_FILTERS [16, 32, 64, 128]``; ``NUM_OUT_FEATURES``
    defaults to the x_conv4 width (128 in OpenPCDet; LoGoNet's ``Backbone3D_align`` with
    ``CHANNELS [8, 16, 32, 64]`` gives 64). ``USE_BIAS`` sets the block conv bias (default
    True). Attributes as VoxelBackBone8x.
    """

    CONFIG_KEYS = {
        "NUM_FILTERS": Key("list of 4 int >= 1", [16, 32, 64, 128], "widths of x_conv1..x_conv4"),
        "CHANNELS": Key(
            "list of 4 int >= 1",
            None,
            "another name for NUM_FILTERS (LoGoNet's Backbone3D_align); must agree with it "
            "when both are given",
        ),
        "NUM_OUT_FEATURES": Key("int >= 1", OPTIONAL, "width of conv_out", "the x_conv4 width"),
        "last_pad": LAST_PAD_KEY,
        "USE_BIAS": Key(
            "bool or null", None, "conv bias of the SparseBasicBlocks", default_doc="= true"
        ),
    }

    def __init__(
        self,
        model_cfg: Optional[Mapping[str, Any]],
        input_channels: int,
        grid_size: Sequence[int],
        **kwargs: Any,
    ) -> None:
        super().__init__()
        self._init_common(model_cfg, input_channels, grid_size)
        keys = VoxelResBackBone8x.CONFIG_KEYS
        c1, c2, c3, c4 = _channel_list(model_cfg, keys)
        c_out = values.integer(
            read(model_cfg, keys, "NUM_OUT_FEATURES", default=c4),
            "BACKBONE_3D.NUM_OUT_FEATURES",
            low=1,
        )
        last_pad = read(model_cfg, keys, "last_pad")
        use_bias = read(model_cfg, keys, "USE_BIAS")
        block = post_act_block

        def res(channels: int, key: str) -> SparseBasicBlock:
            return SparseBasicBlock(channels, channels, bias=use_bias, indice_key=key)

        self.conv_input = SparseSequential(
            SubMConv3d(input_channels, c1, 3, padding=1, bias=False, indice_key="subm1"),
            norm_fn_1d(c1),
            nn.ReLU(),
        )
        self.conv1 = SparseSequential(res(c1, "res1"), res(c1, "res1"))
        self.conv2 = SparseSequential(
            block(c1, c2, 3, stride=2, padding=1, indice_key="spconv2", conv_type="spconv"),
            res(c2, "res2"),
            res(c2, "res2"),
        )
        self.conv3 = SparseSequential(
            block(c2, c3, 3, stride=2, padding=1, indice_key="spconv3", conv_type="spconv"),
            res(c3, "res3"),
            res(c3, "res3"),
        )
        self.conv4 = SparseSequential(
            block(c3, c4, 3, stride=2, padding=(0, 1, 1), indice_key="spconv4", conv_type="spconv"),
            res(c4, "res4"),
            res(c4, "res4"),
        )
        self.conv_out = _conv_out(c4, c_out, last_pad)
        self.num_point_features = c_out
        self.backbone_channels: Dict[str, int] = dict(zip(LEVELS, (c1, c2, c3, c4)))
