"""3D backbones (BACKBONE_3D registry) and, in vfe/, the voxel feature encoders."""

from . import vfe
from .spconv_backbone import SparseBasicBlock, VoxelBackBone8x, VoxelResBackBone8x

__all__ = ["SparseBasicBlock", "VoxelBackBone8x", "VoxelResBackBone8x", "vfe"]
