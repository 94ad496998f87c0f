"""EVENTS.HISTORY (not in the paper): each blind-time window also holds the events of the
periods before the active frame, [-HISTORY, t), read from the previous frames' files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pcdet_ev.config import cfg_from_yaml_file
from pcdet_ev.datasets import build_dataloader
from pcdet_ev.datasets.events import Events, cumulative_windows, read_ev_waymo_events
from pcdet_ev.ops.event_voxel import events_to_voxel_grid

CFG_DIR = Path(__file__).resolve().parents[1] / "cfgs" / "ev_synth_models"


def test_windows_with_history_start_before_the_active_frame():
    assert cumulative_windows(1000, 100.0, [0.0, 0.5]) == [(1000, 1000), (1000, 1050)]
    assert cumulative_windows(1000, 100.0, [0.0, 0.5], 1.0) == [(900, 1000), (900, 1050)]
    assert cumulative_windows(1000, 100.0, [0.3], 0.25) == [(975, 1030)]
    for bad in (-0.5, float("nan"), True, "1"):
        with pytest.raises(ValueError, match="history"):
            cumulative_windows(1000, 100.0, [0.1], bad)


def _dataset(root: Path, history, source: str = "raw"):
    cfg = cfg_from_yaml_file(CFG_DIR / "ev3dod_small.yaml")
    cfg.DATA_CONFIG.DATA_PATH = str(root)
    cfg.DATA_CONFIG.EVENTS.HISTORY = history
    cfg.DATA_CONFIG.EVENTS.SOURCE = source
    cfg.DATA_CONFIG.EVENTS.OUTPUT = ["voxels", "events"] if source == "raw" else ["voxels"]
    ds, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, 1, False, workers=0,
                                training=False)  # fmt: skip
    return ds


def _raw(ds, info) -> Events:
    seq_dir = Path(info["_seq_dir"])
    path = seq_dir / "raw_events" / f"{int(info['sample_idx']):04d}.npz"
    return read_ev_waymo_events(path, height=60, width=80)


def test_history_window_holds_the_previous_frames_events(tiny_synth_root):
    ds = _dataset(tiny_synth_root, 1.0)
    period = int(ds.period_us)
    info, prev = ds.infos[1], ds.infos[0]
    assert int(info["sample_idx"]) == int(prev["sample_idx"]) + 1
    t0 = int(info["time_stamp"])
    both = Events.concatenate([_raw(ds, prev), _raw(ds, info)])
    sample = ds.get_raw_sample(1, np.random.default_rng(0))
    for k, t in enumerate(sample["blind_times"]):
        t1 = t0 + int(round(float(t) * period))
        part = both.slice_time(t0 - period, t1)
        expected = events_to_voxel_grid(part.x, part.y, part.t, part.p, ds.num_bins, 60, 80,
                                        True, t0 - period, t1)  # fmt: skip
        assert np.allclose(sample["event_voxels"][k], expected, atol=1e-6)
        assert sample["event_counts"][k] == len(part)
    # t = 0 now has the whole previous period; its events come first (relative times < period)
    assert sample["event_counts"][0] > 0
    assert sample["events"][: sample["event_counts"][0], 2].max() < period
    without = _dataset(tiny_synth_root, 0.0).get_raw_sample(1, np.random.default_rng(0))
    assert without["event_counts"][0] == 0
    assert sample["event_counts"][-1] - sample["event_counts"][0] == without["event_counts"][-1]


def test_history_at_a_sequence_start_has_only_the_frames_own_events(tiny_synth_root):
    ds = _dataset(tiny_synth_root, 1.0)
    first = next(i for i, info in enumerate(ds.infos) if int(info["sample_idx"]) == 0)
    sample = ds.get_raw_sample(first, np.random.default_rng(0))
    own = _raw(ds, ds.infos[first])
    t0 = int(ds.infos[first]["time_stamp"])
    assert sample["event_counts"][0] == 0
    assert sample["event_counts"][-1] == len(own.slice_time(t0, t0 + int(0.9 * ds.period_us)))


def test_history_reads_per_interval_clocks_too(tiny_synth_root, tmp_path):
    """TIME_REFERENCE interval (each file's times from 0): the previous file's events land in
    [-period, 0) of the active frame all the same."""
    import shutil

    root = tmp_path / "rel"
    shutil.copytree(tiny_synth_root, root)
    ds_abs = _dataset(root, 1.0)
    reference = ds_abs.get_raw_sample(1, np.random.default_rng(0))
    for info in ds_abs.infos:
        path = Path(info["_seq_dir"].replace(str(tiny_synth_root), str(root))) / "raw_events"
        path = path / f"{int(info['sample_idx']):04d}.npz"
        data = np.load(path)["data"].copy()
        data[:, 3] -= int(info["time_stamp"])  # columns (x, y, p, t)
        np.savez(path, data=data)
    cfg = cfg_from_yaml_file(CFG_DIR / "ev3dod_small.yaml")
    cfg.DATA_CONFIG.DATA_PATH = str(root)
    cfg.DATA_CONFIG.EVENTS.HISTORY = 1.0
    cfg.DATA_CONFIG.EVENTS.TIME_REFERENCE = "interval"
    cfg.DATA_CONFIG.EVENTS.OUTPUT = ["voxels"]
    ds_rel, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, 1, False, workers=0,
                                    training=False)  # fmt: skip
    rel = ds_rel.get_raw_sample(1, np.random.default_rng(0))
    assert np.allclose(rel["event_voxels"], reference["event_voxels"], atol=1e-6)


def test_history_config_errors(tiny_synth_root):
    with pytest.raises(ValueError, match="EVENTS.HISTORY"):
        _dataset(tiny_synth_root, -1.0)
    with pytest.raises(ValueError, match="EVENTS.HISTORY.*SOURCE raw"):
        _dataset(tiny_synth_root, 1.0, source="voxel")


def test_streaming_detector_keeps_the_history_the_loader_reads(tiny_synth_root):
    """Two frames streamed with their events: the second interval's grids equal the loader's
    [-1, t) grids of that frame."""
    from pcdet_ev.datasets.ev_waymo.ev_waymo_dataset import read_png
    from pcdet_ev.models import build_network
    from pcdet_ev.runtime.streaming_detector import StreamingDetector
    from pcdet_ev.utils.calibration import Calibration

    ds = _dataset(tiny_synth_root, 1.0)
    cfg = cfg_from_yaml_file(CFG_DIR / "ev3dod_small.yaml")
    cfg.DATA_CONFIG.DATA_PATH = str(tiny_synth_root)
    cfg.DATA_CONFIG.EVENTS.HISTORY = 1.0
    stream_ds = type(ds)(dataset_cfg=cfg.DATA_CONFIG, class_names=cfg.CLASS_NAMES,
                         training=False, include_infos=False)  # fmt: skip
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), stream_ds).eval()
    det = StreamingDetector(model, stream_ds)
    assert det.history_us == int(ds.period_us)
    for pos in (0, 1):
        info = ds.infos[pos]
        seq, idx = Path(info["_seq_dir"]), int(info["sample_idx"])
        image = read_png(seq / "image_0" / f"{idx:04d}.png")
        cam = info["image"]
        calib = Calibration.from_waymo(
            cam["image_0_intrinsic"], cam["image_0_extrinsic"], image.shape[1:]
        )
        det.push_frame(np.load(seq / "lidar_fov" / f"{idx:04d}.npy"), image,
                       int(info["time_stamp"]), calib, pose=info["pose"])  # fmt: skip
        own = _raw(ds, info)
        det.push_events(own.x, own.y, own.t, own.p)
    sample = ds.get_raw_sample(1, np.random.default_rng(0))
    t0 = int(ds.infos[1]["time_stamp"])
    for k in (4, 9):
        np.testing.assert_allclose(det.event_grid(t0 + k * 10_000), sample["event_voxels"][k],
                                   atol=1e-6)  # fmt: skip
    assert det.query(t0 + 50_000)["t_us"] == t0 + 50_000
