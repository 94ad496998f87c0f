"""StreamingDetector: the batch model's answers at label times, sensible answers between them,
chunking that does not matter, the documented handling of bad / late / early input, bounded
memory, and threads."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from pcdet_ev.config import ROOT_DIR, cfg_from_yaml_file
from pcdet_ev.datasets import build_dataloader
from pcdet_ev.datasets.ev_waymo.ev_waymo_dataset import read_png
from pcdet_ev.datasets.events import read_ev_waymo_events
from pcdet_ev.models import build_network, load_data_to_gpu
from pcdet_ev.runtime import StreamingDetector
from pcdet_ev.training.track_prior import attach_track_prior
from pcdet_ev.utils.calibration import Calibration

CFG = ROOT_DIR / "cfgs" / "ev_synth_models" / "ev3dod_small.yaml"
CKPT = ROOT_DIR / "checkpoints" / "ev_synth_models" / "ev3dod_small.pth"
PERIOD = 100_000


@pytest.fixture(scope="module")
def sequence_root(tmp_path_factory) -> Path:
    """One synthetic sequence at the shipped models' resolution (240 x 320), 3 frames."""
    from pcdet_ev.datasets.synthetic.writer import write_dataset

    root = tmp_path_factory.mktemp("stream_seq")
    write_dataset(str(root), 1, frames=3, seed=5, workers=1, val=1, progress=False)
    return root


@pytest.fixture(scope="module")
def frame(sequence_root):
    """The first val frame as a stream would deliver it, and the dataset that reads it."""
    cfg = cfg_from_yaml_file(CFG)
    cfg.DATA_CONFIG.DATA_PATH = str(sequence_root)
    ds, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, 1, False, workers=0,
                                training=False)  # fmt: skip
    info = ds.infos[0]
    seq, idx = Path(info["_seq_dir"]), int(info["sample_idx"])
    image = read_png(seq / "image_0" / f"{idx:04d}.png")
    h, w = image.shape[1:]
    calib = Calibration.from_waymo(info["image"]["image_0_intrinsic"],
                                   info["image"]["image_0_extrinsic"], (h, w))  # fmt: skip
    events = read_ev_waymo_events(seq / "raw_events" / f"{idx:04d}.npz", height=h, width=w)
    return {"cfg": cfg, "dataset": ds, "points": np.load(seq / "lidar_fov" / f"{idx:04d}.npy"),
            "image": image, "calib": calib, "t0": int(info["time_stamp"]),
            "pose": np.asarray(info["pose"], dtype=np.float64),
            "events": (events.x, events.y, events.t, events.p)}  # fmt: skip


@pytest.fixture(scope="module")
def streamed(frame):
    """A detector with the frame and all its events pushed in one chunk."""
    det = StreamingDetector.from_config(CFG, CKPT)
    det.push_frame(frame["points"], frame["image"], frame["t0"], frame["calib"], pose=frame["pose"])
    det.push_events(*frame["events"])
    return det


def test_answers_equal_the_batch_model_at_label_times(frame, streamed):
    ds = frame["dataset"]
    model = build_network(frame["cfg"].MODEL, len(frame["cfg"].CLASS_NAMES), ds)
    model.load_params_from_file(str(CKPT))
    attach_track_prior(model, ds, torch.device("cpu"), show_progress=False)  # MOTION_PRIOR
    batch = ds.collate_batch([ds[0]])
    load_data_to_gpu(batch, torch.device("cpu"))
    with torch.no_grad():
        ref, _ = model.eval()(batch)
    assert len(ref[0]) == 10
    for k, pred in enumerate(ref[0]):
        got = streamed.query(frame["t0"] + k * 10_000)
        assert got["elapsed"] == pytest.approx(k / 10)
        assert len(got["boxes"]) == len(pred["pred_boxes"]) > 0
        np.testing.assert_allclose(got["boxes"], pred["pred_boxes"][:, :7].numpy(), atol=1e-4)
        np.testing.assert_allclose(got["scores"], pred["pred_scores"].numpy(), atol=1e-5)
        np.testing.assert_array_equal(got["labels"], pred["pred_labels"].numpy())
    # the model moved the boxes: the answer at 90 ms is not stage 1's
    assert np.abs(streamed.query(frame["t0"] + 90_000)["boxes"] - ref[0][0]["pred_boxes"][:, :7]
                  .numpy()).max() > 0.05  # fmt: skip


def test_queries_between_label_times_lie_between_them(frame, streamed):
    t0, gaps = frame["t0"], []
    for k in range(1, 9):
        a = streamed.query(t0 + k * 10_000)["boxes"][:, :2]
        b = streamed.query(t0 + (k + 1) * 10_000)["boxes"][:, :2]
        mid = streamed.query(t0 + k * 10_000 + 4_321)["boxes"][:, :2]  # not a multiple of 10 ms
        outside = np.maximum(np.minimum(a, b) - mid, mid - np.maximum(a, b)).clip(0)
        gaps.append(outside.max(axis=1))
    gaps = np.concatenate(gaps)
    assert gaps.max() < 0.15  # metres, against boxes metres long
    assert np.mean(gaps < 0.01) > 0.9


def test_chunked_pushes_with_interleaved_queries_equal_one_push(frame, streamed):
    rng = np.random.default_rng(0)
    t0 = frame["t0"]
    n = 1_000_000  # the recorded events plus uniform noise events, a million in all
    x, y, t, p = frame["events"]
    h, w = frame["image"].shape[1:]
    extra = n - len(t)
    xs = np.concatenate([x, rng.integers(0, w, extra)])
    ys = np.concatenate([y, rng.integers(0, h, extra)])
    ts = np.concatenate([t, rng.integers(t0, t0 + PERIOD, extra)])
    ps = np.concatenate([p, rng.choice([-1, 1], extra)])
    order = np.argsort(ts + rng.integers(0, 2000, n), kind="stable")  # out of order by <= 2 ms
    xs, ys, ts, ps = xs[order], ys[order], ts[order], ps[order]
    one = StreamingDetector(streamed.model, streamed.dataset)
    one.push_frame(frame["points"], frame["image"], t0, frame["calib"], pose=frame["pose"])
    one.push_events(xs, ys, ts, ps)
    many = StreamingDetector(streamed.model, streamed.dataset)
    many.push_frame(frame["points"], frame["image"], t0, frame["calib"], pose=frame["pose"])
    i = 0
    while i < n:
        k = int(rng.integers(1, 200_000))
        many.push_events(xs[i : i + k], ys[i : i + k], ts[i : i + k], ps[i : i + k])
        i += k
        many.query(int(t0 + rng.integers(0, PERIOD)))  # an answer from the events so far
    assert many.stats == one.stats and one.stats["reordered"] > 0
    for tq in (t0 + 10_000, t0 + 55_555, t0 + 99_999):
        np.testing.assert_array_equal(many.event_grid(tq), one.event_grid(tq))
        a, b = many.query(tq), one.query(tq)
        np.testing.assert_array_equal(a["boxes"], b["boxes"])
        np.testing.assert_array_equal(a["scores"], b["scores"])


def test_late_events_raise_or_are_counted_and_answers_refresh(frame, streamed):
    t0 = frame["t0"]
    det = StreamingDetector(streamed.model, streamed.dataset, tolerance_us=1000)
    det.push_frame(frame["points"], frame["image"], t0, frame["calib"], pose=frame["pose"])
    det.push_events([5, 6], [5, 6], [t0 + 50_000, t0 + 60_000], [1, 1])
    first = det.query(t0 + 70_000)
    with pytest.raises(ValueError, match="later than the tolerance of 1000 us"):
        det.push_events([7], [7], [t0 + 20_000], [1])
    assert det.stats["received"] == 2
    det.push_events([7], [7], [t0 + 59_500], [1])  # within the tolerance: merged in order
    assert det.stats["reordered"] == 1
    assert det.event_grid(t0 + 70_000).any()
    again = det.query(t0 + 70_000)  # a new event before t: not the cached answer
    assert det.timings.get("cached") is None
    assert det.query(t0 + 70_000)["t_us"] == again["t_us"] and det.timings["cached"] == 1.0
    assert first["t_us"] == again["t_us"]
    dropping = StreamingDetector(streamed.model, streamed.dataset, tolerance_us=1000,
                                 late_policy="drop")  # fmt: skip
    dropping.push_frame(frame["points"], frame["image"], t0, frame["calib"], pose=frame["pose"])
    dropping.push_events([1, 2, 3], [1, 2, 3], [t0 + 50_000, t0 + 10_000, t0 + 49_500], [1, 1, 1])
    assert dropping.stats["late_dropped"] == 1 and dropping.stats["accepted"] == 2


def test_query_outside_the_interval_and_frame_order_are_errors(frame, streamed):
    det = StreamingDetector(streamed.model, streamed.dataset)
    with pytest.raises(ValueError, match="no frame yet"):
        det.query(0)
    assert det.push_events([1], [1], [5], [1]) == 0 and det.stats["before_frame_dropped"] == 1
    t0 = frame["t0"] + 1_000_000
    out0 = det.push_frame(frame["points"], frame["image"], t0, frame["calib"], pose=frame["pose"])
    assert out0["t_us"] == t0 and out0["elapsed"] == 0.0 and len(out0["boxes"]) > 0
    for bad in (t0 - 1, t0 + PERIOD, t0 + 5 * PERIOD):
        with pytest.raises(ValueError, match=r"outside the current interval \["):
            det.query(bad)
    with pytest.raises(ValueError, match="t_us"):
        det.query(float(t0 + 10))
    with pytest.raises(ValueError, match="is not after the last frame"):
        det.push_frame(frame["points"], frame["image"], t0, frame["calib"], pose=frame["pose"])
    # the next frame: calib kept, events of the old interval are gone, pending ones come in
    det.push_events([2, 3], [2, 3], [t0 + 10, t0 + PERIOD + 10], [1, 1])
    det.push_frame(frame["points"], frame["image"], t0 + PERIOD, pose=frame["pose"])
    assert det.stats["events_held"] == 1 and det.interval == (t0 + PERIOD, t0 + 2 * PERIOD)


def test_memory_does_not_grow_over_a_long_stream(frame, streamed):
    det = StreamingDetector(streamed.model, streamed.dataset, late_policy="drop")
    rng = np.random.default_rng(1)
    h, w = frame["image"].shape[1:]
    sizes = []
    # an empty point cloud makes the active step cheap; the event store is what could grow
    for k in range(24):
        t0 = k * PERIOD
        empty = np.zeros((0, 4), np.float32)
        det.push_frame(empty, frame["image"], t0, frame["calib"], pose=frame["pose"])
        n = int(rng.integers(50_000, 150_000))
        t = np.sort(rng.integers(t0, t0 + PERIOD + 20_000, n))
        det.push_events(rng.integers(0, w, n), rng.integers(0, h, n), t, rng.choice([0, 1], n))
        det.query(t0 + 50_000)
        sizes.append(det.events.nbytes)
        assert det.stats["events_held"] <= n + 150_000 * 20_000 // PERIOD  # + the carried-in
    assert max(sizes[8:]) <= max(sizes[:8])
    assert len(det._answers) <= 1


def test_threads_may_push_and_query_concurrently(frame, streamed):
    det = StreamingDetector(streamed.model, streamed.dataset)
    t0 = frame["t0"]
    det.push_frame(frame["points"], frame["image"], t0, frame["calib"], pose=frame["pose"])
    x, y, t, p = frame["events"]
    errors = []

    def pusher():
        try:
            for part in np.array_split(np.arange(len(t)), 50):
                det.push_events(x[part], y[part], t[part], p[part])
        except Exception as err:  # noqa: BLE001 - reported below
            errors.append(err)

    def querier():
        try:
            for k in range(5):
                det.query(t0 + 20_000 * k + 1)
        except Exception as err:  # noqa: BLE001
            errors.append(err)

    threads = [threading.Thread(target=pusher), threading.Thread(target=querier)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors
    np.testing.assert_array_equal(det.query(t0 + 90_000)["boxes"],
                                  streamed.query(t0 + 90_000)["boxes"])  # fmt: skip


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(points=np.full((4, 5), np.nan, np.float32)), r"points: 4 point\(s\) with NaN"),
        (dict(points=np.zeros((4, 2), np.float32)), r"points: expected a numeric \(N, >= 4\)"),
        (dict(image=np.zeros((240, 320), np.float32)), r"image: expected \(3, H, W\)"),
        (dict(image=np.full((3, 240, 320), 2.0, np.float32)), r"image: float values"),
        (dict(calib={"K": np.eye(2), "T_cam_lidar": np.eye(4)}), r"calib: K"),
        (dict(calib={"K": np.eye(3)}), r"calib: missing 'T_cam_lidar'"),
        (dict(calib=None), r"calib: needed for the first frame"),
        (dict(t_us=1.5), r"t_us: expected an integer timestamp"),
        (dict(t_us=2**63), r"t_us: timestamp 9223372036854775808 us is beyond int64"),
        (dict(pose=np.vstack([np.eye(4)[:3], [0.0, 0.0, 1.0, 1.0]])), r"pose: bottom row"),
        (dict(pose=np.diag([2.0, 2.0, 2.0, 1.0])), r"pose: the rotation block is not"),
        (dict(pose="eye"), r"push_frame: pose: expected a numeric array"),
        (dict(image=np.zeros((3, 1, 1), np.float32)), r"calib: its image size \(240, 320\)"),
        (
            dict(calib=None, image=np.zeros((3, 1, 1), np.float32)),
            r"calib: needed for the first frame",
        ),
    ],
)
def test_bad_frames_are_refused_with_the_field(frame, streamed, change, match):
    det = StreamingDetector(streamed.model, streamed.dataset)
    args = {"points": frame["points"], "image": frame["image"], "t_us": frame["t0"],
            "calib": frame["calib"], "pose": frame["pose"], **change}  # fmt: skip
    with pytest.raises(ValueError, match=match):
        det.push_frame(**args)
    assert det.interval is None


def test_uint8_image_and_calib_mapping_give_the_same_answer(frame, streamed):
    det = StreamingDetector(streamed.model, streamed.dataset)
    img8 = np.round(frame["image"] * 255).astype(np.uint8).transpose(1, 2, 0)
    calib = {"K": frame["calib"].K, "T_cam_lidar": frame["calib"].T_cam_lidar}
    out = det.push_frame(frame["points"], img8, frame["t0"], calib, pose=frame["pose"])
    ref = streamed.query(frame["t0"])
    np.testing.assert_allclose(out["boxes"], ref["boxes"], atol=1e-5)


def test_from_config_refuses_other_models_and_checkpoints(tmp_path):
    stage1 = ROOT_DIR / "checkpoints" / "ev_synth_models" / "stage1_rcnn.pth"
    with pytest.raises(ValueError, match=r"stage1_rcnn.pth: does not match the model.*missing"):
        StreamingDetector.from_config(CFG, stage1)
    with pytest.raises(ValueError, match="has no active_step"):
        StreamingDetector.from_config(ROOT_DIR / "cfgs/ev_synth_models/stage1_rcnn.yaml", stage1)
    dsec = ROOT_DIR / "cfgs" / "dsec_models" / "ev3dod_small.yaml"
    with pytest.raises(ValueError, match="only EvWaymoDataset configs stream"):
        StreamingDetector.from_config(dsec, CKPT)
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        StreamingDetector.from_config(CFG, tmp_path / "missing.pth")
    with pytest.raises(ValueError, match="late_policy"):
        StreamingDetector.from_config(CFG, CKPT, late_policy="later")


def test_a_head_that_reads_odometry_is_refused():
    class HeadWithOdometry(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.ego_fc = torch.nn.Linear(3, 4)

    class Model(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.event_roi_head = HeadWithOdometry()

        def active_step(self, batch):
            return {}

        def blind_step(self, state, voxels, times):
            return []

    with pytest.raises(ValueError, match="EGO_MOTION_INPUT"):
        StreamingDetector(Model(), dataset=None)


def test_a_principal_point_outside_the_image_is_refused(frame, streamed):
    det = StreamingDetector(streamed.model, streamed.dataset)
    calib = {"K": frame["calib"].K, "T_cam_lidar": frame["calib"].T_cam_lidar}  # no size
    with pytest.raises(ValueError, match=r"calib: principal point .* outside the 1 x 1 image"):
        det.push_frame(frame["points"], np.zeros((3, 1, 1), np.float32), frame["t0"], calib,
                       pose=frame["pose"])  # fmt: skip


def test_answers_are_the_callers_to_change(frame, streamed):
    t = frame["t0"] + 50_000
    first = streamed.query(t)
    keep = first["boxes"].copy()
    first["boxes"][:] = 0
    first["scores"][:] = -1
    again = streamed.query(t)  # from the cache
    np.testing.assert_array_equal(again["boxes"], keep)
    assert np.all(again["scores"] >= 0)


@pytest.mark.parametrize(
    "option, match",
    [
        (dict(tolerance_us=0.5), r"tolerance_us: expected an integer >= 0, got 0.5"),
        (dict(cache_size=-1), r"cache_size: expected an integer >= 0"),
        (dict(max_events=0), r"max_events: expected an integer >= 1"),
    ],
)
def test_options_that_would_be_truncated_or_keep_nothing_are_refused(streamed, option, match):
    with pytest.raises(ValueError, match=match):
        StreamingDetector(streamed.model, streamed.dataset, **option)


def test_events_before_the_first_frame_are_checked_then_dropped(streamed):
    det = StreamingDetector(streamed.model, streamed.dataset)
    with pytest.raises(ValueError, match=r"push_events: t: expected integer microseconds"):
        det.push_events([0], [0], [0.5], [1])
    with pytest.raises(ValueError, match=r"push_events: x, y: expected pixels >= 0"):
        det.push_events([-3], [0], [5], [1])
    with pytest.raises(ValueError, match=r"x: pixel 4294967301 is beyond"):
        det.push_events(np.array([2**32 + 5], np.int64), [0], [5], [1])
    assert det.push_events([1, 2], [1, 2], [5, 6], [1, 0]) == 0
    assert det.stats["before_frame_dropped"] == 2 and det.stats["received"] == 2


def test_empty_chunks_and_an_empty_image_get_plain_answers(frame, streamed):
    det = StreamingDetector(streamed.model, streamed.dataset)
    assert det.push_events([], [], [], []) == 0  # was refused as "float64 t"
    with pytest.raises(ValueError, match=r"push_frame: image: empty \(3, 0, 0\)"):
        det.push_frame(frame["points"], np.zeros((3, 0, 0), np.float32), frame["t0"],
                       frame["calib"], pose=frame["pose"])  # fmt: skip
    assert streamed.push_events([], [], [], []) == 0
