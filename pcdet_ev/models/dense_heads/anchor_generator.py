"""Anchors on the BEV feature map (OpenPCDet's ``AnchorGenerator``).

Per class config (one ``ANCHOR_GENERATOR_CONFIG`` entry): every feature-map cell gets one anchor
per (size, rotation), ``[x, y, z, dx, dy, dz, heading]`` with z the box centre (the bottom
height plus dz / 2). ``align_center: false`` (OpenPCDet's default) spaces the nx centres from
the range's first edge to its last, both included (step (x1 - x0) / (nx - 1)); ``true`` puts
them at the cell centres (step (x1 - x0) / nx, half a step in). Anchors of one class are
``(1, ny, nx, n_size, n_rot, 7)``; the head concatenates the classes on the size axis, so the
flat anchor index is ``((y * nx + x) * n_sets + set) * n_rot + rot`` over the sets
(class, size) in config order, which is the channel order of the head's 1x1 convs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Sequence, Tuple

import torch

__all__ = ["AnchorClassConfig", "generate_anchors"]


@dataclass(frozen=True)
class AnchorClassConfig:
    """One ANCHOR_GENERATOR_CONFIG entry: sizes [[dx, dy, dz], ...], rotations (rad), one
    bottom height (m), whether centres sit at cell centres."""

    class_name: str
    sizes: Tuple[Tuple[float, float, float], ...]
    rotations: Tuple[float, ...]
    bottom_height: float
    align_center: bool

    @property
    def num_per_location(self) -> int:
        return len(self.sizes) * len(self.rotations)


def _centres(lo: float, hi: float, n: int, align_center: bool) -> torch.Tensor:
    """(n,) float32 anchor centres along one axis of [lo, hi] over n cells."""
    if align_center:
        step = (hi - lo) / n
        return lo + step / 2 + step * torch.arange(n, dtype=torch.float64).float()
    if n == 1:
        return torch.tensor([lo], dtype=torch.float32)
    step = (hi - lo) / (n - 1)
    return (lo + step * torch.arange(n, dtype=torch.float64)).float()


def generate_anchors(
    point_cloud_range: Sequence[float],
    feature_map_size: Tuple[int, int],
    configs: Sequence[AnchorClassConfig],
) -> List[torch.Tensor]:
    """Anchors of each class config over a (nx, ny) feature map covering point_cloud_range
    [x0, y0, z0, x1, y1, z1] -> per config (1, ny, nx, n_size, n_rot, 7) float32."""
    nx, ny = int(feature_map_size[0]), int(feature_map_size[1])
    if nx < 1 or ny < 1:
        raise ValueError(f"feature_map_size: expected (nx, ny) >= 1, got {feature_map_size}")
    x0, y0, _, x1, y1, _ = (float(v) for v in point_cloud_range)
    out = []
    for cfg in configs:
        xs = _centres(x0, x1, nx, cfg.align_center)
        ys = _centres(y0, y1, ny, cfg.align_center)
        sizes = torch.tensor(cfg.sizes, dtype=torch.float32).view(-1, 3)
        rots = torch.tensor(cfg.rotations, dtype=torch.float32).view(-1)
        ns, nr = sizes.shape[0], rots.shape[0]
        anchors = torch.empty(1, ny, nx, ns, nr, 7)
        anchors[..., 0] = xs.view(1, 1, nx, 1, 1)
        anchors[..., 1] = ys.view(1, ny, 1, 1, 1)
        anchors[..., 3:6] = sizes.view(1, 1, 1, ns, 1, 3)
        anchors[..., 2] = cfg.bottom_height + sizes[:, 2].view(1, 1, 1, ns, 1) / 2
        anchors[..., 6] = rots.view(1, 1, 1, 1, nr)
        out.append(anchors)
    return out
