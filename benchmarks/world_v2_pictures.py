"""Pictures of a world-v2 dataset for docs/DATASETS.md: an intersection, a turn, an occlusion
birth and the event stream, each the frame's image_0 with its events and labels, beside the
LiDAR from above.

    python benchmarks/world_v2_pictures.py DATA_PATH [--split val] [--out docs/images]

Frames are chosen from the labels alone (the 100 FPS infos, in the active frame): the most
objects moving across the ego's heading ("intersection"), the largest ego yaw rate over an
interval ("turn"), a pedestrian first labelled within 30 m outside a sequence start
("birth"; its box red), the most events in an interval ("events"). Image panels: the events
of [0, 10 ms) of the interval (positive red, negative blue) over the grey image, the boxes at
t = 0 projected (green) and the new object (red). BEV panels: the LiDAR points (grey) and the
box footprints, 60 m ahead. Prints which frame each picture shows.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pcdet_ev.datasets.synthetic.generate import box_corners  # noqa: E402
from pcdet_ev.datasets.synthetic.stats import split_infos  # noqa: E402
from pcdet_ev.utils.array_utils import box_rows  # noqa: E402
from pcdet_ev.utils.calibration import Calibration  # noqa: E402
from pcdet_ev.utils.label_frame import in_active_frame  # noqa: E402

EVENT_WINDOW_US = 10_000


def _footprint(box: np.ndarray) -> np.ndarray:
    """(7,) box -> (5, 2) closed BEV outline."""
    hx, hy = 0.5 * box[3], 0.5 * box[4]
    local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy], [hx, hy]])
    c, s = math.cos(box[6]), math.sin(box[6])
    return local @ np.array([[c, s], [-s, c]]) + box[:2]


_SIGNS = np.array(np.meshgrid([-0.5, 0.5], [-0.5, 0.5], [-0.5, 0.5])).reshape(3, -1).T
# the 12 edges join corners that differ in one coordinate (box_corners' corner order)
_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8)
          if np.sum(_SIGNS[a] != _SIGNS[b]) == 1]  # fmt: skip


def _calib(info: dict) -> Calibration:
    im = info["image"]
    return Calibration.from_waymo(im["image_0_intrinsic"], im["image_0_extrinsic"],
                                  tuple(im["image_shape_0"]))  # fmt: skip


def _yaw_rate(info: dict) -> float:
    poses = np.asarray(info["pose_at_t"])
    rel = np.linalg.inv(poses[0]) @ poses[-1]
    return abs(math.atan2(rel[1, 0], rel[0, 0])) / 0.09


def choose(infos: Sequence[dict], root: Path) -> Dict[str, dict]:
    """{picture: info} by the rules of the module docstring."""
    by_seq: Dict[str, List[dict]] = {}
    for info in infos:
        by_seq.setdefault(info["sequence_name"], []).append(info)
    picks: Dict[str, tuple] = {}

    def offer(key: str, score: float, info: dict, extra=None) -> None:
        if key not in picks or score > picks[key][0]:
            picks[key] = (score, info, extra)

    for frames in by_seq.values():
        frames.sort(key=lambda i: i["sample_idx"])
        prev = None
        for info in frames:
            offer("turn", _yaw_rate(info), info)
            a0 = info["annos"][0]
            ids = list(a0["obj_ids"])
            boxes = box_rows(a0["gt_boxes_lidar"], len(ids))
            names = np.asarray(a0["name"]).astype(str)
            if prev is not None:
                for k, oid in enumerate(ids):
                    r = float(np.hypot(boxes[k, 0], boxes[k, 1]))
                    if oid not in prev and names[k] == "Pedestrian" and r < 30.0:
                        offer("birth", -r, info, oid)
            events = root / info["event_path"]
            if events.exists():
                offer("events", float(events.stat().st_size), info)
            # the ego at a junction: objects crossing its path (moving across its heading)
            last = info["annos"][-1]
            at_end = dict(zip(last["obj_ids"], box_rows(last["gt_boxes_lidar"], len(last["name"]))))
            crossing = sum(
                1
                for k, oid in enumerate(ids)
                if oid in at_end
                and abs(math.sin(boxes[k, 6])) > 0.7
                and np.linalg.norm(at_end[oid][:2] - boxes[k, :2]) > 0.1
            )
            offer("intersection", float(crossing), info)
            prev = set(ids)
    return {k: (v[1], v[2]) for k, v in picks.items()}


def draw(root: Path, info: dict, title: str, out: Path, new_id: Optional[str] = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    image = np.asarray(Image.open(root / info["image"]["image_0_path"]).convert("L"), np.float64)
    rgb = np.repeat(image[..., None] / 255.0, 3, axis=2) * 0.8
    with np.load(root / info["event_path"]) as z:
        ev = z["data"]
    if len(ev):
        keep = ev[:, 3] < ev[0, 3] + EVENT_WINDOW_US
        x, y, p = ev[keep, 0].astype(int), ev[keep, 1].astype(int), ev[keep, 2] > 0
        rgb[y[p], x[p]] = [1.0, 0.15, 0.15]
        rgb[y[~p], x[~p]] = [0.2, 0.4, 1.0]
    calib = _calib(info)
    a0 = info["annos"][0]
    ids = list(a0["obj_ids"])
    boxes = box_rows(a0["gt_boxes_lidar"], len(ids))
    fig, (ax, bev) = plt.subplots(1, 2, figsize=(14, 5), gridspec_kw={"width_ratios": [1.6, 1]})
    ax.imshow(rgb)
    for k, box in enumerate(boxes):
        corners = box_corners(box[None, :7])[0]
        uv, depth = calib.lidar_to_img(corners)
        if np.any(np.asarray(depth) <= 0.1):
            continue
        colour = "red" if ids[k] == new_id else "lime"
        for a, b in _EDGES:
            ax.plot(uv[[a, b], 0], uv[[a, b], 1], color=colour, lw=1.5 if ids[k] == new_id else 0.8)
    ax.set_xlim(0, rgb.shape[1])
    ax.set_ylim(rgb.shape[0], 0)
    ax.set_title(f"{title}: {info['sequence_name']} frame {info['sample_idx']}")
    ax.axis("off")
    pts = np.load(root / info["lidar_path"])
    bev.scatter(pts[:, 1], pts[:, 0], s=0.2, c="0.5")
    for k, box in enumerate(boxes):
        c = _footprint(box)
        bev.plot(c[:, 1], c[:, 0], color="red" if ids[k] == new_id else "green", lw=1.0)
    bev.set_xlim(30, -30)
    bev.set_ylim(-2, 60)
    bev.set_aspect("equal")
    bev.set_title(f"LiDAR from above (x ahead); ego yaw rate {_yaw_rate(info):.2f} rad/s")
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    plt.close(fig)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data_path", type=Path)
    parser.add_argument("--split", default="val")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "images")
    args = parser.parse_args(argv)
    infos = [in_active_frame(i) for i in split_infos(args.data_path, args.split)]
    args.out.mkdir(parents=True, exist_ok=True)
    for key, (info, extra) in sorted(choose(infos, args.data_path).items()):
        path = args.out / f"world_v2_{key}.png"
        draw(args.data_path, info, key, path, new_id=extra)
        print(f"{path}: {info['sequence_name']} frame {info['sample_idx']}"
              + (f" (new object {extra})" if extra else ""))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
