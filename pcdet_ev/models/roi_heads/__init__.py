"""Second-stage RoI heads (ROI_HEAD registry)."""

from . import proposal_target_layer, rgb_lidar_roi_head, roi_head_template
from .proposal_target_layer import ProposalTargetLayer
from .rgb_lidar_roi_head import RGBLiDARRoIHead, VoxelRCNNHead
from .roi_head_template import RoIHeadTemplate
from .v3d_ef_head import V3DEFHead

__all__ = [
    "ProposalTargetLayer",
    "RGBLiDARRoIHead",
    "RoIHeadTemplate",
    "V3DEFHead",
    "VoxelRCNNHead",
    "proposal_target_layer",
    "rgb_lidar_roi_head",
    "roi_head_template",
]
