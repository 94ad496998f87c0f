"""Ray caster vs a per-ray Python reference, and the LiDAR sweep's geometry and labels."""

import math

import numpy as np
import pytest

from pcdet_ev.datasets.synthetic import (
    LidarConfig,
    beam_directions,
    cast_rays,
    count_points_in_boxes,
    make_scene,
    simulate_sweep,
)


def reference_cast(o, d, boxes, ground_z, max_range):
    """Per ray: intersect the six face planes of every box, keep entering faces whose hit point
    lies on the face rectangle, then the ground; nearest wins (box before ground on ties)."""
    best, best_k, best_n = math.inf, -2, (0.0, 0.0, 0.0)
    if ground_z is not None and d[2] != 0.0:
        t = (ground_z - o[2]) / d[2]
        if t >= 0.0:
            best, best_k = t, -1
            best_n = (0.0, 0.0, 1.0 if o[2] >= ground_z else -1.0)
    for k, (x, y, z, dx, dy, dz, h) in enumerate(boxes):
        c, s = math.cos(h), math.sin(h)
        rel = (o[0] - x, o[1] - y, o[2] - z)
        lo = (rel[0] * c + rel[1] * s, -rel[0] * s + rel[1] * c, rel[2])
        ld = (d[0] * c + d[1] * s, -d[0] * s + d[1] * c, d[2])
        half = (dx / 2, dy / 2, dz / 2)
        for axis in range(3):
            for sign in (-1.0, 1.0):
                if ld[axis] * sign >= 0.0:  # not entering through this face
                    continue
                t = (sign * half[axis] - lo[axis]) / ld[axis]
                if t < 0.0:
                    continue
                p = [lo[i] + t * ld[i] for i in range(3)]
                if all(abs(p[i]) <= half[i] + 1e-9 for i in range(3) if i != axis):
                    if t < best - 1e-12 or (abs(t - best) <= 1e-12 and best_k == -1):
                        local = [0.0, 0.0, 0.0]
                        local[axis] = sign
                        n = (local[0] * c - local[1] * s, local[0] * s + local[1] * c, local[2])
                        best, best_k, best_n = t, k, n
    if best > max_range:
        return math.inf, -2, (0.0, 0.0, 0.0)
    return best, best_k, best_n


def random_boxes(rng, m):
    return np.concatenate(
        [
            rng.uniform([-15, -15, 0.0], [15, 15, 3.0], (m, 3)),
            rng.uniform(0.3, 5.0, (m, 3)),
            rng.uniform(-np.pi, np.pi, (m, 1)),
        ],
        axis=1,
    )


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@pytest.mark.parametrize("seed", range(3))
def test_cast_rays_matches_reference_on_random_scenes(seed):
    rng = np.random.default_rng(seed)
    boxes = random_boxes(rng, 25)
    n = 1500
    origins = rng.uniform([-18, -18, 0.2], [18, 18, 4.0], (n, 3))
    # a share of the origins inside boxes, and rays aimed at box centres
    origins[:100] = boxes[rng.integers(0, 25, 100), :3]
    targets = boxes[rng.integers(0, 25, n), :3] + rng.normal(0, 1.0, (n, 3))
    dirs = unit(np.where(rng.random((n, 1)) < 0.7, targets - origins, rng.normal(size=(n, 3))))
    max_range = 20.0 if seed == 2 else np.inf
    dist, hit, normals = cast_rays(origins, dirs, boxes, 0.0, max_range)
    ref = [reference_cast(o, d, boxes, 0.0, max_range) for o, d in zip(origins, dirs)]
    np.testing.assert_array_equal(hit, [r[1] for r in ref])
    np.testing.assert_allclose(dist, [r[0] for r in ref], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(normals, [r[2] for r in ref], atol=1e-9)
    assert (hit >= 0).sum() > 300 and (hit == -1).sum() > 100  # both kinds exercised
    finite = np.isfinite(dist)
    np.testing.assert_allclose(np.linalg.norm(normals[finite], axis=1), 1.0)


def test_cast_rays_edge_cases():
    box = np.array([[5.0, 0.0, 1.0, 2.0, 2.0, 2.0, 0.0]])
    # frontal hit, axis-parallel ray (two direction components exactly zero)
    r = cast_rays([[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]], box)
    assert r.hit[0] == 0 and r.dist[0] == pytest.approx(4.0)
    np.testing.assert_allclose(r.normals[0], [-1, 0, 0])
    # origin inside the box: the box is ignored, the ray goes on to the ground
    d = unit(np.array([[1.0, 0.0, -1.0]]))
    r = cast_rays([[5.0, 0.0, 1.0]], d, box)
    assert r.hit[0] == -1 and r.dist[0] == pytest.approx(math.sqrt(2.0))
    np.testing.assert_allclose(r.normals[0], [0, 0, 1])
    # origin on the surface: entering hits at distance 0, leaving ignores the box
    r = cast_rays([[4.0, 0.0, 1.0], [4.0, 0.0, 1.0]], [[1.0, 0, 0], [-1.0, 0, 0]], box, None)
    assert r.hit.tolist() == [0, -2] and r.dist[0] == 0.0 and np.isinf(r.dist[1])
    # a ray parallel to a slab but outside it misses; exactly on the face plane it grazes in
    r = cast_rays([[0.0, 1.5, 1.0], [0.0, 1.0, 1.0]], [[1.0, 0, 0], [1.0, 0, 0]], box, None)
    assert r.hit.tolist() == [-2, 0]
    # rotated box: a 45 degree box's corner is sqrt(2) from its centre
    rot = np.array([[5.0, 0.0, 1.0, 2.0, 2.0, 2.0, math.pi / 4]])
    r = cast_rays([[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]], rot)
    assert r.dist[0] == pytest.approx(5.0 - math.sqrt(2.0))
    # the nearer of two boxes wins whatever their order; the far one is occluded
    two = np.array([[9.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0], box[0]])
    r = cast_rays([[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]], two)
    assert r.hit[0] == 1 and r.dist[0] == pytest.approx(4.0)
    # max_range: a hit at exactly max_range counts, beyond it is dropped
    r = cast_rays([[0.0, 0.0, 1.0]] * 2, [[1.0, 0.0, 0.0]] * 2, box, None, 4.0)
    assert r.hit.tolist() == [0, 0]
    r = cast_rays([[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]], box, None, 3.999)
    assert r.hit[0] == -2 and np.isinf(r.dist[0]) and not r.normals.any()
    # ground only, from above and below; ground_z elsewhere; no ground at all
    r = cast_rays(
        [[0.0, 0.0, 2.0], [0.0, 0.0, -3.0]], [[0, 0, -1.0], [0, 0, 1.0]], np.zeros((0, 7))
    )
    assert r.dist.tolist() == [2.0, 3.0] and r.normals[:, 2].tolist() == [1.0, -1.0]
    r = cast_rays([[0.0, 0.0, 2.0]], [[0, 0, -1.0]], np.zeros((0, 7)), ground_z=1.5)
    assert r.dist[0] == pytest.approx(0.5)
    r = cast_rays([[0.0, 0.0, 2.0]], [[0, 0, -1.0]], np.zeros((0, 7)), ground_z=None)
    assert r.hit[0] == -2
    # empty inputs
    r = cast_rays(np.zeros((0, 3)), np.zeros((0, 3)), box)
    assert r.dist.shape == (0,) and r.hit.dtype == np.int64 and r.normals.shape == (0, 3)


def test_cast_rays_rejects_bad_input():
    o, d, b = np.zeros((2, 3)), np.tile([1.0, 0, 0], (2, 1)), np.zeros((1, 7)) + 1
    with pytest.raises(ValueError, match="origins"):
        cast_rays(np.zeros((2, 2)), d, b)
    with pytest.raises(ValueError, match="dirs"):
        cast_rays(o, d * 2.0, b)
    with pytest.raises(ValueError, match="dirs"):
        cast_rays(o, d[:1], b)
    with pytest.raises(ValueError, match="origins, dirs"):
        cast_rays(o + np.nan, d, b)
    with pytest.raises(ValueError, match="boxes"):
        cast_rays(o, d, np.zeros((1, 5)))
    with pytest.raises(ValueError, match="boxes"):
        cast_rays(o, d, -b)
    with pytest.raises(ValueError, match="max_range"):
        cast_rays(o, d, b, 0.0, 0.0)
    with pytest.raises(ValueError, match="ground_z"):
        cast_rays(o, d, b, float("nan"))


def test_beam_directions():
    cfg = LidarConfig()
    full = beam_directions(cfg)
    assert full.shape == (64 * 1800, 3)
    np.testing.assert_allclose(np.linalg.norm(full, axis=1), 1.0)
    el = np.degrees(np.arcsin(full[:, 2]))
    assert el.min() == pytest.approx(-17.6) and el.max() == pytest.approx(2.4)
    assert len(np.unique(el.round(6))) == 64
    fov = beam_directions(cfg, 90.0)
    assert fov.shape == (64 * 450, 3)
    az = np.degrees(np.arctan2(fov[:, 1], fov[:, 0]))
    assert az.min() == pytest.approx(-44.9) and az.max() == pytest.approx(44.9)
    assert np.diff(np.unique(az.round(6))).min() == pytest.approx(0.2)
    for bad in (0.0, -10.0, 400.0, float("nan")):
        with pytest.raises(ValueError, match="fov_deg"):
            beam_directions(cfg, bad)
    with pytest.raises(ValueError, match="dropout"):
        LidarConfig(dropout=1.0)
    with pytest.raises(ValueError, match="azimuth_step_deg"):
        LidarConfig(azimuth_step_deg=0.0)


def signed_distance_to_box(p_world, box):
    """Signed distance of points (N, 3) to a box surface (negative inside)."""
    c, s = math.cos(box[6]), math.sin(box[6])
    rel = p_world - box[:3]
    local = np.stack([rel[:, 0] * c + rel[:, 1] * s, -rel[:, 0] * s + rel[:, 1] * c, rel[:, 2]], 1)
    q = np.abs(local) - box[3:6] / 2
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return outside + np.minimum(q.max(axis=1), 0.0)


@pytest.fixture(scope="module")
def scene():
    return make_scene(5, 1.0, n_vehicles=14, n_pedestrians=10, n_cyclists=5, n_parked=6)


def to_world(scene, t, pts):
    pose = scene.lidar_pose(t)
    return pts[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]


def test_sweep_points_lie_on_ground_or_box_surfaces(scene):
    t, sigma = 0.37, LidarConfig().range_noise_m
    pts, surface = simulate_sweep(scene, t, fov_deg=120.0, return_surface=True)
    assert pts.dtype == np.float32 and pts.shape[1] == 4
    world = to_world(scene, t, pts)
    boxes, _ = scene.raycast_boxes_world(t)
    ground = surface == -1
    assert ground.sum() > 5000 and (surface >= 0).sum() > 1000 and (surface <= -2).sum() > 100
    assert np.all(np.abs(world[ground, 2]) < 5 * sigma)
    # the range noise along each ray has the configured spread
    ray_z = (world[ground, 2] - scene.lidar_height) / np.linalg.norm(pts[ground, :3], axis=1)
    est = world[ground, 2] / ray_z  # signed range error of ground returns
    assert 0.9 * sigma < est.std() < 1.1 * sigma and abs(est.mean()) < 0.1 * sigma
    n_act = len(scene.actors)
    for j in np.unique(surface[~ground]):
        k = j if j >= 0 else n_act + (-2 - j)
        sd = signed_distance_to_box(world[surface == j], boxes[k])
        assert np.all(np.abs(sd) < 5 * sigma), (j, np.abs(sd).max())
    # independently of the surface labels: every point is near the ground or some surface
    near = np.abs(world[:, 2]) < 5 * sigma
    for box in boxes:
        near |= np.abs(signed_distance_to_box(world, box)) < 5 * sigma
    assert near.all()
    # the field of view is respected, intensities and ranges are valid
    az = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))
    assert np.all(np.abs(az) <= 60.0 + 1e-4)
    assert np.all((pts[:, 3] >= 0) & (pts[:, 3] <= 1))
    assert np.linalg.norm(pts[:, :3], axis=1).max() <= 75.0 + 5 * sigma
    # the ground is at z = -lidar_height in the LiDAR frame
    np.testing.assert_allclose(pts[ground, 2], -scene.lidar_height, atol=5 * sigma)


def test_sweep_noise_free_is_exact_and_dropout_rate(scene):
    exact = LidarConfig(range_noise_m=0.0, dropout=0.0)
    pts, surface = simulate_sweep(scene, 0.2, 360.0, rng=0, config=exact, return_surface=True)
    world = to_world(scene, 0.2, pts)
    np.testing.assert_allclose(world[surface == -1, 2], 0.0, atol=1e-4)  # float32 points
    dirs = beam_directions(exact)
    pose = scene.lidar_pose(0.2)
    boxes, _ = scene.raycast_boxes_world(0.2)
    origins = np.broadcast_to(pose[:3, 3], dirs.shape)
    hits = cast_rays(origins, dirs @ pose[:3, :3].T, boxes, 0.0, exact.max_range_m)
    assert pts.shape[0] == int((hits.hit != -2).sum())  # every hit within range returned
    noisy = simulate_sweep(scene, 0.2, 360.0, rng=1)
    ratio = noisy.shape[0] / pts.shape[0]
    assert 0.975 < ratio < 0.985  # 2 % dropout over ~100k returns
    # lane markings are brighter than asphalt at the same incidence
    assert np.unique(pts[surface == -1, 3].round(2)).size > 10


def test_sweep_is_deterministic(scene):
    a = simulate_sweep(scene, 0.5)
    np.testing.assert_array_equal(a, simulate_sweep(scene, 0.5))
    b = simulate_sweep(scene, 0.5, rng=123)
    np.testing.assert_array_equal(b, simulate_sweep(scene, 0.5, rng=np.random.default_rng(123)))
    assert a.shape != b.shape or not np.array_equal(a, b)
    with pytest.raises(ValueError, match="t: expected a finite"):
        simulate_sweep(scene, float("nan"))


def reference_count(points, boxes):
    """Per box, OpenPCDet's test written out: inclusive in z, strict in local x and y."""
    p = points[:, :3].astype(np.float64)
    counts = np.zeros(len(boxes), dtype=np.int64)
    for k, (x, y, z, dx, dy, dz, h) in enumerate(boxes[:, :7]):
        c, s = math.cos(h), math.sin(h)
        lx = (p[:, 0] - x) * c + (p[:, 1] - y) * s
        ly = -(p[:, 0] - x) * s + (p[:, 1] - y) * c
        inside = (np.abs(p[:, 2] - z) <= dz / 2) & (np.abs(lx) < dx / 2) & (np.abs(ly) < dy / 2)
        counts[k] = inside.sum()
    return counts


def test_num_points_in_gt_matches_points_in_box_count(scene):
    t = 0.6
    pts, surface = simulate_sweep(scene, t, fov_deg=90.0, return_surface=True)
    labels = scene.boxes_in_lidar_frame(t, t)
    counts = count_points_in_boxes(pts, labels)
    np.testing.assert_array_equal(counts, reference_count(pts, labels))
    assert counts.dtype == np.int64 and (counts > 0).sum() >= 5
    # labels enclose the surfaces: almost every return from actor k is counted in box k
    for k in range(len(scene.actors)):
        own = int((surface == k).sum())
        if own >= 30:
            assert counts[k] >= 0.95 * own, (k, counts[k], own)
    # a box outside the field of view gets no points
    behind = labels[labels[:, 0] < -5.0]
    if len(behind):
        assert count_points_in_boxes(pts, behind).sum() == 0
