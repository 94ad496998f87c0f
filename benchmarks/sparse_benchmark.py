"""Speed (and memory) of the sparse convolutions on a Waymo-sized grid: medians of 7 runs.

    python benchmarks/sparse_benchmark.py            # full sizes (bench_data sites)
    python benchmarks/sparse_benchmark.py --quick    # tiny sizes, one run (a smoke test)

Case: SubMConv3d 16->16 followed by SparseConv3d 16->32 (k3 s2 p1), both bias-free as in
OpenPCDet, on the 60,000 sites of ``../shared/bench_data/coords_realistic_60000.npy`` in the
[41, 1504, 1504] grid with 16 random float32 channels; every forward builds fresh rule books
(a new SparseConvTensor each time, as each training step does). Where spconv (its CPU wheel, for
comparison only) is installed, it runs the same pair with the same weights, at one torch thread
(where its CPU scatter is exact) and at the default thread count (where it races), and the
ratio is printed.

Sections are a name -> function table (see ``SECTIONS``) so that more cases (the sparse
backbones) can be added beside this one.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import sys
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np
import torch

from pcdet_ev.ops.sparse import (
    SparseConv3d,
    SparseConvTensor,
    SparseSequential,
    SubMConv3d,
    build_conv_rulebook,
    build_subm_rulebook,
)

REPO = Path(__file__).resolve().parents[1]
DEFAULT_BENCH_DATA = REPO.parent / "shared" / "bench_data"
WAYMO_SHAPE = [41, 1504, 1504]


def _load_ops_benchmark():
    """The measuring helpers (median_ms, peak_extra_mb) of ops_benchmark.py, not duplicated."""
    spec = importlib.util.spec_from_file_location(
        "ops_benchmark", Path(__file__).with_name("ops_benchmark.py")
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_ops = _load_ops_benchmark()
median_ms: Callable[..., float] = _ops.median_ms
peak_extra_mb: Callable[..., Optional[float]] = _ops.peak_extra_mb

Row = Tuple[str, str, str]


# --------------------------------------------------------------------------- inputs


def load_sites(args) -> Tuple[torch.Tensor, List[int], str]:
    """indices (N, 4) int32 [0, z, y, x], spatial shape, description."""
    if args.quick:
        rng = np.random.default_rng(args.seed)
        shape = [9, 40, 40]
        flat = rng.choice(int(np.prod(shape)), 500, replace=False)
        zyx = np.stack(np.unravel_index(flat, shape), 1)
        label = f"{len(zyx)} random sites in {shape}"
    else:
        path = args.bench_data / "coords_realistic_60000.npy"
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found (pass --bench-data DIR)")
        zyx = np.load(path)
        shape = WAYMO_SHAPE
        label = f"{len(zyx) // 1000}k bench_data sites in {shape}"
    indices = np.concatenate([np.zeros((len(zyx), 1), np.int64), zyx], 1).astype(np.int32)
    return torch.from_numpy(indices), shape, label


def _set_threads(n: int) -> Callable[[], None]:
    """Sets torch's thread count; returns the function that restores the previous one."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    return lambda: torch.set_num_threads(before)


# --------------------------------------------------------------------------- cases


def bench_sparse_conv(args) -> List[Row]:
    indices, shape, label = load_sites(args)
    gen = torch.Generator().manual_seed(args.seed)
    feats = torch.randn(indices.shape[0], 16, generator=gen)
    torch.manual_seed(args.seed)
    net = SparseSequential(
        SubMConv3d(16, 16, 3, padding=1, bias=False, indice_key="subm1"),
        SparseConv3d(16, 32, 3, 2, 1, bias=False, indice_key="spconv2"),
    )
    warm = 1 if args.quick else 3

    def forward():
        return net(SparseConvTensor(feats, indices, shape, 1))

    leaf = feats.clone().requires_grad_()

    def forward_backward():
        out = net(SparseConvTensor(leaf, indices, shape, 1))
        out.features.sum().backward()
        return out

    def rulebooks():
        build_subm_rulebook(indices, shape, (3, 3, 3), (1, 1, 1))
        return build_conv_rulebook(indices, shape, (3, 3, 3), (2, 2, 2), (1, 1, 1), (1, 1, 1))

    out = forward()  # compiles / loads the kernels before any timing
    x = SparseConvTensor(feats, indices, shape, 1)
    net[0](x)
    subm_pairs = x.find_indice_pair("subm1").num_pairs + x.indices.shape[0]
    conv_pairs = out.find_indice_pair("spconv2").num_pairs
    mem = peak_extra_mb(forward)
    mem_fb = peak_extra_mb(forward_backward)
    rb_ms = median_ms(rulebooks, args.runs, warm)
    fwd_ms = median_ms(forward, args.runs, warm)
    fb_ms = median_ms(forward_backward, args.runs, warm)
    with torch.no_grad():
        nograd_ms = median_ms(forward, args.runs, warm)
    restore = _set_threads(1)
    try:
        fwd1_ms = median_ms(forward, args.runs, warm)
    finally:
        restore()
    mem_note = f", peak +{mem:.0f} MB" if mem is not None else ""
    mem_fb_note = f", peak +{mem_fb:.0f} MB" if mem_fb is not None else ""
    rows: List[Row] = [
        ("input", label, f"{subm_pairs} SubM pairs, {conv_pairs} conv pairs -> "
         f"{out.indices.shape[0]} sites in {out.spatial_shape}"),
        ("rule books alone (SubM k3 + SparseConv k3 s2 p1)", f"{rb_ms:8.2f} ms", "numba, 1 thread"),
        ("SubM 16->16 + SparseConv 16->32, forward", f"{fwd_ms:8.2f} ms",
         f"fresh rule books, {torch.get_num_threads()} torch threads{mem_note}"),
        ("  same, under torch.no_grad()", f"{nograd_ms:8.2f} ms", ""),
        ("  same, torch.set_num_threads(1)", f"{fwd1_ms:8.2f} ms", ""),
        ("  forward + backward (sum of outputs)", f"{fb_ms:8.2f} ms",
         f"{fb_ms / fwd_ms:.1f}x forward (target <= 3x){mem_fb_note}"),
    ]  # fmt: skip
    if importlib.util.find_spec("spconv") is not None:
        rows += _spconv_rows(net, feats, indices, shape, args, fwd_ms, fwd1_ms, warm)
    elif not args.quick:
        rows.append(("spconv", "skipped", "not installed"))
    return rows


def _spconv_rows(net, feats, indices, shape, args, fwd_ms, fwd1_ms, warm) -> List[Row]:
    """spconv 2.x's CPU forward (and forward + backward) of the same pair and weights."""
    import spconv.pytorch as spconv
    import spconv.pytorch.ops as spconv_ops

    theirs = spconv.SparseSequential(
        spconv.SubMConv3d(16, 16, 3, padding=1, bias=False, indice_key="subm1"),
        spconv.SparseConv3d(16, 32, 3, 2, 1, bias=False, indice_key="spconv2"),
    )
    theirs.load_state_dict(net.state_dict())

    def forward():
        return theirs(spconv.SparseConvTensor(feats, indices, shape, 1))

    leaf = feats.clone().requires_grad_()

    def forward_backward():
        out = theirs(spconv.SparseConvTensor(leaf, indices, shape, 1))
        out.features.sum().backward()
        return out

    rows: List[Row] = []
    restore = _set_threads(1)
    try:
        ours_out = net(SparseConvTensor(feats, indices, shape, 1))
        ref = forward()
        same = _same_output(ours_out, ref)
        mem = peak_extra_mb(forward)
        sp1_ms = median_ms(forward, args.runs, warm)
        # its backward calls torch.cuda.current_stream() on a CPU-only torch unless patched
        stream = spconv_ops.get_current_stream
        spconv_ops.get_current_stream = lambda: 0
        try:
            sp_fb_ms = median_ms(forward_backward, args.runs, warm)
        finally:
            spconv_ops.get_current_stream = stream
    finally:
        restore()
    sp_ms = median_ms(forward, args.runs, warm)
    mem_note = f", peak +{mem:.0f} MB" if mem is not None else ""
    rows.append(
        ("spconv 2.x CPU forward, 1 torch thread (exact)", f"{sp1_ms:8.2f} ms",
         f"ours/spconv {fwd_ms / sp1_ms:.2f}x (target <= 0.5x), ours at 1 thread "
         f"{fwd1_ms / sp1_ms:.2f}x; same output: {same}{mem_note}")
    )  # fmt: skip
    rows.append(
        (f"  spconv forward, {torch.get_num_threads()} torch threads (races)", f"{sp_ms:8.2f} ms",
         f"ours/spconv {fwd_ms / sp_ms:.2f}x")
    )  # fmt: skip
    rows.append(("  spconv forward + backward, 1 thread", f"{sp_fb_ms:8.2f} ms", "patched stream"))
    return rows


def _same_output(ours, theirs) -> str:
    """Max abs difference of two outputs matched by site (spconv's order is its own)."""
    shape = ours.spatial_shape

    def keyed(t):
        i = t.indices.long()
        k = ((i[:, 0] * shape[0] + i[:, 1]) * shape[1] + i[:, 2]) * shape[2] + i[:, 3]
        order = torch.argsort(k)
        return k[order], t.features[order]

    ka, fa = keyed(ours.replace_feature(ours.features.detach()))
    kb, fb = keyed(theirs.replace_feature(theirs.features.detach()))
    if not torch.equal(ka, kb):
        return "different sites"
    return f"sites equal, max |diff| {float((fa - fb).abs().max()) if len(fa) else 0.0:.1e}"


# --------------------------------------------------------------------------- sparse backbone

BACKBONE_VOXEL_SIZE = [0.1, 0.1, 0.15]
BACKBONE_RANGE = [-75.2, -75.2, -2.0, 75.2, 75.2, 4.0]


def load_backbone_frame(args) -> Tuple[Dict, np.ndarray, str]:
    """A voxelized frame as the backbone sees it: batch_dict with voxel_features (MeanVFE),
    voxel_coords (M, 4) [0, z, y, x] and batch_size 1; the grid size (x, y, z); a label."""
    from pcdet_ev.models.backbones_3d.vfe import MeanVFE
    from pcdet_ev.ops.voxelize import VoxelGenerator

    if args.quick:
        rng = np.random.default_rng(args.seed)
        lo, hi = np.array(BACKBONE_RANGE[:3]), np.array(BACKBONE_RANGE[3:])
        points = rng.uniform(lo, hi, (2000, 3)) * [0.1, 0.1, 1.0]  # near the sensor: neighbours
        points = np.concatenate([points, rng.uniform(0, 1, (2000, 1))], 1).astype(np.float32)
        what = f"{len(points)} random points"
    else:
        path = args.bench_data / "lidar_points_64b_1sweep.npy"
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found (pass --bench-data DIR)")
        points = np.load(path).astype(np.float32)
        points[:, 2] -= 2.0  # the file's ground is at z = 0; the LiDAR frame's is at z = -2 m
        what = f"{len(points) // 1000}k-point 64-beam sweep (bench_data)"
    generator = VoxelGenerator(BACKBONE_VOXEL_SIZE, BACKBONE_RANGE, 5, 150_000)
    voxels, coords, num_points = generator(points)
    coords = np.concatenate([np.zeros((len(coords), 1), np.int32), coords], 1)
    batch = {
        "voxels": torch.from_numpy(voxels),
        "voxel_num_points": torch.from_numpy(num_points),
        "voxel_coords": torch.from_numpy(coords),
        "batch_size": 1,
    }
    batch = MeanVFE(None, num_point_features=points.shape[1])(batch)
    return batch, generator.grid_size, f"{what} -> {len(voxels)} voxels"


def _peak_mb_trimmed(fn: Callable[[], object]) -> Optional[float]:
    """peak_extra_mb after glibc has returned its free heap to the OS: freed buffers of earlier
    calls would otherwise count in the baseline RSS and hide this call's peak."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    return peak_extra_mb(fn)


def bench_backbone(args) -> List[Row]:
    """VoxelBackBone8x (OpenPCDet widths) forward and forward + backward on one frame."""
    from pcdet_ev.models.backbones_3d import VoxelBackBone8x

    batch, grid_size, label = load_backbone_frame(args)
    torch.manual_seed(args.seed)
    model = VoxelBackBone8x(None, input_channels=4, grid_size=grid_size)
    warm = 1 if args.quick else 2

    def forward():
        with torch.no_grad():
            return model(dict(batch))

    def forward_backward():
        out = model(dict(batch))
        out["encoded_spconv_tensor"].features.sum().backward()
        return out

    model.eval()
    out = forward()  # compiles / loads the kernels before any timing
    levels = out["multi_scale_3d_features"]
    sites = [levels[k].indices.shape[0] for k in sorted(levels)]
    sites.append(out["encoded_spconv_tensor"].indices.shape[0])
    mem = _peak_mb_trimmed(forward)
    fwd_ms = median_ms(forward, args.runs, warm)
    model.train()
    forward_backward()
    mem_fb = _peak_mb_trimmed(forward_backward)
    train_fwd_ms = median_ms(lambda: model(dict(batch)), args.runs, warm)
    fb_ms = median_ms(forward_backward, args.runs, warm)
    model.eval()
    mem_note = f", peak +{mem:.0f} MB" if mem is not None else ""
    mem_fb_note = f", peak +{mem_fb:.0f} MB" if mem_fb is not None else ""
    rows: List[Row] = [
        ("input", label, f"sites x_conv1..4, out: {sites}"),
        ("VoxelBackBone8x forward, eval, torch.no_grad()", f"{fwd_ms:8.1f} ms",
         f"fresh rule books, {torch.get_num_threads()} torch threads{mem_note}"),
        ("  forward, train mode (BN batch stats, autograd)", f"{train_fwd_ms:8.1f} ms", ""),
        ("  forward + backward, train mode", f"{fb_ms:8.1f} ms",
         f"{fb_ms / train_fwd_ms:.1f}x the train forward{mem_fb_note}"),
    ]  # fmt: skip
    if importlib.util.find_spec("spconv") is not None:
        rows += _spconv_backbone_rows(model, batch, args, fwd_ms, warm)
    elif not args.quick:
        rows.append(("spconv", "skipped", "not installed"))
    return rows


def _spconv_twin(module: torch.nn.Module, spconv) -> torch.nn.Module:
    """The same layers built from spconv modules (same names, so the state dict loads)."""
    import copy

    if isinstance(module, (SubMConv3d, SparseConv3d)):
        cls = spconv.SubMConv3d if isinstance(module, SubMConv3d) else spconv.SparseConv3d
        return cls(
            module.in_channels, module.out_channels, module.kernel_size, stride=module.stride,
            padding=module.padding, dilation=module.dilation, bias=module.bias is not None,
            indice_key=module.indice_key,
        )  # fmt: skip
    if isinstance(module, SparseSequential):
        return spconv.SparseSequential(*[_spconv_twin(m, spconv) for m in module])
    return copy.deepcopy(module)


def _spconv_backbone_rows(model, batch, args, fwd_ms, warm) -> List[Row]:
    """spconv 2.x's CPU forward of the same backbone and weights, at one torch thread."""
    import spconv.pytorch as spconv

    stages = ["conv_input", "conv1", "conv2", "conv3", "conv4", "conv_out"]
    twin = torch.nn.Module()
    for name in stages:
        twin.add_module(name, _spconv_twin(getattr(model, name), spconv))
    twin.load_state_dict(model.state_dict(), strict=True)
    twin.eval()

    def forward():
        with torch.no_grad():
            x = spconv.SparseConvTensor(
                batch["voxel_features"], batch["voxel_coords"], model.sparse_shape, 1
            )
            for name in stages:
                x = getattr(twin, name)(x)
            return x

    restore = _set_threads(1)
    try:
        same = _same_output(model(dict(batch))["encoded_spconv_tensor"], forward())
        sp_ms = median_ms(forward, args.runs, warm)
        with torch.no_grad():
            ours1_ms = median_ms(lambda: model(dict(batch)), args.runs, warm)
    finally:
        restore()
    return [
        ("spconv 2.x CPU, same backbone + weights, 1 thread", f"{sp_ms:8.1f} ms",
         f"ours/spconv {fwd_ms / sp_ms:.2f}x, ours at 1 thread {ours1_ms / sp_ms:.2f}x; "
         f"encoded_spconv_tensor: {same}"),
    ]  # fmt: skip


SECTIONS: Dict[str, Callable[[argparse.Namespace], List[Row]]] = {
    "sparse conv": bench_sparse_conv,
    "sparse backbone": bench_backbone,
}


# --------------------------------------------------------------------------- main


def main(argv: Optional[List[str]] = None) -> Dict[str, List[Row]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes, one run (smoke test)")
    parser.add_argument("--bench-data", type=Path, default=DEFAULT_BENCH_DATA)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    args.runs = 1 if args.quick else 7
    print(
        f"pcdet_ev sparse conv benchmark | {platform.processor() or platform.machine()} | "
        f"{os.cpu_count()} cores | torch {torch.__version__} ({torch.get_num_threads()} threads) "
        f"| medians of {args.runs} runs after warm-ups",
        flush=True,
    )
    sections = {name: (lambda run=run: run(args)) for name, run in SECTIONS.items()}
    return _ops.run_sections(sections, label_width=52)


if __name__ == "__main__":
    main()
    sys.exit(0)
