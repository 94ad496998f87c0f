"""Sparse 3D convolutions (spconv 2.x semantics and weight layout) as torch gather-GEMM-scatter.

Semantics (cross-correlation, as torch's conv3d):
- ``SparseConv3d``: output site o gets ``sum_k W[:, k] @ x[o * stride - padding + k * dilation]``
  over the kernel offsets whose input site is active; the output sites are every in-bounds o
  whose window holds an active input, sorted by (b, z, y, x); output spatial shape
  ``floor((D + 2p - d (k - 1) - 1) / s) + 1`` per axis.
- ``SubMConv3d``: output sites = the input sites in input order, input
  ``o + (k - (K - 1) // 2) * dilation`` (centred kernel; padding is ignored, stride must be 1).
- ``SparseInverseConv3d(indice_key)``: the transpose of the ``SparseConv3d`` that stored
  ``indice_key``: its pairs swapped, output = that conv's input sites (in their order) and
  spatial shape.
- Parameters: ``weight (out, kD, kH, kW, in)`` (spconv 2.x KRSC) and ``bias (out,)``, so
  OpenPCDet / spconv 2.x state dicts load unchanged.

Compute: the rule book's pairs are grouped by kernel offset; per offset, ``index_select``
gathers the inputs, one GEMM multiplies them by ``W_k.T`` and a scatter-add adds the products
into the outputs (a numba loop on CPU, measured 1.2-2x faster than ``index_add_``, which it
falls back to elsewhere). A SubM's centre offset is a plain GEMM over all sites. The per-offset
buffers are reused across offsets: allocating P x C temporaries (tens of MB) costs more in page
faults than the GEMMs. A custom autograd Function runs the same steps backwards, recomputing
the gathered inputs instead of keeping them (P x in floats per layer).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Any, List, Optional, Sequence, Tuple, Union

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from .rulebook import RuleBook, Triple, build_conv_rulebook, build_subm_rulebook, scatter_add_rows
from .sparse_tensor import SparseConvTensor

IntOr3 = Union[int, Sequence[int]]


def _triple(value: IntOr3, name: str, minimum: int) -> Triple:
    if isinstance(value, int) and not isinstance(value, bool):
        values = (value, value, value)
    else:
        try:
            values = tuple(int(v) for v in value)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{name}: expected an int or 3 ints (D, H, W), got {value!r}") from err
    if len(values) != 3 or min(values) < minimum:
        raise ValueError(f"{name}: expected an int or 3 ints (D, H, W) >= {minimum}, got {value!r}")
    return values


def _scatter_add_(out: torch.Tensor, index: torch.Tensor, src: torch.Tensor) -> None:
    """out (M, C) [index (P,) int64] += src (P, C), in place; numba on CPU, else index_add_."""
    if (
        out.device.type == "cpu"
        and out.dtype in (torch.float32, torch.float64)
        and src.dtype == out.dtype
        and out.is_contiguous()
        and src.is_contiguous()
        and index.is_contiguous()
    ):
        scatter_add_rows(out.numpy(), index.numpy(), src.numpy())
    else:
        out.index_add_(0, index, src)


def _buffers(like: torch.Tensor, groups: List[Tuple[int, int, int]], *widths: int):
    """Scratch (n, w) buffers for the largest group: reused by every offset, so the pass touches
    a few MB instead of allocating (and page-faulting) P x C temporaries."""
    n_max = max(e - s for _, s, e in groups)
    return [like.new_empty(n_max, w) for w in widths]


class _GatherGemmScatter(torch.autograd.Function):
    """out (M, Cout) = [x @ W_c.T] + sum_k scatter(out_idx_k, x[in_idx_k] @ W_k.T) [+ bias]."""

    @staticmethod
    def forward(
        ctx: Any,
        features: torch.Tensor,
        weight: torch.Tensor,
        bias: Optional[torch.Tensor],
        in_idx: torch.Tensor,
        out_idx: torch.Tensor,
        groups: List[Tuple[int, int, int]],
        centre: Optional[int],
        num_out: int,
    ) -> torch.Tensor:
        c_out, c_in = weight.shape[0], weight.shape[-1]
        # (K, in, out): per-offset right-hand sides, contiguous
        w_t = weight.reshape(c_out, -1, c_in).permute(1, 2, 0).contiguous()
        if centre is not None:
            out = features @ w_t[centre]
        else:
            out = features.new_zeros(num_out, c_out)
        if groups:
            g_buf, y_buf = _buffers(features, groups, c_in, c_out)
            for k, s, e in groups:
                g = torch.index_select(features, 0, in_idx[s:e], out=g_buf[: e - s])
                y = torch.mm(g, w_t[k], out=y_buf[: e - s])
                _scatter_add_(out, out_idx[s:e], y)
        if bias is not None:
            out += bias
        ctx.save_for_backward(features, w_t, in_idx, out_idx)
        ctx.groups, ctx.centre = groups, centre
        ctx.weight_shape, ctx.has_bias = weight.shape, bias is not None
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad_out: torch.Tensor):
        features, w_t, in_idx, out_idx = ctx.saved_tensors
        groups, centre = ctx.groups, ctx.centre
        need_x, need_w, need_b = ctx.needs_input_grad[:3]
        grad_out = grad_out.contiguous()
        grad_x = grad_w = grad_b = None
        if need_x:
            if centre is not None:
                grad_x = grad_out @ w_t[centre].t()
            else:
                grad_x = features.new_zeros(features.shape)
        if need_w:
            g_w_t = torch.zeros_like(w_t)
            if centre is not None:
                torch.mm(features.t(), grad_out, out=g_w_t[centre])
        if groups and (need_x or need_w):
            c_in, c_out = w_t.shape[1], w_t.shape[2]
            gy_buf, gx_buf, x_buf = _buffers(features, groups, c_out, c_in, c_in)
            for k, s, e in groups:
                n = e - s
                gy = torch.index_select(grad_out, 0, out_idx[s:e], out=gy_buf[:n])
                if need_x:
                    _scatter_add_(grad_x, in_idx[s:e], torch.mm(gy, w_t[k].t(), out=gx_buf[:n]))
                if need_w:
                    x = torch.index_select(features, 0, in_idx[s:e], out=x_buf[:n])
                    torch.mm(x.t(), gy, out=g_w_t[k])
        if need_w:
            grad_w = g_w_t.permute(2, 0, 1).reshape(ctx.weight_shape)
        if need_b and ctx.has_bias:
            grad_b = grad_out.sum(0)
        return grad_x, grad_w, grad_b, None, None, None, None, None


def apply_rulebook(
    features: torch.Tensor,
    weight: torch.Tensor,
    bias: Optional[torch.Tensor],
    rulebook: RuleBook,
    transpose: bool = False,
) -> torch.Tensor:
    """Features (N, in) through the rule book with weight (out, kD, kH, kW, in) -> (M, out).

    transpose: run the pairs backwards (inverse conv: the conv's outputs are the inputs).
    """
    in_idx, out_idx = rulebook.pairs_on(features.device)
    if transpose:
        in_idx, out_idx, num_out = out_idx, in_idx, rulebook.num_in
    else:
        num_out = rulebook.num_out
    centre = None if transpose else rulebook.centre
    return _GatherGemmScatter.apply(
        features, weight, bias, in_idx, out_idx, rulebook.groups, centre, num_out
    )


def _same_sites(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Whether two (N, 4) index tensors hold the same sites in the same order (cheap if shared)."""
    return a is b or (a.shape == b.shape and bool(torch.equal(a, b.to(a.device))))


class SparseModule(nn.Module):
    """Base class of the modules that take and return a SparseConvTensor (SparseSequential
    passes these the whole tensor, and any other module only its features)."""


class _SparseConv3dBase(SparseModule):
    """Shared parameters, init and checks of the three convolutions."""

    subm = False
    inverse = False

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: IntOr3,
        stride: IntOr3 = 1,
        padding: IntOr3 = 0,
        dilation: IntOr3 = 1,
        bias: bool = True,
        indice_key: Optional[str] = None,
    ) -> None:
        super().__init__()
        for name, value in (("in_channels", in_channels), ("out_channels", out_channels)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected a positive int, got {value!r}")
        if indice_key is not None and not isinstance(indice_key, str):
            raise ValueError(f"indice_key: expected a str or None, got {indice_key!r}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = _triple(kernel_size, "kernel_size", 1)
        self.stride = _triple(stride, "stride", 1)
        self.padding = _triple(padding, "padding", 0)
        self.dilation = _triple(dilation, "dilation", 1)
        if self.subm and self.stride != (1, 1, 1):
            raise ValueError(f"stride: a SubMConv3d must have stride 1, got {stride!r}")
        self.indice_key = indice_key
        self.weight = nn.Parameter(torch.empty(out_channels, *self.kernel_size, in_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # spconv / torch conv init: kaiming_uniform(a=sqrt(5)) and a uniform bias, both with the
        # true fan-in in * kD * kH * kW (torch's fan-in rule assumes the (out, in, k...) layout)
        fan_in = self.in_channels * math.prod(self.kernel_size)
        gain = nn.init.calculate_gain("leaky_relu", math.sqrt(5))
        bound = gain * math.sqrt(3.0 / fan_in)
        with torch.no_grad():
            self.weight.uniform_(-bound, bound)
            if self.bias is not None:
                self.bias.uniform_(-1 / math.sqrt(fan_in), 1 / math.sqrt(fan_in))

    def extra_repr(self) -> str:
        s = f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}"
        if not self.inverse:
            s += f", stride={self.stride}, padding={self.padding}, dilation={self.dilation}"
        if self.bias is None:
            s += ", bias=False"
        if self.indice_key is not None:
            s += f", indice_key={self.indice_key!r}"
        return s

    def _check_input(self, x: SparseConvTensor) -> None:
        if not isinstance(x, SparseConvTensor):
            raise ValueError(
                f"{type(self).__name__}: expected a SparseConvTensor, got {type(x).__name__}"
            )
        if x.features.shape[1] != self.in_channels:
            raise ValueError(
                f"features: {type(self).__name__} expects {self.in_channels} channels, got "
                f"{x.features.shape[1]}"
            )

    def _stored_rulebook(self, x: SparseConvTensor) -> Optional[RuleBook]:
        """The rule book stored under indice_key, checked against this layer and x, or None."""
        rb = x.find_indice_pair(self.indice_key)
        if rb is None:
            return None
        what = "SubMConv3d" if rb.subm else "SparseConv3d"
        if rb.subm != self.subm:
            raise ValueError(
                f"indice_key {self.indice_key!r}: holds the rule book of a {what}, which a "
                f"{type(self).__name__} cannot share"
            )
        same = (
            rb.kernel_size == self.kernel_size
            and rb.dilation == self.dilation
            and (self.subm or (rb.stride == self.stride and rb.padding == self.padding))
        )
        if not same or rb.in_shape != x.spatial_shape or rb.num_in != x.indices.shape[0]:
            raise ValueError(
                f"indice_key {self.indice_key!r}: the stored rule book ({what}, kernel "
                f"{rb.kernel_size}, stride {rb.stride}, padding {rb.padding}, dilation "
                f"{rb.dilation}, {rb.num_in} sites in {rb.in_shape}) does not match this layer "
                f"(kernel {self.kernel_size}, stride {self.stride}, padding {self.padding}, "
                f"dilation {self.dilation}) on its input ({x.indices.shape[0]} sites in "
                f"{x.spatial_shape})"
            )
        if not _same_sites(rb.in_indices, x.indices):
            raise ValueError(
                f"indice_key {self.indice_key!r}: the stored rule book was built on other sites "
                f"(same count {rb.num_in}); tensors sharing an indice_dict must share sites per key"
            )
        return rb


class SubMConv3d(_SparseConv3dBase):
    """Submanifold conv: output sites = input sites (in order); padding is ignored."""

    subm = True

    def forward(self, x: SparseConvTensor) -> SparseConvTensor:
        self._check_input(x)
        rb = self._stored_rulebook(x)
        if rb is None:
            rb = build_subm_rulebook(x.indices, x.spatial_shape, self.kernel_size, self.dilation)
            if self.indice_key is not None:
                x.indice_dict[self.indice_key] = rb
        features = apply_rulebook(x.features, self.weight, self.bias, rb)
        return SparseConvTensor.derived(
            features, x.indices, x.spatial_shape, x.batch_size, x.indice_dict
        )


class SparseConv3d(_SparseConv3dBase):
    """Regular (strided) sparse conv: every output whose window touches an active input."""

    def forward(self, x: SparseConvTensor) -> SparseConvTensor:
        self._check_input(x)
        rb = self._stored_rulebook(x)
        if rb is None:
            rb = build_conv_rulebook(
                x.indices, x.spatial_shape, self.kernel_size, self.stride, self.padding,
                self.dilation,
            )  # fmt: skip
            if self.indice_key is not None:
                x.indice_dict[self.indice_key] = rb
        features = apply_rulebook(x.features, self.weight, self.bias, rb)
        return SparseConvTensor.derived(
            features, rb.out_indices, rb.out_shape, x.batch_size, x.indice_dict
        )


class SparseInverseConv3d(_SparseConv3dBase):
    """Transpose of the SparseConv3d that stored ``indice_key``: back to its input sites."""

    inverse = True

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: IntOr3,
        indice_key: str,
        bias: bool = True,
    ) -> None:
        if not isinstance(indice_key, str):
            raise ValueError(
                f"indice_key: a SparseInverseConv3d needs the key of a SparseConv3d, got "
                f"{indice_key!r}"
            )
        super().__init__(in_channels, out_channels, kernel_size, bias=bias, indice_key=indice_key)

    def forward(self, x: SparseConvTensor) -> SparseConvTensor:
        self._check_input(x)
        rb = x.find_indice_pair(self.indice_key)
        if rb is None:
            raise ValueError(
                f"indice_key {self.indice_key!r}: no rule book under this key (known keys: "
                f"{sorted(x.indice_dict)}); the SparseConv3d with this key must run first"
            )
        if rb.subm:
            raise ValueError(
                f"indice_key {self.indice_key!r}: holds a SubMConv3d rule book; a "
                "SparseInverseConv3d needs the key of a SparseConv3d"
            )
        if rb.kernel_size != self.kernel_size:
            raise ValueError(
                f"kernel_size: {self.kernel_size} differs from the kernel {rb.kernel_size} of the "
                f"SparseConv3d with indice_key {self.indice_key!r}"
            )
        if (
            rb.out_shape != x.spatial_shape
            or rb.num_out != x.indices.shape[0]
            or not _same_sites(rb.out_indices, x.indices)
        ):
            raise ValueError(
                f"indice_key {self.indice_key!r}: the input ({x.indices.shape[0]} sites in "
                f"{x.spatial_shape}) is not at the {rb.num_out} output sites in {rb.out_shape} "
                "of the SparseConv3d with this key"
            )
        features = apply_rulebook(x.features, self.weight, self.bias, rb, transpose=True)
        return SparseConvTensor.derived(
            features, rb.in_indices, rb.in_shape, x.batch_size, x.indice_dict
        )


class SparseSequential(SparseModule, nn.Sequential):
    """nn.Sequential for sparse tensors: SparseModules get the SparseConvTensor, any other module
    (BatchNorm1d, ReLU, Dropout, ...) its ``.features`` (wrapped back with replace_feature).

    Built from modules or one OrderedDict, as nn.Sequential, plus named modules as keyword
    arguments (as spconv's); state-dict keys are "0.weight", ... as spconv's.
    """

    def __init__(
        self, *args: Union[nn.Module, OrderedDict[str, nn.Module]], **kwargs: nn.Module
    ) -> None:
        nn.Sequential.__init__(self, *args)
        for name, module in kwargs.items():
            if name in self._modules:
                raise ValueError(f"SparseSequential: module name {name!r} given twice")
            self.add_module(name, module)

    def forward(self, x: Any) -> Any:
        for module in self:
            if isinstance(module, SparseModule) or not isinstance(x, SparseConvTensor):
                x = module(x)
            else:
                # also on 0 sites: torch's modules accept (0, C) and the channel count stays right
                x = x.replace_feature(module(x.features))
        return x
