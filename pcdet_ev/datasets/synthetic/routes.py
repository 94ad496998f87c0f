"""Paths through world v2's street grid (``city``): lanes, turns and lane changes as polylines.

A vehicle's route starts in a lane and, at each node ahead, goes straight, left or right (as
the node's arms allow; no U-turns). A turn is a circular arc tangent to the lane it leaves and
the lane it enters (radius 9-12 m right, 14-20 m left); a lane change is a smooth S over
30-45 m on a straight stretch, made before a turn that needs another lane. A pedestrian's
route walks the sidewalk centre, crosses at the zebras or turns the corner. Every route is a
polyline sampled every ``STEP_M`` metres along its direction (a lane change adds its
lateral part) with its arc length, and it records where it must
stop for the signals (stop lines for vehicles, the kerb for pedestrians).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np

from .city import EW, NS, CityMap, heading_of, lane_offset, right_of, unit
from .city_ground import (
    CROSSWALK_DEPTH,
    LANE_WIDTH,
    PARKING_WIDTH,
    SIDEWALK_WIDTH,
    STOP_LINE_GAP,
)

__all__ = [
    "Route",
    "StopPoint",
    "pedestrian_route",
    "polyline_route",
    "straight_route",
    "vehicle_route",
]

STEP_M = 0.25


@dataclass
class StopPoint:
    """Where a route must stop when node (i, j)'s signal for `axis` is not green (arc length)."""

    s: float
    i: int
    j: int
    axis: int


@dataclass
class Route:
    """Polyline ``points`` (P, 2) float64 with arc length ``s`` (P,), and its stop points."""

    points: np.ndarray
    s: np.ndarray
    stops: List[StopPoint] = field(default_factory=list)

    def at(self, s: float) -> np.ndarray:
        """(2,) point at arc length s (clamped to the route)."""
        k = int(np.clip(np.searchsorted(self.s, s), 1, len(self.s) - 1))
        s0, s1 = self.s[k - 1], self.s[k]
        u = 0.0 if s1 <= s0 else float(np.clip((s - s0) / (s1 - s0), 0.0, 1.0))
        return self.points[k - 1] * (1.0 - u) + self.points[k] * u

    def heading_at(self, s: float) -> float:
        """Heading (rad) of the segment at arc length s, or of the next one at least 1 mm
        long (a near-zero segment has no reliable direction)."""
        k = int(np.clip(np.searchsorted(self.s, s), 1, len(self.s) - 1))
        while k < len(self.s) - 1 and self.s[k] - self.s[k - 1] < 1e-3:
            k += 1
        return heading_of(self.points[k] - self.points[k - 1])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def curvature(self) -> np.ndarray:
        """(P,) float64 |curvature| (1/m) from the heading change between samples."""
        d = np.diff(self.points, axis=0)
        h = np.arctan2(d[:, 1], d[:, 0])
        dh = np.abs((np.diff(h) + math.pi) % (2 * math.pi) - math.pi)
        ds = np.maximum(np.linalg.norm(d, axis=1)[1:], 1e-6)
        k = np.concatenate([[0.0], dh / ds, [0.0]])
        return k


class _Builder:
    def __init__(self, start: np.ndarray) -> None:
        self.pts: List[np.ndarray] = [np.asarray(start, np.float64)]
        self.stops: List[Tuple[np.ndarray, int, int, int]] = []

    @property
    def end(self) -> np.ndarray:
        return self.pts[-1]

    def line_to(self, p: np.ndarray) -> None:
        a = self.end
        n = int(math.ceil(np.linalg.norm(p - a) / STEP_M))
        for u in np.arange(1, n + 1) / max(n, 1):
            self.pts.append(a + (p - a) * u)

    def shift_to(self, p: np.ndarray, d: np.ndarray, lateral: float, length: float) -> None:
        """Straight along d to p while moving `lateral` metres to the right (cosine S)."""
        a = self.end
        n = int(math.ceil(np.linalg.norm(p - a) / STEP_M))
        total = float(np.dot(p - a, d))
        r = right_of(d)
        start = 0.5 * (total - length)
        for u in np.arange(1, n + 1) / max(n, 1):
            along = u * total
            w = float(np.clip((along - start) / length, 0.0, 1.0))
            off = lateral * 0.5 * (1.0 - math.cos(math.pi * w))
            self.pts.append(a + d * along + r * off)
        # the last point lies on the new lane (p is on the old one)
        self.pts[-1] = p + r * lateral

    def arc(self, centre: np.ndarray, radius: float, a0: float, a1: float) -> None:
        n = int(math.ceil(abs(a1 - a0) * radius / STEP_M))
        for u in np.arange(1, n + 1) / max(n, 1):
            a = a0 + (a1 - a0) * u
            self.pts.append(centre + radius * np.array([math.cos(a), math.sin(a)]))

    def route(self, stops_axis: Optional[list] = None) -> Route:
        pts = np.array(self.pts)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9])
        pts = pts[keep]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        stops = []
        for p, i, j, axis in self.stops:
            k = int(np.argmin(np.linalg.norm(pts - p, axis=1)))
            stops.append(StopPoint(float(s[k]), i, j, axis))
        return Route(pts, s, stops)


def _node_of(city: CityMap, axis: int, k: int, m: int) -> Tuple[int, int]:
    return (m, k) if axis == EW else (k, m)


def _along(axis: int, p: np.ndarray) -> float:
    return float(p[0] if axis == EW else p[1])


def _node_point(city: CityMap, i: int, j: int) -> np.ndarray:
    return np.array([city.xs[i], city.ys[j]], np.float64)


def _stop_distance(city: CityMap, axis: int, i: int, j: int) -> float:
    """Node centre to the stop line of an approach along `axis` (the crossing's kerb, the
    crosswalk and the gap)."""
    cross = city.half_road(NS, i) if axis == EW else city.half_road(EW, j)
    return cross + 0.5 + CROSSWALK_DEPTH + STOP_LINE_GAP


def vehicle_route(
    city: CityMap,
    rng: np.random.Generator,
    axis: int,
    k: int,
    sign: int,
    lane: int,
    along: float,
    length: float,
    turn_probs: Tuple[float, float, float] = (0.5, 0.25, 0.25),
    radii: Tuple[Tuple[float, float], Tuple[float, float]] = ((9.0, 12.0), (14.0, 20.0)),
) -> Route:
    """A route of at least `length` m from `along` on street k of `axis`, driving `sign`
    (+1 towards +x / +y) in lane `lane` (0 next to the centre line). turn_probs (straight,
    right, left) are renormalised over the arms a node has; radii (right, left) ranges."""
    d = unit(axis, sign)
    centre_line = city.ys[k] if axis == EW else city.xs[k]
    base = np.array([along, centre_line]) if axis == EW else np.array([centre_line, along])
    b = _Builder(base + right_of(d) * lane_offset(lane))
    travelled = 0.0
    for _ in range(64):
        nodes = city.xs if axis == EW else city.ys
        pos = _along(axis, b.end)
        ahead = np.flatnonzero((nodes - pos) * sign > 1e-6)
        m = None if not ahead.size else int(ahead[0] if sign > 0 else ahead[-1])
        if m is None or not city.edge(axis, k, m - 1 if sign > 0 else m):
            # no street ahead (grid border): run straight to the length
            b.line_to(b.end + d * max(length - travelled, 5.0))
            break
        i, j = _node_of(city, axis, k, m)
        node = _node_point(city, i, j)
        arms = city.arms(i, j)
        options = []
        lanes_here = city.lanes(axis, k)
        for name, prob in zip(("straight", "right", "left"), turn_probs):
            d_out = {"straight": d, "right": right_of(d), "left": -right_of(d)}[name]
            out_axis = EW if abs(d_out[0]) > 0.5 else NS
            out_sign = int(round(d_out[0] + d_out[1]))
            if (out_axis, out_sign) in arms and prob > 0:
                options.append((name, prob, d_out, out_axis, out_sign))
        if not options:
            b.line_to(b.end + d * max(length - travelled, 5.0))
            break
        straight = [o for o in options if o[0] == "straight"]
        probs = np.array([o[1] for o in options])
        name, _, d_out, out_axis, out_sign = options[
            int(rng.choice(len(options), p=probs / probs.sum()))
        ]
        out_k = j if out_axis == EW else i
        lanes_out = city.lanes(out_axis, out_k)
        want = {"straight": min(lane, lanes_out - 1), "right": lanes_out - 1, "left": 0}[name]
        need_lane = {"straight": lane, "right": lanes_here - 1, "left": 0}[name]
        stop_d = _stop_distance(city, axis, i, j)
        # a lane change ends this far before the stop line, ahead of where a turn's arc
        # begins (up to 20 m radius), so the arc keeps its radius
        shift_end = stop_d + 8.0
        gap = float(np.dot(node - d * shift_end - b.end, d))
        if need_lane != lane and gap > 40.0:
            lat = lane_offset(need_lane) - lane_offset(lane)
            b.shift_to(
                node - d * shift_end + right_of(d) * lane_offset(lane),
                d,
                lat,
                float(rng.uniform(30.0, min(45.0, gap - 5.0))),
            )
            lane = need_lane
        elif need_lane != lane:
            # too close to change lanes: go straight on, or turn from this lane where the
            # street ends (a swerve across lanes would kink the route)
            if straight:
                name, _, d_out, out_axis, out_sign = straight[0]
                out_k = k
                want = min(lane, city.lanes(out_axis, out_k) - 1)
        entry = node + right_of(d) * lane_offset(lane)
        radius = 0.0
        if name != "straight":
            exit_p = node + right_of(d_out) * lane_offset(want)
            # corner: where the entry lane line meets the exit lane line
            corner = entry + d * float(np.dot(exit_p - entry, d))
            lo, hi = radii[0] if name == "right" else radii[1]
            # a start close to the corner turns tighter; closer still, it goes straight on
            # (the arc must begin ahead of the start, or the route would run backwards)
            room = float(np.dot(corner - b.end, d)) - 0.5
            radius = min(float(rng.uniform(lo, hi)), room)
            if radius < 0.5 * lo and straight:
                name, _, d_out, out_axis, out_sign = straight[0]
                out_k = k
                want = min(lane, city.lanes(out_axis, out_k) - 1)
            else:
                radius = max(radius, STEP_M)
        stop_p = node - d * stop_d + right_of(d) * lane_offset(lane)
        if city.signalled(i, j) and float(np.dot(stop_p - b.end, d)) > 0.0:
            b.stops.append((stop_p, i, j, axis))  # not one the start has passed
        if name == "straight":
            exit_p = entry + d * (_stop_distance(city, axis, i, j) + 1.0)
            if float(np.dot(exit_p - b.end, d)) > 0.0:
                b.line_to(exit_p)
            travelled = _len(b)
        else:
            t1 = corner - d * radius
            t2 = corner + d_out * radius
            side = right_of(d) if name == "right" else -right_of(d)
            centre = t1 + side * radius
            a0 = math.atan2(*(t1 - centre)[::-1])
            a1 = math.atan2(*(t2 - centre)[::-1])
            da = (a1 - a0 + math.pi) % (2 * math.pi) - math.pi
            b.line_to(t1)
            b.arc(centre, radius, a0, a0 + da)
            axis, k, sign, d, lane = out_axis, out_k, out_sign, d_out, want
            b.line_to(b.end + d * 1.0)
            travelled = _len(b)
        if travelled >= length:
            break
    return b.route()


def _len(b: _Builder) -> float:
    pts = np.array(b.pts)
    return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))


def straight_route(start: np.ndarray, heading: float, length: float) -> Route:
    """A straight route of `length` m from start (2,) along heading (rad)."""
    b = _Builder(np.asarray(start, np.float64))
    b.line_to(b.end + np.array([math.cos(heading), math.sin(heading)]) * length)
    return b.route()


def pedestrian_route(
    city: CityMap,
    rng: np.random.Generator,
    start: np.ndarray,
    axis: int,
    k: int,
    sign: int,
    side: int,
    length: float,
    cross_prob: float = 0.6,
) -> Route:
    """Walks the sidewalk of street k of `axis` on `side` (+1 left of the street seen along
    +x / +y... i.e. +y for E-W, +x for N-S) in direction `sign`; at each corner crosses the
    street ahead on the zebra (cross_prob, waiting for the signal) or turns along the other
    street's sidewalk."""
    d = unit(axis, sign)
    b = _Builder(np.asarray(start, np.float64))
    walked = 0.0
    for _ in range(32):
        nodes = city.xs if axis == EW else city.ys
        pos = _along(axis, b.end)
        ahead = np.flatnonzero((nodes - pos) * sign > 1e-6)
        if not ahead.size:
            b.line_to(b.end + d * max(length - walked, 5.0))
            break
        m = int(ahead[0] if sign > 0 else ahead[-1])
        i, j = _node_of(city, axis, k, m)
        node = _node_point(city, i, j)
        # the crossing street: does it leave the node on the walker's side, and does the
        # walker's street go on beyond the node?
        c_axis = NS if axis == EW else EW
        c_k = i if axis == EW else j
        c_half = city.half_road(c_axis, c_k)
        lateral = b.end - node
        across = right_of(d)  # world direction from the street's centre to the walker's side
        side_sign = 1.0 if float(np.dot(lateral, across)) >= 0 else -1.0
        away = across * side_sign
        c_m = j if axis == EW else i  # the crossing street's node index
        b_sign = int(round(away[0] + away[1]))
        b_here = city.edge(c_axis, c_k, c_m if b_sign > 0 else c_m - 1)
        a_on = city.edge(axis, k, m if sign > 0 else m - 1)
        kerb_p = node + lateral - d * float(np.dot(lateral, d)) - d * (c_half + 0.3)
        if b_here and a_on and rng.random() < cross_prob:
            # the zebra lies 0.5-3.5 m beyond the kerb of the walker's street: wait at the
            # crossing street's kerb for the signal, then cross its whole road
            b.line_to(kerb_p)
            b.stops.append((kerb_p, i, j, axis))
            b.line_to(kerb_p + d * (2.0 * c_half + 0.6))
        elif b_here:
            # turn the corner onto the crossing street's sidewalk, away from the node
            b.line_to(kerb_p)
            axis, k, sign, d = c_axis, c_k, b_sign, away
        elif a_on:
            b.line_to(kerb_p + d * (2.0 * c_half + 0.6))  # a T's bar: the sidewalk goes on
        else:
            b.line_to(kerb_p)  # the outside of a corner: walk back
            sign, d = -sign, -d
        walked = _len(b)
        if walked >= length:
            break
    return b.route()


def sidewalk_offset(city: CityMap, axis: int, k: int) -> float:
    """Street centre line to its sidewalk's centre (m)."""
    return city.half_road(axis, k) + 0.5 * SIDEWALK_WIDTH


def parking_offset(city: CityMap, axis: int, k: int) -> float:
    """Street centre line to the parking strip's centre (m)."""
    return city.lanes(axis, k) * LANE_WIDTH + 0.5 * PARKING_WIDTH


def polyline_route(points: np.ndarray) -> Route:
    """A route through the corners points (K, 2), K >= 2."""
    pts = np.asarray(points, np.float64)
    b = _Builder(pts[0])
    for p in pts[1:]:
        b.line_to(p)
    return b.route()
