"""Physically plausible agent motion: CTRA within 10 ms steps, driver-like controls between.

Each agent follows a plan of segments that start at random moments (cruise, brake, hard brake,
lane change, evasive swerve, turn, pedestrian stop / start). A controller turns the plan into a
longitudinal acceleration ``a`` and a yaw rate ``w`` per control step (``dt`` = 10 ms), with
jerk and yaw-acceleration limits, the class speed range, a lateral-acceleration limit
``|v w| <= a_lat_max`` and, for wheeled agents, a minimum turning radius ``|w| <= v / r_min``.
Within a step ``a`` and ``w`` are constant and the state is the exact CTRA solution
(``v(s) = v_k + a s``, ``psi(s) = psi_k + w s``, position the integral of the velocity, taken
with 3-point Gauss-Legendre quadrature, exact to ~1e-12 m at these step lengths). Sampling and
stepping use the same formula, so the trajectory is continuous with a continuous velocity and
can be sampled at any time. Everything is deterministic given the numpy Generator.

Jerk: building up acceleration or braking is limited to ``jerk_max`` (``jerk_emergency`` in
emergency segments); releasing it may use ``jerk_emergency``, and the controller eases off
before the speed range's ends, so reaching a stop or the top speed does not jump the
acceleration (the last 10 ms step into the bound can change it by up to ~2 jerk_emergency dt).
Agents ignore each other (no car following): overlaps during motion are possible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

CONTROL_DT = 0.01
_GL_NODES = np.array([-math.sqrt(0.6), 0.0, math.sqrt(0.6)])
_GL_WEIGHTS = np.array([5.0, 8.0, 5.0]) / 9.0


@dataclass(frozen=True)
class MotionLimits:
    """Per-class limits: speeds m/s, accelerations m/s^2, jerk m/s^3, yaw rate rad/s."""

    v_min: float
    v_max: float
    a_max: float  # comfortable acceleration
    b_max: float  # normal braking deceleration (positive number)
    b_emergency: float  # hard-braking deceleration
    a_lat_max: float
    yaw_rate_max: float
    jerk_max: float
    jerk_emergency: float
    yaw_accel_max: float
    r_min: float  # minimum turning radius, 0 for agents that turn on the spot


CLASS_LIMITS = {
    "Vehicle": MotionLimits(0.0, 20.0, 2.5, 3.0, 8.0, 4.0, 0.8, 4.0, 25.0, 1.5, 5.0),
    "Pedestrian": MotionLimits(0.0, 2.0, 1.0, 1.5, 3.0, 2.0, 1.5, 5.0, 10.0, 4.0, 0.0),
    "Cyclist": MotionLimits(2.0, 8.0, 1.5, 2.5, 5.0, 3.0, 0.8, 4.0, 20.0, 2.0, 3.0),
    "Ego": MotionLimits(0.0, 15.0, 2.0, 2.5, 6.0, 2.0, 0.2, 2.0, 15.0, 0.3, 6.0),
}


@dataclass(frozen=True)
class Trajectory:
    """Sampled CTRA trajectory: state (K + 1,) at ``t0 + k dt``; ``accel``, ``yaw_rate`` (K + 1,)
    are the controls held on ``[t_k, t_k+1)`` (the last one extends the final step).

    Times outside ``[t0, t0 + K dt]`` are clamped to that span.
    """

    t0: float
    dt: float
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    yaw_rate: np.ndarray

    @property
    def t_end(self) -> float:
        return self.t0 + (self.x.shape[0] - 1) * self.dt

    @classmethod
    def static(cls, x: float, y: float, heading: float, duration_s: float) -> Trajectory:
        """A parked agent: constant pose, zero speed over [0, duration_s]."""
        k = max(1, int(math.ceil(duration_s / CONTROL_DT)))
        full = np.full(k + 1, 1.0)
        zeros = np.zeros(k + 1)
        return cls(0.0, CONTROL_DT, x * full, y * full, heading * full, zeros, zeros, zeros.copy())

    def _locate(self, t) -> Tuple[np.ndarray, np.ndarray]:
        t = np.clip(np.asarray(t, dtype=np.float64), self.t0, self.t_end)
        k = np.clip(np.floor((t - self.t0) / self.dt).astype(np.int64), 0, self.x.shape[0] - 2)
        return k, t - (self.t0 + k * self.dt)

    def state_at(self, t) -> np.ndarray:
        """t scalar or (T,) float -> (..., 6) float64 [x, y, heading, speed, accel, yaw_rate]."""
        k, tau = self._locate(t)
        x, y = _ctra_advance(
            self.x[k], self.y[k], self.heading[k], self.speed[k], self.accel[k],
            self.yaw_rate[k], tau,
        )  # fmt: skip
        heading = self.heading[k] + self.yaw_rate[k] * tau
        speed = np.maximum(self.speed[k] + self.accel[k] * tau, 0.0)
        return np.stack([x, y, heading, speed, self.accel[k], self.yaw_rate[k]], axis=-1)

    def velocity_at(self, t) -> np.ndarray:
        """t scalar or (T,) -> (..., 2) float64 world velocity [vx, vy] in m/s."""
        s = self.state_at(t)
        return np.stack([s[..., 3] * np.cos(s[..., 2]), s[..., 3] * np.sin(s[..., 2])], axis=-1)

    def pose_at(self, t: float) -> np.ndarray:
        """(4, 4) float64 world_from_body at time t (body origin on the ground, x forward)."""
        s = self.state_at(float(t))
        c, si = math.cos(s[2]), math.sin(s[2])
        pose = np.eye(4)
        pose[:2, :2] = [[c, -si], [si, c]]
        pose[0, 3] = s[0]
        pose[1, 3] = s[1]
        return pose


def _ctra_advance(x, y, psi, v, a, w, tau):
    """Position after tau seconds with constant a, w (arrays broadcast); exact quadrature."""
    tau = np.asarray(tau, dtype=np.float64)
    half = 0.5 * tau[..., None]
    s = half * (1.0 + _GL_NODES)
    vel = np.asarray(v)[..., None] + np.asarray(a)[..., None] * s
    ang = np.asarray(psi)[..., None] + np.asarray(w)[..., None] * s
    dx = np.sum(_GL_WEIGHTS * vel * np.cos(ang), axis=-1) * half[..., 0]
    dy = np.sum(_GL_WEIGHTS * vel * np.sin(ang), axis=-1) * half[..., 0]
    return x + dx, y + dy


def _ctra_advance_scalar(x, y, psi, v, a, w, tau):
    """Scalar twin of _ctra_advance (same quadrature, ~20x faster on Python floats)."""
    half = 0.5 * tau
    dx = dy = 0.0
    for node, weight in zip(_GL_NODES_F, _GL_WEIGHTS_F):
        s = half * (1.0 + node)
        vel = v + a * s
        dx += weight * vel * math.cos(psi + w * s)
        dy += weight * vel * math.sin(psi + w * s)
    return x + dx * half, y + dy * half


def ctra_advance(x, y, psi, v, a, w, tau):
    """Position after tau seconds with constant acceleration a and yaw rate w (arrays
    broadcast): the quadrature ``Trajectory.state_at`` uses, so a trajectory stepped with it
    samples back exactly."""
    return _ctra_advance(x, y, psi, v, a, w, tau)


_GL_NODES_F = tuple(float(n) for n in _GL_NODES)
_GL_WEIGHTS_F = tuple(float(w) for w in _GL_WEIGHTS)


@dataclass
class Segment:
    """One manoeuvre of the plan, active from t_start until the next segment starts."""

    t_start: float
    v_ref: float
    emergency: bool = False
    lane_offset: Optional[float] = None  # lateral reference (lane mode), metres left of road axis
    yaw_rate: float = 0.0  # free mode: commanded yaw rate
    steer_gain: float = 1.5


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def integrate(
    limits: MotionLimits,
    plan: list,
    x0: float,
    y0: float,
    heading0: float,
    v0: float,
    duration_s: float,
    road_heading: Optional[float] = None,
    dt: float = CONTROL_DT,
) -> Trajectory:
    """Runs the controller over [0, duration_s] for a plan sorted by t_start.

    Lane mode (``road_heading`` given): the yaw rate steers towards the segment's lane offset
    (measured to the left of the road axis through the world origin) with a look-ahead law.
    Free mode: the segment's yaw rate is commanded directly.
    """
    steps = max(1, int(math.ceil(duration_s / dt)))
    xs, ys, hs, vs = (np.empty(steps + 1) for _ in range(4))
    acc, yaw = np.zeros(steps + 1), np.zeros(steps + 1)
    x, y, psi = float(x0), float(y0), float(heading0)
    v = float(np.clip(v0, limits.v_min, limits.v_max))
    a_prev, w_prev = 0.0, 0.0
    seg_i = 0
    for k in range(steps + 1):
        t = k * dt
        while seg_i + 1 < len(plan) and plan[seg_i + 1].t_start <= t:
            seg_i += 1
        seg = plan[seg_i]
        # longitudinal: P control on speed, a small extra push so a stop is reached in finite time
        lo = -(limits.b_emergency if seg.emergency else limits.b_max)
        a_des = 1.2 * (seg.v_ref - v) - (0.3 if seg.v_ref <= limits.v_min + 1e-9 else 0.0)
        a_des = min(max(a_des, lo), limits.a_max)
        # releasing (|a| shrinking) may be quick; building up braking or throttle is gentle
        # unless the segment is an emergency
        j_ease = limits.jerk_emergency
        # ease off before the speed range's ends so a can ramp to 0 within the jerk limit
        # (ramping from a to 0 at jerk j changes the speed by a^2 / 2j)
        a_des = max(a_des, -math.sqrt(1.6 * j_ease * max(v - limits.v_min, 0.0)))
        a_des = min(a_des, math.sqrt(1.6 * j_ease * max(limits.v_max - v, 0.0)))
        easing = abs(a_des) < abs(a_prev) or a_des * a_prev < 0.0
        jerk = (j_ease if easing or seg.emergency else limits.jerk_max) * dt
        a = a_prev + min(max(a_des - a_prev, -jerk), jerk)
        # speed range: never cross it within the step (|a| only shrinks)
        a = min(max(a, (limits.v_min - v) / dt), (limits.v_max - v) / dt)
        # lateral
        if road_heading is not None and seg.lane_offset is not None:
            nrm_x, nrm_y = -math.sin(road_heading), math.cos(road_heading)
            err = seg.lane_offset - (x * nrm_x + y * nrm_y)
            look = max(6.0, 1.2 * v)
            psi_des = road_heading + math.atan2(err, look)
            w_des = seg.steer_gain * _wrap(psi_des - psi)
        else:
            w_des = seg.yaw_rate
        dw = limits.yaw_accel_max * (4.0 if seg.emergency else 1.0) * dt
        w = w_prev + min(max(w_des - w_prev, -dw), dw)
        w_lim = limits.yaw_rate_max
        v_hi = max(v, v + a * dt)  # the largest speed within the step
        if v_hi > 0:
            w_lim = min(w_lim, limits.a_lat_max / v_hi)
        if limits.r_min > 0:
            w_lim = min(w_lim, min(v, v + a * dt) / limits.r_min)
        w = min(max(w, -w_lim), w_lim)
        xs[k], ys[k], hs[k], vs[k], acc[k], yaw[k] = x, y, psi, v, a, w
        if k < steps:
            x, y = _ctra_advance_scalar(x, y, psi, v, a, w, dt)
            psi = psi + w * dt
            v = min(max(v + a * dt, limits.v_min), limits.v_max)
            a_prev, w_prev = a, w
    return Trajectory(0.0, dt, xs, ys, hs, vs, acc, yaw)


def _segment_starts(rng: np.random.Generator, duration_s: float, mean_s: float) -> list:
    starts = [0.0]
    while True:
        nxt = starts[-1] + float(np.clip(rng.exponential(mean_s), 0.4, 4.0 * mean_s))
        if nxt >= duration_s:
            return starts
        starts.append(nxt)


def sample_plan(
    rng: np.random.Generator,
    cls: str,
    duration_s: float,
    v0: float,
    lane_offset: Optional[float],
    lane_width: float = 3.5,
    critical_rate: float = 0.1,
    lanes_per_side: int = 2,
) -> list:
    """Random manoeuvre plan for one agent of class ``cls`` ('Vehicle', 'Pedestrian', 'Cyclist',
    'Ego'); ``lane_offset`` None means free mode (random yaw-rate segments). Lane offsets are
    metres to the left of the road axis, seen in the direction of travel, so the lanes of the
    agent's own direction have offsets ``-(i + 0.5) * lane_width``, i < lanes_per_side.

    ``critical_rate`` is the probability that a segment is safety-critical (hard brake, evasive
    swerve, a pedestrian stopping or stepping out).
    """
    lim = CLASS_LIMITS[cls]
    mean = {"Vehicle": 1.5, "Pedestrian": 1.2, "Cyclist": 1.5, "Ego": 3.0}[cls]
    plan = []
    cruise = float(np.clip(v0, lim.v_min, lim.v_max))
    for t in _segment_starts(rng, duration_s, mean):
        u = rng.random()
        seg = Segment(t, cruise, lane_offset=lane_offset)
        if cls == "Pedestrian":
            if u < critical_rate or u > 0.85:  # stop, or start walking again
                seg.v_ref = 0.0 if cruise > 0.3 else float(rng.uniform(1.0, 1.8))
            else:
                seg.v_ref = float(np.clip(cruise + rng.normal(0, 0.3), 0.6, lim.v_max))
            seg.yaw_rate = float(rng.normal(0.0, 0.6 if u < 0.3 else 0.15))
        elif u < critical_rate and cls != "Ego":  # the ego drives gently
            if rng.random() < 0.5:
                seg.v_ref, seg.emergency = 0.0, True  # hard braking
            elif lane_offset is not None:
                side = float(rng.choice([-1.0, 1.0]))
                seg.lane_offset = lane_offset + side * float(rng.uniform(1.0, 2.0))
                seg.steer_gain, seg.emergency = 3.0, True  # evasive swerve, then back
                plan.append(seg)
                seg = Segment(t + float(rng.uniform(0.8, 1.4)), cruise, lane_offset=lane_offset)
            else:
                seg.yaw_rate, seg.emergency = float(rng.choice([-1.0, 1.0]) * 0.6), True
        else:
            u = rng.random()
            if u < 0.45:  # change the cruise speed
                cruise = float(np.clip(cruise + rng.normal(0, 3.0), lim.v_min, lim.v_max))
            elif u < 0.6:  # slow down (traffic ahead), possibly to a stop
                cruise = float(max(lim.v_min, cruise * rng.uniform(0.0, 0.7)))
            elif u < 0.75 and lane_offset is not None and cls == "Vehicle":
                # lane change, only into another lane of the same direction (offsets < 0)
                target = lane_offset + float(rng.choice([-1.0, 1.0])) * lane_width
                if -(lanes_per_side - 0.5) * lane_width - 1e-6 <= target <= -0.5 * lane_width:
                    lane_offset = target
            elif lane_offset is None:
                seg.yaw_rate = float(rng.normal(0.0, 0.25))  # turn
            seg.v_ref = cruise
            seg.lane_offset = lane_offset
        plan.append(seg)
    plan.sort(key=lambda s: s.t_start)
    return plan


def sample_trajectory(
    rng: np.random.Generator,
    cls: str,
    x0: float,
    y0: float,
    heading0: float,
    v0: float,
    duration_s: float,
    road_heading: Optional[float] = None,
    critical_rate: float = 0.1,
    lane_width: float = 3.5,
    lanes_per_side: int = 2,
) -> Trajectory:
    """Random plan + integration for one agent; lane mode when ``road_heading`` is given, with
    the starting lateral position as the lane reference."""
    lane = None
    if road_heading is not None:
        lane = -x0 * math.sin(road_heading) + y0 * math.cos(road_heading)
    plan = sample_plan(rng, cls, duration_s, v0, lane, lane_width, critical_rate, lanes_per_side)
    return integrate(CLASS_LIMITS[cls], plan, x0, y0, heading0, v0, duration_s, road_heading)
