"""Box motion models between two frames: constant turn rate and velocity extrapolation from
associated pairs, and interpolation between them (the const-velocity and interpolation
baselines; the streaming evaluation's stale-answer rule)."""

from __future__ import annotations

from typing import Any

import numpy as np

from .association import wrap_angle, wrap_half_turn

__all__ = ["extrapolate_ctrv", "interpolate_boxes"]


def extrapolate_ctrv(prev_boxes: Any, cur_boxes: Any, gap: float, times: Any) -> np.ndarray:
    """Boxes (T, M, 7) at times (T,) after the current frame, from associated pairs.

    prev_boxes (M, 7), cur_boxes (M, 7) float: the same objects `gap` periods apart, both in the
    current frame. The centre moves on a circular arc at constant speed and turn rate: the
    velocity direction now is the chord direction plus half the turn over the gap (exact for
    CTRV motion, whatever the offset between heading and velocity). z moves linearly, sizes are
    the current ones, the heading turns at the same rate.
    """
    prev = np.asarray(prev_boxes, dtype=np.float64).reshape(-1, 7)
    cur = np.asarray(cur_boxes, dtype=np.float64).reshape(-1, 7)
    ts = np.asarray(times, dtype=np.float64).reshape(-1, 1)
    gap = float(gap)
    omega = wrap_half_turn(cur[:, 6] - prev[:, 6]) / gap
    chord = cur[:, 0:2] - prev[:, 0:2]
    length = np.hypot(chord[:, 0], chord[:, 1])
    half = 0.5 * omega * gap
    small = np.abs(half) < 1e-9
    arc_factor = np.where(small, 1.0, half / np.where(small, 1.0, np.sin(half)))
    speed = length / gap * arc_factor
    phi = np.arctan2(chord[:, 1], chord[:, 0]) + half
    out = np.broadcast_to(cur, (len(ts),) + cur.shape).copy()
    turning = np.abs(omega) >= 1e-9
    safe_omega = np.where(turning, omega, 1.0)
    angle = phi + omega * ts
    dx_turn = speed / safe_omega * (np.sin(angle) - np.sin(phi))
    dy_turn = speed / safe_omega * (np.cos(phi) - np.cos(angle))
    dx_line = speed * ts * np.cos(phi)
    dy_line = speed * ts * np.sin(phi)
    out[:, :, 0] += np.where(turning, dx_turn, dx_line)
    out[:, :, 1] += np.where(turning, dy_turn, dy_line)
    out[:, :, 2] += (cur[:, 2] - prev[:, 2]) / gap * ts
    out[:, :, 6] = wrap_angle(cur[:, 6] + omega * ts)
    return out


def interpolate_boxes(boxes0: Any, boxes1: Any, fractions: Any) -> np.ndarray:
    """Boxes (T, M, 7) between associated boxes0 (M, 7) and boxes1 (M, 7) at fractions (T,).

    Centre and size linear, heading by SLERP on the unit circle (the shorter arc, with a change
    taken modulo pi, so a heading flip between the two frames is not a half turn).
    """
    b0 = np.asarray(boxes0, dtype=np.float64).reshape(-1, 7)
    b1 = np.asarray(boxes1, dtype=np.float64).reshape(-1, 7)
    s = np.asarray(fractions, dtype=np.float64).reshape(-1, 1, 1)
    out = b0[None] + s * (b1 - b0)[None]
    turn = wrap_half_turn(b1[:, 6] - b0[:, 6])
    out[:, :, 6] = wrap_angle(b0[None, :, 6] + s[:, :, 0] * turn[None])
    return out
