"""Ground-truth database augmentation (OpenPCDet's ``gt_sampling`` / ``DataBaseSampler``) and the
database it reads (``write_gt_database``, run by ``tools/create_data.py gt_database``).

The database (OpenPCDet's Waymo layout, under the data root): ``<tag>_gt_database_train_
sampled_1/<seq>_<sample_idx:04d>_<name>_<i>.bin`` float32 points of each labelled object at
t = 0, xyz relative to its box centre (each point belongs to the first box holding it), and
``<tag>_waymo_dbinfos_train_sampled_1.pkl`` {class name: [{name, path, sequence_name,
sample_idx, gt_idx, box3d_lidar (7 + C,), num_points_in_gt, difficulty}]}. As OpenPCDet,
vehicles come from every 4th frame and pedestrians from every 2nd (cyclists from all), which
thins the near-duplicates of consecutive frames.

Sampling, per training sample and class of SAMPLE_GROUPS ("Class:N") in order: with
LIMIT_WHOLE_SCENE N minus the scene's boxes of the class (none if <= 0); draw that many
database objects without replacement (a shuffled pass over the class's list, reshuffled when
used up); drop every drawn box whose rotated BEV IoU with a box of the scene (or one accepted
before it) or with another drawn box is > 0; remove the scene points inside the accepted boxes
(grown by REMOVE_EXTRA_WIDTH) and add their object points at their stored place. Pasted objects
exist at t = 0 only: the step refuses a sample that carries other label times (a stage-1
augmentation), and the camera image and events do not show them (use it for LiDAR-only
models).
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Sequence, Tuple

import numpy as np

from ...ops.iou3d_nms import boxes_iou_bev
from ...ops.points_in_boxes import points_in_boxes
from ...utils.safe_pickle import load_pickle

__all__ = ["DataBaseSampler", "database_names", "write_gt_database"]

# OpenPCDet keeps vehicles of every 4th frame and pedestrians of every 2nd
FRAME_STRIDE = {"Vehicle": 4, "Pedestrian": 2}


def database_names(tag: str) -> Tuple[str, str]:
    """(points folder, info pickle) names of the database of processed-data tag `tag`."""
    return f"{tag}_gt_database_train_sampled_1", f"{tag}_waymo_dbinfos_train_sampled_1.pkl"


def write_gt_database(
    frames: Iterable[Tuple[str, int, np.ndarray, np.ndarray, np.ndarray]],
    root: Path,
    tag: str,
    used_classes: Sequence[str],
) -> Dict[str, int]:
    """Writes the database of frames (sequence name, sample_idx, points (N, 3 + C) float32,
    boxes (G, 7 + C), names (G,)) under root; returns the objects written per class."""
    folder_name, info_name = database_names(tag)
    folder = root / folder_name
    folder.mkdir(parents=True, exist_ok=True)
    infos: Dict[str, List[Dict[str, Any]]] = {name: [] for name in used_classes}
    for k, (seq, sample_idx, points, boxes, names) in enumerate(frames):
        names = np.asarray(names)
        keep = np.array(
            [n in infos and k % FRAME_STRIDE.get(str(n), 1) == 0 for n in names], dtype=bool
        )
        boxes, names = np.asarray(boxes)[keep], names[keep]
        if not len(boxes):
            continue
        owner = points_in_boxes(points, boxes[:, :7])
        for i, (box, name) in enumerate(zip(boxes, names)):
            obj = np.array(points[owner == i], dtype=np.float32)
            obj[:, :3] -= box[:3]
            rel = f"{folder_name}/{seq}_{int(sample_idx):04d}_{name}_{i}.bin"
            obj.tofile(root / rel)
            infos[str(name)].append(
                {
                    "name": str(name),
                    "path": rel,
                    "sequence_name": seq,
                    "sample_idx": int(sample_idx),
                    "gt_idx": i,
                    "box3d_lidar": np.asarray(box, dtype=np.float32),
                    "num_points_in_gt": int(obj.shape[0]),
                    "difficulty": 0,
                }
            )
    with open(root / info_name, "wb") as f:
        pickle.dump(infos, f)
    return {name: len(v) for name, v in infos.items()}


def _counts(entries: Sequence[str], key: str) -> List[Tuple[str, int]]:
    """['Class:N', ...] -> [(Class, N), ...]; ValueError naming gt_sampling.<key>."""
    out = []
    for entry in entries or []:
        name, sep, num = str(entry).partition(":")
        if not sep or not num.strip().lstrip("-").isdigit():
            raise ValueError(f"gt_sampling.{key}: expected 'Class:N' entries, got {entry!r}")
        out.append((name.strip(), int(num)))
    return out


class DataBaseSampler:
    """OpenPCDet's DataBaseSampler (see the module docstring) on a database under root_path."""

    def __init__(self, root_path: Path, sampler_cfg: Mapping, class_names: Sequence[str]) -> None:
        self.root_path = Path(root_path)
        self.class_names = list(class_names)
        self.num_point_features = int(sampler_cfg.get("NUM_POINT_FEATURES", 5))
        self.limit_whole_scene = bool(sampler_cfg.get("LIMIT_WHOLE_SCENE", False))
        width = sampler_cfg.get("REMOVE_EXTRA_WIDTH", [0.0, 0.0, 0.0])
        self.extra_width = np.asarray(width, dtype=np.float64).reshape(3)
        if sampler_cfg.get("DATABASE_WITH_FAKELIDAR", False):
            raise ValueError("gt_sampling.DATABASE_WITH_FAKELIDAR: only False is supported")
        if sampler_cfg.get("USE_ROAD_PLANE", False):
            raise ValueError("gt_sampling.USE_ROAD_PLANE: KITTI's road planes are not supported")
        if sampler_cfg.get("USE_SHARED_MEMORY", False):
            raise ValueError("gt_sampling.USE_SHARED_MEMORY: not supported (set it False)")
        paths = list(sampler_cfg.get("DB_INFO_PATH") or [])
        if not paths:
            raise ValueError("gt_sampling.DB_INFO_PATH: expected a list of database pickles")
        self.db_infos: Dict[str, List[Dict[str, Any]]] = {n: [] for n in self.class_names}
        for rel in paths:
            path = self.root_path / rel
            if not path.is_file():
                raise FileNotFoundError(
                    f"{path}: gt_sampling.DB_INFO_PATH not found (write it with `python "
                    f"tools/create_data.py gt_database --cfg_file CFG`)"
                )
            infos = load_pickle(path)
            if not isinstance(infos, Mapping):
                raise ValueError(f"{path}: expected a dict class name -> list of db infos")
            for name in self.class_names:
                self.db_infos[name].extend(infos.get(name, []))
        prepare = sampler_cfg.get("PREPARE", {}) or {}
        for name, low in _counts(prepare.get("filter_by_min_points", []), "PREPARE"):
            if name in self.db_infos and low > 0:
                self.db_infos[name] = [
                    d for d in self.db_infos[name] if d["num_points_in_gt"] >= low
                ]
        drop = set(prepare.get("filter_by_difficulty", []) or [])
        for name in self.db_infos:
            self.db_infos[name] = [d for d in self.db_infos[name] if d["difficulty"] not in drop]
        self.sample_groups = [
            (n, k) for n, k in _counts(sampler_cfg.get("SAMPLE_GROUPS", []), "SAMPLE_GROUPS")
            if n in self.class_names
        ]  # fmt: skip
        # per class: a shuffled order and the next position in it (OpenPCDet's pointer)
        self.order = {n: np.arange(len(self.db_infos[n])) for n, _ in self.sample_groups}
        self.pointer = {n: len(self.db_infos[n]) for n, _ in self.sample_groups}

    def _draw(self, name: str, n: int, rng: np.random.Generator) -> List[Dict[str, Any]]:
        infos = self.db_infos[name]
        if not infos or n <= 0:
            return []
        if self.pointer[name] >= len(infos):
            self.order[name] = rng.permutation(len(infos))
            self.pointer[name] = 0
        start = self.pointer[name]
        picked = self.order[name][start : start + n]
        self.pointer[name] = start + n
        return [infos[i] for i in picked]

    def _points_of(self, info: Mapping) -> np.ndarray:
        path = self.root_path / info["path"]
        if not path.is_file():
            raise FileNotFoundError(f"{path}: a gt_sampling database object is missing")
        pts = np.fromfile(path, dtype=np.float32)
        if pts.size % self.num_point_features:
            raise ValueError(
                f"{path}: {pts.size} floats are not rows of gt_sampling.NUM_POINT_FEATURES "
                f"{self.num_point_features}"
            )
        pts = pts.reshape(-1, self.num_point_features).copy()
        pts[:, :3] += np.asarray(info["box3d_lidar"][:3], dtype=np.float32)
        return pts

    def __call__(self, data_dict: Dict[str, Any]) -> Dict[str, Any]:
        """Adds sampled objects to points (N, 3 + C), gt_boxes (G, 7 + C), gt_names (G,) (and
        gt_obj_ids, gt_boxes_seq / gt_names_seq / gt_obj_ids_seq of a t = 0-only sample)."""
        times = data_dict.get("blind_times")
        if times is not None and np.any(np.asarray(times) != 0):
            raise ValueError(
                "gt_sampling: pasted objects exist at t = 0 only; the sample carries label times "
                f"{np.asarray(times).tolist()} (set DATA_CONFIG.BLIND_TIMES train [0.0], or "
                "disable gt_sampling: a stage-1 augmentation)"
            )
        rng = data_dict["rng"]
        boxes = np.asarray(data_dict["gt_boxes"])
        names = np.asarray(data_dict["gt_names"])
        existed = boxes[:, :7].astype(np.float64)
        accepted: List[Dict[str, Any]] = []
        for name, count in self.sample_groups:
            n = count - int(np.sum(names == name)) if self.limit_whole_scene else count
            drawn = self._draw(name, n, rng)
            if not drawn:
                continue
            cand = np.stack([np.asarray(d["box3d_lidar"][:7], np.float64) for d in drawn])
            iou_scene = (
                np.asarray(boxes_iou_bev(cand, existed))
                if len(existed)
                else np.zeros((len(cand), 0))
            )
            iou_self = np.asarray(boxes_iou_bev(cand, cand))
            np.fill_diagonal(iou_self, 0.0)
            hit = np.zeros(len(cand))
            if iou_scene.shape[1]:
                hit += iou_scene.max(axis=1)
            hit += iou_self.max(axis=1)
            valid = np.flatnonzero(hit == 0)
            accepted.extend(drawn[i] for i in valid)
            existed = np.concatenate([existed, cand[valid]], axis=0)
        if accepted:
            self._paste(data_dict, accepted)
        return data_dict

    def _paste(self, data_dict: Dict[str, Any], accepted: List[Dict[str, Any]]) -> None:
        points = data_dict["points"]
        width = points.shape[1]
        obj_points = [self._points_of(d)[:, :width] for d in accepted]
        if any(p.shape[1] < width for p in obj_points):
            raise ValueError(
                f"gt_sampling: database objects have {obj_points[0].shape[1]} point features, "
                f"the scene {width} (NUM_POINT_FEATURES)"
            )
        boxes = np.asarray(data_dict["gt_boxes"])
        new = np.stack([np.asarray(d["box3d_lidar"], np.float32) for d in accepted])
        cols = boxes.shape[1]
        if new.shape[1] < cols:
            new = np.concatenate([new, np.zeros((len(new), cols - new.shape[1]), np.float32)], 1)
        new = new[:, :cols].astype(boxes.dtype)
        grown = new[:, :7].astype(np.float64).copy()
        grown[:, 3:6] += self.extra_width
        inside = points_in_boxes(points, grown) >= 0
        data_dict["points"] = np.concatenate(obj_points + [points[~inside]], axis=0).astype(
            points.dtype
        )
        names = np.asarray([d["name"] for d in accepted])
        data_dict["gt_boxes"] = np.concatenate([boxes, new], axis=0)
        data_dict["gt_names"] = np.concatenate([np.asarray(data_dict["gt_names"]), names])
        if "gt_obj_ids" in data_dict:
            ids = np.asarray(data_dict["gt_obj_ids"])
            if np.issubdtype(ids.dtype, np.integer):  # one new object each, above the scene's
                start = int(ids.max()) + 1 if ids.size else 1
                added = np.arange(start, start + len(new), dtype=ids.dtype)
            else:
                added = np.array([f"gt_sampling_{d['path']}" for d in accepted])
            data_dict["gt_obj_ids"] = np.concatenate([ids, added])
        # a t = 0-only sample: every label time's rows are the t = 0 rows
        for base in ("gt_boxes", "gt_names", "gt_obj_ids"):
            if f"{base}_seq" in data_dict:
                data_dict[f"{base}_seq"] = [
                    np.array(data_dict[base]) for _ in data_dict[f"{base}_seq"]
                ]
