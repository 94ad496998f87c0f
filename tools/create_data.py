"""Dataset preparation:

    python tools/create_data.py ev_synth --out DIR [generator options]
    python tools/create_data.py gt_database --cfg_file CFG [--data_path DIR] [--tag TAG]

``ev_synth`` forwards its options to ``python -m pcdet_ev.datasets.synthetic`` (same code; a
non-empty --out is refused unless --overwrite). ``gt_database`` writes the ground-truth
database of the config's train split for the ``gt_sampling`` augmentation (OpenPCDet's Waymo
layout, ``pcdet_ev.datasets.augmentor.database_sampler``): ``<TAG>_gt_database_train_sampled_1/``
and ``<TAG>_waymo_dbinfos_train_sampled_1.pkl`` under the data root, TAG the config's
PROCESSED_DATA_TAG (OpenPCDet's configs then find it unchanged) or ``ev_waymo``. A bad argument
prints one `error: ...` line and exits with code 2 (--debug or PCDET_EV_DEBUG=1: with the
traceback).
"""

from __future__ import annotations

import sys
from typing import List, Optional

from pcdet_ev.utils.cli import run_cli


def main(argv: Optional[List[str]] = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: create_data.py ev_synth --out DIR [--cfg CFG] [--sequences N] [--frames F] "
              "[--seed S] [--workers W] [--val N] [--oracle] [--voxels] [--overwrite] [--debug] "
              "(ev_synth --help: every option)\n       create_data.py gt_database "
              "--cfg_file CFG [--data_path DIR] [--tag TAG]")  # fmt: skip
        return
    kind, rest = argv[0], argv[1:]
    if kind == "ev_synth":
        from pcdet_ev.datasets.synthetic.__main__ import main as synth_main

        synth_main(rest, prog="create_data.py ev_synth")
        return
    if kind == "gt_database":
        gt_database(rest)
        return
    raise ValueError(f"create_data.py: unknown dataset {kind!r} (known: ev_synth, gt_database)")


def gt_database(argv: List[str]) -> None:
    """The gt_sampling database of a config's train split (see the module docstring)."""
    import argparse
    from pathlib import Path

    from tqdm import tqdm

    from pcdet_ev.config import load_config
    from pcdet_ev.datasets.augmentor.database_sampler import database_names, write_gt_database
    from pcdet_ev.registry import DATASET

    parser = argparse.ArgumentParser(prog="create_data.py gt_database")
    parser.add_argument("--cfg_file", required=True, help="a dataset or model config")
    parser.add_argument("--data_path", help="the data root (default: its DATA_PATH)")
    parser.add_argument("--tag", help="file-name tag (default: PROCESSED_DATA_TAG or ev_waymo)")
    args = parser.parse_args(argv)
    cfg = load_config(args.cfg_file)
    data_cfg = cfg.get("DATA_CONFIG", cfg)
    if args.data_path:
        data_cfg.DATA_PATH = str(Path(args.data_path).resolve())
    names = list(cfg.get("CLASS_NAMES") or data_cfg.get("CLASS_NAMES") or [])
    if not names:
        raise ValueError(f"{args.cfg_file}: no CLASS_NAMES (the classes of the database)")
    # the train split, read without augmentation: the raw points and the t = 0 labels
    data_cfg.DATA_AUGMENTOR = {"AUG_CONFIG_LIST": []}
    dataset = DATASET.build(data_cfg, class_names=names, training=True)
    tag = args.tag or data_cfg.get("PROCESSED_DATA_TAG") or "ev_waymo"

    def frames():
        for info in tqdm(dataset.infos, desc="gt database", unit="frame"):
            seq_dir = Path(info["_seq_dir"])
            idx = int(info["sample_idx"])
            where = f"{info['_info_path']} (sample_idx {idx})"
            boxes, labels, _ = dataset.labels_at(info["annos"][0], {}, where)
            points = dataset.sample_points(info, seq_dir, idx)
            yield info.get("sequence_name", seq_dir.name), idx, points, boxes, labels

    counts = write_gt_database(frames(), dataset.root_path, tag, names)
    folder, pkl = database_names(tag)
    features = list(data_cfg.POINT_FEATURE_ENCODING.src_feature_list)
    print(
        f"{dataset.root_path / pkl}: {counts} objects (points in {folder}/, {len(features)} "
        f"floats per point {features}: gt_sampling.NUM_POINT_FEATURES {len(features)})"
    )


if __name__ == "__main__":
    sys.exit(run_cli(main))
