"""Pinhole renderer of the synthetic generator: geometry vs Calibration, texture, shading."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from pcdet_ev.datasets.synthetic.camera import (
    SUN_DIRECTION,
    GroundStyle,
    ground_albedo,
    render_intensity,
    to_uint8,
)
from pcdet_ev.utils.calibration import Calibration

AMBIENT = 0.35  # the renderer's ambient term, restated: the shading checks depend on it


def look_along_x(height=1.6, x=0.0, y=0.0):
    """Camera -> world (4, 4): OpenCV camera at (x, y, height) looking along world +x."""
    T = np.eye(4)
    T[:3, :3] = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], dtype=float).T
    T[:3, 3] = [x, y, height]
    return T


def look_down(height, x=0.0, y=0.0):
    """Camera -> world (4, 4): nadir camera, image x along world +x, image y along world -y."""
    T = np.eye(4)
    T[:3, :3] = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]], dtype=float).T
    T[:3, 3] = [x, y, height]
    return T


K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
SHAPE = (120, 160)


def box_corners(box):
    x, y, z, dx, dy, dz, yaw = box
    g = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * [dx, dy, dz] / 2
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return g @ rot.T + [x, y, z]


def test_box_lands_where_its_projected_corners_say():
    box = np.array([9.0, 0.7, 1.0, 3.0, 1.8, 1.5, 0.5])
    T = look_along_x()
    img, hit = render_intensity(K, T, box[None], [0.8], SHAPE, return_hits=True)
    calib = Calibration(K, np.linalg.inv(T), SHAPE)
    uv, depth, _ = calib.project(box_corners(box))
    assert np.all(depth > 0)
    hull = shapely.MultiPoint(uv).convex_hull
    rows, cols = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]]
    centres = shapely.points(cols.ravel() + 0.5, rows.ravel() + 0.5)
    inside = shapely.contains(hull, centres).reshape(SHAPE)
    near_edge = (shapely.distance(hull.exterior, centres) < 1e-3).reshape(SHAPE)
    assert inside.sum() > 300
    np.testing.assert_array_equal((hit == 0)[~near_edge], inside[~near_edge])
    # pixels off the box see what they see without it
    empty = render_intensity(K, T, np.zeros((0, 7)), [], SHAPE)
    np.testing.assert_array_equal(img[hit != 0], empty[hit != 0])
    assert np.mean(img[hit == 0] != empty[hit == 0]) > 0.95


def test_deterministic_and_seeded_texture():
    T = look_along_x()
    boxes = np.array([[15.0, -2.0, 0.8, 4.5, 1.9, 1.6, 0.3]])
    a = render_intensity(K, T, boxes, [0.5], SHAPE, texture_seed=4)
    b = render_intensity(K, T, boxes, [0.5], SHAPE, texture_seed=4)
    c = render_intensity(K, T, boxes, [0.5], SHAPE, texture_seed=5)
    assert a.dtype == np.float32 and a.shape == SHAPE
    assert a.min() >= 0 and a.max() <= 1
    np.testing.assert_array_equal(a, b)
    assert np.mean(a != c) > 0.3


def test_texture_moves_with_the_camera_one_texel_one_pixel():
    h = 8.0
    footprint = h / K[0, 0]  # metres per pixel on the ground for a nadir camera
    a, hit = render_intensity(K, look_down(h, 3.0, -2.0), [], [], SHAPE, return_hits=True)
    b = render_intensity(K, look_down(h, 3.0 + footprint, -2.0), [], [], SHAPE)
    c = render_intensity(K, look_down(h, 3.0, -2.0 - footprint), [], [], SHAPE)
    assert np.all(hit == -1)
    assert a.std() > 0.01  # the texture has content
    # x shift: one column; -y shift: one row (image y is world -y)
    assert np.mean(np.isclose(b[:, :-1], a[:, 1:], atol=1e-5)) > 0.995
    assert np.mean(np.isclose(c[:-1, :], a[1:, :], atol=1e-5)) > 0.995
    assert np.mean(np.isclose(b, a, atol=1e-5)) < 0.5


def test_ground_and_box_top_shading():
    h = 20.0
    top = np.array([[0.0, 0.0, 1.0, 4.0, 3.0, 2.0, 0.2]])  # top face at z = 2
    img, hit = render_intensity(K, look_down(h), top, [0.6], SHAPE, return_hits=True)
    shade = AMBIENT + (1 - AMBIENT) * SUN_DIRECTION[2]
    vals = np.unique(img[hit == 0])
    np.testing.assert_allclose(np.sort(vals), np.array([0.6 * 0.7 * shade, 0.6 * shade]), rtol=1e-6)
    # ground pixels: albedo at the pixel-centre ray's ground point times the same shading
    rows, cols = np.nonzero(hit == -1)
    u, v = cols + 0.5, rows + 0.5
    gx = (u - K[0, 2]) / K[0, 0] * h
    gy = -(v - K[1, 2]) / K[1, 1] * h
    expect = ground_albedo(gx, gy) * shade
    np.testing.assert_allclose(img[rows, cols], expect, atol=1e-5)


def test_sky_brightness_and_side_faces():
    T = look_along_x()
    # the camera sees the -x face (towards the sun) and the -y face (away from it) of this box
    box = np.array([[10.0, 2.5, 0.8, 2.0, 2.0, 1.6, 0.0]])
    day, hit = render_intensity(K, T, box, [0.9], SHAPE, return_hits=True)
    night = render_intensity(K, T, box, [0.9], SHAPE, brightness=0.2)
    assert np.all(hit[: SHAPE[0] // 2 - 2] == -2)  # above the horizon: sky
    np.testing.assert_allclose(night, 0.2 * day, rtol=1e-5, atol=1e-7)
    expected = [
        0.9 * pattern * (AMBIENT + (1 - AMBIENT) * max(0.0, float(np.dot(n, SUN_DIRECTION))))
        for n in ([-1.0, 0, 0], [0, -1.0, 0])
        for pattern in (1.0, 0.7)
    ]
    box_vals = day[hit == 0].astype(np.float64)
    dist = np.abs(box_vals[:, None] - np.array(expected)[None])
    assert dist.min(axis=1).max() < 1e-6  # every box pixel is one of the four shades
    assert np.all((dist < 1e-6).sum(axis=0) > 20)  # and each shade shows up


def test_ground_albedo_has_lane_markings():
    x = np.linspace(0, 2.9, 30)  # inside a dash
    line = np.full(30, 3.5)
    assert np.all(ground_albedo(x, line) == 0.75)  # dashed lane boundary
    assert np.all(ground_albedo(x + 3.1, line) < 0.4)  # gap between dashes
    assert np.all(ground_albedo(x + 3.1, np.zeros(30)) == 0.75)  # solid centre line
    assert np.all(ground_albedo(x + 3.1, np.full(30, -7.0)) == 0.75)  # solid road edge
    assert np.all(ground_albedo(x, np.full(30, 10.5)) < 0.75)  # no lines beyond the road
    asphalt = ground_albedo(x, np.full(30, 1.5))
    assert asphalt.min() >= 0.16 and asphalt.max() < 0.34 and asphalt.std() > 0.005
    sidewalk = ground_albedo(x, np.full(30, 9.6))
    assert sidewalk.min() >= 0.31 and sidewalk.max() < 0.49
    style = GroundStyle(lane_width=3.0, lanes_per_side=1, sidewalk_from_m=5.0)
    assert np.all(ground_albedo(x + 3.1, np.full(30, 3.0), style=style) == 0.75)
    assert np.all(ground_albedo(x, np.full(30, 3.5), style=style) < 0.4)


def test_to_uint8_gamma():
    img = np.array([[0.0, 0.5, 1.0, 1.5]], dtype=np.float32)
    out = to_uint8(img)
    assert out.dtype == np.uint8
    assert out.tolist() == [[0, round(255 * 0.5 ** (1 / 2.2)), 255, 255]]


def test_bad_input_raises_value_error():
    T = look_along_x()
    with pytest.raises(ValueError, match="K"):
        render_intensity(np.eye(2), T, [], [], SHAPE)
    with pytest.raises(ValueError, match="T_world_cam"):
        render_intensity(K, np.eye(3), [], [], SHAPE)
    with pytest.raises(ValueError, match="box_albedo"):
        render_intensity(K, T, np.zeros((2, 7)) + 1, [0.5], SHAPE)
    with pytest.raises(ValueError, match="image_shape"):
        render_intensity(K, T, [], [], (0, 10))
    with pytest.raises(ValueError, match="brightness"):
        render_intensity(K, T, [], [], SHAPE, brightness=-1.0)


def test_shade_rays_kernel_equals_shade_hits():
    """World v2's numba shading against the numpy shade_hits it restates: sky, ground and box
    hits on rotated boxes at negative coordinates, normals tied between two axes, and rays
    landing exactly on a checker cell's edge."""
    from pcdet_ev.datasets.synthetic.camera import shade_hits
    from pcdet_ev.datasets.synthetic.shading import shade_rays

    rng = np.random.default_rng(4)
    n, m = 4000, 9
    boxes = np.column_stack(
        [
            rng.uniform(-50, 50, (m, 3)),
            rng.uniform(0.3, 6, (m, 3)),
            rng.uniform(-4, 4, m),
        ]
    )
    boxes[0, 6] = 0.0  # axis-aligned: hit points on exact cell edges below
    albedo = rng.uniform(0.1, 0.9, m)
    origins = rng.uniform(-20, 20, (n, 3))
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dist = rng.uniform(0.5, 80, n)
    hit = rng.integers(-2, m, n)
    dist[hit == -2] = np.inf
    normals = rng.normal(size=(n, 3))
    normals[: n // 4, 2] = 0.0
    normals[: n // 4, 1] = normals[: n // 4, 0]  # a tie between x and y: the first wins
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    normals[hit == -2] = 0.0
    edge = slice(n // 4, n // 4 + 200)
    hit[edge], dirs[edge], normals[edge] = 0, [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]
    cell = rng.integers(-6, 6, (200, 2)) * 0.5
    # start so that origin + dist * dir lands on the cell corner of box 0 exactly
    origins[edge, 1:] = boxes[0, 1:3] - boxes[0, 4:6] / 2 + cell
    origins[edge, 0], dist[edge] = boxes[0, 0] - boxes[0, 3] / 2 - 4.0, 4.0

    def ground(x, y):
        return 0.2 + 0.1 * np.sin(x) * np.cos(y)

    ref = shade_hits(origins, dirs, dist, hit, normals, boxes, albedo, ground)
    points = origins + np.where(np.isfinite(dist), dist, 0.0)[:, None] * dirs
    g = np.where(hit == -1, ground(points[:, 0], points[:, 1]), 0.0)
    got = shade_rays(origins, dirs, dist, hit, normals, boxes, albedo, g)
    assert {-2, -1} <= set(hit.tolist()) and np.unique(ref[hit >= 0]).size > 10
    # equal but for the last bit of the sums (a checker flip would differ by 30 %)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
