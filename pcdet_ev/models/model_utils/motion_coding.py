"""Motion coding: how Ev-3DOD writes a box's motion over [0, t) relative to its active-time box.

A motion code (N, 4) is the ResidualCoder-like (dx, dy, dz, dalpha) of the V3D-EF head (the
paper's Sec. 3.5): the target centre in the RoI's frame over (diagonal, diagonal, height) and
the heading change folded into [-pi/2, pi/2); ``decode_motion`` gives B_t = g(B0, M) with the
size kept. The other helpers are the per-box inputs in the same frame: ``rigid_follow`` (the
training target of a RoI that moves with its object), ``ego_rate`` (the ego's odometry as a rate
per period), ``roi_geometry_features`` (where the box is) and ``prior_codes`` (a tracker's motion
as a code per period).
"""

from __future__ import annotations

import numpy as np
import torch

from ...utils import box_utils
from ...utils.common_utils import limit_period

__all__ = [
    "EGO_YAW_SCALE",
    "PRIOR_INPUT_SCALE",
    "PRIOR_MATCH_DISTANCE",
    "ROI_GEOMETRY_WIDTH",
    "decode_motion",
    "ego_rate",
    "encode_motion",
    "prior_codes",
    "rigid_follow",
    "roi_geometry_features",
]


def encode_motion(gt_boxes: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
    """Motion code (N, 4) of targets gt_boxes (N, 7) from rois (N, 7): the target centre in the
    RoI's frame over (diagonal, diagonal, height), and the heading change folded into
    [-pi/2, pi/2) (a detector's heading flip is kept, not turned)."""
    local = box_utils.boxes_to_box_frame(gt_boxes[:, :7], rois[:, :7])
    diag = torch.sqrt(rois[:, 3] ** 2 + rois[:, 4] ** 2).clamp(min=1e-3)
    height = rois[:, 5].clamp(min=1e-3)
    dalpha = limit_period(local[:, 6], offset=0.5, period=np.pi)
    return torch.stack((local[:, 0] / diag, local[:, 1] / diag, local[:, 2] / height, dalpha), -1)


def decode_motion(codes: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
    """Boxes B_t = g(B0, M) (N, 7) from motion codes (N, 4) and rois B0 (N, 7), size kept."""
    diag = torch.sqrt(rois[:, 3] ** 2 + rois[:, 4] ** 2)
    local = torch.cat(
        (
            (codes[:, 0] * diag)[:, None],
            (codes[:, 1] * diag)[:, None],
            (codes[:, 2] * rois[:, 5])[:, None],
            rois[:, 3:6],
            codes[:, 3:4],
        ),
        dim=-1,
    )
    return box_utils.boxes_from_box_frame(local, rois[:, :7])


def rigid_follow(rois: torch.Tensor, start: torch.Tensor, end: torch.Tensor) -> torch.Tensor:
    """rois (N, 7) moved with the rigid motion that takes the object boxes start (N, 7) to end
    (N, 7): rotated about the object's centre by the heading change (folded into [-pi/2,
    pi/2)), translated with it; sizes kept."""
    dtheta = limit_period(end[:, 6] - start[:, 6], offset=0.5, period=np.pi)
    cos, sin = torch.cos(dtheta), torch.sin(dtheta)
    off = rois[:, 0:2] - start[:, 0:2]
    rot = torch.stack((cos * off[:, 0] - sin * off[:, 1], sin * off[:, 0] + cos * off[:, 1]), -1)
    out = rois[:, :7].clone()
    out[:, 0:2] = end[:, 0:2] + rot
    out[:, 2] = rois[:, 2] + end[:, 2] - start[:, 2]
    out[:, 6] = rois[:, 6] + dtheta
    return out


ROI_GEOMETRY_WIDTH = 8
EGO_YAW_SCALE = 10.0  # a turning ego yaws ~0.05 rad per period; its displacement is ~1 m


def ego_rate(ego_motion: torch.Tensor, times: torch.Tensor) -> torch.Tensor:
    """The ego's odometry ego_motion (..., 3) [dx, dy, dyaw] over windows of times (...) ->
    per period [dx / t, dy / t, EGO_YAW_SCALE * dyaw / t] (zeros at t = 0)."""
    scale = ego_motion.new_tensor([1.0, 1.0, EGO_YAW_SCALE])
    rate = ego_motion / times.clamp(min=1e-6)[..., None]
    return torch.where(times[..., None] > 0, rate * scale, torch.zeros_like(rate))


def roi_geometry_features(rois: torch.Tensor) -> torch.Tensor:
    """The RoI head's view of where a box is: rois (N, 7) -> (N, 8) [x / 50, y / 50, z / 5,
    log dx, log dy, log dz, cos heading, sin heading] (metres scaled to about unit range)."""
    size = torch.log(rois[:, 3:6].clamp(min=0.05))
    scale = rois.new_tensor([50.0, 50.0, 5.0])
    heading = rois[:, 6:7]
    return torch.cat((rois[:, 0:3] / scale, size, torch.cos(heading), torch.sin(heading)), -1)


PRIOR_MATCH_DISTANCE = 2.0  # m: a jittered GT RoI lies within this of its object's detection
PRIOR_INPUT_SCALE = (5.0, 5.0, 5.0, 10.0)  # motion codes per period are ~0.1-0.2, yaw ~0.05


def prior_codes(rois: torch.Tensor, track_prior: torch.Tensor) -> torch.Tensor:
    """Each RoI's tracker motion as a motion code per period: rois (B, R, 7), track_prior
    (B, K, 10) [x, y, z, vx, vy, vz, yaw_rate, confirmed, label, hits] (label 0: padding) ->
    (B, R, 6) [code (4) of the nearest row's motion in the RoI's frame (as encode_motion),
    confirmed, hits]; all zero for a RoI with no row within PRIOR_MATCH_DISTANCE (BEV) or an
    unconfirmed track."""
    batch_size, num_rois = rois.shape[0], rois.shape[1]
    out = rois.new_zeros(batch_size, num_rois, 6)
    if track_prior.shape[1] == 0 or num_rois == 0:
        return out
    prior = track_prior.to(rois.dtype)
    dist = torch.cdist(rois[..., 0:2].contiguous(), prior[..., 0:2].contiguous())
    dist = torch.where(prior[:, None, :, 8] > 0, dist, torch.full_like(dist, float("inf")))
    best, j = dist.min(dim=2)
    rows = prior.gather(1, j[..., None].expand(-1, -1, prior.shape[-1]))  # (B, R, 10)
    confirmed = rows[..., 7] * (best < PRIOR_MATCH_DISTANCE).to(rois.dtype)
    cos, sin = torch.cos(rois[..., 6]), torch.sin(rois[..., 6])
    vx, vy = rows[..., 3], rows[..., 4]
    diag = torch.sqrt(rois[..., 3] ** 2 + rois[..., 4] ** 2).clamp(min=1e-3)
    height = rois[..., 5].clamp(min=1e-3)
    code = torch.stack(
        ((cos * vx + sin * vy) / diag, (cos * vy - sin * vx) / diag, rows[..., 5] / height,
         rows[..., 6]), dim=-1,
    )  # fmt: skip
    out[..., 0:4] = code * confirmed[..., None]
    out[..., 4] = confirmed
    out[..., 5] = rows[..., 9] * confirmed
    return out
