"""World v2's road network: a grid of streets with 4-way and T intersections, corners, signals.

World frame: z up, ground z = 0. Streets run along x ("E-W" streets, at y = ``ys[j]``) and along
y ("N-S" streets, at x = ``xs[i]``); node (i, j) is where they cross. An edge between two
neighbouring nodes may be missing, so nodes have 4 arms (a 4-way intersection), 3 (a T), or 2
at right angles (a corner: the road bends by 90 degrees). Right-hand traffic: on a street
driven towards +x the lanes lie at y < ys[j]. Lane k of a direction (k = 0 next to the centre
line) has its centre ``(k + 0.5) * lane_width`` to the right of the street's centre line.

Cross-section of a street with n lanes per direction (metres from its centre line): lanes up to
``n * lane_width``, a parking strip to the kerb, then the sidewalk; buildings fill the blocks
behind a setback. Markings (bright): solid centre and edge lines, dashed lane lines, a stop line
and a zebra crosswalk at each approach of a signalled node. Signals: nodes with 3 or 4 arms
cycle green for the E-W streets, yellow, all red, green for the N-S streets, ...; pedestrians
cross a street while the traffic parallel to them has green.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Tuple

import numpy as np

# the cross-section's widths live with the ground kernel that draws them
from .city_ground import LANE_WIDTH, PARKING_WIDTH, ground_kernel

__all__ = ["CityMap", "make_city", "EW", "NS"]

EW, NS = 0, 1  # street axes: along x, along y

# a short urban cycle; yellow and all-red as traffic engineers set them for ~50 km/h
GREEN_S, YELLOW_S, ALL_RED_S = 12.0, 3.5, 2.0


@dataclass
class CityMap:
    """Street grid. xs (I,), ys (J,) float64 street centre lines; lanes_ns (I,), lanes_ew (J,)
    int lanes per direction; ns_edge (I, J - 1) bool N-S street i between nodes j and j + 1;
    ew_edge (J, I - 1) bool; signal_offset (I, J) float64 seconds into the cycle at t = 0."""

    xs: np.ndarray
    ys: np.ndarray
    lanes_ns: np.ndarray
    lanes_ew: np.ndarray
    ns_edge: np.ndarray
    ew_edge: np.ndarray
    signal_offset: np.ndarray
    texture_seed: int = 0

    # -- cross-sections --------------------------------------------------------------------------
    def half_road(self, axis: int, k: int) -> float:
        """Centre line to the kerb (lanes + parking) of street k of `axis`."""
        lanes = self.lanes_ew[k] if axis == EW else self.lanes_ns[k]
        return float(lanes) * LANE_WIDTH + PARKING_WIDTH

    def lanes(self, axis: int, k: int) -> int:
        return int(self.lanes_ew[k] if axis == EW else self.lanes_ns[k])

    def edge(self, axis: int, k: int, m: int) -> bool:
        """Whether street k of `axis` exists between its nodes m and m + 1."""
        table = self.ew_edge if axis == EW else self.ns_edge
        return 0 <= m < table.shape[1] and bool(table[k, m])

    def arms(self, i: int, j: int) -> List[Tuple[int, int]]:
        """(axis, sign) of the streets leaving node (i, j): sign +1 towards +x / +y."""
        out = []
        if self.edge(EW, j, i):
            out.append((EW, 1))
        if self.edge(EW, j, i - 1):
            out.append((EW, -1))
        if self.edge(NS, i, j):
            out.append((NS, 1))
        if self.edge(NS, i, j - 1):
            out.append((NS, -1))
        return out

    def signalled(self, i: int, j: int) -> bool:
        """Whether node (i, j) has 3 or 4 arms (and so signals)."""
        return len(self.arms(i, j)) >= 3

    # -- signals ---------------------------------------------------------------------------------
    @property
    def cycle_s(self) -> float:
        return 2.0 * (GREEN_S + YELLOW_S + ALL_RED_S)

    def signal(self, i: int, j: int, axis: int, t: float) -> str:
        """'green', 'yellow' or 'red' for traffic along `axis` at node (i, j), time t (s)."""
        if not self.signalled(i, j):
            return "green"
        phase = (t + self.signal_offset[i, j]) % self.cycle_s
        half = GREEN_S + YELLOW_S + ALL_RED_S
        own = phase if axis == EW else (phase - half) % self.cycle_s
        if own < GREEN_S:
            return "green"
        if own < GREEN_S + YELLOW_S:
            return "yellow"
        return "red"

    # -- the ground -----------------------------------------------------------------------------
    def ground(self, x: np.ndarray, y: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Ground points x, y (N,) -> albedo (N,) float64 and class (N,) int8 (0 other, 1
        sidewalk, 2 road, 3 road marking); ``city_ground`` states the rules."""
        x = np.ascontiguousarray(x, np.float64).reshape(-1)
        y = np.ascontiguousarray(y, np.float64).reshape(-1)
        albedo = np.empty(x.shape[0])
        cls = np.empty(x.shape[0], np.int8)
        ground_kernel(
            x,
            y,
            self.xs,
            self.ys,
            self.lanes_ns.astype(np.int64),
            self.lanes_ew.astype(np.int64),
            self.ns_edge,
            self.ew_edge,
            int(self.texture_seed),
            albedo,
            cls,
        )
        return albedo, cls

    def ground_albedo(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(N,) float64 camera albedo of ground points x, y (N,)."""
        return self.ground(x, y)[0]

    def ground_reflectivity(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(N,) LiDAR reflectivity of ground points x, y (N,): markings 0.6, road 0.12, other
        ground 0.2."""
        cls = self.ground(x, y)[1]
        return np.where(cls == 3, 0.6, np.where(cls == 2, 0.12, 0.2))


def make_city(rng: np.random.Generator, extent_m: float = 320.0) -> CityMap:
    """A random grid around the origin covering [-extent_m, extent_m]^2: blocks 60-110 m,
    main streets (2 lanes per direction) and side streets (1), about 15 % of edges missing
    (T intersections and corners), never leaving a node with fewer than 2 arms."""

    def lines() -> np.ndarray:
        out = [float(rng.uniform(-10.0, 10.0))]
        while out[-1] < extent_m:
            out.append(out[-1] + float(rng.uniform(60.0, 110.0)))
        while out[0] > -extent_m:
            out.insert(0, out[0] - float(rng.uniform(60.0, 110.0)))
        return np.array(out)

    xs, ys = lines(), lines()
    ni, nj = len(xs), len(ys)
    lanes_ns = np.where(rng.random(ni) < 0.5, 2, 1)
    lanes_ew = np.where(rng.random(nj) < 0.5, 2, 1)
    ns_edge = np.ones((ni, nj - 1), bool)
    ew_edge = np.ones((nj, ni - 1), bool)
    city = CityMap(xs, ys, lanes_ns, lanes_ew, ns_edge, ew_edge, np.zeros((ni, nj)))
    edges = [(NS, i, j) for i in range(ni) for j in range(nj - 1)]
    edges += [(EW, j, i) for j in range(nj) for i in range(ni - 1)]
    for idx in rng.permutation(len(edges)):
        if rng.random() >= 0.15:
            continue
        axis, k, m = edges[idx]
        table = ew_edge if axis == EW else ns_edge
        table[k, m] = False
        ends = [(m, k), (m + 1, k)] if axis == EW else [(k, m), (k, m + 1)]
        if any(len(city.arms(i, j)) < 2 or _straight_only(city, i, j) for i, j in ends):
            table[k, m] = True  # keep every node an intersection, a T or a corner
    city.signal_offset = rng.uniform(0.0, city.cycle_s, (ni, nj))
    city.texture_seed = int(rng.integers(0, 2**31 - 1))
    return city


def _straight_only(city: CityMap, i: int, j: int) -> bool:
    """A node with two collinear arms is no junction; allowed only as the grid's border."""
    arms = city.arms(i, j)
    return (
        len(arms) == 2
        and arms[0][0] == arms[1][0]
        and 0 < i < len(city.xs) - 1
        and (0 < j < len(city.ys) - 1)
    )


def lane_offset(k: int) -> float:
    """Lane k's centre, metres to the right of the centre line."""
    return (k + 0.5) * LANE_WIDTH


def unit(axis: int, sign: int) -> np.ndarray:
    return np.array([float(sign), 0.0]) if axis == EW else np.array([0.0, float(sign)])


def right_of(d: np.ndarray) -> np.ndarray:
    return np.array([d[1], -d[0]])


def heading_of(d: np.ndarray) -> float:
    return math.atan2(float(d[1]), float(d[0]))
