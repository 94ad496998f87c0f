"""DSEC-3DOD: the dataset loader, disparity -> points, and raw DSEC file readers (h5py is
imported only when an .h5 file is opened)."""

from pcdet_ev.datasets.dsec3dod.disparity import disparity_to_points, read_disparity_png
from pcdet_ev.datasets.dsec3dod.dsec3dod_dataset import DSEC3DODDataset
from pcdet_ev.datasets.dsec3dod.dsec_io import (
    DSEC_EVENT_HEIGHT,
    DSEC_EVENT_WIDTH,
    CameraIntrinsics,
    CamToCam,
    DSECEventSlicer,
    compute_ms_to_idx,
    read_cam_to_cam,
    read_rectify_map,
    rectify_events,
)

__all__ = [
    "DSEC_EVENT_HEIGHT",
    "DSEC_EVENT_WIDTH",
    "CameraIntrinsics",
    "DSEC3DODDataset",
    "CamToCam",
    "DSECEventSlicer",
    "compute_ms_to_idx",
    "disparity_to_points",
    "read_cam_to_cam",
    "read_disparity_png",
    "read_rectify_map",
    "rectify_events",
]
