"""Evaluation of a detector (tools/test.py, and train.py after training).

The detector runs once per active frame of the split. Its t = 0 detections are scored with the
Waymo metric at the active time, and the blind-time baselines built from them (online_hold,
online_const_velocity, online_kalman, online_kalman_motion, offline_box_interp;
docs/EVALUATION.md) are scored under
the 100 FPS protocol; a blind-time detector (Ev3DOD) is scored beside them on its own
predictions at every t. Predictions are gathered across ranks under torch.distributed and
de-duplicated by (frame id, time index) (the eval sampler pads ranks to equal length). Where
the dataset has `oracle/` sensor data (synthetic `--oracle`), `oracle_sensor` runs the (stage-1)
detector on the true sensors at every blind time (rank 0, cached by `active_fingerprint`).
Rank 0 writes into `result_dir`: result.pkl (all predictions), metrics.json (blind-time table,
with the active-time metrics in meta.active_time), table.md and the AP-vs-time plots, and logs
the table.
"""

from __future__ import annotations

import json
import logging
import pickle
import time
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional

import torch

from ..evaluation.baselines import BASELINES, default_baselines, label_frame_of
from ..evaluation.blind_time import BLIND_TIMES, evaluate_blind_time, frame_id_of, time_to_index
from ..evaluation.reports import format_results_table, plot_ap_vs_time, write_metrics_json
from ..evaluation.slice_reports import format_slices_tables, plot_slices
from ..evaluation.slices import evaluate_slices
from ..models.builder import load_data_to_gpu
from ..utils.safe_pickle import dump_pickle_atomic, load_pickle
from .distributed import gather_objects, get_dist_info, unwrap_model
from .fingerprint import active_fingerprint
from .track_prior import attach_track_prior

__all__ = ["BASELINE_METHODS", "eval_one_epoch", "predict_dataset", "score_predictions"]

BASELINE_METHODS = dict(BASELINES)  # with the `_odometry` variants


def predict_dataset(
    model: torch.nn.Module,
    loader: Any,
    device: torch.device,
    *,
    show_progress: bool = True,
    logger: Optional[logging.Logger] = None,
) -> Dict[str, Any]:
    """Runs the model over `loader` in eval mode; returns {'annos': prediction entries of this
    rank's frames, 'recall': summed recall record, 'seconds': wall time, 'frames': count}."""
    from tqdm import tqdm

    dataset = loader.dataset
    rank, _ = get_dist_info()
    model.eval()
    annos: List[Dict[str, Any]] = []
    recall: Dict[str, int] = {}
    start = time.time()
    for batch in tqdm(
        loader, desc="eval", dynamic_ncols=True, leave=False, disable=not show_progress or rank != 0
    ):
        load_data_to_gpu(batch, device)
        with torch.no_grad():
            pred_dicts, recall_dict = model(batch)
        for key, val in recall_dict.items():
            recall[key] = recall.get(key, 0) + int(val)
        annos += prediction_entries(dataset, batch, pred_dicts)
    frames = len({a["frame_id"] for a in annos})
    return {"annos": annos, "recall": recall, "seconds": time.time() - start, "frames": frames}


def prediction_entries(
    dataset: Any, batch: Mapping[str, Any], pred_dicts: List[Any]
) -> List[Dict[str, Any]]:
    """Prediction entries of one batch: a stage-1 detector gives one dict per sample (t = 0);
    a blind-time detector (Ev3DOD) one list per sample over its `blind_times` (B, T)."""
    if not pred_dicts or isinstance(pred_dicts[0], Mapping):
        return dataset.generate_prediction_dicts(batch, pred_dicts, dataset.class_names)
    times = batch["blind_times"]
    times = times.detach().cpu().numpy() if torch.is_tensor(times) else times
    entries = []
    for b, per_time in enumerate(pred_dicts):
        one = {k: batch[k][b : b + 1] for k in ("frame_id", "metadata") if k in batch}
        for k, pred in enumerate(per_time):
            index = time_to_index(float(times[b][k]), len(BLIND_TIMES))
            entries += dataset.generate_prediction_dicts(
                one, [pred], dataset.class_names, time_index=index
            )
    return entries


def oracle_predictions(
    model: torch.nn.Module,
    dataset: Any,
    device: torch.device,
    annos: List[Mapping[str, Any]],
    *,
    show_progress: bool = True,
) -> List[Dict[str, Any]]:
    """`oracle_sensor`: the detector run on the true LiDAR and image at every blind time
    (synthetic `oracle/` data), its boxes moved from the LiDAR frame of time t into the active
    frame with the two poses; t = 0 reuses the active-time predictions `annos`."""
    from tqdm import tqdm

    from ..evaluation.baselines import oracle_sensor
    from ..tracking.association import relative_transform, transform_boxes

    by_frame = {a["frame_id"]: a for a in annos}
    index_of = {frame_id_of(info): k for k, info in enumerate(dataset.infos)}
    model.eval()
    bar = tqdm(
        total=len(dataset.infos) * (len(BLIND_TIMES) - 1),
        desc="oracle_sensor",
        dynamic_ncols=True,
        leave=False,
        disable=not show_progress,
    )

    def detect(info: Mapping[str, Any], t: float) -> Dict[str, Any]:
        frame_id = frame_id_of(info)
        if t == 0.0:
            return by_frame.get(frame_id, _no_detections())
        index = index_of[frame_id]
        j = time_to_index(t, len(info["annos"]))
        sample = dataset.oracle_sample(index, j)
        batch = load_data_to_gpu(dataset.collate_batch([sample]), device)
        with torch.no_grad():
            if hasattr(model, "active_predictions"):  # a blind-time detector's stage 1
                pred_dicts = model.active_predictions(batch)
            else:
                pred_dicts, _ = model(batch)
        anno = dataset.generate_prediction_dicts(batch, pred_dicts, dataset.class_names)[0]
        if label_frame_of(info) == "active":  # the sensors at t see the frame at t
            move = relative_transform(info["pose_at_t"][j], info["pose"])
            anno["boxes_lidar"] = transform_boxes(anno["boxes_lidar"], move)
        bar.update(1)
        return anno

    preds = oracle_sensor(detect, dataset.infos, BLIND_TIMES)
    bar.close()
    return preds


def _no_detections() -> Dict[str, Any]:
    return {"name": [], "score": [], "boxes_lidar": []}


def _merge_ranks(parts: List[Dict[str, Any]]) -> Dict[str, Any]:
    seen, annos, recall = set(), [], {}
    for part in parts:
        for anno in part["annos"]:
            key = (anno["frame_id"], anno.get("time_index", 0))
            if key not in seen:  # the eval sampler repeats frames to pad ranks
                seen.add(key)
                annos.append(anno)
        for key, val in part["recall"].items():
            recall[key] = recall.get(key, 0) + val
    return {
        "annos": annos,
        "recall": recall,
        "seconds": max(p["seconds"] for p in parts),
        "frames": len({a["frame_id"] for a in annos}),
    }


def score_predictions(
    infos: List[Mapping[str, Any]],
    annos: List[Mapping[str, Any]],
    class_names: List[str],
    methods: Optional[List[str]] = None,
    oracle: Optional[List[Mapping[str, Any]]] = None,
    model_name: Optional[str] = None,
    slices: bool = False,
    period_us: float = 100000.0,
) -> Dict[str, Any]:
    """{'active_time': Waymo metrics at t = 0, 'blind_time': {method: evaluate_blind_time
    result}} of the predictions `annos`: their t = 0 entries give the active-time metrics and
    the baselines; with `model_name` (a blind-time detector) all of them are scored as that
    method too. The `oracle_sensor` predictions are scored when given. With `slices`, also
    'slices': {method: evaluate_slices result}."""
    active_annos = [a for a in annos if int(a.get("time_index", 0)) == 0]
    active = evaluate_blind_time(infos, active_annos, class_names, times=[0.0], warn=False)
    detections = {a["frame_id"]: a for a in active_annos}
    predictions: Dict[str, List[Mapping[str, Any]]] = {}
    if model_name is not None:
        predictions[model_name] = annos
    for name in methods or default_baselines(infos):
        predictions[name] = BASELINE_METHODS[name](infos, detections, BLIND_TIMES)
    if oracle is not None:
        predictions["oracle_sensor"] = oracle
    blind = {
        name: evaluate_blind_time(infos, preds, class_names, warn=False)
        for name, preds in predictions.items()
    }
    scores: Dict[str, Any] = {"active_time": active, "blind_time": blind}
    if slices:
        scores["slices"] = {
            name: evaluate_slices(infos, preds, class_names, period_us=period_us)
            for name, preds in predictions.items()
        }
    return scores


def cached_oracle_predictions(
    model: torch.nn.Module,
    dataset: Any,
    device: torch.device,
    annos: List[Mapping[str, Any]],
    cache_dir: Optional[Path],
    logger: logging.Logger,
    show_progress: bool = True,
) -> List[Dict[str, Any]]:
    """`oracle_predictions`, read from / written to `cache_dir/<active_fingerprint>.pkl`
    (None: no cache). It costs one stage-1 run per (frame, blind time)."""
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"{active_fingerprint(model, dataset)}.pkl"
        if path.is_file():
            logger.info("oracle_sensor: predictions of this stage-1 detector read from %s", path)
            return load_pickle(path)  # arrays, containers and scalars only (safe_pickle)
    logger.info(
        "the dataset has oracle/ sensor data: running oracle_sensor (%d frames x %d blind times)",
        len(dataset.infos),
        len(BLIND_TIMES) - 1,
    )
    oracle = oracle_predictions(
        unwrap_model(model), dataset, device, annos, show_progress=show_progress
    )
    if path is not None:
        dump_pickle_atomic(oracle, path)
        logger.info("oracle_sensor predictions cached in %s", path)
    return oracle


def eval_one_epoch(
    model: torch.nn.Module,
    loader: Any,
    epoch_id: Any,
    result_dir: Path,
    device: torch.device,
    *,
    logger: Optional[logging.Logger] = None,
    save_to_file: bool = False,
    show_progress: bool = True,
    oracle_cache_dir: Optional[Path] = None,
    track_prior_cache_dir: Optional[Path] = None,
    slices: bool = True,
) -> Optional[Dict[str, Any]]:
    """Predicts, gathers, scores and writes the reports (with `slices` the evaluation slices
    too); returns the scores on rank 0.

    A blind-time detector (one with `BLIND_TIME_METHOD`, e.g. Ev3DOD: "ev3dod") predicts every
    (frame, t) and is scored beside the baselines built from its own t = 0 boxes."""
    logger = logger or logging.getLogger(__name__)
    result_dir = Path(result_dir)
    dataset = loader.dataset
    rank, world = get_dist_info()
    method = getattr(unwrap_model(model), "BLIND_TIME_METHOD", None)
    logger.info("*************** EPOCH %s EVALUATION *****************", epoch_id)
    attach_track_prior(model, dataset, device, cache_dir=track_prior_cache_dir, logger=logger,
                       show_progress=show_progress)  # fmt: skip
    part = predict_dataset(model, loader, device, show_progress=show_progress, logger=logger)
    merged = _merge_ranks(gather_objects(part))
    if rank != 0:
        return None
    result_dir.mkdir(parents=True, exist_ok=True)
    annos = merged["annos"]
    frames = merged["frames"]
    logger.info(
        "%d frames (%d predictions) in %.1f s (%.3f s/frame over %d process(es))",
        frames,
        len(annos),
        merged["seconds"],
        merged["seconds"] / max(frames, 1) * world,
        world,
    )
    with open(result_dir / "result.pkl", "wb") as f:
        pickle.dump(annos, f)
    if save_to_file:
        (result_dir / "final_result" / "data").mkdir(parents=True, exist_ok=True)
        with open(result_dir / "final_result" / "data" / "predictions.pkl", "wb") as f:
            pickle.dump(annos, f)
    recall = merged["recall"]
    gt = max(recall.get("gt", 0), 1)
    for key in sorted(k for k in recall if k != "gt"):
        logger.info("recall_%s: %.4f", key, recall[key] / gt)
    class_names = list(dataset.class_names)
    oracle = None
    if hasattr(dataset, "has_oracle") and dataset.has_oracle():
        active_annos = [a for a in annos if int(a.get("time_index", 0)) == 0]
        oracle = cached_oracle_predictions(
            model, dataset, device, active_annos, oracle_cache_dir, logger, show_progress
        )
    scores = score_predictions(
        dataset.infos,
        annos,
        class_names,
        oracle=oracle,
        model_name=method,
        slices=slices,
        period_us=float(getattr(dataset, "period_us", 100000.0)),
    )
    active = scores["active_time"]["pooled"]
    logger.info(
        "active time (t = 0): %s",
        json.dumps({k: round(v, 4) for k, v in active.items() if k.startswith("m")}),
    )
    table_active = format_results_table({"detector (t = 0)": scores["active_time"]}, class_names)
    table_blind = format_results_table(scores["blind_time"], class_names)
    source = f"{method} and the" if method else "the"
    text = (
        f"## Active time (t = 0), {frames} frames\n\n{table_active}\n\n"
        f"## Blind time (t = 0 ... 0.9): {source} baselines from the detector's t = 0 boxes\n\n"
        f"{table_blind}\n"
    )
    if "slices" in scores:
        text += (
            "\n## Slices (GT boxes by situation; docs/EVALUATION.md)\n\n"
            f"{format_slices_tables(scores['slices'])}\n"
        )
    (result_dir / "table.md").write_text(text)
    logger.info("\n%s", text)
    write_metrics_json(
        result_dir / "metrics.json",
        scores["blind_time"],
        meta={
            "epoch": str(epoch_id),
            "frames": frames,
            "active_time": {k: float(v) for k, v in active.items()},
            "recall": {k: v / gt for k, v in recall.items() if k != "gt"},
            "seconds_per_frame": merged["seconds"] / max(frames, 1) * world,
        },
        slices=scores.get("slices"),
    )
    plot_ap_vs_time(scores["blind_time"], result_dir / "plots", class_names)
    if "slices" in scores:
        plot_slices(scores["slices"], result_dir / "plots")
    logger.info("results written to %s", result_dir)
    return scores
