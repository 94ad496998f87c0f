"""The demo: Ev-3DOD answering "where are the objects now?" at 100 Hz between 10 Hz frames.

    python tools/demo.py                       # `make demo`: a fresh synthetic sequence
    python tools/demo.py --data DIR --cfg_file CFG --ckpt CKPT   # any Ev-Waymo-layout data

1. generates a short synthetic sequence (its own seed; with the true sensors at every blind
   time for `oracle_sensor`) unless --data is given;
2. replays it as a live stream through `pcdet_ev.runtime.StreamingDetector`: each 10 Hz frame
   (LiDAR + image) runs the active step, the events follow in 1 ms chunks, and the detector is
   asked for the boxes every 10 ms;
3. prints the paper-style table of that sequence: ev3dod beside online_hold,
   online_const_velocity, online_kalman, offline_box_interp and oracle_sensor (all from the
   same stage-1 boxes), and writes into --out_dir: table.md, metrics.json, strip.png (image +
   events + boxes at t = 0, 0.3, 0.6, 0.9), boxes.gif (the boxes moving at 100 Hz, BEV),
   bev.png (one interval's boxes coloured by t), ap_vs_time.png, timings.json.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import torch

from pcdet_ev.config import ROOT_DIR
from pcdet_ev.utils.cli import (
    add_debug_argument,
    add_overwrite_argument,
    int_at_least,
    repo_path,
    run_cli,
)

# The best shipped model (docs/MODEL_ZOO.md): Small's event head blended with the live tracker.
DEFAULT_CFG = "cfgs/ev_synth_models/ev3dod_small_track_fusion.yaml"
DEFAULT_CKPT = "checkpoints/ev_synth_models/ev3dod_small.pth"
STRIP_TIMES = (0, 3, 6, 9)  # label indices of the picture strip (t = 0, 0.3, 0.6, 0.9)
MARKER = "demo"
LOG = logging.getLogger("pcdet_ev.demo")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cfg_file", default=DEFAULT_CFG, help="an Ev3DOD config")
    p.add_argument("--ckpt", default=DEFAULT_CKPT, help="its checkpoint")
    p.add_argument("--data", default=None, help="an Ev-Waymo-layout dataset (default: generate)")
    p.add_argument("--split", default="val", help="split of --data to replay")
    p.add_argument(
        "--max_frames",
        type=int_at_least(1, "0 would replay nothing"),
        default=None,
        help="replay at most this many frames",
    )
    p.add_argument("--seed", type=int, default=2025, help="seed of the generated sequence")
    p.add_argument(
        "--frames",
        type=int_at_least(2, "a sequence has a last frame without labels after it"),
        default=20,
        help="10 Hz frames of the generated sequence",
    )
    p.add_argument("--out_dir", default=str(ROOT_DIR / "output" / "demo"))
    p.add_argument(
        "--threads",
        type=int_at_least(1),
        default=None,
        help="torch threads (default: torch's)",
    )
    p.add_argument("--score_thresh", type=float, default=0.3, help="boxes drawn in pictures")
    p.add_argument("--no_oracle", action="store_true", help="skip oracle_sensor (faster)")
    add_overwrite_argument(p, "--out_dir")
    add_debug_argument(p)
    return p


def generated_sequence(out_dir: Path, seed: int, frames: int) -> Path:
    """The demo's synthetic sequence (reused when an earlier run wrote the same one)."""
    from pcdet_ev.datasets.synthetic.writer import write_dataset

    root = out_dir / f"data_seed{seed}_frames{frames}"
    done = root / "COMPLETE"
    if done.is_file():
        LOG.info("reusing the sequence in %s", root)
        return root
    LOG.info("generating a %d-frame synthetic sequence (seed %d) in %s", frames, seed, root)
    start = time.perf_counter()
    write_dataset(
        str(root),
        1,
        frames=frames,
        seed=seed,
        workers=1,
        val=1,
        oracle=True,
        progress=True,
        overwrite=True,
    )
    done.write_text("written by tools/demo.py\n")
    LOG.info("generated in %.1f s", time.perf_counter() - start)
    return root


def stream(detector, dataset, max_frames: Optional[int]) -> Dict[str, Any]:
    """Replays every frame of `dataset` through `detector`; returns the prediction entries,
    the answers of every frame and the timings."""
    from tqdm import tqdm

    from pcdet_ev.runtime.replay import answer_entry, read_stream_frame, replay_interval

    n = len(dataset.infos) if max_frames is None else min(max_frames, len(dataset.infos))
    offsets = [k * detector.period_us // 10 for k in range(10)]
    entries, frames, active_ms, query_ms, grid_ms = [], [], [], [], []
    for i in tqdm(range(n), desc="stream (10 Hz frames, 100 Hz answers)", unit="frame"):
        frame = read_stream_frame(dataset, i)
        answers = replay_interval(detector, frame, offsets)
        active_ms.append(answers[0]["latency_ms"])
        query_ms += [a["latency_ms"] for a in answers[1:]]
        grid_ms.append(detector.timings.get("grid_ms", 0.0))
        entries += [answer_entry(dataset, frame, a, k) for k, a in enumerate(answers)]
        strip = {}
        if i == n // 2:  # the picture frame: its event grids at the strip times
            strip = {k: detector.event_grid(frame.t0_us + offsets[k]) for k in STRIP_TIMES if k}
        frames.append({"frame": frame, "answers": answers, "grids": strip})
    timing = {
        "frames": n,
        "active_step_ms_median": float(np.median(active_ms)),
        "query_ms_median": float(np.median(query_ms)) if query_ms else 0.0,
        "query_ms_p90": float(np.percentile(query_ms, 90)) if query_ms else 0.0,
        "event_grid_ms_median": float(np.median(grid_ms)),
    }
    timing["answer_rate_hz"] = 1e3 / max(timing["query_ms_median"], 1e-9)
    return {"entries": entries, "frames": frames, "timing": timing}


def gt_boxes(info: Dict[str, Any], k: int, class_names: List[str]) -> np.ndarray:
    """(G, 7) GT boxes of the detector's classes at label index k of the frame `info`."""
    anno = info["annos"][k]
    keep = np.isin(np.asarray(anno["name"]).astype(str), class_names)
    boxes = np.asarray(anno["gt_boxes_lidar"], np.float64)
    return boxes.reshape(-1, boxes.shape[-1] if boxes.size else 7)[keep, :7]


def pictures(out_dir: Path, run: Dict[str, Any], scores: Dict[str, Any], class_names, args):
    """strip.png, boxes.gif, bev.png and ap_vs_time.png."""
    from pcdet_ev.tracking.association import relative_transform, transform_boxes
    from pcdet_ev.visualization.demo_plots import (
        StripPanel,
        ap_vs_time_plot,
        bev_plot,
        boxes_gif,
        curves_from_results,
        snapshot_strip,
    )

    def shown(answer):
        keep = answer["scores"] >= args.score_thresh
        return answer["boxes"][keep], answer["scores"][keep]

    frames = run["frames"]
    mid = frames[len(frames) // 2]
    frame, calib = mid["frame"], mid["frame"].calib
    panels = []
    for k in STRIP_TIMES:
        boxes, sc = shown(mid["answers"][k])
        grid = mid["grids"].get(k)
        panels.append(
            StripPanel(
                t=k / 10,
                image=frame.image,
                event_grid=grid,
                pred_boxes=boxes,
                pred_scores=sc,
                gt_boxes=gt_boxes(frame.info, k, class_names),
                calib_K=calib.K,
                T_cam_lidar=calib.T_cam_lidar,
                title=f"t = {k / 10:.1f} ({10 * k} ms after the frame)",
            )
        )
    written = [snapshot_strip(out_dir / "strip.png", panels)]
    bev_frames = [
        {
            "t": k / 10,
            "pred_boxes": shown(mid["answers"][k])[0],
            "gt_boxes": gt_boxes(frame.info, k, class_names),
        }
        for k in range(10)
    ]
    written.append(
        bev_plot(
            out_dir / "bev.png",
            bev_frames,
            points=frame.points,
            title="one interval: predicted (solid) and GT (dashed) boxes by t",
        )
    )
    ref_pose = frames[0]["frame"].info["pose"]
    gif_frames = []
    for rec in frames[:12]:  # 12 intervals x 10 answers: 120 GIF frames at 100 Hz
        info = rec["frame"].info
        move = relative_transform(info["pose"], ref_pose)
        pts = rec["frame"].points[::4, :3] @ move[:3, :3].T + move[:3, 3]
        for k, answer in enumerate(rec["answers"]):
            gif_frames.append(
                {
                    "t_us": answer["t_us"] - frames[0]["frame"].t0_us,
                    "pred_boxes": transform_boxes(shown(answer)[0], move),
                    "gt_boxes": transform_boxes(gt_boxes(info, k, class_names), move),
                    "points": pts,
                }
            )
    written.append(boxes_gif(out_dir / "boxes.gif", gif_frames, fps=20))
    curves = curves_from_results(scores["blind_time"])
    written.append(ap_vs_time_plot(out_dir / "ap_vs_time.png", curves))
    return written


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    from pcdet_ev.utils.cli import check_output_dir, mark_output_dir

    start = time.perf_counter()
    out_dir = check_output_dir(repo_path(args.out_dir), args.overwrite, MARKER, what="--out_dir")
    cfg_file, ckpt = repo_path(args.cfg_file), repo_path(args.ckpt)
    for path, flag in ((cfg_file, "--cfg_file"), (ckpt, "--ckpt")):
        if not path.is_file():
            raise FileNotFoundError(f"{flag} {path}: not found")
    if args.threads:
        torch.set_num_threads(args.threads)
    mark_output_dir(out_dir, MARKER)
    data = (
        repo_path(args.data) if args.data else generated_sequence(out_dir, args.seed, args.frames)
    )

    from pcdet_ev.evaluation.reports import format_results_table, write_metrics_json
    from pcdet_ev.runtime import StreamingDetector
    from pcdet_ev.runtime.replay import recorded_dataset
    from pcdet_ev.training.eval_loop import oracle_predictions, score_predictions

    LOG.info("loading %s with %s", cfg_file.name, ckpt)
    detector = StreamingDetector.from_config(cfg_file, ckpt, logger=logging.getLogger("quiet"))
    dataset = recorded_dataset(detector, data, args.split)
    class_names = list(dataset.class_names)
    run = stream(detector, dataset, args.max_frames)
    entries = run["entries"]
    infos = dataset.infos[: run["timing"]["frames"]]
    dataset.infos = infos
    oracle = None
    if not args.no_oracle and dataset.has_oracle():
        LOG.info("oracle_sensor: stage 1 on the true sensors at every blind time")
        active = [e for e in entries if e["time_index"] == 0]
        oracle = oracle_predictions(detector.model, dataset, detector.device, active)
    scores = score_predictions(infos, entries, class_names, oracle=oracle, model_name="ev3dod")
    table = format_results_table(scores["blind_time"], class_names)
    timing = run["timing"]
    text = (
        f"## Blind time (t = 0 ... 0.9), {timing['frames']} frames of {data.name}\n\n"
        f"{table}\n\nmAPH L2 pooled over t; every method from the same stage-1 boxes.\n"
    )
    (out_dir / "table.md").write_text(text)
    write_metrics_json(
        out_dir / "metrics.json",
        scores["blind_time"],
        meta={"frames": timing["frames"], "data": str(data)},
    )
    written = pictures(out_dir, run, scores, class_names, args)
    timing["total_s"] = time.perf_counter() - start
    (out_dir / "timings.json").write_text(json.dumps(timing, indent=2) + "\n")
    print(text)
    print(
        f"active step {timing['active_step_ms_median']:.0f} ms (median), answers "
        f"{timing['query_ms_median']:.1f} ms median / {timing['query_ms_p90']:.1f} ms p90 "
        f"(event grid {timing['event_grid_ms_median']:.1f} ms): "
        f"{timing['answer_rate_hz']:.0f} answers/s on {torch.get_num_threads()} thread(s)"
    )
    print("wrote " + ", ".join(str(p) for p in [out_dir / "table.md", *written]))
    print(f"demo finished in {timing['total_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
