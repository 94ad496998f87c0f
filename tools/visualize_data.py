"""Per-sample PNGs of a dataset, to check the loader by eye (needs the `viz` extra).

    python tools/visualize_data.py --cfg cfgs/dataset_configs/ev_synth_dataset.yaml \
        --data-path data/ev_synth --split val --samples 3 --out output/viz [--blind-time 0.5] \
        [--set KEY VALUE ...]

For each of the first `--samples` samples of the split it writes
    OUT/<frame_id>_image.png   the t = 0 image (scaled by --scale) with the events of
                               [0, blind time) overlaid (positive red, negative blue) and the GT
                               boxes at t = 0 (green) and at the blind time (yellow) projected
                               with the sample's calibration (boxes with a corner behind the
                               camera are not drawn)
    OUT/<frame_id>_bev.png     the LiDAR points from above with the same boxes' footprints
Samples come from `get_raw_sample` (no augmentation, no range masking). The tool sets
BLIND_TIMES to [0, blind time] and EVENTS.NORMALIZE to False on its copy of the config, so the
bin sum of a pixel is the sum of its event polarities.

A bad argument, config or dataset (missing or empty split, an info pkl with no frames, NaN or
negative-size boxes, ...) prints one `error: ...` line and exits with code 2 (--debug or
PCDET_EV_DEBUG=1: with the traceback). An existing non-empty --out that is not an earlier
visualize_data output is refused unless --overwrite (PNGs of the same name are replaced).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import List, Optional, Sequence

from pcdet_ev.config import add_set_argument
from pcdet_ev.utils.cli import (
    add_debug_argument,
    add_overwrite_argument,
    check_output_dir,
    mark_output_dir,
    run_cli,
)

MARKER = "visualize_data"  # the marker file of its --out folders (pcdet_ev.utils.cli)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="visualize_data.py", description=__doc__.splitlines()[0])
    p.add_argument("--cfg", required=True, help="dataset config YAML (or a model config)")
    p.add_argument("--data-path", default=None, help="dataset root (default: DATA_PATH)")
    p.add_argument("--split", default="val", help="ImageSets/<split>_sample.txt (default val)")
    p.add_argument("--samples", type=int, default=3, help="number of samples (default 3)")
    p.add_argument("--out", required=True, help="output folder for the PNGs")
    p.add_argument("--blind-time", type=float, default=0.5, help="label time t (default 0.5)")
    p.add_argument("--scale", type=int, default=2, help="image upscaling factor (default 2)")
    add_overwrite_argument(p)
    add_debug_argument(p)
    add_set_argument(p)
    return p


def main(argv: Optional[Sequence[str]] = None) -> List[Path]:
    """Runs the tool; returns the written PNG paths (two per sample). A user error raises
    ValueError / OSError (the command line prints it as one `error: ...` line)."""
    args = _parser().parse_args(argv)
    if args.samples < 1:
        raise ValueError(f"--samples: expected >= 1, got {args.samples}")
    if args.scale < 1:
        raise ValueError(f"--scale: expected >= 1, got {args.scale}")
    if not 0.0 <= args.blind_time < 1.0:
        raise ValueError(f"--blind-time: expected a label time in [0, 1), got {args.blind_time}")
    out_dir = check_output_dir(args.out, args.overwrite, marker=MARKER)

    from pcdet_ev import datasets  # noqa: F401  (registers the dataset classes)
    from pcdet_ev.config import load_config
    from pcdet_ev.registry import DATASET
    from pcdet_ev.visualization import plot_bev, plot_image_overlay

    cfg = load_config(args.cfg, args.set_cfgs)
    data_cfg = cfg.get("DATA_CONFIG", cfg)  # a model config nests the dataset config
    times = sorted({0.0, float(args.blind_time)})
    data_cfg["DATA_SPLIT"] = {"train": args.split, "test": args.split}
    data_cfg["BLIND_TIMES"] = {"train": times, "test": times}
    data_cfg.setdefault("EVENTS", {})["NORMALIZE"] = False
    class_names = list(cfg.get("CLASS_NAMES") or data_cfg.get("CLASS_NAMES") or [])
    root = Path(args.data_path) if args.data_path else None
    dataset = DATASET.build(data_cfg, class_names=class_names, training=False, root_path=root)

    written: List[Path] = []
    for index in range(min(args.samples, len(dataset))):
        # e.g. a blind time that is no label time raises here, before anything is written
        sample = dataset.get_raw_sample(index, dataset.sample_rng(index))
        mark_output_dir(out_dir, MARKER)
        k = len(sample["blind_times"]) - 1  # the blind time is the last of [0, t]
        t = float(sample["blind_times"][k])
        boxes_seq = [sample["gt_boxes"], sample["gt_boxes_seq"][k]]
        name = re.sub(r"[^A-Za-z0-9_.-]", "_", str(sample["frame_id"]))
        title = f"{sample['frame_id']}  events [0, {t:g})  green t = 0, yellow t = {t:g}"
        written.append(
            plot_image_overlay(
                out_dir / f"{name}_image.png",
                sample["images"],
                sample["calib"],
                boxes_seq,
                event_voxel=sample["event_voxels"][k],
                scale=args.scale,
                title=title,
            )
        )
        written.append(
            plot_bev(
                out_dir / f"{name}_bev.png",
                sample["points"],
                boxes_seq,
                labels=("t = 0", f"t = {t:g}"),
                title=title,
            )
        )
        print(f"wrote {written[-2]} and {written[-1]}")
    return written


if __name__ == "__main__":
    sys.exit(run_cli(main))
