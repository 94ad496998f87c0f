"""World v2: traffic, actor shapes, the tiled renderer, the per-pixel ESIM, the causal event
camera and the generator's output."""

import copy
import math
import pickle
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pcdet_ev.datasets.synthetic.camera import shade_hits
from pcdet_ev.datasets.synthetic.city_scene import make_city_scene
from pcdet_ev.datasets.synthetic.esim import EventSimulator, PixelEventSimulator
from pcdet_ev.datasets.synthetic.event_camera import (
    SLOT_US,
    EventCamera,
    EventCameraConfig,
    TiledRenderer,
    slot_steps,
)
from pcdet_ev.datasets.synthetic.generate import generator_preset
from pcdet_ev.datasets.synthetic.generate_v2 import CitySensors
from pcdet_ev.datasets.synthetic.kinematics import CONTROL_DT, ctra_advance
from pcdet_ev.datasets.synthetic.raycast import cast_rays
from pcdet_ev.datasets.synthetic.shapes import VEHICLE_TYPES, part_boxes, parts_world
from pcdet_ev.datasets.synthetic.writer import write_dataset

SMALL = {"radius_m": 45.0, "warmup_s": 1.0}


@pytest.fixture(scope="module")
def scene():
    return make_city_scene(11, 3.0, radius_m=90.0, warmup_s=3.0)


# -- traffic ----
def test_trajectories_are_exact_ctra_steps_of_their_controls(scene):
    for actor in scene.actors[:40] + [type("E", (), {"trajectory": scene.ego})]:
        tr = actor.trajectory
        x1, y1 = ctra_advance(
            tr.x[:-1],
            tr.y[:-1],
            tr.heading[:-1],
            tr.speed[:-1],
            tr.accel[:-1],
            tr.yaw_rate[:-1],
            CONTROL_DT,
        )
        np.testing.assert_allclose(x1, tr.x[1:], atol=1e-9)
        np.testing.assert_allclose(y1, tr.y[1:], atol=1e-9)
        np.testing.assert_allclose(
            tr.heading[:-1] + tr.yaw_rate[:-1] * CONTROL_DT, tr.heading[1:], atol=1e-12
        )
        assert np.all(tr.speed >= 0)


def test_drivers_brake_start_and_turn_within_their_limits(scene):
    moving = [a for a in scene.actors if a.name == "Vehicle" and not a.parked]
    assert len(moving) >= 15
    acc = np.concatenate([a.trajectory.accel for a in moving])
    yaw = np.concatenate([a.trajectory.yaw_rate for a in moving])
    dyaw = np.concatenate([np.diff(a.trajectory.yaw_rate) / CONTROL_DT for a in moving])
    assert acc.min() >= -8.0 - 1e-9 and acc.max() <= 3.0 + 1e-9
    assert np.any(acc < -1.5) and np.any(acc > 1.0), "expected braking and starting"
    assert np.max(np.abs(dyaw)) <= 0.8 + 1e-6  # a turn's yaw rate ramps over ~1 s
    assert np.any(np.abs(yaw) > 0.15), "expected lane-following turns"
    peds = [a for a in scene.actors if a.name == "Pedestrian" and not a.parked]
    pacc = np.concatenate([a.trajectory.accel for a in peds])
    assert np.max(np.abs(pacc)) <= 3.0 + 1e-9


def test_followers_do_not_drive_into_the_vehicle_ahead(scene):
    """Car following (IDM): two wheeled agents driving straight the same way never overlap.
    Junction
    conflicts between approaches are not excluded (no yielding at junctions; one pair in this
    scene, a vehicle clearing the junction on yellow and a turning one: docs/DATASETS.md)."""
    from pcdet_ev.datasets.synthetic.scene import bev_overlap

    wheeled = [i for i, a in enumerate(scene.actors) if a.name != "Pedestrian"]
    hits = checks = 0
    for t in np.arange(0.0, 2.0, 0.25):
        boxes = scene.boxes_world(t)[wheeled]
        yaw = np.array([abs(scene.actors[i].trajectory.state_at(t)[5]) for i in wheeled])
        for a in range(len(boxes)):
            near = np.flatnonzero(np.linalg.norm(boxes[:, :2] - boxes[a, :2], axis=1) < 15.0)
            for b in near[near > a]:
                turn = (boxes[a, 6] - boxes[b, 6] + math.pi) % (2 * math.pi) - math.pi
                if abs(turn) > math.radians(20) or max(yaw[a], yaw[b]) > 0.05:
                    continue  # not one behind the other on a straight
                checks += 1
                hits += bev_overlap(boxes[a], boxes[b], -0.3)
    assert checks > 50 and hits == 0


# -- shapes ----
@pytest.mark.parametrize("subtype", list(VEHICLE_TYPES) + ["pedestrian", "cyclist"])
def test_parts_lie_inside_the_label_box_and_front_differs_from_back(subtype):
    size = {"pedestrian": (0.85, 0.8, 1.75), "cyclist": (1.8, 0.75, 1.75)}.get(
        subtype, VEHICLE_TYPES.get(subtype, ((0, 0, 0),))[0]
    )
    size = np.array(size)
    parts = part_boxes(subtype, size)
    for walked in np.linspace(0.0, 1.4, 7):  # legs through a whole stride
        local = parts_world(parts, np.zeros(3), walked, subtype == "pedestrian", float(size[0]))
        lo = local[:, :3] - local[:, 3:6] / 2
        hi = local[:, :3] + local[:, 3:6] / 2
        assert np.all(lo >= np.array([-size[0] / 2, -size[1] / 2, 0.0]) - 1e-9)
        assert np.all(hi <= np.array([size[0] / 2, size[1] / 2, size[2]]) + 1e-9)
    # posed, the parts turn with the actor
    posed = parts_world(parts, np.array([3.0, -2.0, 0.7]))
    c, s = math.cos(0.7), math.sin(0.7)
    np.testing.assert_allclose(posed[:, 0], 3.0 + c * parts[:, 0] - s * parts[:, 1], atol=1e-12)
    # mirrored front to back the parts differ: the heading is not ambiguous by pi
    mirrored = parts.copy()
    mirrored[:, 0] *= -1
    key = lambda p: sorted(map(tuple, np.round(p[:, :6], 6)))  # noqa: E731
    assert key(mirrored) != key(parts)


def test_scene_samples_all_actors_at_once_as_each_alone(scene):
    from pcdet_ev.datasets.synthetic.scene import Scene

    for t in (0.0, 0.337, 1.91, 5.0):  # 5.0: past the end, clamped
        boxes, _ = scene.raycast_boxes_world(t)
        ref = []
        for k, a in enumerate(scene.actors):
            s = a.trajectory.state_at(t)
            u = np.clip((t - a.trajectory.t0) / a.trajectory.dt, 0, len(scene.walked[k]) - 1)
            walked = np.interp(u, np.arange(len(scene.walked[k])), scene.walked[k])
            ref.append(
                parts_world(
                    scene.parts[k],
                    s[:3],
                    walked,
                    scene.subtypes[k] == "pedestrian",
                    float(a.size[0]),
                )
            )
        ref = np.concatenate(ref)
        np.testing.assert_allclose(boxes[: len(ref)], ref, atol=1e-12)
        np.testing.assert_allclose(scene.boxes_world(t), Scene.boxes_world(scene, t), atol=1e-12)


# -- renderer ----
def test_tiled_render_equals_casting_every_ray_against_every_box():
    rng = np.random.default_rng(0)
    h, w, f = 40, 56, 40.0
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    boxes = np.concatenate(
        [
            np.column_stack(
                [
                    rng.uniform(-4, 30, (60, 2)),
                    rng.uniform(0.3, 3, 60),
                    rng.uniform(0.2, 4, (60, 3)),
                    rng.uniform(-3, 3, 60),
                ]
            ),
            [[0.0, 0.0, 1.5, 1.0, 1.0, 1.0, 0.3]],  # contains the camera
            [[8.0, 1.0, 1.0, 2.0, 2.0, 2.0, 0.0], [8.0, 1.0, 1.0, 2.0, 2.0, 2.0, 0.0]],  # a tie
        ]
    )
    albedo = rng.uniform(0.1, 0.9, len(boxes))
    T = np.eye(4)
    T[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # OpenCV camera looking along +x
    T[:3, 3] = [0.0, 0.0, 1.5]

    def ground(x, y):
        return 0.2 + 0.1 * np.sin(x) * np.cos(y)

    r = TiledRenderer(K, (h, w), 8, lambda t: T, lambda t: (boxes, albedo), ground)
    got = r.image(0.0).reshape(-1)
    dirs = r.dirs_cam @ T[:3, :3].T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    o = np.broadcast_to(T[:3, 3], dirs.shape)
    hits = cast_rays(o, dirs, boxes, 0.0, 300.0)
    ref = shade_hits(o, dirs, hits.dist, hits.hit, hits.normals, boxes, albedo, ground)
    np.testing.assert_array_equal(got, np.clip(ref, 0, 1).astype(np.float32))
    # a subset of tiles renders exactly those pixels
    values, pix = r.render(0.0, np.array([5, 2]))
    assert set(pix.tolist()) == set(r.tile_pixels[5].tolist()) | set(r.tile_pixels[2].tolist())
    np.testing.assert_array_equal(values.astype(np.float32), got[pix])


# -- per-pixel ESIM -------------------------------------------------------------------------------
def reference_pixel_esim(samples, cpos, cneg, refractory):
    """One pixel's events from its (t_us, log intensity) samples, esim.cpp's rules."""
    t0, i0 = samples[0]
    ref, last, out = i0, None, []
    for t1, i1 in samples[1:]:
        if abs(i1 - i0) > 1e-6:
            pol = 1.0 if i1 >= i0 else -1.0
            c = cpos if pol > 0 else cneg
            while True:
                cross = ref + pol * c
                if not ((i0 < cross <= i1) if pol > 0 else (i1 <= cross < i0)):
                    break
                off = min(max(math.ceil((cross - i0) / (i1 - i0) * (t1 - t0)), 1), t1 - t0)
                if last is None or t0 + off - last >= refractory:
                    out.append((t0 + off, int(pol)))
                    last = t0 + off
                ref = cross
        t0, i0 = t1, i1
    return out


def test_pixel_esim_equals_esim_when_every_pixel_is_sampled_every_step():
    rng = np.random.default_rng(1)
    h, w = 5, 6
    full = EventSimulator(h, w, 0.15, 0.03, 300, seed=4)
    sparse = PixelEventSimulator(h, w, 0.15, 0.03, 300, seed=4)
    frame = rng.uniform(0.05, 1.0, (h, w))
    full.reset(frame, 0)
    sparse.reset(frame, 0)
    for k in range(1, 6):
        frame = np.clip(frame * rng.uniform(0.5, 1.8, (h, w)), 0.0, 1.0)
        a = full.step(frame, k * 1000)
        b = sparse.step(frame.reshape(-1), np.arange(h * w), k * 1000)
        for u, v in zip(a, b):
            np.testing.assert_array_equal(u, v)


def test_pixel_esim_samples_each_pixel_at_its_own_times():
    rng = np.random.default_rng(2)
    h, w = 3, 4
    sim = PixelEventSimulator(h, w, 0.1, 0.02, 200, seed=9)
    first = rng.uniform(0.05, 1.0, h * w)
    sim.reset(first.reshape(h, w), 0)
    samples = {k: [(0, math.log(first[k] + sim.log_eps))] for k in range(h * w)}
    got = {k: [] for k in range(h * w)}
    for step in range(1, 17):
        pixels = np.flatnonzero(rng.random(h * w) < 0.5)  # each pixel on its own schedule
        if step == 16:
            pixels = np.arange(h * w)
        values = rng.uniform(0.0, 1.0, pixels.size)
        t = step * 625
        x, y, ts, p = sim.step(values, pixels, t)
        assert np.all(np.diff(ts) >= 0)
        for xi, yi, ti, pi in zip(x, y, ts, p):
            got[int(yi) * w + int(xi)].append((int(ti), int(pi)))
        for k, v in zip(pixels, values):
            samples[int(k)].append((t, math.log(v + sim.log_eps)))
    for k in range(h * w):
        ref = reference_pixel_esim(samples[k], sim.contrast_pos[k], sim.contrast_neg[k], 200)
        assert got[k] == ref
    with pytest.raises(ValueError, match="later than"):
        sim.step(np.ones(1), np.array([0]), 16 * 625)


# -- the event camera ----
def small_config(**kw):
    cfg = replace(
        generator_preset(2),
        image_shape=(72, 96),
        frames=2,
        scene_kwargs=dict(SMALL),
        night_probability=0.0,
    )
    return replace(cfg, **kw)


def camera_events(scene, config, slots):
    sensors = CitySensors(scene, config, 1.0)
    cam = EventCamera(
        sensors.renderer,
        EventCameraConfig(tile_px=16),
        3,
        sensors.project,
        sensors.static_points,
        sensors.actor_corners,
    )
    cam.reset(0)
    out, worst = [], []
    for j in range(slots):
        ev, wpx, _ = cam.slot(j * SLOT_US)
        out.append(ev)
        worst.append(wpx)
    return [np.concatenate([e[i] for e in out]) for i in range(4)], worst


def test_events_before_t_do_not_depend_on_the_scene_after_t():
    config = small_config()
    scene = make_city_scene(5, 0.2, **SMALL)
    changed = copy.deepcopy(scene)
    changed.__dict__.pop("_stacked", None)
    k_j = 4  # t_j = 40 ms: every state after t_j moves (actors and the ego)
    for tr_owner in [*changed.actors]:
        tr = tr_owner.trajectory
        x = tr.x.copy()
        x[k_j + 1 :] += 0.3
        tr_owner.trajectory = replace(tr, x=x)
    ego_y = changed.ego.y.copy()
    ego_y[k_j + 1 :] += 0.2
    changed.ego = replace(changed.ego, y=ego_y)
    (xa, ya, ta, pa), worst = camera_events(scene, config, 7)
    (xb, yb, tb, pb), _ = camera_events(changed, config, 7)
    t_j = k_j * 10_000
    before_a, before_b = ta < t_j, tb < t_j
    assert before_a.sum() > 100
    for u, v in ((xa, xb), (ya, yb), (ta, tb), (pa, pb)):
        np.testing.assert_array_equal(u[before_a], v[before_b])
    # and the change is seen afterwards
    assert not (
        np.array_equal(ta[~before_a], tb[~before_b])
        and np.array_equal(xa[~before_a], xb[~before_b])
    )
    assert max(worst) <= 1.0 + 1e-9


# -- the generator's output ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def v2_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("v2") / "ev_synth_v2"
    write_dataset(
        str(root), 2, frames=2, seed=3, workers=1, val=1, config=small_config(), progress=False
    )
    return root


def test_v2_labels_are_seen_by_the_lidar_and_births_are_recorded(v2_root):
    seqs = sorted(p for p in v2_root.iterdir() if p.name.startswith("segment"))
    assert len(seqs) == 2
    n_boxes = 0
    for seq in seqs:
        with open(seq / f"{seq.name}_interpolate_fov_bbox_lidar_check.pkl", "rb") as f:
            infos = pickle.load(f)
        seen = set()  # labelled from the first time with LiDAR points, then tracked in view
        for info in infos:
            at0 = set(info["annos"][0]["obj_ids"].tolist())
            later = set()
            for anno in info["annos"]:
                for oid, pts in zip(anno["obj_ids"].tolist(), anno["num_points_in_gt"]):
                    assert oid in seen or pts >= 1, oid
                    seen.add(oid)
                n_boxes += len(anno["name"])
            for anno in info["annos"][1:]:
                later |= set(anno["obj_ids"].tolist())
            assert sorted(later - at0) == sorted(info["blind_time_births"].tolist())
            assert 0.0 <= info["event_max_px_per_step"] <= 1.0 + 1e-9
            assert info["image"]["image_shape_0"] == (72, 96)
    assert n_boxes > 0
    assert (v2_root / "stats.json").exists()


def test_v2_is_deterministic_per_seed(v2_root, tmp_path):
    again = tmp_path / "again"
    write_dataset(
        str(again), 2, frames=2, seed=3, workers=1, val=1, config=small_config(), progress=False
    )
    for path in sorted(v2_root.rglob("*")):
        if path.is_file():
            twin = again / path.relative_to(v2_root)
            assert twin.read_bytes() == path.read_bytes(), path


def test_the_ev_waymo_loader_reads_v2(v2_root):
    from pcdet_ev.config import cfg_from_yaml_file
    from pcdet_ev.datasets.ev_waymo import ev_waymo_dataset as loader

    repo = Path(__file__).resolve().parents[1]
    cfg = cfg_from_yaml_file(str(repo / "cfgs/dataset_configs/ev_synth_v2_dataset.yaml"))
    cfg.DATA_PATH = str(v2_root)
    ds = loader.EvWaymoDataset(
        dataset_cfg=cfg, class_names=["Vehicle", "Pedestrian", "Cyclist"], training=False
    )
    assert len(ds) == 1  # the val sequence, last frame dropped as the official loader
    sample = ds[0]
    assert sample["event_voxels"].shape[0] == 10
    assert sample["points"].shape[0] > 100


def test_labels_only_writes_the_labels_of_the_full_dataset(v2_root, tmp_path):
    only = tmp_path / "labels_only"
    write_dataset(str(only), 2, frames=2, seed=3, workers=1, val=1,
                  config=small_config(labels_only=True), progress=False)  # fmt: skip
    for seq in sorted(p.name for p in v2_root.iterdir() if p.name.startswith("segment")):
        assert sorted(p.name for p in (only / seq).iterdir()) == [
            f"{seq}_fov_bbox_lidar_check.pkl",
            f"{seq}_interpolate_fov_bbox_lidar_check.pkl",
        ]
        name = f"{seq}_interpolate_fov_bbox_lidar_check.pkl"
        full = pickle.loads((v2_root / seq / name).read_bytes())
        labels = pickle.loads((only / seq / name).read_bytes())
        for a, b in zip(full, labels):
            np.testing.assert_array_equal(a["pose_at_t"], b["pose_at_t"])
            assert list(a["blind_time_births"]) == list(b["blind_time_births"])
            for x, y in zip(a["annos"], b["annos"]):
                for key in x:
                    np.testing.assert_array_equal(x[key], y[key])
    assert (only / "stats.json").read_text() == (v2_root / "stats.json").read_text()


def test_slot_steps_are_the_fewest_divisors_that_keep_one_pixel_per_step():
    motion = np.array([0.0, 0.5, 1.0, 1.01, 3.2, 15.9, 16.0, 16.5, 39.0, 80.0, 200.0])
    steps = slot_steps(motion, 1.0, 80)
    # divisors of 80: 1 2 4 5 8 10 16 20 40 80
    assert steps.tolist() == [1, 1, 1, 2, 4, 16, 16, 20, 40, 80, 80]
    assert np.all(80 % steps == 0)
    ok = motion <= 80.0
    assert np.all(motion[ok] / steps[ok] <= 1.0 + 1e-9)
    # a power-of-2 cap gives powers of 2 (the old rule)
    assert slot_steps(motion, 1.0, 16).tolist() == [1, 1, 1, 2, 4, 16, 16, 16, 16, 16, 16]
    with pytest.raises(ValueError, match="divisor of 10000"):
        EventCameraConfig(max_steps_per_slot=64)
