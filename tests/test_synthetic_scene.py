"""Synthetic scenes: kinematics continuity and limits, placement, frames, determinism."""

import math

import numpy as np
import pytest
from shapely.geometry import Polygon

from pcdet_ev.datasets.synthetic import CLASS_LIMITS, CLASS_NAMES, Trajectory, make_scene
from pcdet_ev.datasets.synthetic.kinematics import Segment, integrate

H = 0.01  # 100 FPS


@pytest.fixture(scope="module")
def scene():
    return make_scene(11, 6.0, n_vehicles=16, n_pedestrians=10, n_cyclists=6, critical_rate=0.3)


def sample(traj, duration, step=H):
    t = np.arange(0.0, duration + 1e-9, step)
    return t, traj.state_at(t)


def moving(scene):
    return [a for a in scene.actors if not a.parked]


def test_trajectory_continuous_and_consistent_with_its_velocity(scene):
    for actor in scene.actors:
        traj = actor.trajectory
        t, s = sample(traj, scene.duration_s, 0.001)
        vel = traj.velocity_at(t)
        # positions vs the trapezoid integral of the velocity (independent of the CTRA formula)
        step = np.diff(s[:, :2], axis=0)
        trap = 0.5 * (vel[1:] + vel[:-1]) * 0.001
        np.testing.assert_allclose(step, trap, atol=2e-7)
        # the yaw rate is piecewise constant: each heading step lies between its end values
        rate = np.diff(s[:, 2]) / 0.001
        lo, hi = np.minimum(s[1:, 5], s[:-1, 5]), np.maximum(s[1:, 5], s[:-1, 5])
        assert np.all((rate >= lo - 1e-8) & (rate <= hi + 1e-8))
        # no jumps over 100 FPS sampling
        lim = CLASS_LIMITS[actor.name]
        t, s = sample(traj, scene.duration_s)
        assert np.linalg.norm(np.diff(s[:, :2], axis=0), axis=1).max() <= lim.v_max * H + 1e-9
        assert np.abs(np.diff(s[:, 2])).max() <= lim.yaw_rate_max * H + 1e-9
        assert np.abs(np.diff(s[:, 3])).max() <= lim.b_emergency * H + 1e-9


def test_trajectory_matches_fine_euler_integration_of_its_controls(scene):
    traj = max(moving(scene), key=lambda a: np.abs(a.trajectory.yaw_rate).max()).trajectory
    assert np.abs(traj.yaw_rate).max() > 0.05  # a turning agent
    x, y, psi, v = traj.x[0], traj.y[0], traj.heading[0], traj.speed[0]
    sub = 200
    h = traj.dt / sub
    for k in range(traj.x.shape[0] - 1):
        a, w = traj.accel[k], traj.yaw_rate[k]
        for _ in range(sub):  # midpoint rule
            vm, pm = v + 0.5 * h * a, psi + 0.5 * h * w
            x, y, psi, v = (
                x + h * vm * math.cos(pm),
                y + h * vm * math.sin(pm),
                psi + h * w,
                v + h * a,
            )
    end = traj.state_at(traj.t_end)
    np.testing.assert_allclose([x, y, psi, v], end[:4], atol=1e-6)


def test_speed_acceleration_and_lateral_limits(scene):
    for actor in moving(scene):
        lim = CLASS_LIMITS[actor.name]
        t, s = sample(actor.trajectory, scene.duration_s)
        assert s[:, 3].min() >= lim.v_min - 1e-9 and s[:, 3].max() <= lim.v_max + 1e-9
        assert np.all((s[:, 4] >= -lim.b_emergency - 1e-9) & (s[:, 4] <= lim.a_max + 1e-9))
        # jerk-limited controls (the last easing step into a speed bound may be a bit sharper)
        traj = actor.trajectory
        assert np.abs(np.diff(traj.accel)).max() / traj.dt <= 2.0 * lim.jerk_emergency
        # finite differences of the positions, independently of the stored controls
        vel = np.diff(s[:, :2], axis=0) / H
        speed = np.linalg.norm(vel, axis=1)
        acc = np.diff(speed) / H
        assert acc.min() >= -lim.b_emergency - 0.05 and acc.max() <= lim.a_max + 0.05
        yaw = np.diff(np.unwrap(np.arctan2(vel[:, 1], vel[:, 0])))[speed[1:] > 0.5] / H
        assert np.all(np.abs(yaw * speed[1:][speed[1:] > 0.5]) <= lim.a_lat_max + 0.05)
    ego = scene.ego
    t, s = sample(ego, scene.duration_s)
    assert s[:, 3].min() >= 0 and s[:, 3].max() <= 15.0 + 1e-9
    assert np.abs(s[:, 5]).max() <= 0.2 + 1e-12  # gentle yaw rate
    assert np.abs(s[:, 5] * s[:, 3]).max() <= 2.0 + 1e-9


def test_motion_is_not_constant_and_has_critical_manoeuvres(scene):
    accs = [actor.trajectory.accel for actor in moving(scene) if actor.name == "Vehicle"]
    assert min(a.min() for a in accs) < -5.0  # hard braking happens
    yaw = [np.abs(a.trajectory.yaw_rate).max() * a.trajectory.speed.max() for a in moving(scene)]
    assert max(yaw) > 2.0  # swerves or turns with noticeable lateral acceleration
    # acceleration changes inside a 0.1 s interval for most moving vehicles
    changing = [np.ptp(a.reshape(-1)[:50]) > 0.05 or np.ptp(a[200:300]) > 0.05 for a in accs]
    assert np.mean(changing) > 0.3
    peds = [a.trajectory.speed for a in moving(scene) if a.name == "Pedestrian"]
    assert any(s.min() < 1e-6 and s.max() > 0.5 for s in peds)  # stopping or starting


def test_stop_is_reached_and_held():
    lim = CLASS_LIMITS["Vehicle"]
    plan = [Segment(0.0, 12.0), Segment(1.0, 0.0, emergency=True)]
    traj = integrate(lim, plan, 0.0, 0.0, 0.0, 12.0, 5.0)
    t, s = sample(traj, 5.0)
    assert s[:, 4].min() == pytest.approx(-lim.b_emergency)
    stop = np.flatnonzero(s[:, 3] == 0.0)
    assert stop.size and np.all(s[stop[0] :, 3] == 0.0)
    assert np.ptp(s[stop[0] :, 0]) < 1e-9  # stays put once stopped
    assert 9.0 < s[stop[0], 0] - s[100, 0] < 13.0  # ~ v^2 / 2b with a jerk-limited ramp


def test_static_trajectory_and_time_clamp():
    traj = Trajectory.static(3.0, -2.0, 0.5, 1.0)
    np.testing.assert_allclose(traj.state_at(0.7), [3.0, -2.0, 0.5, 0, 0, 0])
    np.testing.assert_allclose(traj.velocity_at(0.3), [0.0, 0.0])
    np.testing.assert_allclose(traj.state_at(5.0), traj.state_at(traj.t_end))
    pose = traj.pose_at(0.2)
    np.testing.assert_allclose(pose @ [1.0, 0, 0, 1], [3 + math.cos(0.5), -2 + math.sin(0.5), 0, 1])


def test_scene_is_deterministic_per_seed():
    a, b, c = make_scene(4, 2.0), make_scene(4, 2.0), make_scene(5, 2.0)
    for t in (0.0, 0.55, 1.9):
        np.testing.assert_array_equal(a.boxes_world(t), b.boxes_world(t))
        np.testing.assert_array_equal(a.lidar_pose(t), b.lidar_pose(t))
    np.testing.assert_array_equal(a.clutter_boxes, b.clutter_boxes)
    assert a.ground_texture_seed == b.ground_texture_seed
    assert a.boxes_world(0.0).shape != c.boxes_world(0.0).shape or not np.array_equal(
        a.boxes_world(0.0), c.boxes_world(0.0)
    )


def polygon(box):
    c, s = math.cos(box[6]), math.sin(box[6])
    hx, hy = box[3] / 2, box[4] / 2
    pts = [(x * c - y * s + box[0], x * s + y * c + box[1]) for x, y in
           [(hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy)]]  # fmt: skip
    return Polygon(pts)


@pytest.mark.parametrize("seed", range(3))
def test_actors_start_apart_with_plausible_sizes(seed):
    scene = make_scene(seed, 2.0, n_vehicles=20, n_pedestrians=12, n_cyclists=6, n_parked=8)
    boxes = scene.boxes_world(0.0)
    assert len(boxes) >= 40  # rejection sampling leaves few out
    ego = np.array([0.0, scene.ego.y[0], 0.9, 4.8, 2.1, 1.8, 0.0])
    polys = [polygon(b) for b in boxes]
    others = polys + [polygon(b) for b in scene.clutter_boxes] + [polygon(ego)]
    for i, p in enumerate(polys):
        for j, q in enumerate(others):
            if i != j:
                assert p.intersection(q).area == 0.0, (i, j)
    names = scene.names
    assert set(names) <= set(CLASS_NAMES) and {"Vehicle", "Pedestrian", "Cyclist"} <= set(names)
    mean = {"Vehicle": (4.5, 1.9, 1.6), "Pedestrian": (0.8, 0.8, 1.75), "Cyclist": (1.8, 0.7, 1.7)}
    for name, box in zip(names, boxes):
        assert np.all(np.abs(box[3:6] / mean[name] - 1.0) <= 0.3 + 1e-9)
    np.testing.assert_allclose(boxes[:, 2], boxes[:, 5] / 2)  # resting on the ground
    ids = scene.ids
    assert ids.dtype == np.int64 and len(np.unique(ids)) == len(ids)
    parked = [a for a in scene.actors if a.parked]
    assert parked and all(a.name == "Vehicle" for a in parked)
    np.testing.assert_array_equal(scene.velocities_world(1.3)[[a.parked for a in scene.actors]], 0)
    assert {"building", "pole"} <= set(scene.clutter_kinds)


def test_boxes_in_lidar_frame_consistent_with_pose(scene):
    for t, ref_t in [(0.0, 0.0), (0.37, 0.3), (1.0, 0.0), (5.5, 4.2)]:
        local = scene.boxes_in_lidar_frame(t, ref_t)
        world = scene.boxes_world(t)
        pose = scene.lidar_pose(ref_t)
        back = local[:, :3] @ pose[:3, :3].T + pose[:3, 3]
        np.testing.assert_allclose(back, world[:, :3], atol=1e-9)
        np.testing.assert_allclose(local[:, 3:6], world[:, 3:6])
        ego_yaw = scene.ego.state_at(ref_t)[2]
        dh = (local[:, 6] + ego_yaw - world[:, 6] + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(dh, 0.0, atol=1e-9)
        assert np.all(np.abs(local[:, 6]) <= np.pi)
        vel = scene.velocities_world(t)
        np.testing.assert_allclose(local[:, 7:9] @ pose[:2, :2].T, vel, atol=1e-9)
        # ground at z = -lidar_height: boxes rest on it
        np.testing.assert_allclose(local[:, 2], local[:, 5] / 2 - scene.lidar_height, atol=1e-9)
    default = scene.boxes_in_lidar_frame(0.8)
    np.testing.assert_array_equal(default, scene.boxes_in_lidar_frame(0.8, 0.8))


def test_velocities_and_pose_match_box_motion(scene):
    t, h = 2.345, 1e-4
    fd = (scene.boxes_world(t + h)[:, :2] - scene.boxes_world(t - h)[:, :2]) / (2 * h)
    np.testing.assert_allclose(scene.velocities_world(t), fd, atol=2e-3)
    pose = scene.lidar_pose(t)
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
    s = scene.ego.state_at(t)
    np.testing.assert_allclose(pose[:3, 3], [s[0], s[1], scene.lidar_height])
    np.testing.assert_allclose(pose[:2, 0], [math.cos(s[2]), math.sin(s[2])])


def test_make_scene_rejects_bad_arguments():
    with pytest.raises(ValueError, match="duration_s"):
        make_scene(0, 0.0)
    with pytest.raises(ValueError, match="n_pedestrians"):
        make_scene(0, 1.0, n_pedestrians=-1)
    empty = make_scene(0, 1.0, n_vehicles=0, n_pedestrians=0, n_cyclists=0, n_parked=0)
    assert empty.boxes_world(0.5).shape == (0, 7)
    assert empty.boxes_in_lidar_frame(0.5, 0.0).shape == (0, 9)
    assert empty.velocities_world(0.5).shape == (0, 2)
