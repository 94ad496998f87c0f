"""Sparse 3D convolution vs dense torch conv3d / conv_transpose3d on small random grids.

References: the dense conv of ``.dense()`` evaluated at the active sites (values, gradients),
the dense conv of the occupancy grid (output sites), and a plain-Python rule book (pairs).
"""

from __future__ import annotations

import importlib.util
import math
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from pcdet_ev.ops import sparse
from pcdet_ev.ops.sparse import (
    SparseConv3d,
    SparseConvTensor,
    SparseInverseConv3d,
    SparseModule,
    SparseSequential,
    SubMConv3d,
)
from pcdet_ev.ops.sparse import conv as conv_module

SHAPE = [7, 9, 11]

# (kernel_size, stride, padding, dilation): OpenPCDet's three downsampling convs first
STRIDED = [
    (3, 2, 1, 1),
    (3, 2, (0, 1, 1), 1),
    ((3, 1, 1), (2, 1, 1), 0, 1),
    (2, 2, 0, 1),
    (3, 1, 1, 2),
    (3, (1, 2, 3), (1, 0, 2), (1, 2, 1)),
    (1, 1, 0, 1),
]


def _triple(v):
    return tuple(v) if isinstance(v, tuple) else (v, v, v)


def random_indices(rng, shape, batch_size, n, only_batch=None) -> torch.Tensor:
    """(n, 4) int32 unique random sites [b, z, y, x] (all in sample only_batch if given)."""
    vol = int(np.prod(shape))
    if only_batch is None:
        flat = rng.choice(batch_size * vol, n, replace=False)
    else:
        flat = rng.choice(vol, n, replace=False) + only_batch * vol
    b, rest = np.divmod(flat, vol)
    z, rest = np.divmod(rest, shape[1] * shape[2])
    y, x = np.divmod(rest, shape[2])
    return torch.from_numpy(np.stack([b, z, y, x], 1).astype(np.int32))


def random_tensor(seed=0, n=150, channels=3, dtype=torch.float64, batch_size=2, only_batch=None):
    rng = np.random.default_rng(seed)
    idx = random_indices(rng, SHAPE, batch_size, n, only_batch)
    gen = torch.Generator().manual_seed(seed)
    feats = torch.randn(n, channels, generator=gen, dtype=dtype)
    return SparseConvTensor(feats, idx, SHAPE, batch_size)


def at_sites(dense: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
    """(N, C) rows of a (B, C, D, H, W) grid at indices (N, 4)."""
    i = indices.long()
    return dense[i[:, 0], :, i[:, 1], i[:, 2], i[:, 3]]


def dense_weight(module) -> torch.Tensor:
    return module.weight.permute(0, 4, 1, 2, 3)  # (out, kD, kH, kW, in) -> (out, in, k...)


def subm_reference(x: SparseConvTensor, module) -> torch.Tensor:
    """Dense conv3d with padding (K - 1) // 2 * d (padded at the high end for even K)."""
    k, d = module.kernel_size, module.dilation
    pad = [(kk - 1) // 2 * dd for kk, dd in zip(k, d)]
    extra = [(kk - 1) * dd - 2 * p for kk, dd, p in zip(k, d, pad)]
    grid = F.pad(x.dense(), (0, extra[2], 0, extra[1], 0, extra[0]))
    out = F.conv3d(grid, dense_weight(module), module.bias, padding=pad, dilation=d)
    return at_sites(out, x.indices)


def keys_of(indices: torch.Tensor, shape) -> torch.Tensor:
    i = indices.long()
    return ((i[:, 0] * shape[0] + i[:, 1]) * shape[1] + i[:, 2]) * shape[2] + i[:, 3]


# --------------------------------------------------------------------------- forward values


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize(
    "kernel_size,dilation", [(3, 1), ((3, 1, 1), 1), (5, 1), (3, 2), (2, 1), ((1, 3, 2), (1, 1, 2))]
)
def test_subm_equals_dense_conv_at_sites(kernel_size, dilation, dtype):
    x = random_tensor(seed=1, dtype=dtype)
    conv = SubMConv3d(3, 4, kernel_size, padding=7, dilation=dilation).to(dtype)  # padding ignored
    y = conv(x)
    assert torch.equal(y.indices, x.indices) and y.spatial_shape == SHAPE
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(y.features, subm_reference(x, conv), atol=tol, rtol=tol)


@pytest.mark.parametrize("kernel_size,stride,padding,dilation", STRIDED)
def test_sparse_conv_sites_and_values_equal_dense_conv(kernel_size, stride, padding, dilation):
    x = random_tensor(seed=2, n=60)
    conv = SparseConv3d(3, 5, kernel_size, stride, padding, dilation, bias=True)
    conv = conv.double()
    y = conv(x)
    ks = _triple(kernel_size)
    ref = F.conv3d(x.dense(), dense_weight(conv), conv.bias, stride, padding, dilation)
    occupancy = (x.dense().abs().sum(1, keepdim=True) > 0).double()
    ones = torch.ones(1, 1, *ks, dtype=torch.float64)
    support = F.conv3d(occupancy, ones, None, stride, padding, dilation)[:, 0] > 0
    assert y.spatial_shape == list(ref.shape[2:])
    # output sites = the dense conv's support, sorted by (b, z, y, x)
    expected = support.nonzero().tolist()
    assert y.indices.long().tolist() == expected
    torch.testing.assert_close(y.features, at_sites(ref, y.indices), atol=1e-12, rtol=1e-12)


def test_openpcdet_waymo_output_shapes():
    x = SparseConvTensor(
        torch.zeros(1, 1), torch.tensor([[0, 40, 1503, 1503]]).int(), [41, 1504, 1504], 1
    )
    shapes = []
    for k, s, p in [(3, 2, 1), (3, 2, 1), (3, 2, (0, 1, 1)), ((3, 1, 1), (2, 1, 1), 0)]:
        x = SparseConv3d(1, 1, k, s, p, bias=False)(x)
        shapes.append(x.spatial_shape)
    assert shapes == [[21, 752, 752], [11, 376, 376], [5, 188, 188], [2, 188, 188]]


def test_sparse_conv_output_independent_of_input_order():
    x = random_tensor(seed=3, n=80)
    perm = torch.from_numpy(np.random.default_rng(0).permutation(80))
    xp = SparseConvTensor(x.features[perm], x.indices[perm], SHAPE, 2)
    conv = SparseConv3d(3, 4, 3, 2, 1).double()
    a, b = conv(x), conv(xp)
    assert torch.equal(a.indices, b.indices)
    torch.testing.assert_close(a.features, b.features, atol=1e-12, rtol=0)


def inverse_reference(y: SparseConvTensor, inv, conv, x: SparseConvTensor) -> torch.Tensor:
    """conv_transpose3d of y.dense() grown back to the input shape, at x's sites."""
    k, s, p, d = conv.kernel_size, conv.stride, conv.padding, conv.dilation
    natural = [
        (o - 1) * ss - 2 * pp + dd * (kk - 1) + 1
        for o, ss, pp, dd, kk in zip(y.spatial_shape, s, p, d, k)
    ]
    out_pad = [n - m for n, m in zip(SHAPE, natural)]
    assert all(0 <= op < max(ss, dd) for op, ss, dd in zip(out_pad, s, d))
    weight = inv.weight.permute(4, 0, 1, 2, 3)  # (out, k, in) -> (in, out, k): conv_transpose
    ref = F.conv_transpose3d(y.dense(), weight, inv.bias, s, p, out_pad, 1, d)
    return at_sites(ref, x.indices)


@pytest.mark.parametrize("kernel_size,stride,padding,dilation", STRIDED[:5])
def test_inverse_conv_restores_sites_and_equals_transposed_conv(
    kernel_size, stride, padding, dilation
):
    x = random_tensor(seed=4, n=70)
    conv = SparseConv3d(3, 5, kernel_size, stride, padding, dilation, indice_key="down").double()
    inv = SparseInverseConv3d(5, 2, kernel_size, indice_key="down").double()
    y = conv(x)
    z = inv(y)
    assert torch.equal(z.indices, x.indices) and z.spatial_shape == SHAPE
    assert z.indice_dict is x.indice_dict
    torch.testing.assert_close(z.features, inverse_reference(y, inv, conv, x), atol=1e-12, rtol=0)


# --------------------------------------------------------------------------- gradients


def _grads(loss_fn, *tensors):
    for t in tensors:
        t.grad = None
    loss_fn().backward()
    return [t.grad.clone() for t in tensors]


@pytest.mark.parametrize("kind", ["subm", "conv", "inverse"])
def test_gradients_equal_dense_autograd(kind):
    x = random_tensor(seed=5, n=90, channels=3)
    feats = x.features.clone().requires_grad_()
    conv = SparseConv3d(3, 4, 3, 2, (0, 1, 1), indice_key="k").double()
    subm = SubMConv3d(3, 4, 3, dilation=(1, 2, 1)).double()
    inv = SparseInverseConv3d(4, 3, 3, indice_key="k").double()
    gen = torch.Generator().manual_seed(0)

    def run_sparse():
        xs = SparseConvTensor(feats, x.indices, SHAPE, 2)
        if kind == "subm":
            return subm(xs).features
        y = conv(xs)
        return y.features if kind == "conv" else inv(y).features

    def run_dense():
        xs = SparseConvTensor(feats, x.indices, SHAPE, 2)
        if kind == "subm":
            return subm_reference(xs, subm)
        ref = F.conv3d(xs.dense(), dense_weight(conv), conv.bias, conv.stride, conv.padding)
        y = conv(SparseConvTensor(x.features, x.indices, SHAPE, 2))  # the sites only
        if kind == "conv":
            return at_sites(ref, y.indices)
        y = y.replace_feature(at_sites(ref, y.indices))
        return inverse_reference(y, inv, conv, xs)

    module = subm if kind == "subm" else conv
    params = [feats, module.weight, module.bias] + (
        [inv.weight, inv.bias] if kind == "inverse" else []
    )
    weights = torch.randn(run_sparse().shape, generator=gen, dtype=torch.float64)
    got = _grads(lambda: (run_sparse() * weights).sum(), *params)
    want = _grads(lambda: (run_dense() * weights).sum(), *params)
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, atol=1e-8, rtol=1e-8)
    assert got[0].abs().sum() > 0 and got[1].abs().sum() > 0


@pytest.mark.parametrize("transpose", [False, True])
def test_gradcheck_gather_gemm_scatter(transpose):
    x = random_tensor(seed=6, n=25, channels=2)
    rb = sparse.build_conv_rulebook(x.indices, SHAPE, (3, 3, 3), (2, 2, 2), (1, 1, 1), (1, 1, 1))
    gen = torch.Generator().manual_seed(1)
    rows = rb.num_out if transpose else rb.num_in
    feats = torch.randn(rows, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(3, 3, 3, 3, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(3, generator=gen, dtype=torch.float64, requires_grad=True)

    def fn(f, w, b):
        return sparse.apply_rulebook(f, w, b, rb, transpose=transpose)

    assert torch.autograd.gradcheck(fn, (feats, weight, bias), eps=1e-6, atol=1e-7)


# --------------------------------------------------------------------------- rule books


def python_rulebook(indices, shape, kernel_size, stride, padding, dilation, subm):
    """{offset: set((in_row, out_site))} by plain loops over sites and offsets."""
    sites = {tuple(r): i for i, r in enumerate(indices.tolist())}
    pairs = {}
    ks = kernel_size
    for i, (b, z, y, x) in enumerate(indices.tolist()):
        for kd in range(ks[0]):
            for kh in range(ks[1]):
                for kw in range(ks[2]):
                    k = (kd * ks[1] + kh) * ks[2] + kw
                    kk = (kd, kh, kw)
                    c = (z, y, x)
                    if subm:
                        # input i feeds output o with o + (k - (K-1)//2) * d == i
                        o = tuple(c[a] - (kk[a] - (ks[a] - 1) // 2) * dilation[a] for a in range(3))
                        if (b,) + o in sites:
                            pairs.setdefault(k, set()).add((i, (b,) + o))
                        continue
                    t = [c[a] + padding[a] - kk[a] * dilation[a] for a in range(3)]
                    if any(v < 0 or v % stride[a] for a, v in enumerate(t)):
                        continue
                    o = tuple(v // stride[a] for a, v in enumerate(t))
                    out_shape = [
                        (shape[a] + 2 * padding[a] - dilation[a] * (ks[a] - 1) - 1) // stride[a] + 1
                        for a in range(3)
                    ]
                    if all(o[a] < out_shape[a] for a in range(3)):
                        pairs.setdefault(k, set()).add((i, (b,) + o))
    return pairs


@pytest.mark.parametrize(
    "kernel_size,stride,padding,dilation,subm",
    [((3, 3, 3), (1, 1, 1), (1, 1, 1), (1, 1, 1), True),
     ((2, 3, 4), (1, 1, 1), (0, 0, 0), (2, 1, 1), True),
     ((3, 3, 3), (2, 2, 2), (1, 1, 1), (1, 1, 1), False),
     ((3, 2, 3), (1, 2, 3), (2, 0, 1), (1, 1, 2), False)],
)  # fmt: skip
def test_rulebook_pairs_equal_python_reference(kernel_size, stride, padding, dilation, subm):
    x = random_tensor(seed=7, n=120)
    if subm:
        rb = sparse.build_subm_rulebook(x.indices, SHAPE, kernel_size, dilation)
        out_sites = x.indices
    else:
        rb = sparse.build_conv_rulebook(x.indices, SHAPE, kernel_size, stride, padding, dilation)
        out_sites = rb.out_indices
    got = {}
    for k, s, e in rb.groups:
        outs = out_sites[rb.out_idx[s:e]].tolist()
        got[k] = {(i, tuple(o)) for i, o in zip(rb.in_idx[s:e].tolist(), outs)}
        assert len(got[k]) == e - s  # no duplicate pairs
    if subm:
        got[rb.centre] = {(i, tuple(r)) for i, r in enumerate(x.indices.tolist())}
    want = python_rulebook(x.indices, SHAPE, kernel_size, stride, padding, dilation, subm)
    assert got == want


def test_indice_key_shares_subm_rulebook(monkeypatch):
    calls = []
    real = conv_module.build_subm_rulebook

    def counting(*args, **kwargs):
        calls.append(args[2])
        return real(*args, **kwargs)

    monkeypatch.setattr(conv_module, "build_subm_rulebook", counting)
    x = random_tensor(seed=8, channels=3)
    net = SparseSequential(
        SubMConv3d(3, 4, 3, indice_key="a"),
        nn.ReLU(),
        SubMConv3d(4, 4, 3, indice_key="a"),
        SubMConv3d(4, 4, 3, indice_key="b"),
        SubMConv3d(4, 4, 3),
    ).double()
    y = net(x)
    assert len(calls) == 3  # "a" once, "b" once, the unkeyed layer
    assert set(x.indice_dict) == {"a", "b"} and y.indice_dict is x.indice_dict
    assert x.find_indice_pair("a") is y.find_indice_pair("a")
    assert x.find_indice_pair("missing") is None
    # the shared rule book is really the one used: the second layer equals dense conv
    first = net[0](SparseConvTensor(x.features, x.indices, SHAPE, 2))
    first = first.replace_feature(torch.relu(first.features))
    torch.testing.assert_close(net[2](first).features, subm_reference(first, net[2]))
    # a layer with another kernel under the same key is refused
    with pytest.raises(ValueError, match="indice_key 'a'"):
        SubMConv3d(4, 4, 5, indice_key="a").double()(y)
    # and so is the same key on other sites
    other = SparseConvTensor(x.features[:10], x.indices[:10], SHAPE, 2, indice_dict=x.indice_dict)
    with pytest.raises(ValueError, match="10 sites"):
        SubMConv3d(3, 4, 3, indice_key="a").double()(other)
    moved = x.indices.clone()
    moved[0, 3] = (moved[0, 3] + 1) % SHAPE[2]  # same count, another site
    if not any(torch.equal(moved[0], r) for r in x.indices[1:]):
        other = SparseConvTensor(x.features, moved, SHAPE, 2, indice_dict=x.indice_dict)
        with pytest.raises(ValueError, match="built on other sites"):
            SubMConv3d(3, 4, 3, indice_key="a").double()(other)
    same = SparseConvTensor(x.features, x.indices.clone(), SHAPE, 2, indice_dict=x.indice_dict)
    before = len(calls)
    SubMConv3d(3, 4, 3, indice_key="a").double()(same)  # equal sites, another tensor: shared
    assert len(calls) == before


def test_replace_feature_keeps_sites_and_dict():
    x = random_tensor(seed=9)
    y = x.replace_feature(x.features * 2)
    assert y.indices is x.indices and y.indice_dict is x.indice_dict
    assert y.spatial_shape == x.spatial_shape and y.batch_size == x.batch_size
    torch.testing.assert_close(y.features, x.features * 2)
    with pytest.raises(ValueError, match="new_features"):
        x.replace_feature(x.features[:3])


def test_dense_layouts_and_gradient():
    x = random_tensor(seed=10, channels=3)
    feats = x.features.clone().requires_grad_()
    xs = SparseConvTensor(feats, x.indices, SHAPE, 2)
    d = xs.dense()
    assert d.shape == (2, 3, *SHAPE) and d.is_contiguous()
    assert torch.equal(xs.dense(channels_first=False).permute(0, 4, 1, 2, 3), d)
    torch.testing.assert_close(at_sites(d, x.indices), x.features)
    assert int((d != 0).any(1).sum()) == 150
    (d * 3).sum().backward()
    torch.testing.assert_close(feats.grad, torch.full_like(feats, 3.0))


# --------------------------------------------------------------------------- edge cases


def test_empty_input():
    x = SparseConvTensor(
        torch.zeros(0, 3, dtype=torch.float64, requires_grad=True),
        torch.zeros(0, 4, dtype=torch.int32),
        SHAPE,
        2,
    )
    subm = SubMConv3d(3, 4, 3).double()
    down = SparseConv3d(4, 5, 3, 2, 1, indice_key="d").double()
    up = SparseInverseConv3d(5, 3, 3, indice_key="d").double()
    y = subm(x)
    z = down(y)
    w = up(z)
    assert y.features.shape == (0, 4) and z.features.shape == (0, 5) and w.features.shape == (0, 3)
    assert z.indices.shape == (0, 4) and z.indices.dtype == torch.int32
    assert z.spatial_shape == [4, 5, 6] and w.spatial_shape == SHAPE
    assert torch.equal(z.dense(), torch.zeros(2, 5, 4, 5, 6, dtype=torch.float64))
    w.features.sum().backward()
    assert torch.equal(subm.weight.grad, torch.zeros_like(subm.weight))
    bn = SparseSequential(nn.BatchNorm1d(3).double(), nn.ReLU())
    assert bn(w).features.shape == (0, 3)


def test_one_empty_sample_in_batch():
    x = random_tensor(seed=11, n=60, only_batch=1)  # sample 0 has no sites
    conv = SparseConv3d(3, 4, 3, 2, 1).double()
    subm = SubMConv3d(4, 4, 3).double()
    y = conv(x)
    z = subm(y)
    assert set(y.indices[:, 0].tolist()) == {1}
    ref = F.conv3d(x.dense(), dense_weight(conv), conv.bias, 2, 1)
    torch.testing.assert_close(y.features, at_sites(ref, y.indices), atol=1e-12, rtol=0)
    torch.testing.assert_close(z.features, subm_reference(y, subm), atol=1e-12, rtol=0)
    assert torch.equal(z.dense()[0], torch.zeros_like(z.dense()[0]))


def test_bias_and_no_bias():
    x = random_tensor(seed=12)
    with_bias = SubMConv3d(3, 4, 3).double()
    without = SubMConv3d(3, 4, 3, bias=False).double()
    assert without.bias is None and set(without.state_dict()) == {"weight"}
    without.weight.data.copy_(with_bias.weight.data)
    diff = with_bias(x).features - without(x).features
    torch.testing.assert_close(diff, with_bias.bias.expand_as(diff))
    assert with_bias.bias.abs().sum() > 0


def test_init_bounds_use_the_true_fan_in():
    torch.manual_seed(0)
    conv = SparseConv3d(16, 64, (3, 1, 1), bias=True)
    fan_in = 16 * 3
    bound = 1 / math.sqrt(fan_in)  # kaiming_uniform(a=sqrt(5)) = 1 / sqrt(fan_in)
    assert conv.weight.shape == (64, 3, 1, 1, 16)
    assert conv.weight.abs().max() <= bound and conv.weight.abs().max() > 0.95 * bound
    assert conv.bias.abs().max() <= bound and conv.bias.abs().max() > 0.8 * bound


def test_load_spconv_style_state_dict():
    """OpenPCDet checkpoint keys and shapes (KRSC weights, BatchNorm1d) load strictly."""
    net = SparseSequential(
        SubMConv3d(4, 16, 3, padding=1, bias=False, indice_key="subm1"),
        nn.BatchNorm1d(16, eps=1e-3, momentum=0.01),
        nn.ReLU(),
    )
    gen = torch.Generator().manual_seed(0)
    state = OrderedDict(
        [
            ("0.weight", torch.randn(16, 3, 3, 3, 4, generator=gen)),
            ("1.weight", torch.rand(16, generator=gen)),
            ("1.bias", torch.rand(16, generator=gen)),
            ("1.running_mean", torch.rand(16, generator=gen)),
            ("1.running_var", torch.rand(16, generator=gen) + 0.5),
            ("1.num_batches_tracked", torch.tensor(7)),
        ]
    )
    net.load_state_dict(state, strict=True)
    assert torch.equal(net[0].weight, state["0.weight"])
    net.eval()
    x = random_tensor(seed=13, channels=4, dtype=torch.float32)
    y = net(x)
    bn = net[1]
    want = torch.relu(bn(subm_reference(x, net[0])))
    torch.testing.assert_close(y.features, want, atol=1e-5, rtol=1e-5)
    with pytest.raises(RuntimeError):
        net.load_state_dict({"0.weight": torch.zeros(16, 4, 3, 3, 3)}, strict=False)


def test_sparse_sequential_batchnorm_relu_and_ordered_dict():
    x = random_tensor(seed=14, channels=3)
    conv = SubMConv3d(3, 8, 3).double()
    bn = nn.BatchNorm1d(8).double()
    seq = SparseSequential(OrderedDict([("conv", conv), ("bn", bn), ("relu", nn.ReLU())]))
    assert isinstance(seq, SparseModule) and list(seq.state_dict())[0] == "conv.weight"
    seq.train()
    y = seq(x)
    feats = conv(x).features
    want = torch.relu((feats - feats.mean(0)) / torch.sqrt(feats.var(0, unbiased=False) + 1e-5))
    torch.testing.assert_close(y.features, want * bn.weight + bn.bias)
    assert (y.features >= 0).all() and (y.features == 0).any()
    nested = SparseSequential(seq, SparseConv3d(8, 2, 3, 2, 1).double())
    assert nested(x).features.shape[1] == 2


def test_input_validation_errors():
    idx = torch.tensor([[0, 1, 2, 3]], dtype=torch.int32)
    f = torch.zeros(1, 2)
    with pytest.raises(ValueError, match="indices: expected shape"):
        SparseConvTensor(f, idx[:, :3], SHAPE, 1)
    with pytest.raises(ValueError, match="indices: expected dtype torch.int32"):
        SparseConvTensor(f, idx.long(), SHAPE, 1)
    with pytest.raises(ValueError, match=r"column 3 \(x\)"):
        SparseConvTensor(f, torch.tensor([[0, 1, 2, 11]], dtype=torch.int32), SHAPE, 1)
    with pytest.raises(ValueError, match=r"column 0 \(b\)"):
        SparseConvTensor(f, torch.tensor([[1, 1, 2, 3]], dtype=torch.int32), SHAPE, 1)
    with pytest.raises(ValueError, match=r"column 1 \(z\)"):
        SparseConvTensor(f, torch.tensor([[0, -1, 2, 3]], dtype=torch.int32), SHAPE, 1)
    with pytest.raises(ValueError, match="features: expected one row per site"):
        SparseConvTensor(torch.zeros(2, 2), idx, SHAPE, 1)
    with pytest.raises(ValueError, match="spatial_shape"):
        SparseConvTensor(f, idx, [7, 9], 1)
    with pytest.raises(ValueError, match="batch_size"):
        SparseConvTensor(f, idx, SHAPE, 0)
    with pytest.raises(ValueError, match="spatial_shape: batch_size"):
        SparseConvTensor(f, idx, [2**13, 2**13, 2**13], 1)
    dup = SparseConvTensor(torch.zeros(2, 2), torch.cat([idx, idx]), SHAPE, 1)
    with pytest.raises(ValueError, match="row 1 repeats the site of row 0"):
        SubMConv3d(2, 2, 3)(dup)
    x = SparseConvTensor(f, idx, SHAPE, 1)
    with pytest.raises(ValueError, match="expects 3 channels"):
        SubMConv3d(3, 2, 3)(x)
    with pytest.raises(ValueError, match="stride"):
        SubMConv3d(2, 2, 3, stride=2)
    with pytest.raises(ValueError, match="kernel_size"):
        SparseConv3d(2, 2, (3, 3))
    with pytest.raises(ValueError, match="too small"):
        SparseConv3d(2, 2, 9)(x)
    SparseConv3d(2, 2, 3, 2, 1, indice_key="down")(x)
    with pytest.raises(ValueError, match=r"indice_key 'up'.*known keys: \['down'\]"):
        SparseInverseConv3d(2, 2, 3, indice_key="up")(x)
    with pytest.raises(ValueError, match="kernel_size"):
        y = SparseConv3d(2, 2, 3, 2, 1, indice_key="k3")(SparseConvTensor(f, idx, SHAPE, 1))
        SparseInverseConv3d(2, 2, 2, indice_key="k3")(y)
    y = SparseConv3d(2, 2, 3, 2, 1, indice_key="k3")(SparseConvTensor(f, idx, SHAPE, 1))
    moved = y.indices.clone()
    moved[:, 1] = (moved[:, 1] + 1) % y.spatial_shape[0]
    feats = torch.zeros(len(moved), 2)
    elsewhere = SparseConvTensor(feats, moved, y.spatial_shape, 1, y.indice_dict)
    with pytest.raises(ValueError, match=f"not at the {len(moved)} output sites"):
        SparseInverseConv3d(2, 2, 3, indice_key="k3")(elsewhere)


# --------------------------------------------------------------------------- spconv parity


def test_equals_spconv_forward_at_one_thread():
    spconv = pytest.importorskip("spconv.pytorch")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # spconv's CPU scatter races with more threads
    try:
        x = random_tensor(seed=15, n=200, channels=4, dtype=torch.float32)
        theirs = [spconv.SubMConv3d(4, 8, 3, indice_key="s"), spconv.SparseConv3d(8, 6, 3, 2, 1)]
        ours = [SubMConv3d(4, 8, 3, indice_key="s"), SparseConv3d(8, 6, 3, 2, 1)]
        for a, b in zip(theirs, ours):
            b.load_state_dict(a.state_dict())
        with torch.no_grad():
            xs = spconv.SparseConvTensor(x.features, x.indices, SHAPE, 2)
            ys = theirs[0](xs)
            zs = theirs[1](ys)
            yo = ours[0](x)
            zo = ours[1](yo)
        torch.testing.assert_close(yo.features, ys.features, atol=1e-5, rtol=1e-5)
        assert zo.spatial_shape == list(zs.spatial_shape)
        ks, ko = keys_of(zs.indices, zo.spatial_shape), keys_of(zo.indices, zo.spatial_shape)
        assert torch.equal(torch.sort(ks).values, ko)  # ours sorted by key, theirs a permutation
        order = torch.argsort(ks)
        torch.testing.assert_close(zo.features, zs.features[order], atol=1e-5, rtol=1e-5)
    finally:
        torch.set_num_threads(threads)


def test_sparse_benchmark_quick(capsys):
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "sparse_benchmark.py"
    spec = importlib.util.spec_from_file_location("sparse_benchmark", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    results = module.main(["--quick"])
    out = capsys.readouterr().out
    assert "[sparse conv]" in out and results["sparse conv"]
    assert " ms" in out
