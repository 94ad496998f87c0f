"""Box coders (OpenPCDet's `box_coder_utils`): boxes <-> regression residuals w.r.t. anchors/RoIs.

Boxes and anchors are ``[x, y, z, dx, dy, dz, heading, *extra]`` (docs/ARCHITECTURE.md). The RoI
heads encode the GT in the RoI's canonical frame against a zero-centred, zero-heading copy of the
RoI (see ``RoIHeadTemplate.assign_targets``), so the residual is box-local there.
"""

from __future__ import annotations

import torch

__all__ = ["ResidualCoder"]

# Sizes are clamped before the log ratio so a degenerate (zero-size) anchor or box gives a finite
# code instead of -inf (OpenPCDet clamps in place; we clamp copies).
_MIN_SIZE = 1e-5


class ResidualCoder:
    """OpenPCDet's ResidualCoder: 7 residuals (8 with `encode_angle_by_sincos`) + extras.

    encode: ``xt = (xg - xa) / d``, ``yt = (yg - ya) / d`` with ``d = sqrt(dxa^2 + dya^2)`` (the
    anchor's BEV diagonal), ``zt = (zg - za) / dza``, ``dxt = log(dxg / dxa)`` (same for dy, dz),
    ``rt = rg - ra`` (or ``cos rg - cos ra, sin rg - sin ra``), extras ``cg - ca``.
    decode inverts it (the heading from sin/cos by atan2). Neither argument is modified.
    """

    def __init__(self, code_size: int = 7, encode_angle_by_sincos: bool = False) -> None:
        if int(code_size) < 7:
            raise ValueError(f"code_size: expected >= 7, got {code_size}")
        self.encode_angle_by_sincos = bool(encode_angle_by_sincos)
        self.code_size = int(code_size) + (1 if self.encode_angle_by_sincos else 0)

    def encode_torch(self, boxes: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """boxes (..., 7 + C), anchors (..., 7 + C) float -> residuals (..., code_size)."""
        if boxes.shape[-1] < 7 or anchors.shape[-1] < 7:
            raise ValueError(
                f"ResidualCoder.encode_torch: expected (..., 7 + C) boxes and anchors, got "
                f"{tuple(boxes.shape)} and {tuple(anchors.shape)}"
            )
        xa, ya, za = anchors[..., 0:1], anchors[..., 1:2], anchors[..., 2:3]
        size_a = torch.clamp_min(anchors[..., 3:6], _MIN_SIZE)
        ra, ca = anchors[..., 6:7], anchors[..., 7:]
        xg, yg, zg = boxes[..., 0:1], boxes[..., 1:2], boxes[..., 2:3]
        size_g = torch.clamp_min(boxes[..., 3:6], _MIN_SIZE)
        rg, cg = boxes[..., 6:7], boxes[..., 7:]

        diagonal = torch.sqrt(size_a[..., 0:1] ** 2 + size_a[..., 1:2] ** 2)
        xt = (xg - xa) / diagonal
        yt = (yg - ya) / diagonal
        zt = (zg - za) / size_a[..., 2:3]
        size_t = torch.log(size_g / size_a)
        if self.encode_angle_by_sincos:
            rts = [torch.cos(rg) - torch.cos(ra), torch.sin(rg) - torch.sin(ra)]
        else:
            rts = [rg - ra]
        n_extra = min(cg.shape[-1], ca.shape[-1])  # OpenPCDet zips the extras
        return torch.cat([xt, yt, zt, size_t, *rts, cg[..., :n_extra] - ca[..., :n_extra]], dim=-1)

    def decode_torch(self, box_encodings: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """box_encodings (..., code_size), anchors (..., 7 + C) -> boxes (..., 7 + C)."""
        if box_encodings.shape[-1] < self.code_size or anchors.shape[-1] < 7:
            raise ValueError(
                f"ResidualCoder.decode_torch: expected (..., {self.code_size}) encodings and "
                f"(..., 7 + C) anchors, got {tuple(box_encodings.shape)} and "
                f"{tuple(anchors.shape)}"
            )
        xa, ya, za = anchors[..., 0:1], anchors[..., 1:2], anchors[..., 2:3]
        size_a = anchors[..., 3:6]
        ra, ca = anchors[..., 6:7], anchors[..., 7:]
        xt, yt, zt = box_encodings[..., 0:1], box_encodings[..., 1:2], box_encodings[..., 2:3]
        size_t = box_encodings[..., 3:6]

        diagonal = torch.sqrt(size_a[..., 0:1] ** 2 + size_a[..., 1:2] ** 2)
        xg = xt * diagonal + xa
        yg = yt * diagonal + ya
        zg = zt * size_a[..., 2:3] + za
        size_g = torch.exp(size_t) * size_a
        if self.encode_angle_by_sincos:
            cos_g = box_encodings[..., 6:7] + torch.cos(ra)
            sin_g = box_encodings[..., 7:8] + torch.sin(ra)
            rg = torch.atan2(sin_g, cos_g)
            ct = box_encodings[..., 8:]
        else:
            rg = box_encodings[..., 6:7] + ra
            ct = box_encodings[..., 7:]
        # Extras decode against the anchor's extras, pairwise as far as both go (OpenPCDet zip).
        n_extra = min(ct.shape[-1], ca.shape[-1])
        return torch.cat([xg, yg, zg, size_g, rg, ct[..., :n_extra] + ca[..., :n_extra]], dim=-1)
