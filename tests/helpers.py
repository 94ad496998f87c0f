"""Helpers shared by several test files, the one place for them: test files never import each
other (tests/test_test_layout.py checks it). Helpers used by one test file stay in that file."""

from __future__ import annotations

import math
import os
import pickle
import re
import subprocess
import sys
from pathlib import Path
from typing import Callable, Dict, NamedTuple, Optional, Tuple

import numpy as np
import pytest
from PIL import Image

from pcdet_ev.config import ROOT_DIR, cfg_from_yaml_file
from pcdet_ev.ops.event_voxel import events_to_voxel_grid
from pcdet_ev.tracking.association import wrap_angle
from pcdet_ev.utils.box_utils import boxes_to_corners_3d
from pcdet_ev.utils.calibration import Calibration

REPO = Path(__file__).resolve().parents[1]  # the repository root

# --------------------------------------------------------------------------------- registry kinds
# Registry kinds whose input is a whole collated batch: test_batch_contract runs real batches of
# both loaders through every registered module of these kinds (and trains them);
# test_backbones_3d builds the other kinds module by module from synthetic inputs.
WHOLE_BATCH_KINDS = frozenset({"DENSE_HEAD", "ROI_HEAD", "DETECTOR", "DATASET"})


# -------------------------------------- box corners in the camera image (augmentation keeps them)
def project_corners(calib: Calibration, boxes: np.ndarray) -> np.ndarray:
    """(G, 8, 2) pixels of the box corners."""
    corners = boxes_to_corners_3d(np.asarray(boxes[:, :7], np.float64)).reshape(-1, 3)
    uv, _ = calib.lidar_to_img(corners)
    return uv.reshape(-1, 8, 2)


def box_front(boxes: np.ndarray) -> np.ndarray:
    """(G, 3) centre of each box's front face (+dx / 2 along the heading)."""
    h = boxes[:, 6]
    return boxes[:, :3] + np.column_stack([np.cos(h), np.sin(h), 0 * h]) * boxes[:, 3:4] / 2


def assert_same_corner_pixels(uv1: np.ndarray, uv0: np.ndarray, atol: float) -> None:
    """Same pixels per box as sets: a mirror flip permutes the corner order."""
    assert uv1.shape == uv0.shape
    d = np.linalg.norm(uv1[:, :, None, :] - uv0[:, None, :, :], axis=-1)  # (G, 8, 8)
    assert d.min(axis=2).max() <= atol and d.min(axis=1).max() <= atol
    # A bijection: every corner's nearest partner is a different corner.
    nearest = d.argmin(axis=2)
    assert all(len(set(row)) == 8 for row in nearest)


# -------------------------------------------------------- Ev-Waymo fixture in the official layout
EV_WAYMO_SEQ = "segment-fixture_with_camera_labels"
EV_WAYMO_PERIOD = 100_000
EV_WAYMO_T0 = 1_600_000_000_000_000  # Waymo-like absolute microseconds
EV_WAYMO_NAMES = ["Vehicle", "Pedestrian", "Cyclist", "Sign"]


def ev_waymo_random_box(rng: np.random.Generator) -> np.ndarray:
    """(9,) random box [x, y, z, dx, dy, dz, heading, vx, vy] ahead of the ego."""
    return np.array(
        [
            rng.uniform(12, 30),
            rng.uniform(-4, 4),
            rng.uniform(0.5, 1.0),
            rng.uniform(1, 4.5),
            rng.uniform(0.8, 2),
            rng.uniform(1.5, 1.8),
            rng.uniform(-np.pi, np.pi),
            rng.uniform(-5, 5),
            rng.uniform(-1, 1),
        ]
    )


def write_ev_waymo_fixture(
    root: Path,
    frames: int = 3,
    h: int = 48,
    w: int = 64,
    n_points: int = 300,
    n_events: int = 3000,
    seed: int = 0,
    seq: str = EV_WAYMO_SEQ,
) -> dict:
    """One sequence in the official layout; returns what was written (for reference checks)."""
    rng = np.random.default_rng(seed)
    seq_dir = root / seq
    for sub in ("lidar_fov", "image_0", "raw_events"):
        (seq_dir / sub).mkdir(parents=True, exist_ok=True)
    (root / "ImageSets").mkdir(exist_ok=True)
    for split in ("train", "val"):
        (root / "ImageSets" / f"{split}_sample.txt").write_text(f"{seq}.tfrecord\n")
    extrinsic = np.eye(4)  # camera -> vehicle: at (1.5, 0, 2), Waymo axes (x forward)
    extrinsic[:3, 3] = [1.5, 0.0, 2.0]
    intrinsic = np.array([[40.0, 0, w / 2, 0], [0, 40.0, h / 2, 0], [0, 0, 1, 0]])
    infos, events = [], []
    for n in range(frames):
        pts = np.column_stack(
            [
                rng.uniform(1, 40, n_points),
                rng.uniform(-15, 15, n_points),
                rng.uniform(-1.5, 3, n_points),
                rng.uniform(0, 1, n_points),
                rng.uniform(0, 1, n_points),  # elongation: dropped by the loader
            ]
        ).astype(np.float32)
        np.save(seq_dir / "lidar_fov" / f"{n:04d}.npy", pts)
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        Image.fromarray(img).save(seq_dir / "image_0" / f"{n:04d}.png")
        ts = EV_WAYMO_T0 + n * EV_WAYMO_PERIOD
        t = np.sort(rng.integers(ts, ts + EV_WAYMO_PERIOD, n_events))
        ev = np.column_stack(
            [
                rng.integers(0, w, n_events),
                rng.integers(0, h, n_events),
                rng.integers(0, 2, n_events),
                t,
            ]
        ).astype(np.int64)
        np.savez(seq_dir / "raw_events" / f"{n:04d}.npz", data=ev)  # events of [t_n, t_n+1)
        events.append(ev)
        base = np.stack([ev_waymo_random_box(rng) for _ in range(4)])
        annos = []
        for i in range(10):
            boxes = base.copy()
            boxes[:, 0] += boxes[:, 7] * i / 100  # moves along x between label times
            boxes[:, 6] += 0.05 * i
            keep = np.arange(4) if i < 5 else np.array([0, 2, 3])  # object b leaves at t = 0.5
            annos.append(
                {
                    "name": np.array(EV_WAYMO_NAMES)[keep],
                    "gt_boxes_lidar": boxes[keep],
                    "obj_ids": np.array(["a", "b", "c", "d"])[keep],
                    "difficulty": np.zeros(len(keep), np.int32),
                    "num_points_in_gt": np.full(len(keep), 10, np.int32),
                }
            )
        infos.append(
            {
                "sample_idx": n,
                "sequence_name": seq,
                "time_stamp": ts,
                "lidar_path": f"{seq}/lidar_fov/{n:04d}.npy",
                "event_path": f"{seq}/raw_events/{n:04d}.npz",
                "pose": np.eye(4),
                "image": {
                    "image_shape_0": (h, w),
                    "image_0_extrinsic": extrinsic,
                    "image_0_intrinsic": intrinsic,
                    "image_0_path": f"{seq}/image_0/{n:04d}.png",
                },
                "annos": annos,
            }
        )
    with open(seq_dir / f"{seq}_interpolate_fov_bbox_lidar_check.pkl", "wb") as f:
        pickle.dump(infos, f)
    return {"infos": infos, "events": events, "h": h, "w": w}


def ev_waymo_fixture_cfg(root: Path, **overrides) -> dict:
    """The shipped Ev-Waymo dataset config on the fixture at root (keys overridden)."""
    cfg = cfg_from_yaml_file(REPO / "cfgs/dataset_configs/ev_waymo_dataset.yaml")
    cfg.DATA_PATH = str(root)
    cfg.DATA_PROCESSOR[2].MAX_NUMBER_OF_VOXELS = {"train": 2000, "test": 2000}
    for key, value in overrides.items():
        cfg[key] = value
    return cfg


# -------------------------------- DSEC raw files and the DSEC-3DOD fixture in the official layout
DSEC_SEQS = ["zurich_city_00_a", "zurich_city_01_b"]
DSEC_PERIOD = 100_000
DSEC_T_OFFSET = 50_000_000  # DSEC-like t_offset (us) of events.h5
DSEC_SH, DSEC_SW = 48, 64  # small event sensor / image file (the real one is 480 x 640)
DSEC_FX, DSEC_CX, DSEC_CY = 40.0, 32.0, 24.0
DSEC_CAM_POS = np.array([0.5, 0.0, 1.5])
# camera -> LiDAR rotation: camera z (forward) = LiDAR x, camera x (right) = -y, camera y = -z.
DSEC_R_LIDAR_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
DSEC_NAMES = ["Vehicle", "Pedestrian", "Cyclist"]
# uzh-rpg/DSEC scripts/utils/eventslicer.py unit-test vector (REFERENCE_NOTES).
DSEC_UNIT_T = [0, 500, 2100, 5000, 5000, 7100, 7200, 7200, 8100, 9000]


def reference_ms_to_idx(t):
    """Plain loop: for each ms up to the last event, the first index with t >= 1000 ms."""
    if not t:
        return []
    table = []
    for ms in range(t[-1] // 1000 + 1):
        idx = 0
        while idx < len(t) and t[idx] < ms * 1000:
            idx += 1
        table.append(idx)
    return table


def write_dsec_events_h5(path, t_rel, x, y, p, ms_to_idx=None):
    """events.h5 in the DSEC layout: t_rel in us after DSEC_T_OFFSET, ms_to_idx (default: the
    reference_ms_to_idx of t_rel) and t_offset."""
    h5py = pytest.importorskip("h5py")
    with h5py.File(path, "w") as f:
        f.create_dataset("events/t", data=np.asarray(t_rel, np.uint32))
        f.create_dataset("events/x", data=np.asarray(x, np.uint16))
        f.create_dataset("events/y", data=np.asarray(y, np.uint16))
        f.create_dataset("events/p", data=np.asarray(p, np.uint8))
        table = reference_ms_to_idx(list(map(int, t_rel))) if ms_to_idx is None else ms_to_idx
        f.create_dataset("ms_to_idx", data=np.asarray(table, np.uint64))
        f.create_dataset("t_offset", data=np.int64(DSEC_T_OFFSET))


def write_dsec_rectify_map(path, shift_x=0.0):
    """rectify_map.h5 of the DSEC_SH x DSEC_SW sensor: identity, plus shift_x in x."""
    ys, xs = np.mgrid[0:DSEC_SH, 0:DSEC_SW].astype(np.float32)
    h5py = pytest.importorskip("h5py")
    with h5py.File(path, "w") as f:
        f.create_dataset("rectify_map", data=np.stack([xs + shift_x, ys], axis=-1))


def dsec_extrinsic() -> np.ndarray:
    """(4, 4) camera -> LiDAR."""
    e = np.eye(4)
    e[:3, :3] = DSEC_R_LIDAR_CAM
    e[:3, 3] = DSEC_CAM_POS
    return e


def dsec_random_box(rng):
    """(9,) random box [x, y, z, dx, dy, dz, heading, vx, vy] ahead of the ego."""
    return np.array(
        [
            rng.uniform(10, 25),
            rng.uniform(-3, 3),
            rng.uniform(-0.5, 0.5),
            rng.uniform(1, 4.5),
            rng.uniform(0.8, 2),
            rng.uniform(1.5, 1.8),
            rng.uniform(-np.pi, np.pi),
            rng.uniform(-5, 5),
            rng.uniform(-1, 1),
        ]
    )


def write_dsec_fixture(root: Path, frames: int = 3, seed: int = 0, n_events: int = 1500) -> dict:
    """Two sequences in the official DSEC-3DOD layout; returns what was written."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    for split in ("train", "val"):
        (root / f"detection_{split}_sample_new.txt").write_text("\n".join(DSEC_SEQS) + "\n")
    written: dict = {}
    for s, seq in enumerate(DSEC_SEQS):
        d = root / seq
        for sub in ("disparity_pts", "lidar", "image_0", "raw_events", "voxel", "events/left"):
            (d / sub).mkdir(parents=True, exist_ok=True)
        infos = []
        # The unit-vector events lie before the first frame: in no window.
        all_t, all_x, all_y, all_p = [list(DSEC_UNIT_T)], [[3] * 10], [[4] * 10], [[1] * 10]
        for n in range(frames):
            number = 10 + 2 * n  # event_0_path's number; the interval after it is number + 2
            ts = DSEC_T_OFFSET + 20_000 + n * DSEC_PERIOD
            disp = np.column_stack(
                [rng.uniform(2, 60, 80), rng.uniform(-20, 20, 80), rng.uniform(-1.5, 2, 80)]
            ).astype(np.float32)
            lidar = np.column_stack(
                [rng.uniform(2, 60, 50), rng.uniform(-20, 20, 50), rng.uniform(-1.5, 2, 50)]
            ).astype(np.float32)
            np.save(d / "disparity_pts" / f"{number:06d}.npy", disp)
            np.save(d / "lidar" / f"{number:06d}.npy", lidar)
            Image.fromarray(rng.integers(0, 256, (DSEC_SH, DSEC_SW, 3), dtype=np.uint8)).save(
                d / "image_0" / f"{number:06d}.png"
            )
            t = np.sort(rng.integers(ts, ts + DSEC_PERIOD, n_events))
            x, y = rng.integers(0, DSEC_SW, n_events), rng.integers(0, DSEC_SH, n_events)
            p = rng.integers(0, 2, n_events)
            np.save(d / "raw_events" / f"{number + 2:06d}.npy", np.column_stack([t, x, y, p]))
            for j in range(1, 10):
                m = t < ts + j * 10_000
                grid = events_to_voxel_grid(
                    x[m], y[m], t[m], p[m] * 2 - 1, 5, DSEC_SH, DSEC_SW, True, ts, ts + j * 10_000
                )
                np.savez(d / "voxel" / f"{number + 2:06d}_{j}.npz", voxel=grid)
            all_t.append(t - DSEC_T_OFFSET)
            all_x.append(x)
            all_y.append(y)
            all_p.append(p)
            base = np.stack([dsec_random_box(rng) for _ in range(3)])
            annos = []
            for i in range(10):
                boxes = base.copy()
                boxes[:, 0] += boxes[:, 7] * i / 100
                annos.append(
                    {
                        "name": np.array(DSEC_NAMES),
                        "gt_boxes_lidar": boxes,
                        "obj_ids": np.array([f"{seq}-a", f"{seq}-b", f"{seq}-c"]),
                        "difficulty": np.zeros(3, np.int32),
                        "num_points_in_gt": np.full(3, 10, np.int32),
                    }
                )
            infos.append(
                {
                    "sample_idx": n,
                    "sequence_name": seq,
                    "sequence_len": frames,
                    "time_stamp": ts,
                    "pose": np.eye(4),
                    "lidar_path": f"{seq}/lidar/{number:06d}.npy",
                    "disparity_path": f"{seq}/disparity_pts/{number:06d}.npy",
                    "image": {
                        "image_shape_0": (DSEC_SH, DSEC_SW),
                        "image_0_extrinsic": dsec_extrinsic(),
                        "image_0_intrinsic": np.array(
                            [[DSEC_FX, 0, DSEC_CX, 0], [0, DSEC_FX, DSEC_CY, 0], [0, 0, 1, 0]]
                        ),
                        "image_0_path": f"{seq}/image_0/{number:06d}.png",
                        "event_0_path": f"{seq}/events/{number:06d}.png",
                    },
                    "annos": annos,
                }
            )
            written[(s, n)] = {"disp": disp, "lidar": lidar, "events": (t, x, y, p), "ts": ts}
        t_rel = np.concatenate(all_t)
        write_dsec_events_h5(
            d / "events/left/events.h5",
            t_rel,
            np.concatenate(all_x),
            np.concatenate(all_y),
            np.concatenate(all_p),
        )
        write_dsec_rectify_map(d / "events/left/rectify_map.h5")
        with open(d / f"{seq}_interpolate_lidar_check.pkl", "wb") as f:
            pickle.dump(infos, f)
    return written


def dsec_fixture_cfg(root: Path, **overrides):
    """The shipped DSEC-3DOD dataset config on the fixture at root (EVENTS_<KEY>: EVENTS.<KEY>)."""
    cfg = cfg_from_yaml_file(REPO / "cfgs/dataset_configs/dsec3dod_dataset.yaml")
    cfg.DATA_PATH = str(root)
    cfg.EVENTS.SENSOR_SIZE = [DSEC_SH, DSEC_SW]
    cfg.DATA_PROCESSOR[2].MAX_NUMBER_OF_VOXELS = {"train": 2000, "test": 2000}
    for key, value in overrides.items():
        if key.startswith("EVENTS_"):
            cfg.EVENTS[key[len("EVENTS_") :]] = value
        else:
            cfg[key] = value
    return cfg


def dsec_model_cfg(path, root, score_thresh: float | None = 0.0):
    """A DSEC model config on the fixture at root, at the fixture's sensor size and scale 1.0: the
    48 x 64 images at the official 0.5 scale leave 1 x 1 cells at the image encoder's stride 32,
    where training-mode BN has one value (the real 240 x 320 do not). score_thresh sets
    MODEL.POST_PROCESSING.SCORE_THRESH (0.0: an untrained model keeps its boxes); None leaves the
    config's."""
    cfg = cfg_from_yaml_file(path)
    cfg.DATA_CONFIG.DATA_PATH = str(root)
    cfg.DATA_CONFIG.EVENTS.SENSOR_SIZE = [DSEC_SH, DSEC_SW]
    cfg.DATA_CONFIG.IMAGE_SCALE = 1.0
    cfg.DATA_CONFIG.EVENT_SCALE = 1.0
    if score_thresh is not None:
        cfg.MODEL.POST_PROCESSING.SCORE_THRESH = score_thresh
    return cfg


def assert_same_samples(got, ref: list) -> None:
    """A dataset's samples equal `ref` (samples read before, e.g. from another layout of the
    same files): points, image, event grids, GT at t = 0 and the frame id."""
    assert len(got) == len(ref)
    for k in range(len(ref)):
        a, b = got[k], ref[k]
        assert set(a) == set(b)
        for key in ("points", "images", "event_voxels", "gt_boxes", "gt_names", "gt_obj_ids"):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        assert a["frame_id"] == b["frame_id"]


def store_annos_as_object_arrays(pkl: Path) -> None:
    """Rewrites an info pkl with each info's `annos` list as a 1-D object array of the same anno
    dicts (how a pkl may hold them: the official loaders wrap annos with np.array themselves)."""
    infos = pickle.loads(pkl.read_bytes())
    for info in infos:
        annos = np.empty(len(info["annos"]), dtype=object)
        annos[:] = info["annos"]
        info["annos"] = annos
    pkl.write_bytes(pickle.dumps(infos))


def small_training_step(cfg) -> None:
    """An Ev3DOD config's training step at test size: 2 random blind times per sample and 32 RoIs
    (the shipped 10 x 128 cost 10 s a step here and take the same code path); the network is
    built from the config unchanged. Other configs are left as they are."""
    head = cfg.MODEL.get("EVENT_ROI_HEAD")
    if head is None:
        return
    cfg.DATA_CONFIG.BLIND_TIMES.train = 2
    head.TARGET_CONFIG.ROI_PER_IMAGE = 32


def train_step_and_predict(cfg, dataset_cls) -> tuple:
    """Builds cfg's model on dataset_cls (train and test splits of cfg.DATA_CONFIG), runs one
    training step (finite loss, backward) and one eval forward of a test sample; returns
    (the first prediction dict (Ev3DOD: of the first blind time), the predictions, the test
    batch)."""
    import torch

    from pcdet_ev.datasets import DatasetTemplate
    from pcdet_ev.models import build_network, load_data_to_gpu

    train_set = dataset_cls(dataset_cfg=cfg.DATA_CONFIG, class_names=cfg.CLASS_NAMES,
                            training=True)  # fmt: skip
    torch.manual_seed(0)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), train_set)
    batch = load_data_to_gpu(DatasetTemplate.collate_batch([train_set[0]]), "cpu")
    ret, _, _ = model(batch)
    ret["loss"].backward()
    assert torch.isfinite(ret["loss"])
    model.eval()
    test_set = dataset_cls(dataset_cfg=cfg.DATA_CONFIG, class_names=cfg.CLASS_NAMES,
                           training=False)  # fmt: skip
    batch = load_data_to_gpu(DatasetTemplate.collate_batch([test_set[0]]), "cpu")
    with torch.no_grad():
        preds, _ = model(batch)
    return preds[0][0] if isinstance(preds[0], list) else preds[0], preds, batch


# -------------------------------------------- blind-time scenes with known kinematics (baselines)
SCENE_BOX_SIZES = {
    "Vehicle": (4.5, 1.9, 1.6),
    "Pedestrian": (0.8, 0.8, 1.75),
    "Cyclist": (1.8, 0.7, 1.7),
}


def planar_pose(x, y, z, yaw):
    """(4, 4) pose at (x, y, z) turned by yaw about z."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, z], [0, 0, 0, 1]], dtype=np.float64)


def ego_pose(tau, speed=1.2, yaw_rate=0.04):
    """The ego on a CTRV path: tau in active periods, speed in metres per period."""
    yaw = 0.3 + yaw_rate * tau
    x = 100.0 + speed / yaw_rate * (math.sin(yaw) - math.sin(0.3))
    y = -50.0 + speed / yaw_rate * (math.cos(0.3) - math.cos(yaw))
    return planar_pose(x, y, 2.0 + 0.01 * tau, yaw)


def linear_motion(p0, v, heading, vz=0.0):
    """Constant velocity v (and vz) from p0 at a fixed heading: tau -> (x, y, z, heading)."""
    return lambda tau: (p0[0] + v[0] * tau, p0[1] + v[1] * tau, p0[2] + vz * tau, heading)


def turning_motion(centre, radius, angle0, omega, offset=0.0, z=0.0):
    """A point on a circle at angular rate omega; heading along the velocity plus offset."""

    def state(tau):
        a = angle0 + omega * tau
        heading = a + math.copysign(math.pi / 2, omega) + offset
        return (centre[0] + radius * math.cos(a), centre[1] + radius * math.sin(a), z, heading)

    return state


def make_scene_infos(objects, num_frames, seq="seq_a", ego=ego_pose, points=100):
    """100 FPS infos: objects = [(class, motion(tau) -> world (x, y, z, heading))]."""
    infos = []
    for k in range(num_frames):
        pose = ego(k)
        inv = np.linalg.inv(pose)
        yaw = math.atan2(pose[1, 0], pose[0, 0])
        annos = []
        for i in range(10):
            tau = k + i / 10
            rows = []
            for cls, motion in objects:
                x, y, z, heading = motion(tau)
                local = inv @ np.array([x, y, z, 1.0])
                rows.append(
                    [*local[:3], *SCENE_BOX_SIZES[cls], float(wrap_angle(heading - yaw)), 0.0, 0.0]
                )
            n = len(objects)
            annos.append(
                {
                    "name": np.array([cls for cls, _ in objects], dtype=str),
                    "gt_boxes_lidar": np.array(rows, dtype=np.float64).reshape(n, 9),
                    "obj_ids": np.array([f"obj{j}" for j in range(n)]),
                    "difficulty": np.zeros(n, dtype=np.int32),
                    "num_points_in_gt": np.full(n, points, dtype=np.int32),
                }
            )
        infos.append(
            {
                "sequence_name": seq,
                "sample_idx": k,
                "time_stamp": 1_000_000 + 100_000 * k,
                "pose": pose,
                "annos": annos,
            }
        )
    return infos


def gt_boxes_by_key(infos):
    """{(frame_id, time_index): (G, 7) GT boxes} of the infos."""
    from pcdet_ev.evaluation.blind_time import frame_id_of

    return {
        (frame_id_of(info), i): info["annos"][i]["gt_boxes_lidar"][:, :7]
        for info in infos
        for i in range(10)
    }


def max_box_error(preds, infos, frames=None):
    """Worst absolute centre / size / wrapped-heading error of preds against the GT (of frames)."""
    gt = gt_boxes_by_key(infos)
    worst = 0.0
    for p in preds:
        if frames is not None and p["frame_id"] not in frames:
            continue
        ref = gt[(p["frame_id"], p["time_index"])]
        err = np.abs(p["boxes_lidar"][:, :6] - ref[:, :6]).max(initial=0.0)
        err_h = np.abs(wrap_angle(p["boxes_lidar"][:, 6] - ref[:, 6])).max(initial=0.0)
        worst = max(worst, float(err), float(err_h))
    return worst


MOVING_LINEAR = [
    ("Vehicle", linear_motion((130.0, -40.0, 1.0), (1.5, 0.4), math.atan2(0.4, 1.5), vz=0.02)),
    ("Vehicle", linear_motion((120.0, -20.0, 1.0), (-1.0, 0.0), math.pi)),
    ("Pedestrian", linear_motion((110.0, -30.0, 0.9), (0.1, -0.12), 1.0)),  # heading != velocity
    ("Cyclist", linear_motion((140.0, -35.0, 0.9), (0.0, -0.6), -math.pi / 2)),
]
MOVING_TURNING = [
    ("Vehicle", turning_motion((130.0, -40.0), 20.0, 0.2, 0.07)),
    ("Vehicle", turning_motion((120.0, -20.0), 12.0, 2.5, -0.11)),
    ("Cyclist", turning_motion((105.0, -30.0), 6.0, -1.0, 0.15, offset=0.05)),
    # the heading crosses +-pi along this path
    ("Vehicle", turning_motion((140.0, -60.0), 15.0, 0.0, 0.09, offset=math.pi - 1.0)),
]


# --------------------------------------- tools/train.py and tools/test.py run as a user runs them
def run_tool(tool: str, args: list, cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    """tools/<tool> in a subprocess from cwd, one OpenMP thread; never raises on failure."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, str(ROOT_DIR / "tools" / tool), *args]
    return subprocess.run(
        cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env, check=False
    )


def tiny_tool_args(cfg: Path, data: Path, out: Path) -> list:
    """Tool arguments: cfg, batch 2, no workers, output to out, one thread."""
    return [
        "--cfg_file",
        str(cfg),
        "--batch_size",
        "2",
        "--workers",
        "0",
        "--output_dir",
        str(out),
        "--no_progress",
        "--threads",
        "1",
    ]


def data_path_args(data: Path) -> list:
    """--set DATA_CONFIG.DATA_PATH to data."""
    return ["--set", "DATA_CONFIG.DATA_PATH", str(data)]


class TrainedRun(NamedTuple):
    """One finished tools/train.py run: its experiment folder and its process."""

    out: Path
    result: subprocess.CompletedProcess


def train_once_per_config(
    tmp_path_factory: pytest.TempPathFactory, data: Path, train_args: list, sets: list = ()
) -> Callable[[Path], TrainedRun]:
    """train.py (tiny_tool_args + train_args, then --set DATA_PATH data + sets) of a config,
    run at its first call and remembered: returned by a module-scoped fixture, it lets every
    test of one config's trained checkpoint share a single training (each is ~20 s)."""
    runs: Dict[Path, TrainedRun] = {}

    def train(cfg: Path) -> TrainedRun:
        if cfg not in runs:
            out = tmp_path_factory.mktemp(f"train_{cfg.stem}") / "exp"
            args = tiny_tool_args(cfg, data, out) + train_args + data_path_args(data) + list(sets)
            runs[cfg] = TrainedRun(out, run_tool("train.py", args, cwd=out.parent))
        return runs[cfg]

    return train


def oracle_cache_use(out: Path) -> Optional[Tuple[str, Path]]:
    """('read from' | 'cached in', file) of the oracle_sensor cache as the newest test.py log
    of the experiment out names it (eval_loop.cached_oracle_predictions); None: no cache used."""
    log = sorted((out / "eval").glob("log_eval_*.txt"))[-1].read_text()
    found = re.findall(r"oracle_sensor:? predictions .*(read from|cached in) (\S+)$", log, re.M)
    return (found[-1][0], Path(found[-1][1])) if found else None


def gt_track_prior(dataset, velocity=(0.5, -0.2, 0.0), yaw_rate=0.02) -> None:
    """Gives `dataset` a track prior table (DatasetTemplate.track_prior) with one confirmed row
    per t = 0 GT box of each frame, all moving at `velocity` (m per period) and `yaw_rate`:
    a MOTION_PRIOR head's input without running stage 1."""
    from pcdet_ev.utils.frames import frame_id_of

    table = {}
    for info in dataset.infos:
        anno = info["annos"][0]
        boxes = np.asarray(anno["gt_boxes_lidar"], dtype=np.float32).reshape(-1, 9)
        names = list(np.asarray(anno["name"]).reshape(-1))
        labels = [dataset.class_names.index(n) + 1 if n in dataset.class_names else 0
                  for n in names]  # fmt: skip
        rows = np.zeros((len(boxes), 10), np.float32)
        rows[:, 0:3] = boxes[:, 0:3]
        rows[:, 3:6] = velocity
        rows[:, 6] = yaw_rate
        rows[:, 7] = 1.0
        rows[:, 8] = labels
        rows[:, 9] = 5.0  # hits: a track of five updates
        table[frame_id_of(info)] = rows
    dataset.track_prior = table


TRACK_MOTION = (1.0, -0.5, 0.0, 0.05)  # vx, vy, vz (m per period), yaw rate (rad per period)


def constant_track_table(dataset, pred0: dict, hits: float) -> np.ndarray:
    """Gives `dataset` a track prior table whose every frame holds the rows (K, 10) of the
    stage-1 boxes pred0 (a pred_dict), each on a confirmed track of `hits` updates moving at
    TRACK_MOTION; returns the rows."""
    from pcdet_ev.utils.frames import frame_id_of

    boxes0 = pred0["pred_boxes"].numpy()
    rows = np.zeros((len(boxes0), 10), np.float32)
    rows[:, 0:3] = boxes0[:, 0:3]
    rows[:, 3:7] = TRACK_MOTION
    rows[:, 7] = 1.0
    rows[:, 8] = pred0["pred_labels"].numpy()
    rows[:, 9] = hits
    dataset.track_prior = {frame_id_of(info): rows for info in dataset.infos}
    return rows


def assert_moved_by_track_motion(got, boxes0, t: float) -> None:
    """got (K, 7) torch boxes are boxes0 (K, 7) moved t periods at TRACK_MOTION (the heading
    modulo pi)."""
    import torch

    vx, vy, vz, yaw_rate = TRACK_MOTION
    want = torch.as_tensor(boxes0).clone()
    want[:, 0] += vx * t
    want[:, 1] += vy * t
    want[:, 2] += vz * t
    want[:, 6] += yaw_rate * t
    torch.testing.assert_close(got[:, 0:3], want[:, 0:3], atol=1e-4, rtol=1e-4)
    delta = torch.remainder(got[:, 6] - want[:, 6] + math.pi / 2, math.pi) - math.pi / 2
    assert delta.abs().max() < 1e-4
