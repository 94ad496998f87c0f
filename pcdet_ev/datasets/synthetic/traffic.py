"""World v2's traffic: every agent driven along its route at once, each seeing the others.

One 10 ms step (``CONTROL_DT``) for all agents, from a warm-up before t = 0 (so queues have
formed at red lights) to the end of the sequence:
- longitudinal (vehicles, cyclists, the ego): the Intelligent Driver Model towards a desired
  speed, behind the nearest agent in a corridor ahead (its own width plus the other's), with a
  standing leader at the stop line when the signal is red (or yellow and it can still stop),
  and the speed a curve allows (lateral acceleration <= a_lat). Drivers differ: start-up
  acceleration 1.5-3 m/s^2, comfortable braking 2-4 m/s^2; a rare emergency brakes at 6-8 m/s^2
  for about a second. Jerk is limited (building up 6 m/s^3, releasing 20 m/s^3).
- pedestrians: walk at 1.0-1.6 m/s (5-10 % run at 2.5-4 m/s), start and stop at up to 1.4
  m/s^2, wait at the kerb for their signal, and some wait behind a parked van or truck and
  then step out across the street (births from occlusion).
- lateral: pure pursuit of the route (look-ahead growing with speed) with a yaw-acceleration
  limit, so a lane-following turn ramps its yaw rate over about a second.
Within a step the controls are constant and the state advances with the exact CTRA formula of
``kinematics`` (``ctra_advance``), so the recorded ``Trajectory`` samples back exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np

from .city import CityMap
from .kinematics import CONTROL_DT, Trajectory, ctra_advance
from .routes import STEP_M, Route

__all__ = ["AgentSpec", "simulate_traffic"]

B_HARD = 8.0


@dataclass
class AgentSpec:
    """One moving agent: class `kind` ('Vehicle', 'Cyclist', 'Pedestrian', 'Ego'), size (3,)
    [length, width, height], route (it starts at the route's first point, at the start of the
    warm-up), desired speed and driver parameters; ``go_time`` (pedestrians) when it
    starts walking; ``brakes`` [(t_start, duration, deceleration)] emergency stops."""

    kind: str
    size: np.ndarray
    route: Route
    v_des: float
    v0: float = 0.0
    a_max: float = 2.0
    b_comf: float = 3.0
    headway_s: float = 1.4
    gap_m: float = 2.0
    a_lat: float = 2.5
    go_time: float = -math.inf
    frozen_until: float = -math.inf  # held in place (at v0) until then: the ego in the warm-up
    brakes: List[Tuple[float, float, float]] = field(default_factory=list)

    @property
    def walker(self) -> bool:
        return self.kind == "Pedestrian"


def _clamp(v: float, lo: float, hi: float) -> float:
    return float(min(max(v, lo), hi))


def _wrap(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class _State:
    def __init__(self, agents: List[AgentSpec]) -> None:
        n = len(agents)
        self.x, self.y, self.psi = np.zeros(n), np.zeros(n), np.zeros(n)
        self.v = np.array([a.v0 for a in agents], np.float64)
        self.a = np.zeros(n)
        self.w = np.zeros(n)
        self.idx = np.zeros(n, np.int64)
        for k, ag in enumerate(agents):
            r = ag.route
            i = int(np.clip(np.searchsorted(r.s, 0.0), 0, len(r.s) - 2))
            self.idx[k] = i
            p = r.points[i]
            self.x[k], self.y[k] = p
            self.psi[k] = r.heading_at(r.s[i] + 1e-3)
        self.passed = [set() for _ in agents]  # stop points already crossed


def _progress(route: Route, idx: int, p: np.ndarray) -> int:
    """Index of the route sample nearest p, searched forward from idx (no going back)."""
    hi = min(idx + 12, len(route.s))
    seg = route.points[idx:hi]
    d = seg - p
    return idx + int(np.argmin(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]))


def simulate_traffic(
    city: CityMap,
    agents: List[AgentSpec],
    obstacles: np.ndarray,
    duration_s: float,
    warmup_s: float = 6.0,
) -> List[Trajectory]:
    """Trajectories over [0, duration_s] (t = 0 after `warmup_s` of simulation) of `agents`;
    obstacles (P, 7) are parked boxes the corridors also see."""
    n = len(agents)
    steps_warm = int(round(warmup_s / CONTROL_DT))
    steps = int(math.ceil(duration_s / CONTROL_DT))
    st = _State(agents)
    lengths = np.array([a.size[0] for a in agents])
    widths = np.array([a.size[1] for a in agents])
    walker = np.array([a.walker for a in agents])
    frozen_until = np.array([a.frozen_until for a in agents], np.float64)
    curv = [a.route.curvature() for a in agents]
    rec = np.zeros((steps + 1, n, 6))
    obs = np.asarray(obstacles, np.float64).reshape(-1, 7)
    for step in range(-steps_warm, steps + 1):
        t = step * CONTROL_DT
        a_cmd, w_cmd = _controls(city, agents, st, t, lengths, widths, walker, curv, obs)
        if step >= 0:
            rec[step] = np.stack([st.x, st.y, st.psi, st.v, a_cmd, w_cmd], axis=1)
        frozen = frozen_until > t
        a_cmd[frozen] = 0.0
        w_cmd[frozen] = 0.0
        x1, y1 = ctra_advance(st.x, st.y, st.psi, st.v, a_cmd, w_cmd, CONTROL_DT)
        x1, y1 = np.where(frozen, st.x, x1), np.where(frozen, st.y, y1)
        st.x, st.y = x1, y1
        st.psi = st.psi + w_cmd * CONTROL_DT
        st.v = np.maximum(st.v + a_cmd * CONTROL_DT, 0.0)
        st.a, st.w = a_cmd, w_cmd
    out = []
    for k in range(n):
        r = rec[:, k]
        out.append(
            Trajectory(
                0.0,
                CONTROL_DT,
                r[:, 0].copy(),
                r[:, 1].copy(),
                r[:, 2].copy(),
                r[:, 3].copy(),
                r[:, 4].copy(),
                r[:, 5].copy(),
            )
        )
    return out


def _controls(city, agents, st, t, lengths, widths, walker, curv, obs):
    n = len(agents)
    pos = np.stack([st.x, st.y], axis=1)
    c, s = np.cos(st.psi), np.sin(st.psi)
    a_out = np.zeros(n)
    w_out = np.zeros(n)
    # others as seen by everyone: moving agents, then parked obstacles (speed 0)
    o_pos = np.concatenate([pos, obs[:, :2]])
    o_len = np.concatenate([lengths, obs[:, 3]])
    o_wid = np.concatenate([widths, obs[:, 4]])
    o_vx = np.concatenate([st.v * c, np.zeros(len(obs))])
    o_vy = np.concatenate([st.v * s, np.zeros(len(obs))])
    lead_gap, lead_dv = _leaders(
        pos, c, s, st.v, lengths, widths, walker, o_pos, o_len, o_wid, o_vx, o_vy
    )
    for k, ag in enumerate(agents):
        route = ag.route
        st.idx[k] = _progress(route, int(st.idx[k]), pos[k])
        s_here = float(route.s[st.idx[k]])
        v = float(st.v[k])
        if ag.walker:
            a_cmd, look = _walker_accel(city, ag, st, k, s_here, v, t), 1.5
        else:
            gap = None if not np.isfinite(lead_gap[k]) else float(lead_gap[k])
            a_cmd, look = _driver_accel(
                city, ag, st, k, s_here, v, t, gap, float(lead_dv[k]), curv[k]
            )
        # jerk: build-up gentle, release quick; never below a stop within the step
        a_prev = float(st.a[k])
        up = 20.0 if abs(a_cmd) < abs(a_prev) or a_cmd * a_prev < 0 else 6.0
        if ag.brakes and any(t0 <= t < t0 + d for t0, d, _ in ag.brakes):
            up = 30.0
        if ag.walker:
            up = 10.0
        a_cmd = a_prev + _clamp(a_cmd - a_prev, -up * CONTROL_DT, up * CONTROL_DT)
        a_cmd = max(a_cmd, -v / CONTROL_DT)
        a_out[k] = a_cmd
        # lateral: pure pursuit
        # route samples are STEP_M apart: the look-ahead point by index
        target = route.points[min(int(st.idx[k]) + int(look / STEP_M), len(route.s) - 1)]
        alpha = _wrap(math.atan2(target[1] - pos[k, 1], target[0] - pos[k, 0]) - st.psi[k])
        if ag.walker:
            w_des, w_acc, w_max = 3.0 * alpha, 6.0, 3.0
        else:
            w_des = 2.0 * math.sin(alpha) / look * max(v, 0.0)
            w_acc, w_max = 0.8, min(0.9, ag.a_lat / max(v, 0.5))
        w_prev = float(st.w[k])
        w = w_prev + _clamp(w_des - w_prev, -w_acc * CONTROL_DT, w_acc * CONTROL_DT)
        w_out[k] = _clamp(w, -w_max, w_max)
    return a_out, w_out


def _signal_gap(
    city: CityMap, ag: AgentSpec, st: _State, k: int, s_front: float, v: float, t: float
) -> Optional[float]:
    """Distance to the stop line this agent must stop at now, or None."""
    for stop in ag.route.stops:
        key = (stop.i, stop.j, round(stop.s, 2))
        if key in st.passed[k]:
            continue
        d = stop.s - s_front
        if d < -0.5:
            st.passed[k].add(key)
            continue
        if d > 80.0:
            return None
        light = city.signal(stop.i, stop.j, stop.axis, t)
        if light == "green":
            return None
        if light == "yellow" and d < v * v / (2.0 * ag.b_comf) + 1.0:
            return None  # too late to stop comfortably: go
        return max(d, 0.01)
    return None


def _idm(v: float, v_des: float, ag: AgentSpec, gap: Optional[float], dv: float) -> float:
    free = 1.0 - (v / max(v_des, 0.1)) ** 4 if v_des > 0.05 else -1.0
    if gap is None:
        return ag.a_max * free
    s_star = ag.gap_m + max(
        0.0, v * ag.headway_s + v * dv / (2.0 * math.sqrt(ag.a_max * ag.b_comf))
    )
    return ag.a_max * (free - (s_star / max(gap, 0.1)) ** 2)


def _leaders(pos, c, s, v, lengths, widths, walker, o_pos, o_len, o_wid, o_vx, o_vy):
    """Per agent (N,): the gap to the nearest agent or parked box in the corridor ahead (inf
    when none, and for walkers) and the closing speed to it."""
    rel_x = o_pos[None, :, 0] - pos[:, None, 0]
    rel_y = o_pos[None, :, 1] - pos[:, None, 1]
    fx = rel_x * c[:, None] + rel_y * s[:, None]
    fy = -rel_x * s[:, None] + rel_y * c[:, None]
    mask = (fx > 0) & (fx < 80.0) & (np.abs(fy) < 0.5 * (widths[:, None] + o_wid[None]) + 0.3)
    n = pos.shape[0]
    mask[np.arange(n), np.arange(n)] = False
    mask[walker] = False
    g = np.where(mask, fx - 0.5 * lengths[:, None] - 0.5 * o_len[None], np.inf)
    j = np.argmin(g, axis=1)
    gap = g[np.arange(n), j]
    v_lead = o_vx[j] * c + o_vy[j] * s
    return gap, v - np.maximum(v_lead, 0.0)


def _driver_accel(city, ag, st, k, s_here, v, t, gap, dv, curv):
    half = 0.5 * ag.size[0]
    stop = _signal_gap(city, ag, st, k, s_here + half, v, t)
    if stop is not None and (gap is None or stop < gap):
        gap, dv = stop, v
    # the speed the curves ahead allow
    idx = int(st.idx[k])
    look_m = v * v / (2.0 * ag.b_comf) + 15.0
    hi = int(np.searchsorted(ag.route.s, s_here + look_m))
    v_des = ag.v_des
    a_curve = math.inf
    if hi > idx + 1:
        kap = curv[idx:hi]
        j = int(np.argmax(kap))
        if kap[j] > 1e-3:
            v_c = math.sqrt(ag.a_lat / kap[j])
            d = max(float(ag.route.s[idx + j] - s_here), 1.0)
            if v > v_c:
                a_curve = (v_c * v_c - v * v) / (2.0 * d)
            if d < 2.0:
                v_des = min(v_des, v_c)
    a = min(_idm(v, v_des, ag, gap, dv), a_curve)
    for t0, dur, decel in ag.brakes:
        if t0 <= t < t0 + dur:
            a = -decel
    return _clamp(a, -B_HARD, ag.a_max), _clamp(1.0 * v + 3.0, 4.0, 14.0)


def _walker_accel(city, ag, st, k, s_here, v, t) -> float:
    a_lim = 1.4
    if t < ag.go_time:
        v_des = 0.0
    else:
        v_des = ag.v_des
    stop = _signal_gap(city, ag, st, k, s_here, v, t)
    if stop is not None and stop < 6.0:
        v_des = 0.0
        if v > 0.05:
            return _clamp(-v * v / (2.0 * max(stop, 0.05)), -3.0, 0.0)
    if s_here >= ag.route.length - 1.0:
        v_des = 0.0
    return _clamp((v_des - v) * 2.0, -a_lim, a_lim)
