"""Regenerates tests/golden/spconv_golden.npz: spconv 2.x's outputs on fixed inputs and weights.

A script, not a test: it needs spconv (CPU wheel, comparison only, never a pcdet_ev dependency)
in a venv of its own, e.g.

    python3 -m venv /tmp/spconv_venv
    /tmp/spconv_venv/bin/pip install torch==2.13.0          # first: a bare torch is a CUDA build
    /tmp/spconv_venv/bin/pip install spconv==2.3.8 numpy
    /tmp/spconv_venv/bin/python tests/golden/make_spconv_golden.py

It does not import pcdet_ev: everything is built from spconv modules and plain numpy / torch, and
`tests/test_golden_parity.py` checks pcdet_ev against the file. spconv runs at one torch thread
(its CPU scatter-add races with more). Contents (all keys "<case>/<name>"):

- ``conv/in_indices`` (N, 4) int32 [b, z, y, x], ``conv/in_features`` (N, 4) float32,
  ``conv/spatial_shape`` [z, y, x], ``conv/batch_size``: the input of every conv case.
- ``subm/*``: SubMConv3d(4, 8, 3, bias): ``weight`` (KRSC), ``bias``, ``out_indices``,
  ``out_features``.
- ``strided<i>/*`` for each row of STRIDED: SparseConv3d(4, 6, k, s, p, d, bias): ``weight``,
  ``bias``, ``kernel_size``, ``stride``, ``padding``, ``dilation``, ``out_indices``,
  ``out_features``, ``out_spatial_shape``.
- ``inverse<i>/*``: SparseInverseConv3d(6, 5, k, bias) on strided<i>'s output (same
  indice_key): ``weight``, ``bias``, ``out_indices``, ``out_features``.
- ``backbone/*``: OpenPCDet's VoxelBackBone8x built from spconv modules with NUM_FILTERS
  BACKBONE_FILTERS and NUM_OUT_FEATURES BACKBONE_OUT on grid_size BACKBONE_GRID (eval mode,
  random BatchNorm statistics): ``in_indices``, ``in_features``, ``batch_size``,
  ``grid_size``, ``num_filters``, ``num_out_features``, ``state/<param>`` (the state dict, in
  OpenPCDet's names), and per level (x_conv1..x_conv4, out) ``<level>/indices``,
  ``<level>/features``, ``<level>/spatial_shape``.
- ``voxelize/*``: spconv.pytorch.utils.PointToVoxel on ``points`` (N, 4) float32 (a quarter of
  them exactly on voxel borders) with ``voxel_size``, ``pc_range``, ``max_points``,
  ``max_voxels`` (reached, so later voxels are dropped): ``voxels``, ``coords``, ``num_points``.
- ``meta/versions``: spconv, torch and numpy versions, as one string.
"""

from __future__ import annotations

import argparse
from functools import partial
from pathlib import Path

import numpy as np
import spconv
import spconv.pytorch as sp
import torch
from spconv.pytorch.utils import PointToVoxel
from torch import nn

OUT = Path(__file__).resolve().parent / "spconv_golden.npz"
CONV_SHAPE = [9, 11, 13]  # z, y, x
CONV_SITES = 64
# (kernel_size, stride, padding, dilation): OpenPCDet's three downsampling convs, then others
STRIDED = [
    ((3, 3, 3), (2, 2, 2), (1, 1, 1), (1, 1, 1)),
    ((3, 3, 3), (2, 2, 2), (0, 1, 1), (1, 1, 1)),
    ((3, 1, 1), (2, 1, 1), (0, 0, 0), (1, 1, 1)),
    ((2, 2, 2), (2, 2, 2), (0, 0, 0), (1, 1, 1)),
    ((3, 3, 3), (1, 1, 1), (1, 1, 1), (2, 2, 2)),
    ((3, 3, 3), (1, 2, 3), (1, 0, 2), (1, 2, 1)),
]
BACKBONE_GRID = [16, 16, 40]  # x, y, z -> sparse shape [41, 16, 16]
BACKBONE_FILTERS = [4, 8, 8, 8]
BACKBONE_OUT = 8
BACKBONE_SITES = (150, 120)  # per sample
LEVELS = ("x_conv1", "x_conv2", "x_conv3", "x_conv4")
VOXEL_SIZE = [0.5, 0.5, 0.25]
VOXEL_RANGE = [0.0, -2.0, -1.0, 4.0, 2.0, 1.0]


def conv_input(rng):
    vol = int(np.prod(CONV_SHAPE))
    flat = rng.choice(2 * vol, CONV_SITES, replace=False)
    b, rest = np.divmod(flat, vol)
    z, rest = np.divmod(rest, CONV_SHAPE[1] * CONV_SHAPE[2])
    y, x = np.divmod(rest, CONV_SHAPE[2])
    indices = np.stack([b, z, y, x], 1).astype(np.int32)
    features = rng.normal(size=(CONV_SITES, 4)).astype(np.float32)
    return indices, features


def backbone_input(rng):
    """Voxels packed in a window so that SubM kernels see neighbours, all z levels used."""
    gx, gy, gz = BACKBONE_GRID
    coords = []
    for b, n in enumerate(BACKBONE_SITES):
        flat = rng.choice((gz + 1) * 10 * 10, n, replace=False)
        z, rest = np.divmod(flat, 100)
        y, x = np.divmod(rest, 10)
        oy, ox = rng.integers(0, gy - 10 + 1), rng.integers(0, gx - 10 + 1)
        coords.append(np.stack([np.full(n, b), z, y + oy, x + ox], 1))
    indices = np.concatenate(coords).astype(np.int32)
    features = rng.normal(size=(len(indices), 4)).astype(np.float32)
    return indices, features


def randomize(module, gen):
    """Seeded weights, biases and BatchNorm statistics (so that BN is not the identity)."""
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, nn.BatchNorm1d):
                c = m.num_features
                m.weight.copy_(torch.rand(c, generator=gen) + 0.5)
                m.bias.copy_(torch.randn(c, generator=gen) * 0.1 + 0.1)
                m.running_mean.copy_(torch.randn(c, generator=gen) * 0.05)
                m.running_var.copy_(torch.rand(c, generator=gen) * 0.2 + 0.05)
            elif getattr(m, "weight", None) is not None:
                fan_in = m.weight[0].numel()  # KRSC: one output channel's kernel
                m.weight.copy_(torch.randn(m.weight.shape, generator=gen) / fan_in**0.5)
                if getattr(m, "bias", None) is not None:
                    m.bias.copy_(torch.randn(m.bias.shape, generator=gen) * 0.1)


def spconv_backbone():
    """OpenPCDet's VoxelBackBone8x (spconv_backbone.py) with small widths, in its names."""
    norm = partial(nn.BatchNorm1d, eps=1e-3, momentum=0.01)
    c1, c2, c3, c4 = BACKBONE_FILTERS

    def block(cin, cout, key, stride=None, padding=1):
        if stride is None:
            conv = sp.SubMConv3d(cin, cout, 3, bias=False, indice_key=key)
        else:
            conv = sp.SparseConv3d(cin, cout, 3, stride, padding, bias=False, indice_key=key)
        return sp.SparseSequential(conv, norm(cout), nn.ReLU())

    net = nn.Module()
    net.conv_input = sp.SparseSequential(
        sp.SubMConv3d(4, c1, 3, padding=1, bias=False, indice_key="subm1"), norm(c1), nn.ReLU()
    )
    net.conv1 = sp.SparseSequential(block(c1, c1, "subm1"))
    for i, cin, c, pad in (("2", c1, c2, 1), ("3", c2, c3, 1), ("4", c3, c4, (0, 1, 1))):
        down = block(cin, c, f"spconv{i}", stride=2, padding=pad)
        setattr(
            net,
            f"conv{i}",
            sp.SparseSequential(down, block(c, c, f"subm{i}"), block(c, c, f"subm{i}")),
        )
    net.conv_out = sp.SparseSequential(
        sp.SparseConv3d(
            c4, BACKBONE_OUT, (3, 1, 1), (2, 1, 1), 0, bias=False, indice_key="spconv_down2"
        ),
        norm(BACKBONE_OUT),
        nn.ReLU(),
    )
    return net


def put(out, prefix, t):
    out[f"{prefix}/indices"] = t.indices.numpy().astype(np.int32)
    out[f"{prefix}/features"] = t.features.detach().numpy().astype(np.float32)
    out[f"{prefix}/spatial_shape"] = np.asarray(t.spatial_shape, np.int32)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=OUT, help=f"npz to write (default {OUT})")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # spconv's CPU scatter-add races with more threads
    rng = np.random.default_rng(2025)
    gen = torch.Generator().manual_seed(2025)
    out = {}

    idx, feats = conv_input(rng)
    out.update({"conv/in_indices": idx, "conv/in_features": feats})
    out["conv/spatial_shape"] = np.asarray(CONV_SHAPE, np.int32)
    out["conv/batch_size"] = np.asarray(2, np.int32)

    def tensor():
        return sp.SparseConvTensor(torch.from_numpy(feats), torch.from_numpy(idx), CONV_SHAPE, 2)

    with torch.no_grad():
        subm = sp.SubMConv3d(4, 8, 3, bias=True, indice_key="subm")
        randomize(subm, gen)
        y = subm(tensor())
        out["subm/weight"], out["subm/bias"] = subm.weight.numpy(), subm.bias.numpy()
        out["subm/out_indices"] = y.indices.numpy().astype(np.int32)
        out["subm/out_features"] = y.features.numpy()
        for i, (k, s, p, d) in enumerate(STRIDED):
            down = sp.SparseConv3d(4, 6, k, s, p, d, bias=True, indice_key=f"down{i}")
            randomize(down, gen)
            y = down(tensor())
            pre = f"strided{i}"
            out[f"{pre}/weight"], out[f"{pre}/bias"] = down.weight.numpy(), down.bias.numpy()
            for name, v in zip(("kernel_size", "stride", "padding", "dilation"), (k, s, p, d)):
                out[f"{pre}/{name}"] = np.asarray(v, np.int32)
            out[f"{pre}/out_indices"] = y.indices.numpy().astype(np.int32)
            out[f"{pre}/out_features"] = y.features.numpy()
            out[f"{pre}/out_spatial_shape"] = np.asarray(y.spatial_shape, np.int32)
            if d != (1, 1, 1):
                continue  # an inverse of a dilated conv is not an OpenPCDet layer
            up = sp.SparseInverseConv3d(6, 5, k, indice_key=f"down{i}", bias=True)
            randomize(up, gen)
            z = up(y)
            pre = f"inverse{i}"
            out[f"{pre}/weight"], out[f"{pre}/bias"] = up.weight.numpy(), up.bias.numpy()
            out[f"{pre}/out_indices"] = z.indices.numpy().astype(np.int32)
            out[f"{pre}/out_features"] = z.features.numpy()

        idx, feats = backbone_input(rng)
        net = spconv_backbone()
        randomize(net, gen)
        net.eval()
        out.update({"backbone/in_indices": idx, "backbone/in_features": feats})
        out["backbone/batch_size"] = np.asarray(len(BACKBONE_SITES), np.int32)
        out["backbone/grid_size"] = np.asarray(BACKBONE_GRID, np.int32)
        out["backbone/num_filters"] = np.asarray(BACKBONE_FILTERS, np.int32)
        out["backbone/num_out_features"] = np.asarray(BACKBONE_OUT, np.int32)
        for name, v in net.state_dict().items():
            out[f"backbone/state/{name}"] = v.numpy()
        gx, gy, gz = BACKBONE_GRID
        x = sp.SparseConvTensor(
            torch.from_numpy(feats), torch.from_numpy(idx), [gz + 1, gy, gx], len(BACKBONE_SITES)
        )
        x = net.conv_input(x)
        for stage, level in zip(("conv1", "conv2", "conv3", "conv4"), LEVELS):
            x = getattr(net, stage)(x)
            put(out, f"backbone/{level}", x)
        put(out, "backbone/out", net.conv_out(x))

    pts = rng.uniform([0, -2.2, -1.1, 0], [4.2, 2.2, 1.1, 1], (1500, 4)).astype(np.float32)
    pts[:400, :3] = np.round(pts[:400, :3] * 4) / 4  # exactly on voxel borders
    gen_voxels = PointToVoxel(
        vsize_xyz=VOXEL_SIZE,
        coors_range_xyz=VOXEL_RANGE,
        num_point_features=4,
        max_num_voxels=400,
        max_num_points_per_voxel=3,
    )
    voxels, coords, num_points = (t.numpy() for t in gen_voxels(torch.from_numpy(pts)))
    out.update({"voxelize/points": pts, "voxelize/voxels": voxels, "voxelize/coords": coords})
    out["voxelize/num_points"] = num_points
    out["voxelize/voxel_size"] = np.asarray(VOXEL_SIZE, np.float64)
    out["voxelize/pc_range"] = np.asarray(VOXEL_RANGE, np.float64)
    out["voxelize/max_points"] = np.asarray(3, np.int32)
    out["voxelize/max_voxels"] = np.asarray(400, np.int32)

    versions = f"spconv {spconv.__version__}, torch {torch.__version__}, numpy {np.__version__}"
    out["meta/versions"] = np.asarray(versions)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **out)
    sizes = {k: v.shape for k, v in out.items() if k.endswith("features")}
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.1f} KiB; {versions})")
    for k, v in sizes.items():
        print(f"  {k}: {v}")


if __name__ == "__main__":
    main()
