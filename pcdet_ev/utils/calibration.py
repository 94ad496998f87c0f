"""Pinhole camera calibration: LiDAR -> camera -> pixel and back.

``K`` (3, 3) intrinsics and ``T_cam_lidar`` (4, 4), which maps homogeneous LiDAR points into the
camera frame (x right, y down, z forward, OpenCV convention). Pixel (u, v) = (column, row). The
event camera is pixel-aligned with image_0 in the official data, so the same calibration projects
into event frames; a separate event-camera calibration is just another ``Calibration``.

``T_cam_lidar`` may be any invertible 4 x 4: after a world scaling augmentation (points' = s * p)
the calibration of the augmented frame is ``calib.transformed(A)`` with the 4 x 4 augmentation A,
which is no longer rigid.
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple

import numpy as np
import torch

from .common_utils import ArrayLike, check_numpy_to_torch

# Waymo's camera frame has x forward, y left, z up; this maps it to OpenCV's (x right, y down,
# z forward), as the Ev-3DOD / LoGoNet loaders do.
WAYMO_TO_OPENCV_AXES = np.array(
    [[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64
)


def _as_matrix(m: ArrayLike, shape: Tuple[int, int], name: str) -> np.ndarray:
    arr = np.asarray(m.detach().cpu().numpy() if isinstance(m, torch.Tensor) else m, np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite values, got {arr.tolist()}")
    return arr


class Calibration:
    """One camera: K (3, 3) and T_cam_lidar (4, 4) float64, optional image_shape (H, W)."""

    def __init__(
        self,
        K: ArrayLike,
        T_cam_lidar: ArrayLike,
        image_shape: Optional[Sequence[int]] = None,
    ) -> None:
        self.K = _as_matrix(K, (3, 3), "K")
        self.T_cam_lidar = _as_matrix(T_cam_lidar, (4, 4), "T_cam_lidar")
        if abs(np.linalg.det(self.T_cam_lidar)) < 1e-12:
            raise ValueError("T_cam_lidar: expected an invertible 4 x 4 matrix")
        if self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise ValueError(f"K: expected positive focal lengths, got {self.K.tolist()}")
        self.image_shape = (
            None if image_shape is None else (int(image_shape[0]), int(image_shape[1]))
        )

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def from_waymo(
        cls,
        intrinsic: ArrayLike,
        extrinsic_cam_to_vehicle: ArrayLike,
        image_shape: Optional[Sequence[int]] = None,
    ) -> Calibration:
        """From a Waymo camera: intrinsic (3, 3), (3, 4) or [f_u, f_v, c_u, c_v, ...] and the
        camera -> vehicle extrinsic (4, 4); T_cam_lidar = axes @ inv(extrinsic)."""
        intr = np.asarray(intrinsic, dtype=np.float64)
        if intr.ndim == 1:
            if intr.shape[0] < 4:
                raise ValueError(f"intrinsic: expected [f_u, f_v, c_u, c_v, ...], got {intr}")
            K = np.array([[intr[0], 0, intr[2]], [0, intr[1], intr[3]], [0, 0, 1]])
        elif intr.shape in ((3, 3), (3, 4)):
            K = intr[:, :3]
        else:
            raise ValueError(f"intrinsic: expected (3, 3), (3, 4) or a vector, got {intr.shape}")
        ext = _as_matrix(extrinsic_cam_to_vehicle, (4, 4), "extrinsic_cam_to_vehicle")
        return cls(K, WAYMO_TO_OPENCV_AXES @ np.linalg.inv(ext), image_shape)

    def transformed(self, lidar_transform: ArrayLike) -> Calibration:
        """Calibration for points moved by lidar_transform (4, 4): p' = A p (augmentation)."""
        A = _as_matrix(lidar_transform, (4, 4), "lidar_transform")
        return Calibration(self.K, self.T_cam_lidar @ np.linalg.inv(A), self.image_shape)

    def scaled(self, scale_x: float, scale_y: Optional[float] = None) -> Calibration:
        """Calibration for the image resized by (scale_x, scale_y) (e.g. IMAGE_SCALE 0.5)."""
        sy = scale_x if scale_y is None else scale_y
        S = np.diag([scale_x, sy, 1.0])
        shape = None
        if self.image_shape is not None:
            shape = (
                int(round(self.image_shape[0] * sy)),
                int(round(self.image_shape[1] * scale_x)),
            )
        return Calibration(S @ self.K, self.T_cam_lidar, shape)

    # -- transforms -----------------------------------------------------------------------------
    def _mat(self, m: np.ndarray, like: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(m, dtype=like.dtype, device=like.device)

    def lidar_to_cam(self, points: ArrayLike) -> ArrayLike:
        """LiDAR points (N, 3 + C) -> camera-frame xyz (N, 3)."""
        pts, is_numpy = check_numpy_to_torch(points)
        _check_points(pts)
        T = self._mat(self.T_cam_lidar, pts)
        cam = pts[:, :3] @ T[:3, :3].T + T[:3, 3]
        return cam.numpy() if is_numpy else cam

    def cam_to_lidar(self, points_cam: ArrayLike) -> ArrayLike:
        """Camera-frame xyz (N, 3) -> LiDAR xyz (N, 3)."""
        pts, is_numpy = check_numpy_to_torch(points_cam)
        _check_points(pts, "points_cam")
        T = self._mat(np.linalg.inv(self.T_cam_lidar), pts)
        lidar = pts[:, :3] @ T[:3, :3].T + T[:3, 3]
        return lidar.numpy() if is_numpy else lidar

    def cam_to_img(self, points_cam: ArrayLike) -> Tuple[ArrayLike, ArrayLike]:
        """Camera-frame xyz (N, 3) -> pixels (N, 2) (u, v) and depth (N,) (z in the camera).

        Points at depth <= 0 get NaN pixels (they are behind the camera)."""
        pts, is_numpy = check_numpy_to_torch(points_cam)
        _check_points(pts, "points_cam")
        K = self._mat(self.K, pts)
        depth = pts[:, 2]
        uvw = pts[:, :3] @ K.T
        safe = torch.where(depth > 0, depth, torch.full_like(depth, float("nan")))
        uv = uvw[:, :2] / safe[:, None]
        return (uv.numpy(), depth.numpy()) if is_numpy else (uv, depth)

    def lidar_to_img(self, points: ArrayLike) -> Tuple[ArrayLike, ArrayLike]:
        """LiDAR points (N, 3 + C) -> pixels (N, 2) (u, v) and depth (N,)."""
        return self.cam_to_img(self.lidar_to_cam(points))

    def in_image(self, uv: ArrayLike, depth: ArrayLike, min_depth: float = 1e-3) -> ArrayLike:
        """(N,) bool: pixels (N, 2) inside [0, W) x [0, H) with depth (N,) > min_depth."""
        if self.image_shape is None:
            raise ValueError("in_image: this Calibration has no image_shape (H, W)")
        uv_t, is_numpy = check_numpy_to_torch(uv)
        depth_t, _ = check_numpy_to_torch(depth)
        h, w = self.image_shape
        mask = (
            (depth_t > min_depth)
            & (uv_t[:, 0] >= 0)
            & (uv_t[:, 0] < w)
            & (uv_t[:, 1] >= 0)
            & (uv_t[:, 1] < h)
        )
        return mask.numpy() if is_numpy else mask

    def project(self, points: ArrayLike) -> Tuple[ArrayLike, ArrayLike, ArrayLike]:
        """LiDAR points (N, 3 + C) -> pixels (N, 2), depth (N,), in-image mask (N,) bool."""
        uv, depth = self.lidar_to_img(points)
        return uv, depth, self.in_image(uv, depth)

    def img_to_cam(self, uv: ArrayLike, depth: ArrayLike) -> ArrayLike:
        """Pixels (N, 2) (u, v) with depth (N,) -> camera-frame xyz (N, 3)."""
        uv_t, is_numpy = check_numpy_to_torch(uv)
        depth_t, _ = check_numpy_to_torch(depth)
        K = self.K
        x = (uv_t[:, 0] - K[0, 2] - K[0, 1] * (uv_t[:, 1] - K[1, 2]) / K[1, 1]) / K[0, 0]
        y = (uv_t[:, 1] - K[1, 2]) / K[1, 1]
        cam = torch.stack((x * depth_t, y * depth_t, depth_t.to(x.dtype)), dim=1)
        return cam.numpy() if is_numpy else cam

    def img_to_lidar(self, uv: ArrayLike, depth: ArrayLike) -> ArrayLike:
        """Pixels (N, 2) with depth (N,) -> LiDAR xyz (N, 3)."""
        return self.cam_to_lidar(self.img_to_cam(uv, depth))

    def __repr__(self) -> str:
        return (
            f"Calibration(K={self.K.tolist()}, T_cam_lidar={self.T_cam_lidar.tolist()}, "
            f"image_shape={self.image_shape})"
        )


def _check_points(points: torch.Tensor, name: str = "points") -> None:
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"{name}: expected shape (N, 3 + C), got {tuple(points.shape)}")
