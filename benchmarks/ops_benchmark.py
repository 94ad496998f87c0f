"""Speed (and memory) of the numba ops on this machine: medians of 7 runs after a warm-up.

    python benchmarks/ops_benchmark.py            # full sizes, as reported in docs/BENCHMARKS.md
    python benchmarks/ops_benchmark.py --quick    # tiny sizes, one run (a smoke test)

Where spconv (its CPU wheel, for comparison only) is installed, its ``PointToVoxel`` runs
beside ours on the same points in the same process and the ratio is printed; where shapely or
tonic are installed, their rotated-IoU / event-voxel-grid times are printed beside ours too.
The shared inputs of ``../shared/bench_data`` (see its README) are used when present.
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np
import torch

from pcdet_ev.ops.event_voxel import events_to_voxel_grid
from pcdet_ev.ops.iou3d_nms import boxes_iou_bev, nms_rotated
from pcdet_ev.ops.points_in_boxes import points_in_boxes
from pcdet_ev.ops.voxelize import VoxelGenerator

REPO = Path(__file__).resolve().parents[1]
DEFAULT_BENCH_DATA = REPO.parent / "shared" / "bench_data"
EV_WAYMO_RANGE = [0.0, -75.2, -2.0, 75.2, 75.2, 4.0]
VOXEL_SIZE = [0.1, 0.1, 0.15]


# --------------------------------------------------------------------------- measuring


def median_ms(fn: Callable[[], object], runs: int, warmup: int = 3) -> float:
    """Median wall time of `runs` calls after `warmup` calls, in ms.

    A few warm-up calls, not one: on this VM the first calls after an allocation pattern
    changes run up to 1.5x slower (page and cache warm-up); ours and spconv get the same."""
    for _ in range(warmup):
        fn()
    times = []
    # no gc.collect() between runs: walking the whole heap evicts the caches the next run uses
    gc.disable()
    try:
        for _ in range(runs):
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e3)
    finally:
        gc.enable()
    return statistics.median(times)


def median_ms_side_by_side(
    fa: Callable[[], object], fb: Callable[[], object], runs: int, warmup: int = 3
) -> Tuple[float, float]:
    """Medians (ms) of fa and fb timed alternately, so both see the same machine load."""
    for _ in range(warmup):
        fa()
        fb()
    ta, tb = [], []
    gc.disable()
    try:
        for _ in range(runs):
            for fn, times in ((fa, ta), (fb, tb)):
                t0 = time.perf_counter()
                fn()
                times.append((time.perf_counter() - t0) * 1e3)
    finally:
        gc.enable()
    return statistics.median(ta), statistics.median(tb)


def _read_status_kb(field: str) -> Optional[int]:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def peak_extra_mb(fn: Callable[[], object]) -> Optional[float]:
    """Peak resident memory above the current level while fn() runs (Linux: VmHWM reset)."""
    gc.collect()
    try:
        Path("/proc/self/clear_refs").write_text("5")  # resets the peak RSS (VmHWM)
    except OSError:
        return None
    before = _read_status_kb("VmRSS")
    result = fn()
    peak = _read_status_kb("VmHWM")
    del result
    if before is None or peak is None:
        return None
    return max(peak - before, 0) / 1024.0


# --------------------------------------------------------------------------- inputs


def uniform_points(rng: np.random.Generator, n: int) -> np.ndarray:
    lo, hi = EV_WAYMO_RANGE[:3], EV_WAYMO_RANGE[3:]
    xyz = rng.uniform(lo, hi, size=(n, 3))
    return np.concatenate([xyz, rng.uniform(0, 1, (n, 1))], axis=1).astype(np.float32)


def load_sweep(bench_data: Path) -> Optional[np.ndarray]:
    path = bench_data / "lidar_points_64b_1sweep.npy"
    if not path.is_file():
        return None
    pts = np.load(path).astype(np.float32)
    pts[:, 2] -= 2.0  # the file's ground is at z = 0; the LiDAR frame's is at z = -2 m
    return pts


def random_boxes(rng: np.random.Generator, n: int, spread: bool = True) -> np.ndarray:
    """Car/pedestrian/cyclist-sized boxes; spread over the Ev-Waymo range or within 2 m."""
    if spread:
        centers = rng.uniform([0, -75.2, -1], [75.2, 75.2, 1], (n, 3))
    else:
        centers = rng.uniform([-1, -1, -0.2], [1, 1, 0.2], (n, 3))
    sizes = rng.uniform([0.5, 0.5, 1.0], [5.0, 2.5, 2.0], (n, 3))
    heading = rng.uniform(-np.pi, np.pi, (n, 1))
    return np.concatenate([centers, sizes, heading], axis=1)


def clustered_proposals(rng: np.random.Generator, n: int, clusters: int) -> np.ndarray:
    """n proposals jittered around `clusters` objects, as a detector head emits them."""
    objects = random_boxes(rng, clusters)
    pick = rng.integers(0, clusters, n)
    boxes = objects[pick].copy()
    boxes[:, :2] += rng.normal(0, 0.3, (n, 2))
    boxes[:, 3:6] *= rng.uniform(0.9, 1.1, (n, 3))
    boxes[:, 6] += rng.normal(0, 0.2, n)
    return boxes


def random_events(rng: np.random.Generator, n: int, width: int, height: int):
    x = rng.integers(0, width, n).astype(np.uint16)
    y = rng.integers(0, height, n).astype(np.uint16)
    t = np.sort(rng.integers(0, 50_000, n)).astype(np.int64) + 1_600_000_000_000
    p = rng.integers(0, 2, n).astype(np.uint8)
    return x, y, t, p


# --------------------------------------------------------------------------- cases

Row = Tuple[str, str, str]


def make_spconv_voxelizer():
    """spconv 2.x's CPU PointToVoxel with the benchmark's settings (comparison only)."""
    from spconv.pytorch.utils import PointToVoxel

    return PointToVoxel(
        vsize_xyz=VOXEL_SIZE,
        coors_range_xyz=EV_WAYMO_RANGE,
        num_point_features=4,
        max_num_voxels=150_000,
        max_num_points_per_voxel=5,
    )


def bench_voxelize(rng, args, bench_data) -> List[Row]:
    rows: List[Row] = []
    # (label, points, the speed bar vs spconv or None)
    uniform = (
        f"{args.points // 1000}k uniform points, Ev-Waymo range",
        uniform_points(rng, args.points),
        4.0,
    )
    inputs = [uniform]
    sweep = load_sweep(bench_data)
    if sweep is not None and not args.quick:
        inputs.append((f"{len(sweep) // 1000}k-point 64-beam sweep (bench_data)", sweep, None))
    elif not args.quick:
        rows.append(("voxelize sweep", "skipped", f"{bench_data} not found"))
    spconv_gen = make_spconv_voxelizer() if importlib.util.find_spec("spconv") else None

    # compile / load the kernels on a tiny input, so that the memory figures below see only the
    # buffers of one call (the heap has not been grown by earlier big calls yet)
    # (ours: a VoxelGenerator, which keeps its hash table between calls as spconv's
    # PointToVoxel keeps its buffers; the memory figures are of a fresh one: construct + call)
    def make_ours():
        return VoxelGenerator(VOXEL_SIZE, EV_WAYMO_RANGE, 5, 150_000)

    make_ours()(uniform_points(rng, 100))
    mems = {label: peak_extra_mb(lambda pts=pts: make_ours()(pts)) for label, pts, _ in inputs}
    generator = make_ours()
    for label, pts, bar in inputs:

        def ours(pts=pts):
            return generator(pts)

        mem = mems[label]
        note = f"{ours()[0].shape[0]} voxels" + (f", peak +{mem:.1f} MB" if mem else "")
        if spconv_gen is None:
            rows.append((f"voxelize: {label}", f"{median_ms(ours, args.runs):8.2f} ms", note))
            continue
        tpts = torch.from_numpy(pts)

        def theirs(tpts=tpts):
            return spconv_gen(tpts)

        # back to back (each with warm caches) and interleaved (each after the other's call)
        ms, sp_ms = median_ms(ours, args.runs), median_ms(theirs, args.runs)
        ms_i, sp_ms_i = median_ms_side_by_side(ours, theirs, args.runs)
        rows.append((f"voxelize: {label}", f"{ms:8.2f} ms", note))
        sp_mem = peak_extra_mb(lambda tpts=tpts: make_spconv_voxelizer()(tpts))
        same = all(np.array_equal(a, b.numpy()) for a, b in zip(ours(), theirs()))
        mem_note = f", peak +{sp_mem:.1f} MB (construct + call)" if sp_mem is not None else ""
        target = f" (target >= {bar:.0f}x)" if bar else ""
        rows.append(
            (
                "  spconv 2.x CPU PointToVoxel, same points",
                f"{sp_ms:8.2f} ms",
                f"ours {sp_ms / ms:.1f}x faster{target}; identical output: {same}{mem_note}",
            )
        )
        rows.append(
            (
                "  ours / spconv timed alternately (cold caches)",
                f"{ms_i:5.2f}/{sp_ms_i:.2f}",
                f"ours {sp_ms_i / ms_i:.1f}x faster{target}",
            )
        )
    return rows


def bench_iou(rng, args) -> List[Row]:
    n = args.boxes
    a, b = random_boxes(rng, n), random_boxes(rng, n)
    ms = median_ms(lambda: boxes_iou_bev(a, b), args.runs)
    rows = [(f"boxes_iou_bev {n}x{n}, spread over the range", f"{ms:8.2f} ms", "target <= 30 ms")]
    ca, cb = random_boxes(rng, n, spread=False), random_boxes(rng, n, spread=False)
    ms_dense = median_ms(lambda: boxes_iou_bev(ca, cb), args.runs)
    rows.append(
        (f"boxes_iou_bev {n}x{n}, all within 2 m (worst case)", f"{ms_dense:8.2f} ms", "no target")
    )
    if importlib.util.find_spec("shapely") is not None and not args.quick:
        rows.append(_shapely_iou_row(a, b))
    return rows


def _shapely_iou_row(a: np.ndarray, b: np.ndarray) -> Row:
    import shapely

    from pcdet_ev.utils.box_utils import boxes_to_corners_3d

    def polys(boxes):
        return shapely.polygons(boxes_to_corners_3d(boxes)[:, :4, :2])

    def shapely_strtree():
        pa, pb = polys(a), polys(b)
        tree = shapely.STRtree(pb)
        ia, ib = tree.query(pa, predicate="intersects")
        inter = shapely.area(shapely.intersection(pa[ia], pb[ib]))
        out = np.zeros((len(a), len(b)))
        out[ia, ib] = inter / (shapely.area(pa[ia]) + shapely.area(pb[ib]) - inter)
        return out

    ms = median_ms(shapely_strtree, 3)
    return ("  shapely 2 + STRtree prefilter, same boxes", f"{ms:8.2f} ms", "reference only")


def bench_nms(rng, args) -> List[Row]:
    n = args.nms_boxes
    boxes = clustered_proposals(rng, n, max(n // 10, 1))
    scores = rng.uniform(0, 1, n)
    ms = median_ms(lambda: nms_rotated(boxes, scores, 0.7), args.runs)
    kept = len(nms_rotated(boxes, scores, 0.7))
    return [
        (
            f"nms_rotated {n} clustered proposals, IoU 0.7",
            f"{ms:8.2f} ms",
            f"{kept} kept; target <= 20 ms",
        )
    ]


def bench_points_in_boxes(rng, args) -> List[Row]:
    pts = uniform_points(rng, args.points)[:, :3]
    boxes = random_boxes(rng, 100)
    ms = median_ms(lambda: points_in_boxes(pts, boxes), args.runs)
    return [(f"points_in_boxes {len(pts) // 1000}k points x 100 boxes", f"{ms:8.2f} ms", "")]


def bench_event_voxel(rng, args) -> List[Row]:
    x, y, t, p = random_events(rng, args.events, 640, 480)
    ms = median_ms(lambda: events_to_voxel_grid(x, y, t, p, 5, 480, 640), args.runs)
    rows = [
        (
            f"events_to_voxel_grid {args.events // 1000}k events, 640x480, 5 bins",
            f"{ms:8.2f} ms",
            "normalised; target <= 30 ms",
        )
    ]
    xr = x.astype(np.float32) + rng.uniform(-0.5, 0.5, len(x)).astype(np.float32)
    yr = y.astype(np.float32) + rng.uniform(-0.5, 0.5, len(y)).astype(np.float32)
    ms_r = median_ms(lambda: events_to_voxel_grid(xr, yr, t, p, 5, 480, 640), args.runs)
    rows.append(("  same, rectified float coordinates (bilinear)", f"{ms_r:8.2f} ms", ""))
    if importlib.util.find_spec("tonic") is not None and not args.quick:
        from tonic.functional import to_voxel_grid_numpy

        ev = np.zeros(len(x), dtype=[("x", "<i8"), ("y", "<i8"), ("t", "<i8"), ("p", "<i8")])
        ev["x"], ev["y"], ev["t"], ev["p"] = x, y, t, p
        ms_t = median_ms(lambda: to_voxel_grid_numpy(ev.copy(), (640, 480, 2), 5), args.runs)
        rows.append(("  tonic to_voxel_grid_numpy, same events", f"{ms_t:8.2f} ms", "no norm."))
    return rows


# --------------------------------------------------------------------------- main


def main(argv: Optional[List[str]] = None) -> Dict[str, List[Row]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes, one run (smoke test)")
    parser.add_argument("--bench-data", type=Path, default=DEFAULT_BENCH_DATA)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.quick:
        args.runs, args.points, args.boxes, args.nms_boxes, args.events = 1, 2000, 50, 200, 5000
    else:
        args.runs, args.points, args.boxes, args.nms_boxes, args.events = (
            7,
            150_000,
            1000,
            4096,
            1_000_000,
        )
    rng = np.random.default_rng(args.seed)
    print(
        f"pcdet_ev ops benchmark | {platform.processor() or platform.machine()} | "
        f"{os.cpu_count()} cores | python {platform.python_version()} | numpy {np.__version__} "
        f"| torch {torch.__version__} | medians of {args.runs} runs after a warm-up",
        flush=True,
    )
    sections = {
        "voxelization": lambda: bench_voxelize(rng, args, args.bench_data),
        "rotated IoU": lambda: bench_iou(rng, args),
        "rotated NMS": lambda: bench_nms(rng, args),
        "points in boxes": lambda: bench_points_in_boxes(rng, args),
        "event voxel grid": lambda: bench_event_voxel(rng, args),
    }
    return run_sections(sections, label_width=58)


def run_sections(
    sections: Dict[str, Callable[[], List[Row]]], label_width: int
) -> Dict[str, List[Row]]:
    """Runs each section, printing its rows as they come; returns {section: rows}."""
    results: Dict[str, List[Row]] = {}
    for name, run in sections.items():
        print(f"\n[{name}]", flush=True)
        results[name] = run()
        for label, value, note in results[name]:
            print(f"  {label:<{label_width}} {value:>12}   {note}", flush=True)
    return results


if __name__ == "__main__":
    main()
    sys.exit(0)
