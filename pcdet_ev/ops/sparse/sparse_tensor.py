"""SparseConvTensor: active sites of a batch of 3D grids and their features (spconv 2.x API)."""

from __future__ import annotations

import operator
from typing import Any, Dict, List, Optional, Sequence

import torch

from ..hash_table import KEY_BITS, VALUE_BITS


def check_spatial_shape(spatial_shape: Any, name: str = "spatial_shape") -> List[int]:
    """[D, H, W] as a list of 3 positive Python ints (accepts lists, tuples, arrays, tensors)."""
    try:
        values = [int(v) for v in spatial_shape]
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"{name}: expected 3 positive ints [D, H, W], got {spatial_shape!r}"
        ) from err
    if len(values) != 3 or min(values) < 1:
        raise ValueError(f"{name}: expected 3 positive ints [D, H, W], got {values}")
    return values


class SparseConvTensor:
    """Active sites ``indices (N, 4) int32 [b, z, y, x]`` of B grids [D, H, W], ``features (N, C)``.

    ``indice_dict`` maps an ``indice_key`` to the rule book a convolution built for it; tensors
    derived from one another (``replace_feature``, convolution outputs) share the same dict, so a
    rule book is built once per forward and found again by later layers with the same key.
    """

    def __init__(
        self,
        features: torch.Tensor,
        indices: torch.Tensor,
        spatial_shape: Sequence[int],
        batch_size: int,
        indice_dict: Optional[Dict[str, Any]] = None,
    ) -> None:
        """features (N, C) float, indices (N, 4) int32 [b, z, y, x] inside [batch_size] + shape."""
        shape = check_spatial_shape(spatial_shape)
        try:
            batch_size = operator.index(batch_size)  # int, numpy or 0-d tensor integers
        except TypeError:
            batch_size = -1
        if batch_size < 1:
            raise ValueError(f"batch_size: expected a positive int, got {batch_size!r}")
        if not isinstance(indices, torch.Tensor):
            raise ValueError(f"indices: expected a torch tensor, got {type(indices).__name__}")
        if indices.dim() != 2 or indices.shape[1] != 4:
            raise ValueError(
                f"indices: expected shape (N, 4) [b, z, y, x], got {tuple(indices.shape)}"
            )
        if indices.dtype != torch.int32:
            raise ValueError(
                f"indices: expected dtype torch.int32 (use .int()), got {indices.dtype}"
            )
        if not isinstance(features, torch.Tensor) or features.dim() != 2:
            raise ValueError(
                "features: expected a (N, C) tensor, got "
                + (str(tuple(features.shape)) if isinstance(features, torch.Tensor) else "")
                + f" {type(features).__name__}"
            )
        if features.shape[0] != indices.shape[0]:
            raise ValueError(
                f"features: expected one row per site ({indices.shape[0]} indices rows), "
                f"got {features.shape[0]} rows"
            )
        if features.device != indices.device:
            raise ValueError(
                f"indices: expected the features' device {features.device}, got {indices.device}"
            )
        if indices.shape[0] >= 1 << VALUE_BITS:
            raise ValueError(
                f"indices: at most {(1 << VALUE_BITS) - 1} sites, got {indices.shape[0]}"
            )
        if batch_size * shape[0] * shape[1] * shape[2] >= 1 << KEY_BITS:
            raise ValueError(
                f"spatial_shape: batch_size * D * H * W must be < 2**{KEY_BITS} (site keys), got "
                f"{batch_size} * {shape}"
            )
        if indices.shape[0] > 0:
            lo = indices.amin(0).tolist()
            hi = indices.amax(0).tolist()
            limits = [batch_size] + shape
            for axis, name in enumerate(("b", "z", "y", "x")):
                if lo[axis] < 0 or hi[axis] >= limits[axis]:
                    raise ValueError(
                        f"indices: column {axis} ({name}) must lie in [0, {limits[axis]}), got "
                        f"values in [{lo[axis]}, {hi[axis]}] (batch_size {batch_size}, "
                        f"spatial_shape {shape})"
                    )
        self.features = features
        self.indices = indices
        self.spatial_shape = shape
        self.batch_size = batch_size
        self.indice_dict: Dict[str, Any] = {} if indice_dict is None else indice_dict

    @classmethod
    def derived(
        cls,
        features: torch.Tensor,
        indices: torch.Tensor,
        spatial_shape: List[int],
        batch_size: int,
        indice_dict: Dict[str, Any],
    ) -> SparseConvTensor:
        """A tensor built from parts already validated (convolution outputs): no checks."""
        out = cls.__new__(cls)
        out.features = features
        out.indices = indices
        out.spatial_shape = list(spatial_shape)
        out.batch_size = batch_size
        out.indice_dict = indice_dict
        return out

    def replace_feature(self, new_features: torch.Tensor) -> SparseConvTensor:
        """Same sites, shape, batch size and indice_dict object, with new_features (N, C')."""
        if not isinstance(new_features, torch.Tensor) or new_features.dim() != 2:
            raise ValueError("new_features: expected a (N, C) tensor")
        if new_features.shape[0] != self.indices.shape[0]:
            raise ValueError(
                f"new_features: expected {self.indices.shape[0]} rows (one per site), "
                f"got {new_features.shape[0]}"
            )
        return SparseConvTensor.derived(
            new_features, self.indices, self.spatial_shape, self.batch_size, self.indice_dict
        )

    @property
    def spatial_size(self) -> int:
        return self.spatial_shape[0] * self.spatial_shape[1] * self.spatial_shape[2]

    def find_indice_pair(self, key: Optional[str]) -> Optional[Any]:
        """The rule book stored under ``key``, or None (as spconv)."""
        if key is None:
            return None
        return self.indice_dict.get(key)

    def dense(self, channels_first: bool = True) -> torch.Tensor:
        """(B, C, D, H, W) (or (B, D, H, W, C)) zero-filled grid; differentiable w.r.t. features."""
        d, h, w = self.spatial_shape
        channels = self.features.shape[1]
        idx = self.indices.long()
        flat = ((idx[:, 0] * d + idx[:, 1]) * h + idx[:, 2]) * w + idx[:, 3]
        grid = self.features.new_zeros(self.batch_size * d * h * w, channels)
        grid = grid.index_copy(0, flat, self.features).view(self.batch_size, d, h, w, channels)
        if not channels_first:
            return grid
        return grid.permute(0, 4, 1, 2, 3).contiguous()

    def __repr__(self) -> str:
        return (
            f"SparseConvTensor(sites={self.indices.shape[0]}, channels={self.features.shape[1]}, "
            f"spatial_shape={self.spatial_shape}, batch_size={self.batch_size}, "
            f"keys={sorted(self.indice_dict)})"
        )
