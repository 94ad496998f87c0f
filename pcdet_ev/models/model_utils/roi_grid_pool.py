"""RoI grid pooling: dense grid points of RoIs and neighbour pooling of point features at them.

- ``get_dense_grid_points(rois, grid_size)``: the local grid ``(i + 0.5) / G * size - size / 2``,
  ``i in {0..G-1}^3``, in OpenPCDet's order (x index slowest, z fastest).
- ``get_global_grid_points_of_roi(rois, grid_size)``: the grid rotated about z by the heading and
  translated to the RoI centre (Voxel R-CNN / LoGoHead ``get_global_grid_points_of_roi``).
- ``StackSAModuleMSG``: LoGoNet / PointNet++-stack pooling: for each radius, the first
  ``nsample`` neighbours (ball query, ``pcdet_ev.ops.roi_query``), their xyz relative to the grid
  point concatenated with their features, a shared MLP (1x1 conv + BN + ReLU), max (or avg) pool
  over the samples; an empty neighbourhood pools to zeros. Radii are concatenated.
- ``NeighborVoxelSAModuleMSG``: Voxel R-CNN's block (OpenPCDet ``voxel_pool_modules``): a pre-MLP
  (1x1 conv + BN) on the source features, grouped, plus a 1x1 conv + BN of the relative xyz,
  ReLU, pool, then a 1x1 conv + BN + ReLU. Empty neighbourhoods are handled as OpenPCDet (zero
  grouped features and xyz before the position MLP), so OpenPCDet weights give its outputs.
- ``sample_image_features``: project points with K and T_cam_lidar and bilinear-sample a stride-s
  image feature map; zeros behind the camera or outside the image.

Neighbour slots past the hit count repeat the first hit (OpenPCDet's layout), so max/avg pooling
and the BatchNorm statistics match OpenPCDet's. Parameter names and shapes follow OpenPCDet
(``mlps.k.0.weight`` (out, in, 1, 1), ``mlps_in`` / ``mlps_pos`` / ``mlps_out``); the 1x1
convolutions run as matrix products on (rows, C) tensors.
"""

from __future__ import annotations

from typing import List, NamedTuple, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from ...ops.roi_query import ball_query_centroids
from ...ops.segment_max import segment_max
from ...utils.common_utils import rotate_points_along_z

__all__ = [
    "NeighborVoxelSAModuleMSG",
    "PoolPlan",
    "StackSAModuleMSG",
    "apply_pointwise",
    "get_dense_grid_points",
    "get_global_grid_points_of_roi",
    "group_neighbours",
    "sample_image_features",
]

POOL_METHODS = ("max_pool", "avg_pool")


def get_dense_grid_points(rois: torch.Tensor, grid_size: int) -> torch.Tensor:
    """Local grid points (N, G^3, 3) of rois (N, 7 + C): ``(i + 0.5) / G * size - size / 2``."""
    g = int(grid_size)
    ar = torch.arange(g, device=rois.device, dtype=rois.dtype)
    ix, iy, iz = torch.meshgrid(ar, ar, ar, indexing="ij")  # x slowest, z fastest (as nonzero())
    dense_idx = torch.stack((ix, iy, iz), dim=-1).reshape(1, g**3, 3)
    size = rois[:, None, 3:6]
    return (dense_idx + 0.5) / g * size - size / 2


def get_global_grid_points_of_roi(
    rois: torch.Tensor, grid_size: int
) -> Tuple[torch.Tensor, torch.Tensor]:
    """rois (N, 7 + C) -> (global (N, G^3, 3), local (N, G^3, 3)) grid points."""
    local = get_dense_grid_points(rois, grid_size)
    if rois.shape[0] == 0:
        return local.clone(), local
    glob = rotate_points_along_z(local, rois[:, 6]) + rois[:, None, 0:3]
    return glob, local


def group_neighbours(
    query_xyz: torch.Tensor,
    query_batch: torch.Tensor,
    src_xyz: torch.Tensor,
    src_batch: torch.Tensor,
    radius: float,
    nsample: int,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Ball query in OpenPCDet's layout: idx (P, nsample) int32 with the slots after the hits
    filled with the first hit and rows without hits pointing at row M (the zero row that
    ``_with_zero_row`` appends to a source table), empty (P,) bool."""
    idx, count = ball_query_centroids(
        query_xyz.detach(), query_batch, src_xyz.detach(), src_batch, radius, nsample, True
    )
    idx = idx.to(query_xyz.device)
    idx.masked_fill_(idx < 0, src_xyz.shape[0])
    return idx, count.to(query_xyz.device) == 0


def _with_zero_row(table: torch.Tensor) -> torch.Tensor:
    """(M, C) -> (M + 1, C): empty neighbourhoods gather zeros (OpenPCDet zeroes their inputs)."""
    return torch.cat((table, table.new_zeros(1, table.shape[1])), dim=0)


def _gather_rows(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """values (M, C) at idx (P, nsample) int -> (P, nsample, C) (index_select takes int32)."""
    return values.index_select(0, idx.reshape(-1)).view(idx.shape[0], idx.shape[1], -1)


def _bn_affine(bn: nn.Module) -> Tuple[torch.Tensor, torch.Tensor]:
    """(scale, shift) of an eval-mode BatchNorm: bn(x) = x * scale + shift."""
    scale = torch.rsqrt(bn.running_var + bn.eps)
    if bn.weight is not None:
        scale = scale * bn.weight
    shift = -bn.running_mean * scale
    if bn.bias is not None:
        shift = shift + bn.bias
    return scale, shift


def _foldable(bn: nn.Module) -> bool:
    return (
        isinstance(bn, (nn.BatchNorm1d, nn.BatchNorm2d))
        and not bn.training
        and bn.running_mean is not None
    )


def apply_pointwise(layers: nn.Module, x: torch.Tensor, owned: bool = False) -> torch.Tensor:
    """Runs a stack of 1x1 Conv1d/Conv2d, BatchNorm1d/2d, ReLU, Dropout on rows x (N, C).

    A 1x1 convolution over (1, C, N[, 1]) is a matrix product over rows; BatchNorm2d over a
    (N, C, 1, 1) view has the same statistics as over (1, C, N, nsample). In eval mode a
    BatchNorm right after a convolution is folded into its weights (one pass fewer). Without
    autograd, ReLU runs in place on tensors made here (or on x when the caller `owned` it); with
    autograd it does not: in place on a view costs a full copy in backward (CopySlices)."""
    layers = list(layers)
    owned = owned and not torch.is_grad_enabled()
    i = 0
    while i < len(layers):
        layer = layers[i]
        if isinstance(layer, (nn.Conv1d, nn.Conv2d)):
            weight, bias = layer.weight.flatten(1), layer.bias
            if i + 1 < len(layers) and _foldable(layers[i + 1]):
                scale, shift = _bn_affine(layers[i + 1])
                weight = weight * scale[:, None]
                bias = shift if bias is None else bias * scale + shift
                i += 1
            x = F.linear(x, weight, bias)
            owned = not torch.is_grad_enabled()
        elif isinstance(layer, nn.BatchNorm2d):
            x = layer(x[:, :, None, None]).flatten(1)
            owned = not torch.is_grad_enabled()
        elif isinstance(layer, nn.ReLU):
            x = F.relu(x, inplace=owned)
        else:
            x = layer(x)
            owned = not torch.is_grad_enabled()
        i += 1
    return x


def _pool(x: torch.Tensor, method: str) -> torch.Tensor:
    """(P, nsample, C) -> (P, C)."""
    if method != "max_pool":
        return x.mean(dim=1)
    # Ties (the first hit repeated in the padding slots) share one source row, so where the
    # gradient of a tie goes changes nothing downstream: without autograd amax (no indices);
    # with it max, whose backward is one scatter (amax's re-finds the ties: ~3x slower).
    return x.max(dim=1).values if torch.is_grad_enabled() else x.amax(dim=1)


def _hit_pairs(idx: torch.Tensor, empty: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """The (query, hit) pairs of a ball query idx (P, nsample), empty (P,) in OpenPCDet's layout
    (the slots after a ball's hits repeat its first hit): (query (N,), source row (N,)) long, in
    query order."""
    hit = torch.ones_like(idx, dtype=torch.bool)
    hit[:, 1:] = idx[:, 1:] != idx[:, :1]
    hit &= ~empty[:, None]
    query, slot = torch.nonzero(hit, as_tuple=True)
    return query, idx[query, slot].long()


def _max_pool_hits(
    rest: Sequence[nn.Module],
    table: torch.Tensor,
    per_query: Optional[torch.Tensor],
    idx: torch.Tensor,
    empty: torch.Tensor,
) -> torch.Tensor:
    """Max pooling over the real hits of each ball only: the slots after a ball's hits repeat
    its first hit (identical rows, so the same maximum) and empty balls pool to zeros, so the
    MLP runs on the (query, hit) pairs alone (about half the rows of the padded layout).
    table (M, C) first-layer source terms, per_query (P, C) / (C,) / None, idx (P, nsample),
    empty (P,) -> (P, C_out)."""
    p = idx.shape[0]
    query, src = _hit_pairs(idx, empty)
    h = table.index_select(0, src)
    if per_query is not None:
        h = h - (per_query.index_select(0, query) if per_query.dim() == 2 else per_query)
    out = apply_pointwise(rest, h, owned=True)
    pooled = out.new_zeros(p, out.shape[1])
    if query.numel() == 0:
        return pooled
    return pooled.scatter_reduce(
        0, query[:, None].expand(-1, out.shape[1]), out, "amax", include_self=False
    )


def _check_msg(radii: Sequence[float], nsamples: Sequence[int], mlps: Sequence, method: str):
    if not (len(radii) == len(nsamples) == len(mlps)) or len(radii) == 0:
        raise ValueError(
            f"radii, nsamples and mlps: expected the same non-zero length, got {len(radii)}, "
            f"{len(nsamples)}, {len(mlps)}"
        )
    if method not in POOL_METHODS:
        raise ValueError(f"pool_method: expected one of {POOL_METHODS}, got {method!r}")


class StackSAModuleMSG(nn.Module):
    """Multi-radius ball-query pooling of point features at query points (LoGoNet / PointNet++).

    in_channels: C of the source features; mlps: per radius, the output widths (the input width
    ``C + 3`` is prepended, as OpenPCDet's ``mlps[k] = [C] + MLPS[k]`` plus use_xyz).
    ``out_channels = sum(mlps[k][-1])``.
    """

    def __init__(
        self,
        *,
        in_channels: int,
        radii: Sequence[float],
        nsamples: Sequence[int],
        mlps: Sequence[Sequence[int]],
        pool_method: str = "max_pool",
        use_xyz: bool = True,
    ) -> None:
        super().__init__()
        _check_msg(radii, nsamples, mlps, pool_method)
        self.radii = [float(r) for r in radii]
        self.nsamples = [int(n) for n in nsamples]
        self.pool_method = pool_method
        self.use_xyz = bool(use_xyz)
        self.mlps = nn.ModuleList()
        for spec in mlps:
            layers: List[nn.Module] = []
            pre = int(in_channels) + (3 if self.use_xyz else 0)
            for width in spec:
                layers += [
                    nn.Conv2d(pre, int(width), kernel_size=1, bias=False),
                    nn.BatchNorm2d(int(width)),
                    nn.ReLU(),
                ]
                pre = int(width)
            self.mlps.append(nn.Sequential(*layers))
        self.out_channels = sum(int(spec[-1]) for spec in mlps)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1.0)
                nn.init.constant_(m.bias, 0.0)

    def group(
        self,
        query_xyz: torch.Tensor,
        query_batch: torch.Tensor,
        src_xyz: torch.Tensor,
        src_batch: torch.Tensor,
    ) -> List[Tuple[torch.Tensor, torch.Tensor]]:
        """Per radius, the ball query (idx (P, nsample) int32, empty (P,) bool) of
        ``group_neighbours``: what ``forward(groups=...)`` reuses for new source features."""
        return [
            group_neighbours(query_xyz, query_batch, src_xyz, src_batch, radius, nsample)
            for radius, nsample in zip(self.radii, self.nsamples)
        ]

    def forward(
        self,
        query_xyz: torch.Tensor,
        query_batch: torch.Tensor,
        src_xyz: torch.Tensor,
        src_batch: torch.Tensor,
        src_features: torch.Tensor,
        groups: Optional[Sequence[Tuple[torch.Tensor, torch.Tensor]]] = None,
    ) -> torch.Tensor:
        """query_xyz (P, 3), query_batch (P,) long, src_xyz (M, 3), src_batch (M,) long,
        src_features (M, C) -> pooled (P, out_channels). `groups`: the ``group`` of these
        points, when the caller already has it (the same points with other features)."""
        p = query_xyz.shape[0]
        if p == 0:
            return src_features.new_zeros(0, self.out_channels)
        if groups is None:
            groups = self.group(query_xyz, query_batch, src_xyz, src_batch)
        # Coordinates relative to the mean query: the products below subtract large W s and W q,
        # which in float32 would otherwise lose precision at 75 m.
        centre = query_xyz.detach().mean(dim=0, keepdim=True)
        src_rel = (src_xyz - centre).to(src_features.dtype)
        query_rel = (query_xyz - centre).to(src_features.dtype)
        outputs = []
        for (idx, empty), nsample, mlp in zip(groups, self.nsamples, self.mlps):
            keep = (~empty).to(src_features.dtype)[:, None]
            # The first 1x1 conv of [rel_xyz, features] (OpenPCDet's channel order) is linear, so
            # it is evaluated once per source row and once per query, then gathered:
            # W [s - q; f] = (W_x s + W_f f)[idx] - W_x q. An eval-mode BN after it folds in.
            w = mlp[0].weight.flatten(1)
            table = F.linear(src_features, w[:, 3:] if self.use_xyz else w)
            per_query = None
            if self.use_xyz:
                table = table + F.linear(src_rel, w[:, :3])
                per_query = F.linear(query_rel, w[:, :3])
            rest = list(mlp)[1:]
            if _foldable(rest[0]):
                # (Empty balls then get W_x q terms instead of BN(0); their pooled output is
                # zeroed below and eval mode has no batch statistics, so nothing sees them.)
                scale, shift = _bn_affine(rest[0])
                table = table * scale
                per_query = -shift if per_query is None else per_query * scale - shift
                rest = rest[1:]
            elif per_query is not None:
                per_query = per_query * keep  # empty balls: zero inputs, zero conv output
            # With BN in training mode the padded rows enter its batch statistics (OpenPCDet's
            # training semantics), so only then the padded layout runs.
            batch_stats = any(isinstance(m, nn.modules.batchnorm._BatchNorm) and m.training
                              for m in rest)  # fmt: skip
            if self.pool_method == "max_pool" and not batch_stats:
                outputs.append(_max_pool_hits(rest, table, per_query, idx, empty))
                continue
            h = _gather_rows(_with_zero_row(table), idx)
            if per_query is not None:
                # In place only without autograd (on a view it would cost a copy in backward).
                if torch.is_grad_enabled():
                    h = h - per_query[:, None, :]
                else:
                    h.sub_(per_query[:, None, :])
            out = apply_pointwise(rest, h.reshape(p * nsample, -1), owned=True)
            out = out.view(p, nsample, -1)
            outputs.append(_pool(out, self.pool_method) * keep)
        return torch.cat(outputs, dim=-1)

    def plan(
        self,
        query_xyz: torch.Tensor,
        query_batch: torch.Tensor,
        src_xyz: torch.Tensor,
        src_batch: torch.Tensor,
        groups: Optional[Sequence[Tuple[torch.Tensor, torch.Tensor]]] = None,
    ) -> Optional[PoolPlan]:
        """The pooling of these points (as ``forward``'s arguments) for many source features:
        the hits, the relative-xyz terms and the folded BatchNorm once, so that
        ``forward_planned(plan, f)`` equals ``forward(..., f)`` at the cost of one gather and
        the MLP per call (a blind-time step pools new event features at the same points).
        None where that does not hold (autograd, training BatchNorm, avg pool, no xyz)."""
        first = [list(mlp)[1] if len(mlp) > 1 else None for mlp in self.mlps]
        if (
            torch.is_grad_enabled()
            or self.training
            or self.pool_method != "max_pool"
            or not self.use_xyz
            or not all(bn is not None and _foldable(bn) for bn in first)
        ):
            return None
        if groups is None:
            groups = self.group(query_xyz, query_batch, src_xyz, src_batch)
        centre = query_xyz.mean(dim=0, keepdim=True)  # as forward: float32 precision at 75 m
        src_rel, query_rel = src_xyz - centre, query_xyz - centre
        plan = PoolPlan(query_xyz.shape[0], [], [], [], [], [])
        for (idx, empty), mlp, bn in zip(groups, self.mlps, first):
            w = mlp[0].weight.flatten(1)
            scale, shift = _bn_affine(bn)
            query, src = _hit_pairs(idx, empty)
            src_term = F.linear(src_rel.to(w.dtype), w[:, :3]) * scale
            query_term = F.linear(query_rel.to(w.dtype), w[:, :3]) * scale - shift
            counts = torch.bincount(query, minlength=query_xyz.shape[0])  # nonzero: query order
            plan.src.append(src)
            plan.starts.append(torch.cat((counts.new_zeros(1), torch.cumsum(counts, 0))))
            plan.const.append(src_term.index_select(0, src) - query_term.index_select(0, query))
            plan.weight.append(w[:, 3:] * scale[:, None])
            plan.rest.append(list(mlp)[2:])
        return plan

    def forward_planned(
        self, plan: PoolPlan, src_features: torch.Tensor, out: Optional[torch.Tensor] = None
    ) -> torch.Tensor:
        """pooled (P, out_channels) of src_features (M, C) at the points of ``plan``, written
        into `out` (a (P, out_channels) view, e.g. columns of a wider buffer; every element is
        written) if given."""
        if out is None:
            out = src_features.new_empty(plan.num_queries, self.out_channels)
        start = 0
        for src, starts, const, weight, rest in zip(plan.src, plan.starts, plan.const, plan.weight,
                                                    plan.rest):  # fmt: skip
            table = F.linear(src_features, weight.to(src_features.dtype))
            h = apply_pointwise(rest, table.index_select(0, src).add_(const), owned=True)
            out[:, start : start + h.shape[1]] = segment_max(h, starts)  # empty balls: zeros
            start += h.shape[1]
        return out


class PoolPlan(NamedTuple):
    """StackSAModuleMSG's pooling of fixed query and source points, everything but the source
    features worked out once (``StackSAModuleMSG.plan``): per radius, the (query, hit) pairs
    src (N,) long, their constant first-layer term const (N, C1), the source features'
    first-layer weight (C1, C) and the layers after it; the pairs are in query order, query
    p's from starts[p] to starts[p + 1] ((P + 1,) long)."""

    num_queries: int
    src: List[torch.Tensor]
    starts: List[torch.Tensor]
    const: List[torch.Tensor]
    weight: List[torch.Tensor]
    rest: List[List[nn.Module]]


class NeighborVoxelSAModuleMSG(nn.Module):
    """Voxel R-CNN's multi-radius pooling block; mlps[k] = [c1, c2] (OpenPCDet MLPS entries)."""

    def __init__(
        self,
        *,
        in_channels: int,
        radii: Sequence[float],
        nsamples: Sequence[int],
        mlps: Sequence[Sequence[int]],
        pool_method: str = "max_pool",
    ) -> None:
        super().__init__()
        _check_msg(radii, nsamples, mlps, pool_method)
        for spec in mlps:
            if len(spec) != 2:
                raise ValueError(f"mlps: each entry must be [c1, c2] for this block, got {spec}")
        self.radii = [float(r) for r in radii]
        self.nsamples = [int(n) for n in nsamples]
        self.pool_method = pool_method
        self.mlps_in = nn.ModuleList()
        self.mlps_pos = nn.ModuleList()
        self.mlps_out = nn.ModuleList()
        for c1, c2 in mlps:
            c1, c2 = int(c1), int(c2)
            self.mlps_in.append(
                nn.Sequential(nn.Conv1d(int(in_channels), c1, 1, bias=False), nn.BatchNorm1d(c1))
            )
            self.mlps_pos.append(nn.Sequential(nn.Conv2d(3, c1, 1, bias=False), nn.BatchNorm2d(c1)))
            self.mlps_out.append(
                nn.Sequential(nn.Conv1d(c1, c2, 1, bias=False), nn.BatchNorm1d(c2), nn.ReLU())
            )
        self.out_channels = sum(int(spec[-1]) for spec in mlps)
        for m in self.modules():
            if isinstance(m, (nn.Conv1d, nn.Conv2d)):
                nn.init.kaiming_normal_(m.weight)
            elif isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
                nn.init.constant_(m.weight, 1.0)
                nn.init.constant_(m.bias, 0.0)

    def forward(
        self,
        query_xyz: torch.Tensor,
        query_batch: torch.Tensor,
        src_xyz: torch.Tensor,
        src_batch: torch.Tensor,
        src_features: torch.Tensor,
    ) -> torch.Tensor:
        """Same arguments and result shape as StackSAModuleMSG.forward."""
        p = query_xyz.shape[0]
        if p == 0:
            return src_features.new_zeros(0, self.out_channels)
        centre = query_xyz.detach().mean(dim=0, keepdim=True)
        src_rel = (src_xyz - centre).to(src_features.dtype)
        query_rel = (query_xyz - centre).to(src_features.dtype)
        outputs = []
        for k, (radius, nsample) in enumerate(zip(self.radii, self.nsamples)):
            feats_in = apply_pointwise(self.mlps_in[k], src_features)
            idx, empty = group_neighbours(
                query_xyz, query_batch, src_xyz, src_batch, radius, nsample
            )
            keep = (~empty).to(src_features.dtype)[:, None]
            grouped = _gather_rows(_with_zero_row(feats_in), idx)
            # Position term BN(W (s - q)), W s per source row and W q per query (linear); empty
            # balls have zero relative xyz (OpenPCDet), i.e. BN(0).
            w_pos = self.mlps_pos[k][0].weight.flatten(1)
            pos = _gather_rows(_with_zero_row(F.linear(src_rel, w_pos)), idx)
            pos = pos - (F.linear(query_rel, w_pos) * keep)[:, None, :]
            pos = apply_pointwise(self.mlps_pos[k][1:], pos.reshape(p * nsample, -1))
            out = F.relu(grouped + pos.view(p, nsample, -1))
            outputs.append(apply_pointwise(self.mlps_out[k], _pool(out, self.pool_method)))
        return torch.cat(outputs, dim=-1)


def sample_image_features(
    points: torch.Tensor,
    image_features: torch.Tensor,
    stride: float,
    calib_K: torch.Tensor,
    T_cam_lidar: torch.Tensor,
    image_shape: torch.Tensor,
    min_depth: float = 1e-3,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Bilinear image features at projected LiDAR points.

    points (B, N, 3) LiDAR frame; image_features (B, C, Hf, Wf) at `stride` pixels per cell;
    calib_K (B, 3, 3); T_cam_lidar (B, 4, 4) (homogeneous LiDAR -> camera, OpenCV axes);
    image_shape (B, 2) (H, W) pixels. Returns features (B, N, C) and valid (B, N) bool: depth
    > min_depth and the pixel inside [0, W) x [0, H) (``Calibration.in_image``); invalid points
    get zeros. Pixel (u, v) is continuous with pixel centres at +0.5 (the synthetic camera's
    convention), so the feature coordinate is ``u / stride`` and ``F.grid_sample`` runs with
    ``align_corners=False`` and ``x = 2 u / (stride W_f) - 1``.
    """
    b, n = points.shape[0], points.shape[1]
    dtype = image_features.dtype
    pts = points.to(dtype)
    T = T_cam_lidar.to(device=pts.device, dtype=dtype)
    K = calib_K.to(device=pts.device, dtype=dtype)
    cam = torch.matmul(pts, T[:, :3, :3].transpose(1, 2)) + T[:, None, :3, 3]
    depth = cam[..., 2]
    uvw = torch.matmul(cam, K.transpose(1, 2))
    safe_depth = torch.where(depth > min_depth, depth, torch.ones_like(depth))
    u = uvw[..., 0] / safe_depth
    v = uvw[..., 1] / safe_depth
    shape = image_shape.to(device=pts.device, dtype=dtype)
    h, w = shape[:, 0:1], shape[:, 1:2]
    valid = (depth > min_depth) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    hf, wf = image_features.shape[2], image_features.shape[3]
    gx = 2.0 * u / (float(stride) * wf) - 1.0
    gy = 2.0 * v / (float(stride) * hf) - 1.0
    grid = torch.stack((gx, gy), dim=-1)
    grid = torch.where(valid[..., None], grid, torch.zeros_like(grid)).view(b, n, 1, 2)
    if n == 0:
        return image_features.new_zeros(b, 0, image_features.shape[1]), valid
    sampled = F.grid_sample(
        image_features, grid.detach(), mode="bilinear", padding_mode="zeros", align_corners=False
    )  # (B, C, N, 1)
    sampled = sampled[..., 0].transpose(1, 2)
    return sampled * valid[..., None].to(dtype), valid
