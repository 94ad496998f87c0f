"""World v2's scenes: a street grid (``city``), traffic that drives it (``traffic``), actors of
several solids (``shapes``), parked vans and trucks that hide pedestrians, buildings and poles.

A ``CityScene`` is a ``scene.Scene`` (the same boxes, poses and frames, documented there) whose
sensors see the actors' parts instead of their label boxes, and whose ground is the city's.
The ego drives the grid too: it starts 10-40 m before a signalled node and turns at most nodes
(right or left 70 %), changes lanes before a turn and stops at red lights. Other agents are
placed on the streets within ``radius_m`` of the ego's route at densities per 100 m, apart from
each other; the traffic runs a warm-up before t = 0 so queues have formed. Births the ego
sees: vans, trucks and buses parked along its route ahead, each hiding a pedestrian who steps
out into the street when the ego is 8-28 m behind the vehicle (``ego_births_per_10s``, a
first pass of the traffic times them; the ego then reacts to them like any driver).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np

from .city import EW, NS, CityMap, lane_offset, make_city, right_of, unit
from .kinematics import Trajectory, ctra_advance
from .routes import (
    Route,
    parking_offset,
    pedestrian_route,
    polyline_route,
    sidewalk_offset,
    vehicle_route,
)
from .scene import Actor, Scene, bev_overlap
from .shapes import PEDESTRIAN_SWING, leg_swing, part_boxes, sample_size
from .traffic import AgentSpec, simulate_traffic

__all__ = ["CityScene", "make_city_scene"]

_EGO_SIZE = np.array([4.8, 2.1, 1.8])
_MOVING_MIX = {"car": 0.78, "van": 0.12, "truck": 0.05, "bus": 0.05}
_PARKED_MIX = {"car": 0.5, "van": 0.3, "truck": 0.15, "bus": 0.05}


@dataclass
class CityScene(Scene):
    """A Scene on a CityMap. ``subtypes`` (M,) per actor; ``parts`` per actor (P_k, 7) in its
    frame; ``walked`` per actor (K + 1,) metres walked at each control step (legs)."""

    city: CityMap = None  # type: ignore[assignment]
    subtypes: List[str] = field(default_factory=list)
    parts: List[np.ndarray] = field(default_factory=list)
    walked: List[np.ndarray] = field(default_factory=list)

    @property
    def part_owner(self) -> np.ndarray:
        """(P + C,) int64 actor index of each box ``raycast_boxes_world`` returns, -1 clutter."""
        return np.concatenate([self._stack()["owner"], np.full(len(self.clutter_boxes), -1)])

    def _stack(self) -> dict:
        """All actors' trajectories as (A, K + 1) arrays and their parts (P, 7) with owners
        (built once): the scene is sampled for every render, so per-actor loops would cost."""
        cache = self.__dict__.get("_stacked")
        if cache is not None:
            return cache
        trajs = [a.trajectory for a in self.actors]
        k = max([len(t.x) for t in trajs] + [2])

        def pad(values: np.ndarray) -> np.ndarray:
            return np.concatenate([values, np.full(k - len(values), values[-1])])

        fields = ("x", "y", "heading", "speed", "accel", "yaw_rate")
        arrays = {
            f: np.array([pad(getattr(t, f)) for t in trajs]).reshape(len(trajs), k) for f in fields
        }
        parts = [np.asarray(p, np.float64).reshape(-1, 7) for p in self.parts]
        owner = np.concatenate(
            [np.full(len(p), i, np.int64) for i, p in enumerate(parts)] + [np.zeros(0, np.int64)]
        )
        leg_sign = np.concatenate(
            [
                np.array(PEDESTRIAN_SWING)
                if self.subtypes[i] == "pedestrian" and len(p) == len(PEDESTRIAN_SWING)
                else np.zeros(len(p))
                for i, p in enumerate(parts)
            ]
            + [np.zeros(0)]
        )
        walked = np.array([pad(w) for w in self.walked]).reshape(len(trajs), k)
        cache = dict(
            arrays,
            parts=np.concatenate(parts + [np.zeros((0, 7))]),
            owner=owner,
            leg_sign=leg_sign,
            walked=walked,
            k=k,
            size=np.array([a.size for a in self.actors]).reshape(-1, 3),
            refl=np.array([a.reflectivity for a in self.actors]),
        )
        self.__dict__["_stacked"] = cache
        return cache

    def _states(self, t: float) -> np.ndarray:
        """(A, 3) x, y, heading of every actor at t (Trajectory.state_at, all at once)."""
        st = self._stack()
        tr0 = self.actors[0].trajectory if self.actors else None
        if tr0 is None:
            return np.zeros((0, 3))
        k_max = st["k"] - 1
        tc = min(max(float(t), tr0.t0), tr0.t0 + k_max * tr0.dt)
        i = min(max(int(math.floor((tc - tr0.t0) / tr0.dt)), 0), k_max - 1)
        tau = tc - (tr0.t0 + i * tr0.dt)
        x, y = ctra_advance(
            st["x"][:, i],
            st["y"][:, i],
            st["heading"][:, i],
            st["speed"][:, i],
            st["accel"][:, i],
            st["yaw_rate"][:, i],
            np.full(len(self.actors), tau),
        )
        heading = st["heading"][:, i] + st["yaw_rate"][:, i] * tau
        return np.stack([x, y, heading], axis=1)

    def boxes_world(self, t: float) -> np.ndarray:
        """(M, 7) float64 actor boxes in the world at time t, heading wrapped to [-pi, pi)."""
        s = self._states(t)
        st = self._stack()
        out = np.zeros((len(self.actors), 7))
        out[:, :2] = s[:, :2]
        out[:, 2] = 0.5 * st["size"][:, 2]
        out[:, 3:6] = st["size"]
        out[:, 6] = (s[:, 2] + np.pi) % (2.0 * np.pi) - np.pi
        return out

    def raycast_boxes_world(self, t: float) -> Tuple[np.ndarray, np.ndarray]:
        """(P + C, 7) float64 the actors' parts at time t then the clutter, and (P + C,)
        reflectivity (a car's or van's upper part, its windows, darker)."""
        st = self._stack()
        s = self._states(t)
        owner = st["owner"]
        p = st["parts"].copy()
        if np.any(st["leg_sign"] != 0):
            tr0 = self.actors[0].trajectory
            u = min(max((float(t) - tr0.t0) / tr0.dt, 0.0), st["k"] - 1.0)
            i = min(int(u), st["k"] - 2)
            walked = st["walked"][:, i] + (st["walked"][:, i + 1] - st["walked"][:, i]) * (u - i)
            length = st["size"][owner, 0]
            p[:, 0] += st["leg_sign"] * leg_swing(length, walked[owner])
        c, si = np.cos(s[owner, 2]), np.sin(s[owner, 2])
        out = p.copy()
        out[:, 0] = s[owner, 0] + c * p[:, 0] - si * p[:, 1]
        out[:, 1] = s[owner, 1] + si * p[:, 0] + c * p[:, 1]
        out[:, 6] = (p[:, 6] + s[owner, 2] + np.pi) % (2.0 * np.pi) - np.pi
        refl = st["refl"][owner].copy()
        window = np.isin(np.array(self.subtypes, dtype=object)[owner], ("car", "van"))
        first = (
            np.concatenate([[True], owner[1:] != owner[:-1]]) if len(owner) else owner.astype(bool)
        )
        refl[window & ~first] *= 0.45
        boxes = np.concatenate([out, self.clutter_boxes.reshape(-1, 7)], axis=0)
        return boxes, np.concatenate([refl, self.clutter_reflectivity])

    def ground_reflectivity(self, xy: np.ndarray) -> np.ndarray:
        """(N,) LiDAR reflectivity of ground points (N, 2)."""
        return self.city.ground_reflectivity(xy[:, 0], xy[:, 1])


def _choice(rng: np.random.Generator, mix: dict) -> str:
    names = list(mix)
    p = np.array([mix[n] for n in names])
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def _edges_near(city: CityMap, lo: np.ndarray, hi: np.ndarray) -> List[Tuple[int, int, int]]:
    """(axis, street, m) of the street edges that cross the rectangle [lo, hi]."""
    out = []
    for j, y in enumerate(city.ys):
        if lo[1] - 10 <= y <= hi[1] + 10:
            for i in range(len(city.xs) - 1):
                if city.ew_edge[j, i] and city.xs[i + 1] >= lo[0] and city.xs[i] <= hi[0]:
                    out.append((EW, j, i))
    for i, x in enumerate(city.xs):
        if lo[0] - 10 <= x <= hi[0] + 10:
            for j in range(len(city.ys) - 1):
                if city.ns_edge[i, j] and city.ys[j + 1] >= lo[1] and city.ys[j] <= hi[1]:
                    out.append((NS, i, j))
    return out


def _edge_span(city: CityMap, axis: int, k: int, m: int) -> Tuple[float, float]:
    """Along-street interval of edge m between the crossing streets' kerbs (+2 m)."""
    nodes = city.xs if axis == EW else city.ys
    other = NS if axis == EW else EW
    a = nodes[m] + city.half_road(other, m) + 2.0
    b = nodes[m + 1] - city.half_road(other, m + 1) - 2.0
    return float(a), float(b)


def _point(city: CityMap, axis: int, k: int, along: float, offset: float) -> np.ndarray:
    """Point `along` street k at `offset` metres to +y (E-W) / +x (N-S) of its centre line."""
    if axis == EW:
        return np.array([along, city.ys[k] + offset])
    return np.array([city.xs[k] + offset, along])


def _make_clutter(rng, city: CityMap, lo, hi):
    """Buildings filling the blocks near [lo, hi] behind the sidewalks, poles at the kerbs."""
    boxes, kinds, refl = [], [], []
    for i in range(len(city.xs) - 1):
        for j in range(len(city.ys) - 1):
            xa = city.xs[i] + city.half_road(NS, i) + 3.5 + 1.0
            xb = city.xs[i + 1] - city.half_road(NS, i + 1) - 3.5 - 1.0
            ya = city.ys[j] + city.half_road(EW, j) + 3.5 + 1.0
            yb = city.ys[j + 1] - city.half_road(EW, j + 1) - 3.5 - 1.0
            if xb < lo[0] or xa > hi[0] or yb < lo[1] or ya > hi[1] or xb - xa < 5 or yb - ya < 5:
                continue
            x = xa
            while x < xb - 4.0:  # a row of buildings along x, each spanning the block's depth
                length = float(min(rng.uniform(12.0, 35.0), xb - x))
                setback = rng.uniform(0.0, 2.0, 2)
                height = float(rng.uniform(6.0, 25.0))
                y0, y1 = ya + setback[0], yb - setback[1]
                boxes.append(
                    [
                        x + length / 2,
                        0.5 * (y0 + y1),
                        height / 2,
                        length - 0.5,
                        y1 - y0,
                        height,
                        0.0,
                    ]
                )
                kinds.append("building")
                refl.append(float(rng.uniform(0.3, 0.7)))
                x += length
    for axis, k, m in _edges_near(city, lo, hi):
        a, b = _edge_span(city, axis, k, m)
        for side in (-1.0, 1.0):
            off = side * (city.half_road(axis, k) + 0.4)
            along = a + rng.uniform(0.0, 10.0)
            while along < b:
                p = _point(city, axis, k, along, off)
                boxes.append([p[0], p[1], 3.0, 0.25, 0.25, 6.0, 0.0])
                kinds.append("pole")
                refl.append(0.6)
                along += rng.uniform(15.0, 35.0)
    return np.array(boxes, np.float64).reshape(-1, 7), kinds, np.array(refl, np.float64)


def make_city_scene(
    seed: int,
    duration_s: float,
    radius_m: float = 110.0,
    vehicles_per_100m: float = 3.5,
    pedestrians_per_100m: float = 4.0,
    parked_per_100m: float = 4.0,
    cyclists_per_100m: float = 1.0,
    jaywalker_rate: float = 0.5,
    hard_brake_rate: float = 0.06,
    runner_rate: float = 0.08,
    ego_births_per_10s: float = 12.0,
    lidar_height: float = 2.0,
    warmup_s: float = 6.0,
) -> CityScene:
    """A random city scene over [0, duration_s] seconds, deterministic per seed (densities per
    100 m of lane, sidewalk or parking strip; see the module docstring)."""
    if not duration_s > 0:
        raise ValueError(f"duration_s: expected > 0, got {duration_s}")
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0xC17])
    city = make_city(rng)
    horizon = duration_s + 0.05
    sim_s = horizon + warmup_s
    # the ego: on an approach to a signalled node near the origin
    nodes = [
        (i, j)
        for i in range(1, len(city.xs) - 1)
        for j in range(1, len(city.ys) - 1)
        if city.signalled(i, j)
    ]
    nodes.sort(key=lambda ij: math.hypot(city.xs[ij[0]], city.ys[ij[1]]))
    i0, j0 = nodes[int(rng.integers(0, min(4, len(nodes))))]
    arms = city.arms(i0, j0)
    axis, sign = arms[int(rng.integers(0, len(arms)))]  # arriving from that arm
    sign = -sign  # driving towards the node
    k = j0 if axis == EW else i0
    lane = int(rng.integers(0, city.lanes(axis, k)))
    node_along = city.xs[i0] if axis == EW else city.ys[j0]
    along0 = node_along - sign * float(rng.uniform(10.0, 40.0))
    # the warm-up runs the ego too: start it earlier on its own lane, back along the street
    ego_v = float(rng.uniform(8.0, 13.0))
    ego_route = vehicle_route(
        city, rng, axis, k, sign, lane, along0, ego_v * horizon + 80.0, (0.3, 0.35, 0.35)
    )
    ego_spec = AgentSpec(
        "Ego",
        _EGO_SIZE,
        ego_route,
        ego_v,
        v0=float(rng.uniform(0.6, 1.0)) * ego_v,
        a_max=2.0,
        b_comf=2.5,
        frozen_until=0.0,
    )
    lo = ego_route.points.min(axis=0) - radius_m
    hi = ego_route.points.max(axis=0) + radius_m
    clutter, kinds, clutter_refl = _make_clutter(rng, city, lo - 30, hi + 30)

    occupied: List[np.ndarray] = [
        _with_room_to_stop(
            np.array([*ego_route.points[0], 0.9, *_EGO_SIZE[:2], 1.8, ego_route.heading_at(0.5)]),
            ego_spec.v0,
        )
    ]
    occupied += [b for b in clutter if b[5] < 7.0]  # poles (buildings are off the streets)

    def free(box: np.ndarray, margin: float, poles: bool = True) -> bool:
        return not any(
            bev_overlap(box, o, margin) for o in occupied if poles or o[3] > 0.3 or o[4] > 0.3
        )

    specs: List[Tuple[str, str, AgentSpec]] = []
    parked: List[Tuple[str, np.ndarray, np.ndarray]] = []
    edges = _edges_near(city, lo, hi)
    for axis, k, m in edges:
        a, b = _edge_span(city, axis, k, m)
        span = b - a
        if span < 5.0:
            continue
        lanes = city.lanes(axis, k)
        for sign in (-1, 1):
            d = unit(axis, sign)
            side = float(
                np.dot(right_of(d), np.array([0.0, 1.0]) if axis == EW else np.array([1.0, 0.0]))
            )
            # moving vehicles and cyclists in each lane of this direction
            for lane in range(lanes):
                for _ in range(rng.poisson(vehicles_per_100m * span / 100.0)):
                    sub = _choice(rng, _MOVING_MIX)
                    size = sample_size(rng, sub)
                    along = float(rng.uniform(a, b))
                    p = _point(city, axis, k, along, side * lane_offset(lane))
                    box = np.array([*p, size[2] / 2, *size, math.atan2(d[1], d[0])])
                    v_des = float(rng.uniform(8.0, 14.0)) * (
                        0.8 if sub in ("truck", "bus") else 1.0
                    )
                    v0 = float(rng.uniform(0.0, 1.0)) * v_des
                    # 2 m apart (each box grown by 1 m) beyond the room to stop in, so the
                    # start is safe; the kerb's poles are off the lanes
                    box = _with_room_to_stop(box, v0)
                    if not free(box, 1.0, poles=False):
                        continue
                    occupied.append(box)
                    route = vehicle_route(
                        city, rng, axis, k, sign, lane, along, v_des * sim_s + 60.0
                    )
                    brakes = []
                    if rng.random() < hard_brake_rate:
                        brakes.append(
                            (
                                float(rng.uniform(0.0, horizon)),
                                float(rng.uniform(0.8, 1.5)),
                                float(rng.uniform(6.0, 8.0)),
                            )
                        )
                    spec = AgentSpec(
                        "Vehicle",
                        size,
                        route,
                        v_des,
                        v0=v0,
                        a_max=float(rng.uniform(1.5, 3.0)),
                        b_comf=float(rng.uniform(2.0, 4.0)),
                        headway_s=float(rng.uniform(1.0, 1.8)),
                        brakes=brakes,
                    )
                    specs.append(("Vehicle", sub, spec))
            for _ in range(rng.poisson(cyclists_per_100m * span / 100.0)):
                size = sample_size(rng, "cyclist")
                along = float(rng.uniform(a, b))
                lane = lanes - 1
                p = _point(city, axis, k, along, side * lane_offset(lane))
                box = np.array([*p, size[2] / 2, *size, math.atan2(d[1], d[0])])
                if not free(box, 1.0, poles=False):
                    continue
                occupied.append(box)
                v_des = float(rng.uniform(4.0, 7.0))
                route = vehicle_route(
                    city,
                    rng,
                    axis,
                    k,
                    sign,
                    lane,
                    along,
                    v_des * sim_s + 40.0,
                    radii=((6.0, 9.0), (9.0, 13.0)),
                )
                spec = AgentSpec(
                    "Cyclist", size, route, v_des, v0=v_des, a_max=1.5, b_comf=2.5, a_lat=2.0
                )
                specs.append(("Cyclist", "cyclist", spec))
        # parked vehicles on both kerbs, aligned with the street
        for side in (-1.0, 1.0):
            if axis == EW:  # the kerb of the lanes driving towards +x lies at y < centre
                heading = 0.0 if side < 0 else math.pi
            else:
                heading = math.pi / 2 if side > 0 else -math.pi / 2
            for _ in range(rng.poisson(parked_per_100m * span / 100.0)):
                sub = _choice(rng, _PARKED_MIX)
                size = sample_size(rng, sub)
                along = float(rng.uniform(a, b))
                p = _point(city, axis, k, along, side * parking_offset(city, axis, k))
                box = np.array([*p, size[2] / 2, *size, heading + rng.normal(0, 0.02)])
                if not free(box, 0.6):
                    continue
                occupied.append(box)
                parked.append((sub, size, box))
            # pedestrians on this sidewalk, walking either way
            for _ in range(rng.poisson(pedestrians_per_100m * span / 100.0)):
                size = sample_size(rng, "pedestrian")
                along = float(rng.uniform(a, b))
                off = side * (sidewalk_offset(city, axis, k) + rng.uniform(-1.0, 1.0))
                p = _point(city, axis, k, along, off)
                box = np.array([*p, size[2] / 2, *size, 0.0])
                if not free(box, 0.2):
                    continue
                occupied.append(box)
                sign = int(rng.choice([-1, 1]))
                runner = rng.random() < runner_rate
                v_des = float(rng.uniform(2.5, 4.0) if runner else rng.uniform(1.0, 1.6))
                route = pedestrian_route(
                    city, rng, p, axis, k, sign, int(side), v_des * sim_s + 20.0
                )
                v0 = 0.0 if rng.random() < 0.2 else v_des
                go = float(rng.uniform(-warmup_s, horizon)) if v0 == 0.0 else -math.inf
                specs.append(
                    (
                        "Pedestrian",
                        "pedestrian",
                        AgentSpec("Pedestrian", size, route, v_des, v0=v0, go_time=go),
                    )
                )
    # pedestrians waiting behind parked vans, trucks and buses, who then step out
    for sub, size, box in parked:
        if sub == "car" or rng.random() >= jaywalker_rate:
            continue
        spec = _stepping_out(
            rng, city, box, size, float(rng.uniform(-1.0, horizon)), free, occupied
        )
        if spec is not None:
            specs.append(("Pedestrian", "pedestrian", spec))
    # births the ego will see: vans parked ahead on its route, each hiding a pedestrian who
    # steps out as the ego comes near (a first pass of the traffic gives the ego's timing)
    n_births = int(rng.poisson(ego_births_per_10s * horizon / 10.0))
    if n_births:
        obstacles = np.array([b for _, _, b in parked]).reshape(-1, 7)
        first = simulate_traffic(
            city, [ego_spec] + [s for _, _, s in specs], obstacles, horizon, warmup_s
        )[0]
        for _ in range(n_births):
            for _try in range(8):  # the kerb there may be taken, or the ego turning
                spec = _birth_ahead_of_ego(
                    rng, city, ego_route, first, horizon, free, occupied, parked
                )
                if spec is not None:
                    specs.append(("Pedestrian", "pedestrian", spec))
                    break

    agents = [ego_spec] + [s for _, _, s in specs]
    obstacles = np.array([b for _, _, b in parked]).reshape(-1, 7)
    trajs = simulate_traffic(city, agents, obstacles, horizon, warmup_s)
    ego = trajs[0]
    actors: List[Actor] = []
    subtypes, parts, walked = [], [], []
    refl_range = {"Vehicle": (0.2, 0.9), "Pedestrian": (0.2, 0.5), "Cyclist": (0.3, 0.6)}
    items = [(n, sub, spec.size, tr, False) for (n, sub, spec), tr in zip(specs, trajs[1:])]
    items += [
        (
            ("Vehicle"),
            sub,
            size,
            Trajectory.static(float(b[0]), float(b[1]), float(b[6]), horizon),
            True,
        )
        for sub, size, b in parked
    ]
    for name, sub, size, traj, is_parked in items:
        actors.append(
            Actor(
                len(actors) + 1,
                name,
                np.asarray(size, np.float64),
                traj,
                float(rng.uniform(*refl_range[name])),
                is_parked,
            )
        )
        subtypes.append(sub)
        parts.append(part_boxes(sub, size))
        walked.append(np.concatenate([[0.0], np.cumsum(traj.speed[:-1] * traj.dt)]))
    return CityScene(
        seed=int(seed),
        duration_s=float(duration_s),
        ego=ego,
        actors=actors,
        clutter_boxes=clutter,
        clutter_kinds=kinds,
        clutter_reflectivity=clutter_refl,
        ground_texture_seed=city.texture_seed,
        lidar_height=float(lidar_height),
        city=city,
        subtypes=subtypes,
        parts=parts,
        walked=walked,
    )


def _with_room_to_stop(box: np.ndarray, v0: float, decel: float = 4.0) -> np.ndarray:
    """(7,) box lengthened forwards by what a vehicle at v0 needs to stop at `decel` after
    0.5 s: the space its start takes, so no agent is placed where it must collide."""
    room = 0.5 * v0 + v0 * v0 / (2.0 * decel)
    out = np.array(box, np.float64, copy=True)
    out[0] += 0.5 * room * math.cos(out[6])
    out[1] += 0.5 * room * math.sin(out[6])
    out[3] += room
    return out


def _stepping_out(
    rng,
    city: CityMap,
    box: np.ndarray,
    size: np.ndarray,
    go: float,
    free,
    occupied: list,
    hidden_from: Optional[np.ndarray] = None,
) -> Optional[AgentSpec]:
    """A pedestrian waiting in the parking strip just beyond one end of parked `box` (the end
    away from a viewer coming along `hidden_from` (2,), else a random end), who steps out at
    `go` and crosses the street; None when there is no free place."""
    c, s = math.cos(box[6]), math.sin(box[6])
    fwd = np.array([c, s])
    centre = box[:2]
    axis = EW if abs(c) > 0.5 else NS
    lines = city.ys if axis == EW else city.xs
    across_i = 1 if axis == EW else 0
    k = int(np.argmin(np.abs(lines - centre[across_i])))
    across = centre[across_i] - lines[k]
    out = (np.array([0.0, 1.0]) if axis == EW else np.array([1.0, 0.0])) * np.sign(across)
    if hidden_from is not None:
        end = 1.0 if float(np.dot(fwd, hidden_from)) > 0 else -1.0
    else:
        end = float(rng.choice([-1.0, 1.0]))
    ped_size = sample_size(rng, "pedestrian")
    start = centre + fwd * end * (0.5 * size[0] + 0.5 * ped_size[0] + 0.2) + out * 0.3
    ped_box = np.array([*start, ped_size[2] / 2, *ped_size, 0.0])
    if not free(ped_box, 0.05):
        return None
    occupied.append(ped_box)
    cross = start - out * (2.0 * abs(across) + 0.6)
    route = polyline_route(np.array([start, cross, cross - out * 5.0]))
    runner = rng.random() < 0.2
    v_des = float(rng.uniform(2.5, 3.5) if runner else rng.uniform(1.1, 1.6))
    return AgentSpec("Pedestrian", ped_size, route, v_des, v0=0.0, go_time=go)


def _birth_ahead_of_ego(
    rng,
    city: CityMap,
    ego_route: Route,
    ego: Trajectory,
    horizon: float,
    free,
    occupied: list,
    parked: list,
) -> Optional[AgentSpec]:
    """A van (truck, bus) parked 8-28 m ahead of where the ego is at a random time t_b, on
    the kerb of the ego's street, hiding a pedestrian just beyond its far end who steps out
    at t_b; None if the place is taken or the ego is turning there."""
    t_b = float(rng.uniform(0.3, max(horizon - 0.3, 0.31)))
    i = min(int(round(t_b / ego.dt)), len(ego.x) - 1)
    p = np.array([ego.x[i], ego.y[i]])
    k_r = int(np.argmin(np.linalg.norm(ego_route.points - p, axis=1)))
    s_a = float(ego_route.s[k_r]) + float(rng.uniform(8.0, 28.0))
    if s_a > ego_route.length - 5.0:
        return None
    q = ego_route.at(s_a)
    h = ego_route.heading_at(s_a)
    d = np.array([math.cos(h), math.sin(h)])
    if max(abs(d[0]), abs(d[1])) < 0.99:  # turning there (a lane change bends < 8 deg)
        return None
    axis = EW if abs(d[0]) > 0.5 else NS
    lines = city.ys if axis == EW else city.xs
    across_i = 1 if axis == EW else 0
    k = int(np.argmin(np.abs(lines - q[across_i])))
    right = np.sign(right_of(np.round(d))[across_i])  # + across the street to the ego's right
    side = right if rng.random() < 0.7 else -right
    off = side * parking_offset(city, axis, k)
    centre = q.copy()
    centre[across_i] = lines[k] + off
    heading = h if side == right else h + math.pi
    sub = _choice(rng, {"van": 0.6, "truck": 0.3, "bus": 0.1})
    size = sample_size(rng, sub)
    box = np.array([*centre, size[2] / 2, *size, (heading + math.pi) % (2 * math.pi) - math.pi])
    # the scene is chosen around it: parked vehicles in its place, or in the walker's just
    # beyond its far end, go away
    spot = box.copy()
    spot[3] += 2.0
    spot[:2] += d * 1.0
    for entry in [e for e in parked if bev_overlap(e[2], spot, 0.3)]:
        _remove(parked, entry)
        _remove(occupied, entry[2])
    if not free(box, 0.3, poles=False):
        return None
    occupied.append(box)
    spec = _stepping_out(rng, city, box, size, t_b, free, occupied, hidden_from=d)
    if spec is None:
        occupied.pop()
        return None
    parked.append((sub, size, box))
    return spec


def _remove(items: list, item) -> None:
    """Removes `item` from `items` by identity (arrays do not compare as one value)."""
    for i, other in enumerate(items):
        if other is item:
            del items[i]
            return
