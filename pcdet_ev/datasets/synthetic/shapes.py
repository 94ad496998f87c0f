"""Actors of world v2 built of several solids, so their front differs from their back.

Each actor's label stays its full 3D box ``[length, width, height]``; the sensors see parts that
lie inside it (``MARGIN`` inside, bottoms on or above the ground): a car's low body with a cabin
set back from the hood; a van's cabin nearly to its front; a truck's cab ahead of a taller
cargo box; a bus with its roof unit at the rear; a pedestrian's two legs and feet (swinging as
it walks, toes forwards), hips, a chest leaning forwards and the head ahead of it; a cyclist's
two wheels, frame, and a rider leaning forwards. Parts are boxes ``[x, y, z, dx, dy, dz, yaw]``
in the actor's frame (x forward, z up from the ground, z the part's centre height).
"""

from __future__ import annotations

import math
from typing import Dict, Tuple

import numpy as np

__all__ = [
    "PEDESTRIAN_SWING",
    "VEHICLE_TYPES",
    "leg_swing",
    "part_boxes",
    "parts_world",
    "sample_size",
]

MARGIN = 0.05
STRIDE_M = 1.4  # one gait cycle (two steps)
# per part of a pedestrian (part_boxes' order): +1 swings with the left leg, -1 with the right
PEDESTRIAN_SWING = (1.0, -1.0, 1.0, -1.0, 0.0, 0.0, 0.0)

# mean (length, width, height), std; mixture weights for moving and for parked vehicles
VEHICLE_TYPES: Dict[str, Tuple[Tuple[float, float, float], Tuple[float, float, float]]] = {
    "car": ((4.5, 1.9, 1.55), (0.35, 0.1, 0.12)),
    "van": ((5.3, 2.05, 2.2), (0.3, 0.08, 0.15)),
    "truck": ((8.0, 2.45, 3.3), (1.0, 0.08, 0.25)),
    "bus": ((11.5, 2.55, 3.1), (0.6, 0.05, 0.1)),
}
OTHER_TYPES = {
    "pedestrian": ((0.85, 0.8, 1.75), (0.08, 0.08, 0.08)),
    "cyclist": ((1.8, 0.75, 1.75), (0.1, 0.06, 0.07)),
}


def sample_size(rng: np.random.Generator, subtype: str) -> np.ndarray:
    """(3,) [length, width, height] of a `subtype` ('car', 'van', 'truck', 'bus', 'pedestrian',
    'cyclist'), jitter clipped to +-25 %."""
    mean, std = VEHICLE_TYPES.get(subtype) or OTHER_TYPES[subtype]
    mean, std = np.array(mean), np.array(std)
    return np.clip(mean + std * rng.standard_normal(3), 0.75 * mean, 1.25 * mean)


def _box(x0, x1, y0, y1, z0, z1) -> list:
    return [0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.5 * (z0 + z1), x1 - x0, y1 - y0, z1 - z0, 0.0]


def part_boxes(subtype: str, size: np.ndarray) -> np.ndarray:
    """(P, 7) float64 static parts of a `subtype` of `size` in the actor's frame (legs of a
    pedestrian at rest; ``parts_world`` swings them)."""
    L, W, H = (float(v) for v in size)
    m = MARGIN
    x0, x1, y0, y1, top = -L / 2 + m, L / 2 - m, -W / 2 + m, W / 2 - m, H - m
    if subtype == "car":
        return np.array(
            [
                _box(x0, x1, y0, y1, 0.18, 0.58 * H),
                _box(-0.40 * L, 0.17 * L, 0.86 * y0, 0.86 * y1, 0.58 * H, top),
            ]
        )
    if subtype == "van":
        return np.array(
            [
                _box(x0, x1, y0, y1, 0.2, 0.45 * H),
                _box(x0, 0.30 * L, 0.95 * y0, 0.95 * y1, 0.45 * H, top),
            ]
        )
    if subtype == "truck":
        return np.array(
            [
                _box(0.22 * L, x1, 0.96 * y0, 0.96 * y1, 0.35, 0.82 * H),
                _box(x0, 0.20 * L, y0, y1, 0.55, top),
                _box(x0, x1, -0.35 * W, 0.35 * W, 0.3, 0.6),
            ]
        )
    if subtype == "bus":
        return np.array(
            [
                _box(x0, x1, y0, y1, 0.3, H - 0.3),
                _box(-0.42 * L, -0.12 * L, 0.7 * y0, 0.7 * y1, H - 0.3, top),
            ]
        )
    if subtype == "pedestrian":
        leg_h = 0.47 * H
        return np.array(
            [
                _box(-0.08, 0.08, 0.03, 0.19, 0.1, leg_h),  # left leg
                _box(-0.08, 0.08, -0.19, -0.03, 0.1, leg_h),  # right leg
                _box(-0.06, 0.20, 0.05, 0.17, m, 0.1),  # left foot, toes forwards
                _box(-0.06, 0.20, -0.17, -0.05, m, 0.1),  # right foot
                _box(-0.14, 0.12, -0.24, 0.24, leg_h, 0.62 * H),  # hips
                _box(-0.10, 0.18, -0.24, 0.24, 0.62 * H, 0.82 * H),  # chest, leaning forwards
                _box(0.0, 0.22, -0.09, 0.09, 0.84 * H, top),  # head, forwards of the chest
            ]
        )
    if subtype == "cyclist":
        wheel = min(0.68, 0.42 * L)
        return np.array(
            [
                _box(x1 - wheel, x1, -0.03, 0.03, m, wheel),  # front wheel
                _box(x0, x0 + wheel, -0.03, 0.03, m, wheel),  # rear wheel
                _box(x0 + 0.3 * wheel, x1 - 0.3 * wheel, -0.05, 0.05, 0.45, 0.8),  # frame
                _box(-0.28, 0.12, -0.2, 0.2, 0.95, 0.8 * H),  # rider's torso
                _box(0.05, 0.25, -0.1, 0.1, 0.8 * H, top),  # head, forwards
            ]
        )
    raise ValueError(
        f"subtype: expected one of car, van, truck, bus, pedestrian, cyclist, got {subtype!r}"
    )


def leg_swing(length, walked_m):
    """A walker's leg offset along its heading (m): +-0.3 of the leg's free travel inside a
    box of `length`, one cycle per STRIDE_M walked; arrays broadcast."""
    return 0.3 * (0.5 * length - MARGIN - 0.08) * np.sin(2.0 * np.pi * walked_m / STRIDE_M)


def parts_world(
    parts: np.ndarray,
    pose: np.ndarray,
    walked_m: float = 0.0,
    legs: bool = False,
    length: float = 0.85,
) -> np.ndarray:
    """Parts (P, 7) in the actor frame -> world boxes (P, 7) for pose (x, y, heading); a
    pedestrian's legs and feet swing (PEDESTRIAN_SWING) with the distance walked."""
    p = np.array(parts, dtype=np.float64, copy=True)
    if legs and p.shape[0] == len(PEDESTRIAN_SWING):
        swing = float(leg_swing(np.float64(length), np.float64(walked_m)))
        p[:, 0] += np.array(PEDESTRIAN_SWING) * swing
    x, y, h = float(pose[0]), float(pose[1]), float(pose[2])
    c, s = math.cos(h), math.sin(h)
    out = p.copy()
    out[:, 0] = x + c * p[:, 0] - s * p[:, 1]
    out[:, 1] = y + s * p[:, 0] + c * p[:, 1]
    out[:, 6] = (p[:, 6] + h + math.pi) % (2.0 * math.pi) - math.pi
    return out
