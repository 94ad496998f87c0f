"""Synthetic street scenes: an ego vehicle, moving and parked actors, static clutter.

World frame: z up, ground plane z = 0, a straight road along +x through the origin
(right-hand traffic: lanes at y < 0 drive towards +x, lanes at y > 0 towards -x), then a
parking strip, a sidewalk and a row of buildings on each side. The ego starts at x = 0 in the
first lane, heading +x. Boxes are ``[x, y, z, dx, dy, dz, heading]`` with z the geometric
centre (a box on the ground has z = dz / 2). Times are seconds in ``[0, duration_s]``.

The LiDAR frame (x forward, y left, z up) sits ``lidar_height`` above the ego's ground-level
body frame, so the ground is at z = -lidar_height in it (as in Ev-Waymo).
``Scene.lidar_pose(t)`` is world_from_lidar; boxes and points in the LiDAR frame map to the
world with it.

Actors do not overlap each other, the ego or the clutter at t = 0 (rejection sampling on
their bird's-eye rectangles with a margin; an actor that finds no free place in 60 tries is
left out, so a scene can hold fewer actors than asked). During motion, overlaps can happen
(agents do not see each other; a free-moving agent may also leave the road): they are rare over
the short sequences generated and are tolerated.

Object ids are 1..M in creation order (unique within a scene; a writer that needs ids unique
across sequences can offset them). Trajectories cover [0, duration_s + 0.05]; later times are
clamped to that end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np

from .kinematics import Trajectory, sample_trajectory

CLASS_NAMES = ("Vehicle", "Pedestrian", "Cyclist")
# mean size (dx, dy, dz) and jitter std per class (clipped to +-30 %)
_SIZE_MEAN = {
    "Vehicle": (4.5, 1.9, 1.6),
    "Pedestrian": (0.8, 0.8, 1.75),
    "Cyclist": (1.8, 0.7, 1.7),
}
_SIZE_STD = {
    "Vehicle": (0.35, 0.1, 0.15),
    "Pedestrian": (0.1, 0.1, 0.08),
    "Cyclist": (0.1, 0.07, 0.08),
}
_EGO_SIZE = (4.8, 2.1, 1.8)


@dataclass(frozen=True)
class RoadSpec:
    """Road cross-section (metres): lanes, a parking strip and a sidewalk on each side."""

    lane_width: float = 3.5
    lanes_per_side: int = 2
    parking_width: float = 2.4
    sidewalk_width: float = 3.0

    @property
    def half_width(self) -> float:
        return self.lane_width * self.lanes_per_side

    @property
    def sidewalk_inner(self) -> float:
        return self.half_width + self.parking_width

    @property
    def sidewalk_outer(self) -> float:
        return self.sidewalk_inner + self.sidewalk_width


@dataclass
class Actor:
    """A labelled object: persistent ``obj_id``, class ``name``, ``size`` (3,) [dx, dy, dz]."""

    obj_id: int
    name: str
    size: np.ndarray
    trajectory: Trajectory
    reflectivity: float
    parked: bool = False


@dataclass
class Scene:
    """One sequence's world. ``clutter_boxes`` (C, 7) float64 are static, unlabelled."""

    seed: int
    duration_s: float
    ego: Trajectory
    actors: List[Actor]
    clutter_boxes: np.ndarray
    clutter_kinds: List[str]
    clutter_reflectivity: np.ndarray
    road: RoadSpec = field(default_factory=RoadSpec)
    ground_texture_seed: int = 0
    lidar_height: float = 2.0
    surface_margin: float = 0.05

    @property
    def ids(self) -> np.ndarray:
        """(M,) int64 persistent object ids."""
        return np.array([a.obj_id for a in self.actors], dtype=np.int64)

    @property
    def names(self) -> np.ndarray:
        """(M,) str class names."""
        return np.array([a.name for a in self.actors], dtype="<U10")

    def boxes_world(self, t: float) -> np.ndarray:
        """(M, 7) float64 actor boxes in the world at time t, heading wrapped to [-pi, pi)."""
        out = np.zeros((len(self.actors), 7))
        for i, actor in enumerate(self.actors):
            s = actor.trajectory.state_at(float(t))
            out[i, :2] = s[:2]
            out[i, 2] = 0.5 * actor.size[2]
            out[i, 3:6] = actor.size
            out[i, 6] = _wrap(s[2])
        return out

    def velocities_world(self, t: float) -> np.ndarray:
        """(M, 2) float64 actor velocities [vx, vy] in the world frame (m/s) at time t."""
        out = np.zeros((len(self.actors), 2))
        for i, actor in enumerate(self.actors):
            out[i] = actor.trajectory.velocity_at(float(t))
        return out

    def lidar_pose(self, t: float) -> np.ndarray:
        """(4, 4) float64 world_from_lidar at time t."""
        pose = self.ego.pose_at(t)
        pose[2, 3] += self.lidar_height
        return pose

    def boxes_in_lidar_frame(self, t: float, ref_t: Optional[float] = None) -> np.ndarray:
        """(M, 9) float64 [x, y, z, dx, dy, dz, heading, vx, vy] of the boxes at time t, in the
        LiDAR frame at time ref_t (default t). Velocities are over the ground (not relative to
        the ego), rotated into that frame, as Waymo's label speeds."""
        ref_t = t if ref_t is None else ref_t
        pose = self.lidar_pose(ref_t)
        rot, trans = pose[:3, :3], pose[:3, 3]
        boxes = self.boxes_world(t)
        out = np.zeros((boxes.shape[0], 9))
        out[:, :3] = (boxes[:, :3] - trans) @ rot
        out[:, 3:6] = boxes[:, 3:6]
        yaw = math.atan2(rot[1, 0], rot[0, 0])
        out[:, 6] = _wrap(boxes[:, 6] - yaw)
        out[:, 7:9] = self.velocities_world(t) @ rot[:2, :2]
        return out

    def raycast_boxes_world(self, t: float) -> Tuple[np.ndarray, np.ndarray]:
        """Boxes the sensors see at time t: (A + C, 7) float64 (actors first, then clutter)
        and (A + C,) float64 reflectivity. Actor surfaces lie ``surface_margin`` inside their
        label boxes (bottom kept on the ground), as real labels enclose their points."""
        act = self.boxes_world(t)
        m = self.surface_margin
        act[:, 3:5] = np.maximum(act[:, 3:5] - 2.0 * m, 0.05)
        act[:, 5] = np.maximum(act[:, 5] - m, 0.05)
        act[:, 2] = 0.5 * act[:, 5]
        refl = np.array([a.reflectivity for a in self.actors], dtype=np.float64)
        boxes = np.concatenate([act, self.clutter_boxes.reshape(-1, 7)], axis=0)
        return boxes, np.concatenate([refl, self.clutter_reflectivity])


def _wrap(angle):
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def _corners_bev(box: np.ndarray, margin: float) -> np.ndarray:
    c, s = math.cos(box[6]), math.sin(box[6])
    hx, hy = 0.5 * box[3] + margin, 0.5 * box[4] + margin
    local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    return local @ np.array([[c, s], [-s, c]]) + box[:2]


def bev_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    """Whether two (7,) boxes' bird's-eye rectangles, each grown by margin, overlap (SAT)."""
    ca, cb = _corners_bev(a, margin), _corners_bev(b, margin)
    for corners in (ca, cb):
        for i in range(2):
            edge = corners[i + 1] - corners[i]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = ca @ axis, cb @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def _make_clutter(rng: np.random.Generator, road: RoadSpec, x0: float, x1: float) -> tuple:
    boxes, kinds, refl = [], [], []
    for side in (-1.0, 1.0):
        x = x0 + rng.uniform(-5.0, 0.0)
        while x < x1:  # building row behind the sidewalk
            length, depth = rng.uniform(8.0, 25.0), rng.uniform(8.0, 15.0)
            height = rng.uniform(5.0, 20.0)
            setback = road.sidewalk_outer + 0.5 + rng.uniform(0.0, 3.0)
            centre = [x + length / 2, side * (setback + depth / 2), height / 2]
            boxes.append(centre + [length, depth, height, 0.0])
            kinds.append("building")
            refl.append(rng.uniform(0.3, 0.7))
            x += length + rng.uniform(0.0, 6.0)
        x = x0 + rng.uniform(0.0, 10.0)
        while x < x1:  # poles at the kerb side of the sidewalk
            boxes.append([x, side * (road.sidewalk_inner + 0.3), 3.0, 0.25, 0.25, 6.0, 0.0])
            kinds.append("pole")
            refl.append(0.6)
            x += rng.uniform(12.0, 30.0)
    return np.array(boxes, dtype=np.float64).reshape(-1, 7), kinds, np.array(refl, dtype=float)


def _size(rng: np.random.Generator, name: str) -> np.ndarray:
    mean, std = np.array(_SIZE_MEAN[name]), np.array(_SIZE_STD[name])
    return np.clip(mean + std * rng.standard_normal(3), 0.7 * mean, 1.3 * mean)


def make_scene(
    seed: int,
    duration_s: float,
    n_vehicles: int = 12,
    n_pedestrians: int = 8,
    n_cyclists: int = 4,
    n_parked: int = 6,
    critical_rate: float = 0.1,
    road: Optional[RoadSpec] = None,
    lidar_height: float = 2.0,
) -> Scene:
    """A random scene over [0, duration_s] seconds, deterministic per seed.

    Actors are placed along the stretch of road the ego can cover (from 15 m behind its start
    to 60 m beyond the farthest point it may reach), so most of them pass through the sensors'
    view. ``critical_rate`` is the per-segment probability of a safety-critical manoeuvre.
    """
    if not duration_s > 0:
        raise ValueError(f"duration_s: expected > 0, got {duration_s}")
    for arg, n in (("n_vehicles", n_vehicles), ("n_pedestrians", n_pedestrians),
                   ("n_cyclists", n_cyclists), ("n_parked", n_parked)):  # fmt: skip
        if n < 0:
            raise ValueError(f"{arg}: expected >= 0, got {n}")
    road = road or RoadSpec()
    rng = np.random.default_rng(seed)
    horizon = duration_s + 0.05  # a little beyond the last label time
    ego_y = -0.5 * road.lane_width
    lanes = (road.lane_width, road.lanes_per_side)
    ego_v0 = float(rng.uniform(0.0, 15.0))
    ego = sample_trajectory(
        rng, "Ego", 0.0, ego_y, 0.0, ego_v0, horizon, 0.0, critical_rate, *lanes
    )
    x_lo, x_hi = -15.0, 60.0 + 15.0 * duration_s
    clutter, kinds, clutter_refl = _make_clutter(rng, road, x_lo - 20.0, x_hi + 20.0)
    occupied = [np.array([0.0, ego_y, 0.9, *_EGO_SIZE[:2], 1.8, 0.0])] + list(clutter)
    actors: List[Actor] = []
    todo = (["Vehicle"] * n_vehicles + ["Pedestrian"] * n_pedestrians + ["Cyclist"] * n_cyclists
            + ["Parked"] * n_parked)  # fmt: skip
    for kind in todo:
        name = "Vehicle" if kind == "Parked" else kind
        size = _size(rng, name)
        for _ in range(60):
            pose = _sample_start(rng, kind, road, x_lo, x_hi)
            box = np.array([pose[0], pose[1], size[2] / 2, *size, pose[2]])
            if not any(bev_overlap(box, other, 0.5) for other in occupied):
                break
        else:
            continue
        occupied.append(box)
        x, y, heading, v0, road_heading = pose
        if kind == "Parked":
            traj = Trajectory.static(x, y, heading, horizon)
        else:
            traj = sample_trajectory(
                rng, name, x, y, heading, v0, horizon, road_heading, critical_rate, *lanes
            )
        refl = {"Vehicle": (0.2, 0.9), "Pedestrian": (0.2, 0.5), "Cyclist": (0.3, 0.6)}[name]
        actors.append(
            Actor(len(actors) + 1, name, size, traj, float(rng.uniform(*refl)), kind == "Parked")
        )
    return Scene(
        seed=int(seed),
        duration_s=float(duration_s),
        ego=ego,
        actors=actors,
        clutter_boxes=clutter,
        clutter_kinds=kinds,
        clutter_reflectivity=clutter_refl,
        road=road,
        ground_texture_seed=int(rng.integers(0, 2**31 - 1)),
        lidar_height=float(lidar_height),
    )


def _sample_start(rng: np.random.Generator, kind: str, road: RoadSpec, x_lo: float, x_hi: float):
    """(x, y, heading, speed, road_heading or None) of a new actor of ``kind``."""
    x = float(rng.uniform(x_lo, x_hi))
    side = float(rng.choice([-1.0, 1.0]))  # -1: lanes towards +x, +1: towards -x
    road_heading = 0.0 if side < 0 else math.pi
    if kind == "Vehicle":
        lane = int(rng.integers(0, road.lanes_per_side))
        y = side * (lane + 0.5) * road.lane_width
        if rng.random() < 0.15:  # free-moving (turning) vehicle
            return x, y, road_heading + rng.normal(0, 0.2), float(rng.uniform(2, 10)), None
        return x, y, road_heading, float(rng.uniform(0.0, 18.0)), road_heading
    if kind == "Cyclist":
        y = side * (road.half_width - 0.8)
        return x, y, road_heading, float(rng.uniform(2.0, 7.0)), road_heading
    if kind == "Pedestrian":
        y = side * float(rng.uniform(road.sidewalk_inner + 0.6, road.sidewalk_outer - 0.5))
        if rng.random() < 0.25:  # crossing or about to cross
            heading = -side * math.pi / 2 + rng.normal(0, 0.2)
        else:
            heading = float(rng.choice([0.0, math.pi])) + rng.normal(0, 0.1)
        speed = 0.0 if rng.random() < 0.3 else float(rng.uniform(0.8, 1.8))
        return x, y, heading, speed, None
    # parked car on the parking strip, aligned with the kerb
    y = side * (road.half_width + 0.5 * road.parking_width)
    return x, y, road_heading + rng.normal(0, 0.03), 0.0, None
