"""Sparse 3D convolution without spconv: torch gather-GEMM-scatter over numba rule books.

spconv 2.x API and semantics (see conv.py): ``SparseConvTensor``, ``SubMConv3d``,
``SparseConv3d``, ``SparseInverseConv3d``, ``SparseSequential``, ``SparseModule``.
"""

from .conv import (
    SparseConv3d,
    SparseInverseConv3d,
    SparseModule,
    SparseSequential,
    SubMConv3d,
    apply_rulebook,
)
from .rulebook import RuleBook, build_conv_rulebook, build_subm_rulebook, conv_output_shape
from .sparse_tensor import SparseConvTensor

__all__ = [
    "SparseConvTensor",
    "SparseModule",
    "SparseSequential",
    "SubMConv3d",
    "SparseConv3d",
    "SparseInverseConv3d",
    "RuleBook",
    "apply_rulebook",
    "build_subm_rulebook",
    "build_conv_rulebook",
    "conv_output_shape",
]
