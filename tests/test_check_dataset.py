"""tools/check_dataset.py: a good root (exit 0, what it holds) and broken ones (exit 2, the
problem named), in both official layouts."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import pytest
from helpers import EV_WAYMO_SEQ, REPO, write_dsec_fixture, write_ev_waymo_fixture

TOOL = REPO / "tools" / "check_dataset.py"


def _main():
    spec = importlib.util.spec_from_file_location("check_dataset", TOOL)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main


def _check(capsys, *args):
    rc = _main()(list(map(str, args)))
    return rc, capsys.readouterr().out


def test_a_good_root_from_another_directory(tmp_path):
    write_ev_waymo_fixture(tmp_path / "root", frames=3)
    res = subprocess.run([sys.executable, str(TOOL), "root"], cwd=tmp_path, capture_output=True,
                         text=True, check=False, timeout=300)  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    out = res.stdout
    assert "[val] 1 sequences in" in out and "2 frames" in out  # the last frame dropped
    assert "10 label times per frame" in out and "'annos'" in out
    assert "time_stamp: absolute (epoch) microseconds" in out and "frames 100000 apart" in out
    assert f"{EV_WAYMO_SEQ}/raw_events/: 3 files" in out and "/voxel/: absent" in out
    assert "image 48 x 64" in out and out.rstrip().endswith("OK: the root will load")


@pytest.mark.parametrize(
    "breakage, named",
    [
        ("split", r"val_sample.txt: split file not found"),
        ("info", "info pkl of sequence"),
        ("lidar", "lidar_fov/0000.npy"),
        ("raw_events", "raw_events/0000.npz"),
    ],
)
def test_a_broken_root_exits_2_naming_the_problem(breakage, named, tmp_path, capsys):
    root = tmp_path / "root"
    write_ev_waymo_fixture(root, frames=3)
    seq = root / EV_WAYMO_SEQ
    victim = {
        "split": root / "ImageSets" / "val_sample.txt",
        "info": seq / f"{EV_WAYMO_SEQ}_interpolate_fov_bbox_lidar_check.pkl",
        "lidar": seq / "lidar_fov" / "0000.npy",
        "raw_events": seq / "raw_events" / "0000.npz",
    }[breakage]
    victim.unlink()
    rc, out = _check(capsys, root)
    assert rc == 2
    problems = [line for line in out.splitlines() if "problem:" in line]
    assert problems and named in problems[0], out
    assert out.rstrip().endswith("FAILED: fix the lines marked 'problem'")


def test_time_stamps_in_another_unit_are_flagged(tmp_path, capsys):
    import pickle

    root = tmp_path / "root"
    write_ev_waymo_fixture(root, frames=3)
    pkl = root / EV_WAYMO_SEQ / f"{EV_WAYMO_SEQ}_interpolate_fov_bbox_lidar_check.pkl"
    infos = pickle.loads(pkl.read_bytes())
    for info in infos:
        info["time_stamp"] = info["time_stamp"] // 1000  # milliseconds
        info.pop("time_stamp_at_t", None)
    pkl.write_bytes(pickle.dumps(infos))
    _, out = _check(capsys, root, "--set", "EVENTS.TIME_REFERENCE", "interval")
    assert "problem?: frames 100 apart, but EVENTS.PERIOD_US is 100000" in out


def test_the_dsec_layout_with_its_config(tmp_path, capsys):
    write_dsec_fixture(tmp_path / "dsec")
    cfg = REPO / "cfgs" / "dataset_configs" / "dsec3dod_dataset.yaml"
    rc, out = _check(capsys, tmp_path / "dsec", "--cfg_file", cfg, "--set",
                     "EVENTS.SENSOR_SIZE", "[48, 64]")  # fmt: skip
    assert rc == 0, out
    assert "(DSEC3DODDataset)" in out and "EVENTS.SOURCE voxel" in out
    assert "detection_val_sample_new.txt" in out


def test_data_path_not_a_folder(tmp_path):
    res = subprocess.run([sys.executable, str(TOOL), str(tmp_path / "nope")], capture_output=True,
                         text=True, check=False, timeout=300)  # fmt: skip
    assert res.returncode == 2 and res.stderr.startswith("error: ") and "nope" in res.stderr


def test_frames_0_reads_every_frame(tmp_path, capsys):
    root = tmp_path / "root"
    write_ev_waymo_fixture(root, frames=3)
    (root / EV_WAYMO_SEQ / "lidar_fov" / "0001.npy").unlink()
    rc, out = _check(capsys, root, "--no_progress")  # the first frame only: it reads
    assert rc == 0 and "[val] 1 of 2 frames read whole" in out, out
    rc, out = _check(capsys, root, "--frames", "0", "--no_progress")
    assert rc == 2
    assert f"[val] problem: frame {EV_WAYMO_SEQ}_001 does not read: " in out
    assert "lidar_fov/0001.npy" in out


def test_official_roots_with_the_official_dataset_configs(tmp_path, capsys):
    """The official roots (tag folder, the official split files, voxel/ files; Ev-Waymo's raw
    events under the per-blind-time names) with the official dataset configs, unmodified."""
    from official_configs import (
        write_blind_time_event_files,
        write_official_configs,
        write_official_dsec_root,
        write_official_ev_waymo_root,
    )

    configs = tmp_path / "tools" / "cfgs" / "det_dataset_cfgs"
    write_official_configs(tmp_path / "tools")
    waymo = write_official_ev_waymo_root(tmp_path / "waymo")
    rc, out = _check(capsys, waymo, "--cfg_file", configs / "waymo_one_sweep_mm.yaml")
    assert rc == 0, out
    assert "an official Ev-3DOD config" not in out  # the translation lines go to stderr
    assert "waymo_processed_data_v4" in out and "EVENTS.SOURCE voxel" in out
    # The raw events under the official per-blind-time names, read with SOURCE raw.
    flat = tmp_path / "flat"
    written = write_ev_waymo_fixture(flat, frames=3)
    write_blind_time_event_files(flat, written)
    rc, out = _check(capsys, flat)
    assert rc == 0, out
    assert "raw_events/ read per blind time ({N+1:04d}_{j}.npz" in out
    dsec = write_official_dsec_root(tmp_path / "dsec")
    rc, out = _check(capsys, dsec, "--cfg_file",
                     configs / "dsec_one_sweep_mm_image0.5_event0.5.yaml", "--set",
                     "EVENTS.SENSOR_SIZE", "[48, 64]")  # fmt: skip
    assert rc == 0, out
    assert "(DSEC3DODDataset)" in out and "dsec_detection" in out
