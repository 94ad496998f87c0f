"""Fit an Ev3DOD config's TRACK_FUSION weights on a split's predictions (the training split).

    python tools/test.py --cfg_file cfgs/ev_synth_models/ev3dod.yaml \\
        --ckpt checkpoints/ev_synth_models/ev3dod.pth --output_dir output/fit_train \\
        --set DATA_CONFIG.DATA_SPLIT.test train
    python tools/fit_track_fusion.py --cfg_file cfgs/ev_synth_models/ev3dod.yaml \\
        --pred output/fit_train/eval/epoch_2/train/result.pkl --split train \\
        [--hits_edges 2 3 4 6] [--out fusion.yaml] [--set KEY VALUE ...]

The predictions must come from the same model without TRACK_FUSION (the event head alone).
The weights are least-squares fits per class and track-age bucket, then SCORE_DECAY the rate per
class with the highest APH L2 on the split (``pcdet_ev.evaluation.track_fusion``; about 5 s per
rate on the synthetic training split; --no_score_decay skips it); paste the printed
``TRACK_FUSION:`` block under the
config's ``MODEL:`` (or --out writes it to a new file). A missing file or a bad format prints
one `error: ...` line and exits with code 2 (--debug or PCDET_EV_DEBUG=1: with the traceback).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from pcdet_ev.config import add_set_argument
from pcdet_ev.datasets import build_dataloader
from pcdet_ev.evaluation.track_fusion import DECAY_GRID, fit_score_decay, fit_track_fusion
from pcdet_ev.models.model_utils.track_fusion import TrackFusion
from pcdet_ev.training.tool_utils import load_tool_config, run_tool
from pcdet_ev.utils.cli import add_debug_argument
from pcdet_ev.utils.safe_pickle import safe_load


def main(argv: list) -> None:
    parser = argparse.ArgumentParser(description="Fit TRACK_FUSION weights (least squares)")
    parser.add_argument("--cfg_file", required=True, help="the Ev3DOD config (data, classes)")
    parser.add_argument("--pred", required=True, help="tools/test.py result.pkl of --split")
    parser.add_argument("--split", default="train", help="the split the predictions cover")
    parser.add_argument("--hits_edges", type=int, nargs="+", default=[2, 3, 4, 6],
                        help="track-age bucket edges (updates)")  # fmt: skip
    parser.add_argument("--min_samples", type=int, default=50,
                        help="fewer matched boxes in a bucket: weight 1 (events)")  # fmt: skip
    parser.add_argument("--no_score_decay", action="store_true",
                        help="fit the weights only (no SCORE_DECAY)")  # fmt: skip
    parser.add_argument("--decay_grid", type=float, nargs="+", default=list(DECAY_GRID),
                        help="SCORE_DECAY rates (per metre) to choose from")  # fmt: skip
    parser.add_argument("--out", help="also write the TRACK_FUSION block to this new file")
    add_debug_argument(parser)
    add_set_argument(parser)
    args = parser.parse_args(argv)
    pred_path = Path(args.pred)
    if not pred_path.is_file():
        raise FileNotFoundError(f"--pred: file not found: {pred_path}")
    if args.out and Path(args.out).exists():
        raise FileExistsError(f"--out: {args.out} exists (not overwritten)")
    cfg = load_tool_config(args)
    data_cfg = dict(cfg.DATA_CONFIG)
    data_cfg["DATA_SPLIT"] = {**dict(data_cfg["DATA_SPLIT"]), "test": args.split}
    class_names = list(cfg.CLASS_NAMES)
    dataset, _, _ = build_dataloader(data_cfg, class_names, 1, False, workers=0, training=False)
    predictions = safe_load(pred_path, f"--pred {pred_path}")
    if isinstance(predictions, dict):
        predictions = predictions.get("predictions", predictions)
    if not isinstance(predictions, list) or not predictions:
        raise ValueError(f"--pred {pred_path}: expected a non-empty list of prediction dicts")
    fit = fit_track_fusion(dataset.infos, predictions, class_names, args.hits_edges,
                           min_samples=args.min_samples)  # fmt: skip
    TrackFusion(fit["config"], class_names, "fitted TRACK_FUSION")  # the block must load
    print(f"{len(dataset.infos)} frames of split {args.split!r}; per class and track-age bucket "
          "(updates; bucket 0: tentative):")  # fmt: skip
    print("| class | bucket | boxes x t | w translation | w heading | rmse events | rmse track "
          "| rmse fused |")  # fmt: skip
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    edges = args.hits_edges
    for row in fit["report"]:
        b = row["bucket"]
        label = f"< {edges[0]}" if b == 0 else (f">= {edges[-1]}" if b == len(edges) else
                                                 f"{edges[b - 1]}-{edges[b] - 1}")  # fmt: skip
        if "translation" not in row:
            print(f"| {row['class']} | {label} | {row['samples']} | 1 (too few) | 1 | | | |")
            continue
        print(f"| {row['class']} | {label} | {row['samples']} | {row['translation']:.3f} | "
              f"{row['heading']:.3f} | {row['rmse_events']:.3f} | {row['rmse_track']:.3f} | "
              f"{row['rmse_fused']:.3f} |")  # fmt: skip
    config = dict(fit["config"])
    if not args.no_score_decay:
        decay = fit_score_decay(dataset.infos, predictions, config, class_names, args.decay_grid)
        config["SCORE_DECAY"] = decay["rates"]
        TrackFusion(config, class_names, "fitted TRACK_FUSION")
        print("\nSCORE_DECAY: APH L2 (%) of the fused boxes on the split per rate (per metre):")
        print("| rate | " + " | ".join(class_names) + " |")
        print("|---:|" + "---:|" * len(class_names))
        for row in decay["report"]:
            cells = " | ".join(f"{100 * row[n]:.2f}" + (" *" if decay["rates"][n] == row["rate"]
                                                        else "") for n in class_names)  # fmt: skip
            print(f"| {row['rate']:g} | {cells} |")
    block = yaml.safe_dump({"TRACK_FUSION": config}, sort_keys=False,
                           default_flow_style=None)  # fmt: skip
    print("\n" + block)
    if args.out:
        Path(args.out).write_text(block)
        print(f"written to {args.out}")


if __name__ == "__main__":
    run_tool(main, sys.argv[1:])
