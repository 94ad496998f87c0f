"""Check a dataset root before training on it: what each split holds, and what is missing.

    python tools/check_dataset.py data/ev_synth
    python tools/check_dataset.py /data/waymo --cfg_file cfgs/ev_waymo_models/ev3dod.yaml \
        --set DATA_CONFIG.PROCESSED_DATA_TAG waymo_processed_data_v4

The root is read as the config's loader reads it (default: cfgs/dataset_configs/
ev_waymo_dataset.yaml; a model config's DATA_CONFIG works too), with DATA_PATH set to the
argument: per split of DATA_SPLIT the split file, the sequences and frames, the label times,
the info fields, the event files and the source the config reads, the image and event sizes,
the unit of time_stamp, and the first --frames frames read whole (0: all). Exit 0 when every
split loads, 2 otherwise (each problem on a line of its own, in the loader's words).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from pcdet_ev.config import ROOT_DIR, add_set_argument, load_config
from pcdet_ev.utils.cli import add_debug_argument, run_cli

DEFAULT_CFG = ROOT_DIR / "cfgs" / "dataset_configs" / "ev_waymo_dataset.yaml"
DEFAULT_CLASSES = ["Vehicle", "Pedestrian", "Cyclist"]


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="tools/check_dataset.py",
        description="Check that a dataset root will load, and say what it holds.",
    )
    parser.add_argument("data_path", help="the dataset root (DATA_PATH)")
    parser.add_argument(
        "--cfg_file", default=str(DEFAULT_CFG), help="a dataset or model config (its loader)"
    )
    parser.add_argument(
        "--frames",
        type=int,
        default=1,
        help="frames of each split read whole (default 1; 0: every frame, with a progress bar)",
    )
    parser.add_argument("--no_progress", action="store_true", help="no progress bar")
    add_debug_argument(parser)
    add_set_argument(parser)
    args = parser.parse_args(argv)
    if not Path(args.data_path).is_dir():
        raise FileNotFoundError(f"{args.data_path}: DATA_PATH is not a folder")

    from pcdet_ev import datasets  # noqa: F401  (registers the dataset classes)
    from pcdet_ev.datasets.root_check import check_root

    cfg = load_config(args.cfg_file, args.set_cfgs, args.strict_official)
    data_cfg = cfg.get("DATA_CONFIG", cfg)  # a model config nests the dataset config
    data_cfg["DATA_PATH"] = str(Path(args.data_path).resolve())
    class_names = list(cfg.get("CLASS_NAMES") or data_cfg.get("CLASS_NAMES") or DEFAULT_CLASSES)
    if args.frames < 0:
        raise ValueError(f"--frames: expected >= 0 (0: every frame), got {args.frames}")
    lines, ok = check_root(data_cfg, class_names, args.frames, not args.no_progress)
    sys.stdout.write("\n".join(lines) + "\n")
    return 0 if ok else 2


if __name__ == "__main__":
    sys.exit(run_cli(main))
