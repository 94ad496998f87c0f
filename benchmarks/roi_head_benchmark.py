"""Speed of the RoI head's ball query and of RGBLiDARRoIHead's forward on a LiDAR-like frame.

    python benchmarks/roi_head_benchmark.py            # 2 samples x 128 RoIs, 1 torch thread
    python benchmarks/roi_head_benchmark.py --threads 2 --runs 3

The frame is a 64-beam, 180-degree sweep over a ground plane with parked-car boxes (Ev-Waymo
range [0, -75.2, -2, 75.2, 75.2, 4], voxels 0.1 x 0.1 x 0.15 m), with building facades,
trees and vegetation clutter, giving ~20k voxel-point
centroids at x_conv3 (stride 4) per sample. The sparse levels are the voxels of the points at
strides 4 / 8 with random features of LoGoNet's widths (32 / 64): the head's cost does not depend
on the backbone. RoIs are jittered car boxes. Prints medians of `--runs` after one warm-up.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from typing import Dict, List, Optional

import numpy as np
import torch

from pcdet_ev.models.roi_heads import RGBLiDARRoIHead
from pcdet_ev.ops.roi_query import ball_query_centroids
from pcdet_ev.ops.sparse import SparseConvTensor
from pcdet_ev.ops.voxelize import voxel_point_centroids

PC_RANGE = [0.0, -75.2, -2.0, 75.2, 75.2, 4.0]
VOXEL = [0.1, 0.1, 0.15]
SPARSE_SHAPE = {"x_conv3": [11, 376, 188], "x_conv4": [5, 188, 94]}
CHANNELS = {"x_conv1": 8, "x_conv2": 16, "x_conv3": 32, "x_conv4": 64}
STRIDES = {"x_conv1": 1, "x_conv2": 2, "x_conv3": 4, "x_conv4": 8}


def lidar_frame(rng: np.random.Generator, num_cars: int = 60):
    """Points (N, 4) [x, y, z, intensity] and car boxes (num_cars, 7) of one frame."""
    elev = np.deg2rad(np.linspace(-17.6, 2.4, 64))
    azim = np.linspace(-np.pi / 2, np.pi / 2, 1300)
    e, a = np.meshgrid(elev, azim, indexing="ij")
    d = np.stack((np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)), -1).reshape(-1, 3)
    sensor_z, ground_z = 0.0, -1.8
    t = np.where(d[:, 2] < -1e-3, (ground_z - sensor_z) / np.minimum(d[:, 2], -1e-3), np.inf)
    cars = np.c_[
        rng.uniform(5, 70, num_cars),
        rng.uniform(-40, 40, num_cars),
        np.full(num_cars, ground_z + 0.8),
        rng.uniform(3.8, 4.8, num_cars),
        rng.uniform(1.7, 2.0, num_cars),
        rng.uniform(1.4, 1.7, num_cars),
        rng.uniform(-np.pi, np.pi, num_cars),
    ]
    # Building facades at |y| = 18-35 m, with gaps at 18/22 m (the farther ones show behind).
    for wall_y in (22.0, -18.0, 35.0, -30.0):
        tw = wall_y / np.where(np.abs(d[:, 1]) > 1e-6, d[:, 1], 1e-6)
        hx, hz = tw * d[:, 0], sensor_z + tw * d[:, 2]
        ok = (tw > 0) & (hz > ground_z) & (hz < 4.0) & (tw < t)
        if abs(wall_y) < 30:
            ok &= np.sin(hx * 0.7) < 0.3
        t = np.where(ok, tw, t)
    # Trees / poles: vertical cylinders of radius 0.3-1.5 m.
    for _ in range(120):
        x, y, r = rng.uniform(3, 75), rng.uniform(-35, 35), rng.uniform(0.3, 1.5)
        b = d[:, 0] * x + d[:, 1] * y
        hor = d[:, 0] ** 2 + d[:, 1] ** 2
        disc = b * b - hor * (x * x + y * y - r * r)
        th = np.where(disc > 0, (b - np.sqrt(np.maximum(disc, 0))) / np.maximum(hor, 1e-9), np.inf)
        hz = sensor_z + th * d[:, 2]
        ok = (th > 0) & (hz > ground_z) & (hz < 3.5)
        t = np.where(ok & (th < t), th, t)
    # Rays against each car's bounding circle (cheap stand-in for the box surface).
    for x, y, z, dx, dy, dz, _ in cars:
        r = 0.5 * math.hypot(dx, dy)
        b = d[:, 0] * x + d[:, 1] * y
        disc = b * b - (x * x + y * y - r * r)
        hit = disc > 0
        th = np.where(hit, b - np.sqrt(np.maximum(disc, 0)), np.inf)
        hz = sensor_z + th * d[:, 2]
        ok = hit & (th > 0) & (np.abs(hz - z) < dz / 2) & (th < t)
        t = np.where(ok, th, t)
    keep = np.isfinite(t) & (t < 100)
    pts = d[keep] * t[keep, None] + [0, 0, sensor_z] + rng.normal(0, 0.02, (keep.sum(), 3))
    # Vegetation / clutter: point clusters near the ground (what a plain ray model misses).
    centres = np.c_[rng.uniform(2, 75, 450), rng.uniform(-40, 40, 450), rng.uniform(-1.5, 1.0, 450)]
    sizes = rng.integers(20, 60, 450)
    clutter = np.repeat(centres, sizes, axis=0) + rng.normal(0, 0.8, (sizes.sum(), 3))
    pts = np.concatenate((pts, clutter))
    inside = np.all((pts >= PC_RANGE[:3]) & (pts < PC_RANGE[3:]), axis=1)
    pts = pts[inside]
    return np.c_[pts, rng.uniform(0, 1, len(pts))].astype(np.float32), cars.astype(np.float32)


def make_batch(batch_size: int, num_rois: int, seed: int = 0) -> Dict:
    rng = np.random.default_rng(seed)
    points, rois = [], []
    for b in range(batch_size):
        p, cars = lidar_frame(rng)
        points.append(np.c_[np.full(len(p), b), p])
        pick = cars[rng.integers(0, len(cars), num_rois)]
        jitter = rng.normal(0, 1, (num_rois, 7)) * [0.5, 0.5, 0.1, 0.2, 0.1, 0.1, 0.1]
        rois.append(pick + jitter.astype(np.float32))
    pts = torch.from_numpy(np.concatenate(points).astype(np.float32))
    levels = {}
    for name in ("x_conv3", "x_conv4"):
        coords, _, _ = voxel_point_centroids(
            pts[:, 1:4], VOXEL, PC_RANGE, STRIDES[name], pts[:, 0].long()
        )
        shape = SPARSE_SHAPE[name]
        ok = (coords[:, 1] < shape[0]) & (coords[:, 2] < shape[1]) & (coords[:, 3] < shape[2])
        coords = coords[ok]
        feats = torch.randn(coords.shape[0], CHANNELS[name])
        levels[name] = SparseConvTensor(feats, coords.int(), shape, batch_size)
    rois_t = torch.from_numpy(np.stack(rois))
    rois_t[..., 3:6] = rois_t[..., 3:6].abs()
    return {
        "batch_size": batch_size,
        "points": pts,
        "multi_scale_3d_features": levels,
        "multi_scale_3d_strides": dict(STRIDES),
        "rois": rois_t,
        "roi_scores": torch.rand(batch_size, num_rois),
        "roi_labels": torch.ones(batch_size, num_rois, dtype=torch.long),
    }


def timed(fn, runs: int) -> Dict[str, float]:
    fn()  # warm-up (numba compilation is cached, torch allocator warm)
    wall, cpu = [], []
    for _ in range(runs):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return {"wall_ms": 1e3 * statistics.median(wall), "cpu_ms": 1e3 * statistics.median(cpu)}


def main(argv: Optional[List[str]] = None) -> Dict[str, Dict[str, float]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--rois", type=int, default=128)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    batch = make_batch(args.batch_size, args.rois)
    head = RGBLiDARRoIHead(
        model_cfg={"NAME": "RGBLiDARRoIHead"},
        input_channels=128,
        backbone_channels=CHANNELS,
        point_cloud_range=PC_RANGE,
        voxel_size=VOXEL,
    ).eval()
    results: Dict[str, Dict[str, float]] = {}

    cents = {
        k: head.voxel_centroids_of_level(batch["points"], sp, STRIDES[k])
        for k, sp in batch["multi_scale_3d_features"].items()
    }
    n_pts = batch["points"].shape[0] // args.batch_size
    n3 = cents["x_conv3"]["xyz"].shape[0] // args.batch_size
    n4 = cents["x_conv4"]["xyz"].shape[0] // args.batch_size
    print(
        f"[input] {n_pts} points, {n3} x_conv3 / {n4} x_conv4 centroids per sample; "
        f"{args.batch_size} x {args.rois} RoIs = {args.batch_size * args.rois * 216} grid points; "
        f"torch threads {args.threads}"
    )

    def centroids():
        for k, sp in batch["multi_scale_3d_features"].items():
            head.voxel_centroids_of_level(batch["points"], sp, STRIDES[k])

    results["centroids (2 levels)"] = timed(centroids, args.runs)
    from pcdet_ev.models.model_utils.roi_grid_pool import get_global_grid_points_of_roi

    grid, _ = get_global_grid_points_of_roi(batch["rois"].view(-1, 7), 6)
    grid = grid.reshape(-1, 3).contiguous()
    gb = torch.arange(args.batch_size).repeat_interleave(args.rois * 216)
    for name, radii in (("x_conv3", (0.8, 1.2)), ("x_conv4", (1.2, 2.4))):
        c = cents[name]
        for r in radii:
            results[f"ball query {name} r={r}"] = timed(
                lambda c=c, r=r: ball_query_centroids(grid, gb, c["xyz"], c["batch_idx"], r, 8),
                args.runs,
            )

    # ~100k centroids (x_conv2, stride 2) x ~110k queries (2 x 256 RoIs): the kernel's target.
    pts = batch["points"]
    c2, xyz2, _ = voxel_point_centroids(pts[:, 1:4], VOXEL, PC_RANGE, 2, pts[:, 0].long())
    grid2, _ = get_global_grid_points_of_roi(batch["rois"].repeat(1, 2, 1).view(-1, 7), 6)
    grid2 = grid2.reshape(-1, 3).contiguous()
    gb2 = torch.arange(args.batch_size).repeat_interleave(2 * args.rois * 216)
    print(f"[input] stress: {xyz2.shape[0]} x_conv2 centroids, {grid2.shape[0]} queries")
    for r in (0.4, 0.8):
        results[f"ball query stress r={r}"] = timed(
            lambda r=r: ball_query_centroids(grid2, gb2, xyz2, c2[:, 0], r, 16), args.runs
        )

    def forward():
        with torch.no_grad():
            head(dict(batch, voxel_centroids={}))

    results["head forward (eval)"] = timed(forward, args.runs)

    # Training: 512 proposals per sample -> 128 sampled RoIs, forward + loss + backward.
    train_batch = dict(batch)
    train_batch["rois"] = batch["rois"].repeat(1, 4, 1)
    train_batch["rois"][..., :2] += torch.randn(train_batch["rois"][..., :2].shape) * 0.5
    train_batch["roi_scores"] = torch.rand(args.batch_size, 4 * args.rois)
    train_batch["roi_labels"] = torch.ones(args.batch_size, 4 * args.rois, dtype=torch.long)
    gt = batch["rois"][:, :20].clone()
    train_batch["gt_boxes"] = torch.cat((gt, torch.ones(args.batch_size, 20, 1)), dim=-1)
    head.train()

    def train_step():
        head(dict(train_batch, voxel_centroids={}))
        loss, _ = head.get_loss()
        loss.backward()

    results["head train step (fwd + bwd)"] = timed(train_step, args.runs)
    for name, r in results.items():
        print(f"[{name}] {r['wall_ms']:.1f} ms wall, {r['cpu_ms']:.1f} ms cpu")
    return results


if __name__ == "__main__":
    main()
