"""TRACK_FUSION: the config section, the per-(class, track age) weights, the blend of the head's
motion with the track's, the least-squares fit, and Ev3DOD / StreamingDetector using it."""

from __future__ import annotations

import math
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from helpers import (
    MOVING_LINEAR,
    TRACK_MOTION,
    assert_moved_by_track_motion,
    constant_track_table,
    data_path_args,
    make_scene_infos,
    run_tool,
)

from pcdet_ev.config import ROOT_DIR, ConfigError, cfg_from_yaml_file
from pcdet_ev.datasets import build_dataloader
from pcdet_ev.evaluation.baselines import gt_detections
from pcdet_ev.evaluation.track_fusion import (
    fit_score_decay,
    fit_track_fusion,
    fused_predictions,
    least_squares_weight,
)
from pcdet_ev.models import build_network, load_data_to_gpu
from pcdet_ev.models.model_utils.motion_coding import decode_motion, encode_motion, prior_codes
from pcdet_ev.models.model_utils.track_fusion import TrackFusion
from pcdet_ev.tracking.kalman import kalman_motion_prior
from pcdet_ev.tracking.track_prior import needs_track_prior
from pcdet_ev.utils.frames import frame_id_of

CFG_DIR = ROOT_DIR / "cfgs" / "ev_synth_models"
CLASSES = ["Vehicle", "Pedestrian", "Cyclist"]


def _section(translation=(1.0, 0.6, 0.2), heading=(1.0, 1.0, 0.5), edges=(2, 4)):
    return {
        "HITS_EDGES": list(edges),
        "EVENT_WEIGHT": {
            c: {"TRANSLATION": list(translation), "HEADING": list(heading)} for c in CLASSES
        },  # fmt: skip
    }


def _weights(section, name):
    return section["EVENT_WEIGHT"][name]


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda s: s.update(HITS_EDGES=[3, 2]), "HITS_EDGES: expected a list of increasing"),
        (lambda s: s.update(HITS_EDGES=[0, 2]), "HITS_EDGES: expected a list of increasing"),
        (lambda s: s.update(HITS=[2]), "unknown key 'HITS'"),
        (lambda s: s["EVENT_WEIGHT"].pop("Cyclist"), "missing: \\['Cyclist'\\]"),
        (lambda s: s["EVENT_WEIGHT"].update(Car=_weights(s, "Vehicle")),
         "unknown: \\['Car'\\]"),
        (lambda s: _weights(s, "Vehicle").update(TRANSLATION=[1.0, 0.5]),
         "Vehicle.TRANSLATION: expected 3 weights"),
        (lambda s: _weights(s, "Pedestrian").update(HEADING=[1.0, 1.5, 0.0]),
         "Pedestrian.HEADING: expected 3 weights in \\[0, 1\\]"),
        (lambda s: _weights(s, "Vehicle").pop("HEADING"), "Vehicle: expected \\{TRANSLATION"),
        (lambda s: s.update(SCORE_DECAY={"Vehicle": 0.3}), "SCORE_DECAY: expected one rate per"),
        (lambda s: s.update(SCORE_DECAY=dict.fromkeys(CLASSES, -0.1)),
         "SCORE_DECAY: expected rates >= 0"),
    ],
)  # fmt: skip
def test_track_fusion_section_is_checked(change, match):
    section = _section()
    change(section)
    with pytest.raises(ConfigError, match=match):
        TrackFusion(section, CLASSES, "MODEL.TRACK_FUSION")


def test_weights_look_up_class_and_track_age_bucket():
    section = _section()
    section["EVENT_WEIGHT"]["Cyclist"]["TRANSLATION"] = [0.9, 0.8, 0.7]
    section["SCORE_DECAY"] = {"Vehicle": 0.3, "Pedestrian": 1.5, "Cyclist": 0.0}
    fusion = TrackFusion(section, CLASSES, "x")
    again = TrackFusion(fusion.as_config(CLASSES), CLASSES, "x")
    assert again.table.equal(fusion.table) and again.score_decay.equal(fusion.score_decay)
    assert fusion.as_config(CLASSES)["SCORE_DECAY"] == section["SCORE_DECAY"]
    assert "SCORE_DECAY" not in TrackFusion(_section(), CLASSES, "x").as_config(CLASSES)
    labels = torch.tensor([[1, 1, 1, 1, 3, 0]])
    hits = torch.tensor([[0.0, 2.0, 3.0, 9.0, 4.0, 0.0]])  # edges [2, 4]: <2, 2-3, >=4
    w = fusion.weights(labels, hits)
    assert w.shape == (1, 6, 2)
    torch.testing.assert_close(w[0, :, 0], torch.tensor([1.0, 0.6, 0.6, 0.2, 0.7, 1.0]))
    torch.testing.assert_close(w[0, :, 1], torch.tensor([1.0, 1.0, 1.0, 0.5, 0.5, 1.0]))


def test_fuse_blends_translation_and_heading_separately():
    torch.manual_seed(0)
    codes = torch.randn(2, 3, 4, 4)  # (B, S, R, 4)
    prior = torch.randn(2, 4, 6)
    times = torch.tensor([[0.1, 0.5, 0.9], [0.2, 0.4, 0.6]])
    ones = torch.ones(2, 4, 2)
    torch.testing.assert_close(TrackFusion.fuse(codes, prior, ones, times), codes)
    track = prior[:, None, :, 0:4] * times[:, :, None, None]
    torch.testing.assert_close(TrackFusion.fuse(codes, prior, torch.zeros(2, 4, 2), times),
                               track)  # fmt: skip
    w = torch.zeros(2, 4, 2)
    w[..., 0] = 0.25  # translation: a quarter events; heading: the track's
    got = TrackFusion.fuse(codes, prior, w, times)
    torch.testing.assert_close(got[..., 0:3], 0.25 * codes[..., 0:3] + 0.75 * track[..., 0:3])
    torch.testing.assert_close(got[..., 3], track[..., 3])


def _scene_predictions(infos, dets, event_share=0.5, turn=0.0):
    """Predictions of an "event head" that moves each GT detection by event_share of its true
    displacement and turns it by turn * t (radians)."""
    preds = []
    for info in infos:
        fid = frame_id_of(info)
        d = dets[fid]
        for k, anno in enumerate(info["annos"]):
            boxes = np.asarray(d["boxes_lidar"], np.float64).copy()
            true = np.asarray(anno["gt_boxes_lidar"])[:, 0:3] - boxes[:, 0:3]
            boxes[:, 0:3] += event_share * true
            boxes[:, 6] += turn * k / 10
            preds.append({"frame_id": fid, "time_index": k, "t": k / 10, "name": d["name"],
                          "score": d["score"], "boxes_lidar": boxes})  # fmt: skip
    return preds


def test_fused_predictions_equal_the_models_blend_and_score_factor():
    # fused_predictions blends displacements in the LiDAR frame; the model blends codes in B0's
    # frame over its diagonal and decodes them: the two must give the same boxes and factors
    infos = make_scene_infos(MOVING_LINEAR, 8)
    dets = gt_detections(infos)
    preds = _scene_predictions(infos, dets, event_share=0.5, turn=0.2)
    section = _section((1.0, 0.6, 0.2), (1.0, 0.7, 0.4))
    section["SCORE_DECAY"] = {"Vehicle": 0.3, "Pedestrian": 1.5, "Cyclist": 0.7}
    fused, distance = fused_predictions(infos, preds, section, CLASSES)
    assert len(fused) == len(preds) == len(distance)
    fusion = TrackFusion(section, CLASSES, "x")
    prior = kalman_motion_prior(infos, dets)
    labels_of = {c: i + 1 for i, c in enumerate(CLASSES)}
    checked = 0
    for p, f, dist in zip(preds, fused, distance):
        fid = p["frame_id"]
        b0 = torch.as_tensor(dets[fid]["boxes_lidar"], dtype=torch.float64)[:, :7]
        labels = torch.tensor([[labels_of[n] for n in dets[fid]["name"]]])
        rows = prior[fid]
        table = np.zeros((len(b0), 10))
        table[:, 0:3], table[:, 3:7] = b0[:, 0:3].numpy(), rows[:, 0:4]
        table[:, 7], table[:, 8], table[:, 9] = rows[:, 4], labels[0].numpy(), rows[:, 5]
        codes_p = prior_codes(b0[None], torch.as_tensor(table)[None])
        codes = encode_motion(torch.as_tensor(p["boxes_lidar"], dtype=torch.float64), b0)
        t = torch.tensor([[p["t"]]], dtype=torch.float64)
        w = fusion.weights(labels, codes_p[..., 5])
        want = decode_motion(TrackFusion.fuse(codes[None, None], codes_p, w, t)[0, 0], b0)
        got = torch.as_tensor(f["boxes_lidar"], dtype=torch.float64)
        torch.testing.assert_close(got[:, 0:6], want[:, 0:6], atol=1e-5, rtol=0)
        turn = torch.remainder(got[:, 6] - want[:, 6] + math.pi, 2 * math.pi) - math.pi
        assert turn.abs().max() < 1e-5
        factor = fusion.score_factor(codes[None, None], codes_p, t, b0[None], labels)[0, 0]
        rate = fusion.score_decay[labels[0]].double()
        torch.testing.assert_close(factor, torch.exp(-rate * torch.as_tensor(dist)))
        checked += int((rows[:, 4] > 0).sum() > 0 and p["t"] > 0)
    assert checked > 0  # some boxes were on confirmed tracks


def test_fit_score_decay_lowers_boxes_whose_two_motions_disagree():
    # the event head is right for every object but the second vehicle, which it moves 4x too
    # far (plus 2 m per period): that box is off at t and disagrees with its track. With the
    # higher score it ranks first; a positive rate ranks it below the right one
    infos = make_scene_infos(MOVING_LINEAR, 8)
    dets = gt_detections(infos)
    preds = _scene_predictions(infos, dets, event_share=1.0)
    for p, info in zip(preds, [i for i in infos for _ in range(10)]):
        anno = info["annos"][p["time_index"]]
        wrong = np.asarray(p["name"]) == "Vehicle"
        wrong[0] = False  # one vehicle right, one 4x too far
        start = dets[p["frame_id"]]["boxes_lidar"][:, 0:3]
        true = np.asarray(anno["gt_boxes_lidar"])[:, 0:3] - start
        p["boxes_lidar"][wrong, 0:3] += 3.0 * true[wrong] + np.array([2.0, 0.0, 0.0]) * p["t"]
        p["score"] = np.where(wrong, 1.0, 0.9)  # the wrong one ranks first without decay
    section = _section((1.0,) * 3, (1.0,) * 3)
    fit = fit_score_decay(infos, preds, section, CLASSES, grid=(0.0, 0.5, 2.0))
    report = {r["rate"]: r for r in fit["report"]}
    assert fit["rates"]["Vehicle"] > 0.0
    assert report[fit["rates"]["Vehicle"]]["Vehicle"] > report[0.0]["Vehicle"]
    with pytest.raises(ValueError, match="grid: expected rates >= 0"):
        fit_score_decay(infos, preds, section, CLASSES, grid=(-1.0,))


def test_least_squares_weight():
    rng = np.random.default_rng(0)
    events, track = rng.normal(size=(200, 3)), rng.normal(size=(200, 3))
    true = 0.3 * events + 0.7 * track
    assert math.isclose(least_squares_weight(events, track, true), 0.3, abs_tol=1e-9)
    assert least_squares_weight(events, track, 2.0 * events - track) == 1.0  # clipped
    assert least_squares_weight(events, track, 2.0 * track - events) == 0.0
    assert least_squares_weight(track, track, events) == 1.0  # the estimates agree: no choice


def test_fit_prefers_a_long_track_to_shrunk_event_motion():
    # detections = GT boxes (a near-perfect track once it has a few updates); the "event head"
    # moves every box by half its true motion, as a head that shrinks towards holding does
    infos = make_scene_infos(MOVING_LINEAR, 8)
    preds = _scene_predictions(infos, gt_detections(infos), event_share=0.5)
    # empty inputs are valid: a frame without boxes, a label time without objects
    for p in preds:
        if p["frame_id"] == frame_id_of(infos[0]):
            p.update(name=p["name"][:0], score=p["score"][:0], boxes_lidar=p["boxes_lidar"][:0])
    last = infos[-1]["annos"][9]
    infos[-1]["annos"][9] = {**last, "name": last["name"][:0], "obj_ids": last["obj_ids"][:0],
                             "gt_boxes_lidar": last["gt_boxes_lidar"][:0]}  # fmt: skip
    fit = fit_track_fusion(infos, preds, ["Vehicle"], hits_edges=[2, 4], min_samples=5)
    w = fit["config"]["EVENT_WEIGHT"]["Vehicle"]["TRANSLATION"]
    rows = {r["bucket"]: r for r in fit["report"]}
    assert w[0] == 1.0  # tentative: no track motion, the events (even shrunk) beat holding
    assert w[2] < 0.1  # >= 4 updates: the track's velocity
    assert rows[2]["rmse_fused"] <= min(rows[2]["rmse_events"], rows[2]["rmse_track"]) + 1e-9
    with pytest.raises(ValueError, match="no t = 0 entry"):
        fit_track_fusion(infos, [p for p in preds if p["time_index"] > 0], ["Vehicle"])


def _fusion_cfg(root: Path, translation, heading):
    cfg = cfg_from_yaml_file(CFG_DIR / "ev3dod_small.yaml")
    cfg.DATA_CONFIG.DATA_PATH = str(root)
    cfg.MODEL.POST_PROCESSING.SCORE_THRESH = 0.0  # untrained stage 1: keep its boxes
    cfg.MODEL.TRACK_FUSION = _section(translation, heading)
    return cfg


def test_ev3dod_blends_its_motion_with_the_track_at_test(tiny_synth_root):
    torch.manual_seed(0)
    cfg = _fusion_cfg(tiny_synth_root, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    ds, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False,
                                     workers=0, training=False)  # fmt: skip
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), ds).eval()
    assert needs_track_prior(model) and not needs_track_prior(model, training=True)
    with pytest.raises(ValueError, match="TRACK_FUSION needs batch_dict\\['track_prior'\\]"):
        model(load_data_to_gpu(next(iter(loader)), torch.device("cpu")))
    with torch.no_grad():
        preds0 = model.active_predictions(load_data_to_gpu(next(iter(loader)), "cpu"))
    boxes0 = preds0[0]["pred_boxes"].numpy()
    assert len(boxes0) > 0
    constant_track_table(ds, preds0[0], hits=6.0)
    batch = load_data_to_gpu(next(iter(loader)), torch.device("cpu"))
    with torch.no_grad():
        track_only, _ = model(batch)
    t = float(batch["blind_times"][0, 5])
    got = track_only[0][5]["pred_boxes"]
    assert_moved_by_track_motion(got, boxes0, t)
    # weights 1: the event head alone, as the same weights without TRACK_FUSION
    model.track_fusion = TrackFusion(_section((1.0,) * 3, (1.0,) * 3), CLASSES, "x")
    with torch.no_grad():
        events_only, _ = model(batch)
        model.track_fusion = None
        plain, _ = model(batch)
    for k in range(len(plain[0])):
        torch.testing.assert_close(events_only[0][k]["pred_boxes"], plain[0][k]["pred_boxes"])
    assert not torch.allclose(plain[0][5]["pred_boxes"], got)


def test_ev3dod_score_decay_scales_scores_by_the_two_motions_disagreement(tiny_synth_root):
    torch.manual_seed(0)
    cfg = _fusion_cfg(tiny_synth_root, (1.0,) * 3, (1.0,) * 3)
    cfg.MODEL.TRACK_FUSION["SCORE_DECAY"] = {"Vehicle": 0.5, "Pedestrian": 2.0, "Cyclist": 1.0}
    ds, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False,
                                     workers=0, training=False)  # fmt: skip
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), ds).eval()
    with torch.no_grad():
        preds0 = model.active_predictions(load_data_to_gpu(next(iter(loader)), "cpu"))
    constant_track_table(ds, preds0[0], hits=6.0)
    batch = load_data_to_gpu(next(iter(loader)), torch.device("cpu"))
    with torch.no_grad():
        decayed, _ = model(batch)
        fusion, model.track_fusion = model.track_fusion, None
        plain, _ = model(batch)
    boxes0 = preds0[0]["pred_boxes"]
    rate = fusion.score_decay[preds0[0]["pred_labels"].long()]
    track = torch.tensor(TRACK_MOTION[0:2])
    for k, t in enumerate(batch["blind_times"][0].tolist()):
        got, ref = decayed[0][k], plain[0][k]
        torch.testing.assert_close(got["pred_boxes"], ref["pred_boxes"])  # weights 1: events
        shift = ref["pred_boxes"][:, 0:2] - boxes0[:, 0:2]
        want = ref["pred_scores"] * torch.exp(-rate * torch.linalg.norm(shift - t * track, dim=1))
        torch.testing.assert_close(got["pred_scores"], want, atol=1e-5, rtol=1e-5)
    assert (decayed[0][-1]["pred_scores"] < plain[0][-1]["pred_scores"]).all()


def test_track_fusion_and_motion_prior_exclude_each_other(tiny_synth_root):
    cfg = _fusion_cfg(tiny_synth_root, (1.0, 0.5, 0.0), (1.0,) * 3)
    cfg.MODEL.EVENT_ROI_HEAD.MOTION_PRIOR = True
    ds, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False,
                                workers=0, training=False)  # fmt: skip
    with pytest.raises(ConfigError, match="use one of the two"):
        build_network(cfg.MODEL, len(cfg.CLASS_NAMES), ds)


def test_streaming_detector_keeps_a_tracker_for_track_fusion(tiny_synth_root):
    from pcdet_ev.datasets.ev_waymo import EvWaymoDataset
    from pcdet_ev.runtime import StreamingDetector
    from pcdet_ev.runtime.replay import read_stream_frame

    cfg = _fusion_cfg(tiny_synth_root, (1.0, 0.5, 0.0), (1.0,) * 3)
    ds, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False,
                                workers=0, training=False)  # fmt: skip
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), ds).eval()
    stream_ds = EvWaymoDataset(dataset_cfg=cfg.DATA_CONFIG, class_names=cfg.CLASS_NAMES,
                               training=False, include_infos=False)  # fmt: skip
    det = StreamingDetector(model, stream_ds)
    assert det.tracker is not None
    frame = read_stream_frame(ds, 0)
    with pytest.raises(ValueError, match="push_frame: pose: this model uses a tracker"):
        det.push_frame(frame.points, frame.image, frame.t0_us, frame.calib)
    det.push_frame(frame.points, frame.image, frame.t0_us, frame.calib, frame.pose)
    det.push_events(*frame.events)
    out = det.query(frame.t0_us + 50_000)
    assert out["boxes"].shape[1] == 7


def test_fit_track_fusion_tool_writes_a_loadable_section(tiny_synth_root, tmp_path):
    cfg = cfg_from_yaml_file(CFG_DIR / "ev3dod_small.yaml")
    cfg.DATA_CONFIG.DATA_PATH = str(tiny_synth_root)
    data_cfg = dict(cfg.DATA_CONFIG)
    data_cfg["DATA_SPLIT"] = {"train": "train", "test": "train"}
    ds, _, _ = build_dataloader(data_cfg, cfg.CLASS_NAMES, 1, False, workers=0, training=False)
    dets = gt_detections(ds.infos)
    preds = [
        {**dets[frame_id_of(info)], "frame_id": frame_id_of(info), "time_index": k, "t": k / 10}
        for info in ds.infos
        for k in range(10)
    ]  # the boxes held: an event head that sees no motion
    pred_path = tmp_path / "result.pkl"
    pred_path.write_bytes(pickle.dumps(preds))
    out = tmp_path / "fusion.yaml"
    args = ["--cfg_file", str(CFG_DIR / "ev3dod_small.yaml"), "--pred", str(pred_path),
            "--split", "train", "--min_samples", "1", "--out", str(out)]  # fmt: skip
    res = run_tool("fit_track_fusion.py", args + data_path_args(tiny_synth_root), cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "| Vehicle | < 2 |" in res.stdout and "TRACK_FUSION:" in res.stdout
    section = yaml.safe_load(out.read_text())["TRACK_FUSION"]
    fusion = TrackFusion(section, list(cfg.CLASS_NAMES), "fitted")
    assert fusion.hits_edges == [2, 3, 4, 6]
    assert "| rate | Vehicle | Pedestrian | Cyclist |" in res.stdout
    assert set(section["SCORE_DECAY"]) == set(cfg.CLASS_NAMES)  # fitted by default
    no_decay = ["--no_score_decay"] + args[:-2]  # without --out
    res = run_tool("fit_track_fusion.py", no_decay + data_path_args(tiny_synth_root), cwd=tmp_path)
    assert res.returncode == 0 and "SCORE_DECAY" not in res.stdout, res.stderr[-3000:]
    res = run_tool("fit_track_fusion.py", args + data_path_args(tiny_synth_root), cwd=tmp_path)
    assert res.returncode == 2 and "error: --out" in res.stderr and "exists" in res.stderr
    missing = ["--cfg_file", str(CFG_DIR / "ev3dod_small.yaml"), "--pred", str(tmp_path / "no.pkl")]
    res = run_tool("fit_track_fusion.py", missing, cwd=tmp_path)
    assert res.returncode == 2 and "error: --pred: file not found" in res.stderr
