"""World v2's camera and event camera: a tiled ray-cast renderer and a causal, motion-adaptive
ESIM.

Rendering: the image is cut into square tiles; a box is cast against a tile's rays only when
its bounding sphere meets the tile's cone of rays, so a render costs what the visible boxes
cost, and any set of tiles can be rendered alone. The result equals a full ``cast_rays`` over
all boxes (the culling is conservative and keeps box order, so ties resolve the same).

Events: each 10 ms slot [tau, tau + 10 ms) of an interval (the label times' grid) is cut into
equal steps per tile (a divisor of ``max_steps_per_slot``), the fewest for which the tile's
largest image motion over the slot (ground points, building corners and the actors' part
corners, projected with the camera at both ends; an actor's motion covers all the tiles of its
image footprint) is at most ``max_step_px`` per step, up to ``max_steps_per_slot``. Each tile
is rendered at its own steps and every pixel emits the ESIM events since its own previous sample
(``esim.PixelEventSimulator``), so a pixel sees at most ``max_step_px`` of motion between
samples. The steps of a slot depend only on the scene within the slot, and every slot ends
with all tiles rendered at the slot's end: the events before a label time t depend on the
scene up to t only (causal; a test changes the scene after t).

Noise, drawn per slot from its own generator: background activity (each pixel a Poisson
process of ``background_rate_hz``, random polarity) and hot pixels (a fixed random set of
``hot_pixel_fraction`` of the pixels firing at ``hot_pixel_rate_hz``, random polarity).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

from .esim import PixelEventSimulator
from .raycast import cast_groups_kernel
from .shading import shade_rays

__all__ = ["EventCameraConfig", "TiledRenderer", "EventCamera", "SLOT_US", "slot_steps"]

SLOT_US = 10_000


@dataclass(frozen=True)
class EventCameraConfig:
    """Event camera settings (times us, rates Hz)."""

    tile_px: int = 32
    max_step_px: float = 1.0
    max_steps_per_slot: int = 80  # divides SLOT_US (80: 125 us steps for the fastest tiles)
    contrast: float = 0.25
    contrast_sigma: float = 0.03
    refractory_us: int = 500
    background_rate_hz: float = 0.1
    hot_pixel_fraction: float = 2e-4
    hot_pixel_rate_hz: float = 20.0

    def __post_init__(self) -> None:
        m = self.max_steps_per_slot
        if m < 1 or SLOT_US % m:
            raise ValueError(
                f"EventCameraConfig.max_steps_per_slot: expected a divisor of {SLOT_US}, got {m}"
            )
        if self.tile_px < 4:
            raise ValueError(f"EventCameraConfig.tile_px: expected >= 4, got {self.tile_px}")


def slot_steps(motion: np.ndarray, max_step_px: float, max_steps: int) -> np.ndarray:
    """(T,) int64 steps per tile for its motion over a slot (T,) px: the fewest divisors of
    `max_steps` (so every tile's samples fall on the slot's max_steps sub-times) that keep the
    motion per step <= max_step_px, else max_steps."""
    divisors = np.array([d for d in range(1, max_steps + 1) if max_steps % d == 0], np.int64)
    need = np.maximum(np.asarray(motion, np.float64) / max_step_px, 1.0)
    return divisors[np.minimum(np.searchsorted(divisors, need - 1e-9), len(divisors) - 1)]


class TiledRenderer:
    """Renders linear intensity (brightness * radiance, clipped to [0, 1]) of any tiles.

    K (3, 3) intrinsics; image_shape (H, W); ``scene`` gives raycast_boxes_world(t) and the
    camera pose through world_from_cam(t) (4, 4) (OpenCV axes); ``ground(x, y)`` the ground
    albedo."""

    def __init__(
        self,
        K: np.ndarray,
        image_shape: Tuple[int, int],
        tile_px: int,
        world_from_cam,
        boxes_at,
        ground,
        brightness: float = 1.0,
        max_range: float = 300.0,
    ) -> None:
        self.K = np.asarray(K, np.float64)
        self.h, self.w = int(image_shape[0]), int(image_shape[1])
        self.tile = int(tile_px)
        self.world_from_cam, self.boxes_at, self.ground = world_from_cam, boxes_at, ground
        self.brightness, self.max_range = float(brightness), float(max_range)
        cols, rows = np.meshgrid(np.arange(self.w) + 0.5, np.arange(self.h) + 0.5)
        pix = np.stack([cols.ravel(), rows.ravel(), np.ones(self.h * self.w)], axis=1)
        dirs = pix @ np.linalg.inv(self.K).T
        self.dirs_cam = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        self.tiles_y = -(-self.h // self.tile)
        self.tiles_x = -(-self.w // self.tile)
        tile_of = (rows.ravel().astype(np.int64) // self.tile) * self.tiles_x + (
            cols.ravel().astype(np.int64) // self.tile
        )
        self.tile_of_pixel = tile_of
        order = np.argsort(tile_of, kind="stable")
        bounds = np.searchsorted(tile_of[order], np.arange(self.n_tiles + 1))
        self.tile_pixels = [order[bounds[i] : bounds[i + 1]] for i in range(self.n_tiles)]
        axes, half = [], []
        for px in self.tile_pixels:
            d = self.dirs_cam[px]
            a = d.mean(axis=0)
            a /= np.linalg.norm(a)
            axes.append(a)
            half.append(float(np.arccos(np.clip(d @ a, -1.0, 1.0)).max()) + 1e-6)
        self.tile_axis_cam = np.array(axes)
        self.tile_half_angle = np.array(half)

    @property
    def n_tiles(self) -> int:
        return self.tiles_x * self.tiles_y

    def render(self, t: float, tiles: Optional[np.ndarray] = None) -> Tuple[np.ndarray, np.ndarray]:
        """(values (K,) float64, pixels (K,) int64 flat indices) of the given tiles (all if
        None) at time t (s), pixels grouped by tile in the given tile order."""
        tiles = np.arange(self.n_tiles) if tiles is None else np.asarray(tiles, np.int64)
        T = self.world_from_cam(t)
        rot, origin = T[:3, :3], T[:3, 3]
        boxes, albedo = self.boxes_at(t)
        boxes = np.ascontiguousarray(boxes, np.float64).reshape(-1, 7)
        visible = self._visible(boxes, rot, origin, tiles)
        pixels = [self.tile_pixels[i] for i in tiles]
        pix = np.concatenate(pixels) if pixels else np.zeros(0, np.int64)
        dirs = np.ascontiguousarray(self.dirs_cam[pix] @ rot.T)
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        origins = np.ascontiguousarray(np.broadcast_to(origin, dirs.shape))
        ray_bounds = np.concatenate([[0], np.cumsum([px.shape[0] for px in pixels])])
        tile_of_cand, cand = np.nonzero(visible)  # row-major: each tile's boxes ascending
        cand_bounds = np.searchsorted(tile_of_cand, np.arange(len(pixels) + 1))
        dist, hit, normals = cast_groups_kernel(
            origins,
            dirs,
            boxes,
            ray_bounds.astype(np.int64),
            cand_bounds.astype(np.int64),
            cand.astype(np.int64),
            True,
            0.0,
            self.max_range,
        )
        on_ground = hit == -1
        ground = np.zeros(pix.shape[0])
        g = origins[on_ground] + dist[on_ground, None] * dirs[on_ground]
        ground[on_ground] = self.ground(g[:, 0], g[:, 1])
        radiance = shade_rays(origins, dirs, dist, hit, normals, boxes, albedo, ground)
        return np.clip(self.brightness * radiance, 0.0, 1.0), pix

    def image(self, t: float) -> np.ndarray:
        """(H, W) float32 linear intensity of the whole image at t."""
        values, pix = self.render(t)
        out = np.empty(self.h * self.w, np.float32)
        out[pix] = values
        return out.reshape(self.h, self.w)

    def _visible(self, boxes, rot, origin, tiles) -> np.ndarray:
        """(T, M) bool: box m's bounding sphere meets tile t's cone of rays."""
        if boxes.shape[0] == 0:
            return np.zeros((len(tiles), 0), bool)
        centre = boxes[:, :3] - origin
        radius = 0.5 * np.linalg.norm(boxes[:, 3:6], axis=1) + 1e-6
        dist = np.linalg.norm(centre, axis=1)
        axes = self.tile_axis_cam[tiles] @ rot.T  # world
        cos = (axes @ centre.T) / np.maximum(dist, 1e-9)
        angle = np.arccos(np.clip(cos, -1.0, 1.0))
        spread = np.arcsin(np.clip(radius / np.maximum(dist, 1e-9), 0.0, 1.0))
        inside = dist <= radius
        return inside[None, :] | (angle <= self.tile_half_angle[tiles, None] + spread[None, :])


class EventCamera:
    """Events of a renderer's scene, slot by slot (see the module docstring).

    ``project(xyz (N, 3) world, t) -> (uv (N, 2), depth (N,))``, ``static_points()`` (S, 3)
    world points that never move, ``actor_corners(ta, tb)`` the corners of the actors near the
    camera at ta (N, 3), the same corners at tb (N, 3) and each corner's actor (N,) int64."""

    def __init__(
        self,
        renderer: TiledRenderer,
        config: EventCameraConfig,
        seed: int,
        project,
        static_points,
        actor_corners,
    ) -> None:
        self.r, self.config = renderer, config
        self.project, self.static_points, self.actor_corners = project, static_points, actor_corners
        rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0xE7E])
        self.sim = PixelEventSimulator(
            renderer.h,
            renderer.w,
            config.contrast,
            config.contrast_sigma,
            config.refractory_us,
            int(rng.integers(0, 2**31 - 1)),
        )
        n = renderer.h * renderer.w
        n_hot = int(round(config.hot_pixel_fraction * n))
        self.hot_pixels = (
            np.sort(rng.choice(n, size=n_hot, replace=False)) if n_hot else np.zeros(0, np.int64)
        )
        self._noise_rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x0A1])
        self.last_image: Optional[np.ndarray] = None

    def reset(self, t_us: int) -> np.ndarray:
        """Starts at t_us with a full render; returns that (H, W) float32 image."""
        image = self.r.image(t_us * 1e-6)
        self.sim.reset(image, t_us)
        self.last_image = image
        return image

    def tile_motion(self, ta: float, tb: float) -> np.ndarray:
        """(n_tiles,) float64 largest image motion (px) of a tile's content over [ta, tb] s."""
        r = self.r
        motion = np.zeros(r.n_tiles)
        static = self.static_points(ta)
        uv_a, d_a = self.project(static, ta)
        uv_b, d_b = self.project(static, tb)
        ok = (d_a > 0.3) & (d_b > 0.3)
        ok &= (uv_a[:, 0] >= 0) & (uv_a[:, 0] < r.w) & (uv_a[:, 1] >= 0) & (uv_a[:, 1] < r.h)
        if np.any(ok):
            disp = np.linalg.norm(uv_b[ok] - uv_a[ok], axis=1)
            tile = self._tile_of_uv(uv_a[ok])
            np.maximum.at(motion, tile, disp)
            # the ground's motion is smooth: a tile without samples takes its neighbours'
            grid = motion.reshape(r.tiles_y, r.tiles_x)
            pad = np.pad(grid, 1, mode="edge")
            dil = np.max(
                np.stack(
                    [
                        pad[dy : dy + r.tiles_y, dx : dx + r.tiles_x]
                        for dy in range(3)
                        for dx in range(3)
                    ]
                ),
                axis=0,
            )
            motion = dil.reshape(-1)
        pa, pb, group = self.actor_corners(ta, tb)
        ua, da = self.project(pa, ta)
        ub, db = self.project(pb, tb)
        good = (da > 0.3) & (db > 0.3)
        ua, ub, group = ua[good], ub[good], group[good]
        if group.size:
            # per actor: its largest corner motion over its footprint at both ends
            ids = np.unique(group)
            order = np.argsort(group, kind="stable")
            ua, ub = ua[order], ub[order]
            starts = np.searchsorted(group[order], ids)
            disp = np.maximum.reduceat(np.linalg.norm(ub - ua, axis=1), starts)
            lo_uv = np.minimum(np.minimum.reduceat(ua, starts), np.minimum.reduceat(ub, starts))
            hi_uv = np.maximum(np.maximum.reduceat(ua, starts), np.maximum.reduceat(ub, starts))
            size = np.array([r.w, r.h])
            seen = np.all(hi_uv >= 0, axis=1) & np.all(lo_uv < size, axis=1)
            lo = np.floor(np.clip(lo_uv, 0, size - 1) / r.tile).astype(int)
            hi = np.floor(np.clip(hi_uv, 0, size - 1) / r.tile).astype(int)
            grid = motion.reshape(r.tiles_y, r.tiles_x)
            for g in np.flatnonzero(seen):
                sub = grid[lo[g, 1] : hi[g, 1] + 1, lo[g, 0] : hi[g, 0] + 1]
                np.maximum(sub, disp[g], out=sub)
        return motion

    def _tile_of_uv(self, uv: np.ndarray) -> np.ndarray:
        r = self.r
        tx = np.clip(np.floor(uv[:, 0] / r.tile), 0, r.tiles_x - 1).astype(np.int64)
        ty = np.clip(np.floor(uv[:, 1] / r.tile), 0, r.tiles_y - 1).astype(np.int64)
        return ty * r.tiles_x + tx

    def slot(self, tau_us: int) -> Tuple[Tuple[np.ndarray, ...], float, int]:
        """Events of (tau, tau + SLOT_US] -> ((x, y, t, p) sorted by t, the largest motion per
        step (px) of any tile, the number of tile renders)."""
        cfg = self.config
        ta, tb = tau_us * 1e-6, (tau_us + SLOT_US) * 1e-6
        motion = self.tile_motion(ta, tb)
        m = cfg.max_steps_per_slot
        steps = slot_steps(motion, cfg.max_step_px, m)
        worst = float(np.max(motion / steps))
        parts: List[Tuple[np.ndarray, ...]] = []
        renders = 0
        for q in range(1, m + 1):
            stride = m // steps  # a tile with s steps renders at q = stride, 2 stride, ...
            tiles = np.flatnonzero(q % stride == 0)
            if not tiles.size:
                continue
            t_us = tau_us + q * SLOT_US // m
            values, pix = self.r.render(t_us * 1e-6, tiles)
            renders += tiles.size
            parts.append(self.sim.step(values, pix, t_us))
            if q == m:
                img = np.empty(self.r.h * self.r.w, np.float32)
                img[pix] = values
                self.last_image = img.reshape(self.r.h, self.r.w)
        parts.append(self._noise(tau_us))
        x, y, t, p = (np.concatenate([e[i] for e in parts]) for i in range(4))
        order = np.argsort(t, kind="stable")
        return (x[order], y[order], t[order], p[order]), worst, renders

    def _noise(self, tau_us: int) -> Tuple[np.ndarray, ...]:
        """Background activity and hot-pixel events in (tau, tau + SLOT_US]."""
        cfg, rng = self.config, self._noise_rng
        n = self.r.h * self.r.w
        k_ba = int(rng.poisson(cfg.background_rate_hz * n * SLOT_US * 1e-6))
        pix_ba = rng.integers(0, n, k_ba)
        counts = rng.poisson(cfg.hot_pixel_rate_hz * SLOT_US * 1e-6, self.hot_pixels.shape[0])
        pix_hot = np.repeat(self.hot_pixels, counts)
        pix = np.concatenate([pix_ba, pix_hot]).astype(np.int64)
        t = tau_us + rng.integers(1, SLOT_US + 1, pix.shape[0])
        p = np.where(rng.random(pix.shape[0]) < 0.5, 1, -1).astype(np.int8)
        w = self.r.w
        return (pix % w).astype(np.uint16), (pix // w).astype(np.uint16), t.astype(np.int64), p
