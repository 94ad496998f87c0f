"""DSEC-3DOD: raw DSEC file readers (h5py is imported only when an .h5 file is opened)."""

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
    "CamToCam",
    "DSECEventSlicer",
    "compute_ms_to_idx",
    "read_cam_to_cam",
    "read_rectify_map",
    "rectify_events",
]
