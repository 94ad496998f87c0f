"""World v2's street grid: the ground kernel against a per-point reference, the grid's
junctions, the signals, and routes that stay on the road."""

import math

import numpy as np
import pytest

from pcdet_ev.datasets.synthetic import city as C
from pcdet_ev.datasets.synthetic import city_ground as G
from pcdet_ev.datasets.synthetic.camera import value_noise
from pcdet_ev.datasets.synthetic.city_scene import _edge_span
from pcdet_ev.datasets.synthetic.routes import STEP_M, pedestrian_route, unit, vehicle_route


@pytest.fixture(scope="module")
def city():
    return C.make_city(np.random.default_rng(7))


# -- a slow reference of city_ground's rules, one point at a time ---------------------------------
def ref_street(city, axis, px, py):
    across, along = (py, px) if axis == C.EW else (px, py)
    lines = city.ys if axis == C.EW else city.xs
    nodes = city.xs if axis == C.EW else city.ys
    lanes = city.lanes_ew if axis == C.EW else city.lanes_ns
    dists = [abs(across - v) for v in lines]
    k = dists.index(min(dists))  # the first of equals
    off = across - lines[k]
    half = lanes[k] * G.LANE_WIDTH + G.PARKING_WIDTH
    between = [m for m in range(len(nodes) - 1) if nodes[m] < along <= nodes[m + 1]]
    exists = False
    if between:
        m = between[0]
        exists = city.edge(axis, k, m)
        near_node = min(abs(along - nodes[m]), abs(along - nodes[m + 1]))
        if not exists and near_node < 2 * G.LANE_WIDTH + G.PARKING_WIDTH + 0.1:
            exists = city.edge(axis, k, m - 1) or city.edge(axis, k, m + 1)
    return off, half, exists, int(lanes[k]), along


def ref_ground(city, px, py):
    s = {axis: ref_street(city, axis, px, py) for axis in (C.EW, C.NS)}
    on = {a: s[a][2] and abs(s[a][0]) < s[a][1] for a in s}
    road = on[C.EW] or on[C.NS]
    mark = False
    for a in (C.EW, C.NS):
        b = 1 - a
        off, half, _, lanes, along = s[a]
        if not on[a]:
            continue
        dist_off = abs(off)
        kq = round(dist_off / G.LANE_WIDTH)
        on_line = abs(dist_off - kq * G.LANE_WIDTH) <= G.MARKING_WIDTH / 2 and kq <= lanes
        if on_line and (kq in (0, lanes) or along % 9.0 < 3.0) and not on[b]:
            mark = True
        beyond = abs(s[b][0]) - s[b][1]
        if s[b][2] and beyond > 0 and dist_off < half - G.PARKING_WIDTH:
            if 0.5 <= beyond < 0.5 + G.CROSSWALK_DEPTH and dist_off % 1.2 < 0.6:
                mark = True
            if abs(beyond - (0.5 + G.CROSSWALK_DEPTH + G.STOP_LINE_GAP)) < 0.2:
                mark = True
    side = any(
        s[a][2] and s[a][1] <= abs(s[a][0]) < s[a][1] + G.SIDEWALK_WIDTH for a in (C.EW, C.NS)
    )
    seed = city.texture_seed
    grain = float(value_noise(np.array([px]), np.array([py]), 0.15, seed)[0])
    patch = float(value_noise(np.array([px]), np.array([py]), 2.0, seed + 1)[0])
    if road and mark:
        return 0.75, 3
    if road:
        return 0.16 + 0.10 * grain + 0.08 * patch, 2
    if side:
        slab = px % 1.5 < 0.04 or py % 1.5 < 0.04
        return (0.30 if slab else 0.36 + 0.08 * grain), 1
    return 0.22 + 0.12 * patch, 0


def test_ground_kernel_matches_the_per_point_reference(city):
    rng = np.random.default_rng(0)
    # random points, points around every node (junctions, zebras, stop lines) and edge cases:
    # exactly on street centre lines, on nodes, between two streets at equal distance, off grid
    pts = [rng.uniform(-300, 300, (1500, 2))]
    for x in city.xs[1:-1]:
        for y in city.ys[1:-1]:
            pts.append(np.array([x, y]) + rng.uniform(-16, 16, (12, 2)))
    pts.append(
        np.stack(
            [city.xs, city.ys[: len(city.xs)]]
            if len(city.ys) >= len(city.xs)
            else [city.xs[: len(city.ys)], city.ys],
            axis=1,
        )
    )
    mid = 0.5 * (city.ys[2] + city.ys[3])
    pts.append(np.array([[city.xs[2] + 3.0, mid], [5000.0, 0.0], [0.0, -5000.0]]))
    p = np.concatenate(pts)
    albedo, cls = city.ground(p[:, 0], p[:, 1])
    ref = [ref_ground(city, float(x), float(y)) for x, y in p]
    np.testing.assert_array_equal(cls, [r[1] for r in ref])
    np.testing.assert_allclose(albedo, [r[0] for r in ref], rtol=0, atol=1e-12)
    # every class occurs, so the comparison covered them
    assert set(np.unique(cls)) == {0, 1, 2, 3}
    refl = city.ground_reflectivity(p[:, 0], p[:, 1])
    np.testing.assert_array_equal(refl, np.where(cls == 3, 0.6, np.where(cls == 2, 0.12, 0.2)))


def test_ground_of_no_points(city):
    albedo, cls = city.ground(np.zeros(0), np.zeros(0))
    assert albedo.shape == (0,) and cls.shape == (0,)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_every_node_is_a_junction_and_some_are_t_or_corners(seed):
    city = C.make_city(np.random.default_rng(seed))
    kinds = []
    for i in range(1, len(city.xs) - 1):
        for j in range(1, len(city.ys) - 1):
            arms = city.arms(i, j)
            assert len(arms) >= 2
            if len(arms) == 2:  # a corner, never a straight continuation
                assert arms[0][0] != arms[1][0]
            kinds.append(len(arms))
    assert 4 in kinds
    assert set(kinds) & {2, 3}, "expected T intersections or corners"


def test_signals_never_give_both_axes_green(city):
    i, j = next(
        (i, j) for i in range(len(city.xs)) for j in range(len(city.ys)) if city.signalled(i, j)
    )
    states = set()
    for t in np.arange(0.0, 2 * city.cycle_s, 0.1):
        ew, ns = city.signal(i, j, C.EW, t), city.signal(i, j, C.NS, t)
        assert not (ew != "red" and ns != "red")
        states.add((ew, ns))
    assert {("green", "red"), ("red", "green"), ("yellow", "red"), ("red", "red")} <= states


def test_vehicle_routes_stay_in_lanes_on_the_road_and_turn_by_arcs(city):
    rng = np.random.default_rng(3)
    turned = 0
    for trial in range(12):
        axis = trial % 2
        k = int(rng.integers(1, (len(city.ys) if axis == C.EW else len(city.xs)) - 1))
        sign = int(rng.choice([-1, 1]))
        lane = int(rng.integers(0, city.lanes(axis, k)))
        # start mid-block on a street that exists there (one inside a junction turns tighter)
        edges = (len(city.xs) if axis == C.EW else len(city.ys)) - 1
        m = int(rng.choice([m for m in range(edges) if city.edge(axis, k, m)]))
        along = float(np.mean(_edge_span(city, axis, k, m)))
        route = vehicle_route(city, rng, axis, k, sign, lane, along, 300.0)
        steps = np.linalg.norm(np.diff(route.points, axis=0), axis=1)
        assert steps.max() <= 1.05 * STEP_M and route.length >= 299.0  # S curves: a bit more
        _, cls = city.ground(route.points[:, 0], route.points[:, 1])
        assert np.all(cls >= 2), "a lane centre left the road"
        d = np.diff(route.points, axis=0)
        heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        change = heading[-1] - heading[0]
        # turns are multiples of 90 degrees, each an arc of 9-20 m radius
        assert abs(change / (math.pi / 2) - round(change / (math.pi / 2))) < 0.05
        kappa = route.curvature()
        arcs = kappa[kappa > 0.03]  # lane changes bend less (< 0.02 / m)
        if round(abs(change) / (math.pi / 2)):
            turned += 1
            assert 1 / 20.5 < np.median(arcs) and np.percentile(arcs, 90) < 1 / 8.9
    assert turned >= 3


def test_vehicle_routes_from_anywhere_on_a_street_never_run_backwards(city):
    """Starts sampled along every street, as the scene places vehicles, up to the kerb of the
    junction ahead: the first segment points along the lane and no step turns back (a start
    closer to a corner than its arc's radius once got a backward segment and circled)."""
    rng = np.random.default_rng(11)
    routes = 0
    for axis in (C.EW, C.NS):
        streets = len(city.ys) if axis == C.EW else len(city.xs)
        edges = (len(city.xs) if axis == C.EW else len(city.ys)) - 1
        for k in range(streets):
            for m in range(edges):
                if not city.edge(axis, k, m):
                    continue
                a, b = _edge_span(city, axis, k, m)
                for sign in (-1, 1):
                    for lane in range(city.lanes(axis, k)):
                        for along in np.linspace(a, b, 4):
                            route = vehicle_route(city, rng, axis, k, sign, lane, along, 120.0)
                            d = np.diff(route.points, axis=0)
                            d /= np.linalg.norm(d, axis=1, keepdims=True)
                            assert np.dot(d[0], unit(axis, sign)) > 0.999
                            assert np.all(np.sum(d[1:] * d[:-1], axis=1) > 0.9)
                            h = route.heading_at(0.0)
                            assert abs(math.cos(h) - d[0, 0]) + abs(math.sin(h) - d[0, 1]) < 1e-6
                            routes += 1
    assert routes > 200


def test_pedestrian_routes_walk_sidewalks_and_cross_on_zebras(city):
    rng = np.random.default_rng(5)
    j = len(city.ys) // 2
    start = np.array([0.5 * (city.xs[2] + city.xs[3]), city.ys[j] + city.half_road(C.EW, j) + 1.75])
    route = pedestrian_route(city, rng, start, C.EW, j, 1, 1, 400.0, cross_prob=1.0)
    _, cls = city.ground(route.points[:, 0], route.points[:, 1])
    # on the sidewalk or crossing the road on a zebra: never on the grass; a crossing is on
    # stripes half the way over the lanes (none over the parking strips), 0 beside a zebra
    assert np.all(cls != 0)
    on_road = cls >= 2
    assert on_road.any() and np.mean(cls[on_road] == 3) > 0.2
    assert route.stops, "a crossing waits for its signal"
