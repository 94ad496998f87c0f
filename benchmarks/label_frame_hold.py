"""How much the label frame decides the blind-time task: perfect boxes at t = 0 held through
the interval, scored against labels in the active LiDAR frame and against the same labels in
the LiDAR frame at t (pcdet_ev.utils.label_frame), without and with the ego's odometry.

    python benchmarks/label_frame_hold.py                 # data/ev_synth, split val
    python benchmarks/label_frame_hold.py --root DIR --split val

Rows (mAPH L2 pooled over t = 0 ... 0.9, and per class):
- active labels, hold: the held box against labels in the active frame;
- sensor-frame labels, hold: the same boxes against the labels moved into the frame at t (a
  detector that does not know the ego moved);
- sensor-frame labels, hold + odometry: the held box moved by the ego's motion over [0, t)
  (inv(pose_at_t) @ pose), i.e. a baseline given the ego's odometry.
Each sequence's last frame is dropped, as the loaders do. Labels stored in the sensor frame
(world v2's ``label_frame`` 'sensor_at_t') are moved into the active frame first.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Optional, Sequence

from kalman_baseline_eval import load_split_infos
from tracker_slices import drop_last_frames, infos_in_active_frame

from pcdet_ev.evaluation.baselines import gt_detections
from pcdet_ev.evaluation.blind_time import evaluate_blind_time, frame_id_of, make_prediction
from pcdet_ev.utils.label_frame import frame_transform, info_in_frame, transform_boxes

REPO = Path(__file__).resolve().parents[1]
CLASSES = ("Vehicle", "Pedestrian", "Cyclist")


def held_predictions(infos, odometry: bool) -> list:
    """The GT t = 0 boxes held at every label time (with odometry: moved into the frame at t)."""
    preds = []
    by_id = {frame_id_of(i): i for i in infos}
    for frame, det in gt_detections(infos).items():
        info = by_id[frame]
        for j in range(len(info["annos"])):
            boxes = det["boxes_lidar"]
            if odometry:
                t = frame_transform(info["pose"], info["pose_at_t"][j])
                boxes = transform_boxes(boxes, t)
            preds.append(make_prediction(frame, j, det["name"], det["score"], boxes))
    return preds


def main(argv: Optional[Sequence[str]] = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=REPO / "data" / "ev_synth")
    parser.add_argument("--split", default="val")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    infos = infos_in_active_frame(drop_last_frames(load_split_infos(args.root, args.split)))
    sensor = [info_in_frame(i, "active", "sensor_at_t") for i in infos]
    rows = {
        "active labels, hold": evaluate_blind_time(infos, held_predictions(infos, False), CLASSES),
        "sensor-frame labels, hold": evaluate_blind_time(
            sensor, held_predictions(infos, False), CLASSES
        ),
        "sensor-frame labels, hold + odometry": evaluate_blind_time(
            sensor, held_predictions(infos, True), CLASSES
        ),
    }
    print(f"{args.root} {args.split}: {len(infos)} frames, {time.perf_counter() - start:.0f} s")
    print("\n| labels, method | mAPH L2 | " + " | ".join(f"{c} APH L2" for c in CLASSES) + " |")
    print("|---|---:|" + "---:|" * len(CLASSES))
    for name, res in rows.items():
        pooled = res["pooled"]
        cells = [
            f"{100 * pooled[f'OBJECT_TYPE_TYPE_{c.upper()}_LEVEL_2/APH']:.2f}" for c in CLASSES
        ]
        print(f"| {name} | {100 * pooled['mAPH_L2']:.2f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
