"""ESIM event simulator: log-intensity frames -> events (x, y, t, p), esim.cpp semantics.

The model of uzh-rpg/rpg_vid2e ``esim_py/src/esim.cpp`` (REFERENCE_NOTES section 3), per pixel:
a reference level ``ref`` (the first log frame after ``reset``), the previous log frame I0 and the
time of the last emitted event. For a new frame (I1, t1) every pixel with |I1 - I0| > 1e-6 takes
pol = +1 if I1 >= I0 else -1 and its threshold C = Cpos or Cneg, then repeats
``cross = ref + pol * C`` while cross lies in (I0, I1] (pol > 0) or [I1, I0) (pol < 0): the event
time interpolates linearly, t = t0 + (cross - I0) (t1 - t0) / (I1 - I0); the event is emitted
unless it falls within the refractory period of the pixel's last *emitted* event; ``ref = cross``
in both cases (suppressed crossings still move the reference). Finally I0 = I1.

Choices made here (documented, tested):
- Timestamps are int64 microseconds: t = t0 + ceil(offset), so every event lies in (t0, t1]; the
  refractory check compares those integers (t - last >= refractory_us). The first event of a
  pixel is never suppressed.
- Per-pixel thresholds Cpos, Cneg ~ N(contrast, sigma) independently, clipped to >= 0.01
  (v2e's sigma_thres), drawn once per simulator from ``seed``.
- Log transform ``log(I + log_eps)`` of linear intensity I in [0, 1], or v2e's ``lin_log`` on
  the 0-255 scale (linear below 20 DN, so dark pixels are not dominated by noise).
- Optional noise as independent Poisson processes per pixel (v2e-like rates in Hz): shot noise
  with random polarity and leak events (+1); noise events do not move the reference level and
  are not subject to the refractory period (a leak cycle leaves the reference where it was).
- Events of one ``step`` are sorted by time (stable: ties keep pixel order, row-major).
"""

from __future__ import annotations

import math
from typing import Tuple

import numpy as np
from numba import njit

__all__ = [
    "EventSimulator",
    "adaptive_substeps",
    "lin_log",
    "log_intensity",
    "V2E_LEAK_RATE_HZ",
    "V2E_SHOT_NOISE_RATE_HZ",
    "V2E_REFRACTORY_US",
]

# v2e defaults (v2e_args.py), for callers who want its noise model.
V2E_LEAK_RATE_HZ = 0.01
V2E_SHOT_NOISE_RATE_HZ = 0.001
V2E_REFRACTORY_US = 500

_NO_EVENT = np.iinfo(np.int64).min  # last_ts of a pixel that has not emitted yet
_MIN_CONTRAST = 0.01
_TOLERANCE = 1e-6  # esim.cpp skips pixels whose log intensity moved less than this

Events = Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def lin_log(intensity: np.ndarray) -> np.ndarray:
    """v2e's lin_log of linear intensity (H, W) in [0, 1] (scaled to 0-255 DN) -> float64."""
    x = np.asarray(intensity, dtype=np.float64) * 255.0
    threshold = 20.0
    y = np.where(x <= threshold, x * (math.log(threshold) / threshold), np.log(np.maximum(x, 1.0)))
    return np.round(y, 8)


def log_intensity(intensity: np.ndarray, log_eps: float = 1e-3, mode: str = "log") -> np.ndarray:
    """Linear intensity (H, W) >= 0 -> log intensity (H, W) float64 ("log" or "linlog")."""
    if mode == "log":
        return np.log(np.asarray(intensity, dtype=np.float64) + log_eps)
    if mode == "linlog":
        return lin_log(intensity)
    raise ValueError(f"mode: expected 'log' or 'linlog', got {mode!r}")


def adaptive_substeps(max_pixel_motion: float, max_step_px: float = 1.0) -> int:
    """Number of renders per interval so that no pixel moves more than max_step_px per render.

    ``max_pixel_motion`` is the largest image-plane displacement (pixels) over the interval; the
    generator renders that many frames (>= 1), equally spaced, and feeds each to ``step``."""
    motion = float(max_pixel_motion)
    if not math.isfinite(motion) or motion < 0:
        raise ValueError(f"max_pixel_motion: expected a finite value >= 0, got {max_pixel_motion}")
    if not max_step_px > 0:
        raise ValueError(f"max_step_px: expected > 0, got {max_step_px}")
    return max(1, int(math.ceil(motion / max_step_px - 1e-9)))


@njit(cache=True)
def _pixel_crossings(i0, i1, ref, last, cpos, cneg, dt, refractory, t_out, write):
    """Crossings of one pixel; returns (emitted count, new ref, new last offset).

    ``last`` is the time of the last emitted event relative to t0 (or the _NO_EVENT sentinel);
    when ``write`` the emitted offsets go to t_out[0:count] (pol is the same for all)."""
    count = 0
    if abs(i1 - i0) <= _TOLERANCE:
        return count, ref, last
    pol = 1.0 if i1 >= i0 else -1.0
    c = cpos if pol > 0 else cneg
    delta = i1 - i0
    while True:
        cross = ref + pol * c
        if pol > 0:
            inside = cross > i0 and cross <= i1
        else:
            inside = cross < i0 and cross >= i1
        if not inside:
            break
        off = math.ceil((cross - i0) / delta * dt)
        # rounding guards: the exact value lies in (0, dt]
        if off < 1:
            off = 1
        if off > dt:
            off = dt
        if last == _NO_EVENT or off - last >= refractory:
            if write:
                t_out[count] = off
            count += 1
            last = off
        ref = cross
    return count, ref, last


@njit(cache=True)
def _esim_count(log0, log1, ref, last_rel, cpos, cneg, dt, refractory):
    n = log0.shape[0]
    counts = np.zeros(n, np.int64)
    dummy = np.zeros(0, np.int64)
    for k in range(n):
        cnt, _, _ = _pixel_crossings(
            log0[k], log1[k], ref[k], last_rel[k], cpos[k], cneg[k], dt, refractory, dummy, False
        )
        counts[k] = cnt
    return counts


@njit(cache=True)
def _esim_write(log0, log1, ref, last_rel, cpos, cneg, dt, refractory, offsets, t_rel, pix, pol):
    """Writes the events of every pixel at offsets[k] and updates ref / last_rel in place."""
    n = log0.shape[0]
    for k in range(n):
        start = offsets[k]
        cnt, new_ref, new_last = _pixel_crossings(
            log0[k],
            log1[k],
            ref[k],
            last_rel[k],
            cpos[k],
            cneg[k],
            dt,
            refractory,
            t_rel[start:],
            True,
        )
        ref[k] = new_ref
        last_rel[k] = new_last
        p = 1 if log1[k] >= log0[k] else -1
        for j in range(start, start + cnt):
            pix[j] = k
            pol[j] = p


class EventSimulator:
    """ESIM contrast-threshold event camera of (height, width) pixels (see module docstring).

    ``reset(first_frame, t_us)`` starts it; each ``step(frame, t_us)`` returns the events of
    (t_prev, t_us] as x (E,) uint16 column, y (E,) uint16 row, t (E,) int64 us, p (E,) int8 +-1,
    sorted by time."""

    def __init__(
        self,
        height: int,
        width: int,
        contrast: float = 0.2,
        sigma: float = 0.03,
        refractory_us: int = 0,
        seed: int = 0,
        *,
        contrast_neg: float | None = None,
        log_eps: float = 1e-3,
        log_mode: str = "log",
        shot_noise_rate_hz: float = 0.0,
        leak_rate_hz: float = 0.0,
    ) -> None:
        for name, value in (("height", height), ("width", width)):
            if isinstance(value, bool) or int(value) != value or not 1 <= value <= 65536:
                raise ValueError(f"{name}: expected an integer in [1, 65536], got {value!r}")
        c_neg = contrast if contrast_neg is None else contrast_neg
        for name, value in (("contrast", contrast), ("contrast_neg", c_neg)):
            if not (math.isfinite(value) and value > _MIN_CONTRAST):
                raise ValueError(f"{name}: expected a finite value > {_MIN_CONTRAST}, got {value}")
        checks = (
            ("sigma", sigma),
            ("refractory_us", refractory_us),
            ("shot_noise_rate_hz", shot_noise_rate_hz),
            ("leak_rate_hz", leak_rate_hz),
        )
        for name, value in checks:
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a finite value >= 0, got {value}")
        if not (math.isfinite(log_eps) and log_eps > 0):
            raise ValueError(f"log_eps: expected a finite value > 0, got {log_eps}")
        if log_mode not in ("log", "linlog"):
            raise ValueError(f"log_mode: expected 'log' or 'linlog', got {log_mode!r}")
        self.height, self.width = int(height), int(width)
        self.refractory_us = int(refractory_us)
        self.log_eps = float(log_eps)
        self.log_mode = log_mode
        self.shot_noise_rate_hz = float(shot_noise_rate_hz)
        self.leak_rate_hz = float(leak_rate_hz)
        self._rng = np.random.default_rng(seed)
        n = self.height * self.width
        self.contrast_pos = np.maximum(self._rng.normal(contrast, sigma, n), _MIN_CONTRAST)
        self.contrast_neg = np.maximum(self._rng.normal(c_neg, sigma, n), _MIN_CONTRAST)
        self._log0: np.ndarray | None = None
        self._ref = np.zeros(0)
        self._last = np.zeros(0, np.int64)  # absolute us of the last emitted event, or _NO_EVENT
        self._t0 = 0

    # -- state ----------------------------------------------------------------------------------
    @property
    def reference(self) -> np.ndarray:
        """(H, W) float64 per-pixel reference log level (a copy)."""
        if self._log0 is None:
            raise RuntimeError("EventSimulator: call reset(first_frame, t_us) first")
        return self._ref.reshape(self.height, self.width).copy()

    @property
    def time_us(self) -> int:
        """Timestamp (us) of the last frame given to reset or step."""
        return self._t0

    def _log_frame(self, frame: np.ndarray, name: str) -> np.ndarray:
        arr = np.asarray(frame)
        if arr.shape != (self.height, self.width):
            raise ValueError(
                f"{name}: expected shape ({self.height}, {self.width}), got {tuple(arr.shape)}"
            )
        if arr.dtype.kind not in "fiu":
            raise ValueError(f"{name}: expected a numeric intensity image, got dtype {arr.dtype}")
        arr = arr.astype(np.float64)
        if arr.size and not (np.all(np.isfinite(arr)) and arr.min() >= 0):
            raise ValueError(f"{name}: expected finite linear intensities >= 0")
        return np.ascontiguousarray(log_intensity(arr, self.log_eps, self.log_mode).reshape(-1))

    def reset(self, first_frame: np.ndarray, t_us: int) -> None:
        """first_frame (H, W) linear intensity in [0, 1]; references := its log; no events."""
        self._log0 = self._log_frame(first_frame, "first_frame")
        self._ref = self._log0.copy()
        self._last = np.full(self._log0.shape[0], _NO_EVENT, np.int64)
        self._t0 = int(t_us)

    def step(self, frame: np.ndarray, t_us: int) -> Events:
        """frame (H, W) linear intensity at t_us > previous time -> events of (t_prev, t_us]."""
        if self._log0 is None:
            raise RuntimeError("EventSimulator: call reset(first_frame, t_us) before step")
        t1 = int(t_us)
        if t1 <= self._t0:
            raise ValueError(f"t_us: expected > the previous frame's time {self._t0}, got {t1}")
        log1 = self._log_frame(frame, "frame")
        t0, dt = self._t0, t1 - self._t0
        # the kernel works with times relative to t0, so absolute us never lose precision
        last_rel = np.where(self._last == _NO_EVENT, _NO_EVENT, self._last - t0)
        last_rel = np.ascontiguousarray(last_rel, dtype=np.int64)
        args = (self._log0, log1, self._ref, last_rel, self.contrast_pos, self.contrast_neg)
        counts = _esim_count(*args, np.int64(dt), np.int64(self.refractory_us))
        offsets = np.zeros(counts.shape[0] + 1, np.int64)
        np.cumsum(counts, out=offsets[1:])
        total = int(offsets[-1])
        t_rel = np.empty(total, np.int64)
        pix = np.empty(total, np.int64)
        pol = np.empty(total, np.int8)
        _esim_write(*args, np.int64(dt), np.int64(self.refractory_us), offsets, t_rel, pix, pol)
        self._last = np.where(last_rel == _NO_EVENT, _NO_EVENT, last_rel + t0)
        self._log0 = log1
        self._t0 = t1
        pix, t_rel, pol = self._add_noise(pix, t_rel, pol, dt)
        order = np.argsort(t_rel, kind="stable")
        pix = pix[order]
        x = (pix % self.width).astype(np.uint16)
        y = (pix // self.width).astype(np.uint16)
        return x, y, t_rel[order] + t0, pol[order]

    def _add_noise(
        self, pix: np.ndarray, t_rel: np.ndarray, pol: np.ndarray, dt: int
    ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Appends Poisson shot (+-1) and leak (+1) events in (0, dt] (relative us)."""
        parts_pix, parts_t, parts_p = [pix], [t_rel], [pol]
        n = self.height * self.width
        for rate, signed in ((self.shot_noise_rate_hz, True), (self.leak_rate_hz, False)):
            if rate <= 0:
                continue
            counts = self._rng.poisson(rate * dt * 1e-6, n)
            k = int(counts.sum())
            parts_pix.append(np.repeat(np.arange(n, dtype=np.int64), counts))
            parts_t.append(self._rng.integers(1, dt + 1, k, dtype=np.int64))
            if signed:
                parts_p.append(np.where(self._rng.random(k) < 0.5, 1, -1).astype(np.int8))
            else:
                parts_p.append(np.ones(k, np.int8))
        if len(parts_pix) == 1:
            return pix, t_rel, pol
        return np.concatenate(parts_pix), np.concatenate(parts_t), np.concatenate(parts_p)


@njit(cache=True)
def _sparse_count(pix, log1, log0, ref, last, t_prev, cpos, cneg, t1, refractory):
    counts = np.zeros(pix.shape[0], np.int64)
    dummy = np.zeros(0, np.int64)
    for q in range(pix.shape[0]):
        k = pix[q]
        dt = t1 - t_prev[k]
        rel = _NO_EVENT if last[k] == _NO_EVENT else last[k] - t_prev[k]
        cnt, _, _ = _pixel_crossings(
            log0[k], log1[q], ref[k], rel, cpos[k], cneg[k], dt, refractory, dummy, False
        )
        counts[q] = cnt
    return counts


@njit(cache=True)
def _sparse_write(
    pix, log1, log0, ref, last, t_prev, cpos, cneg, t1, refractory, offsets, t_out, pix_out, pol_out
):
    """Crossings of the pixels pix since each one's own previous sample; updates ref, last,
    log0 and t_prev in place; event times are absolute."""
    for q in range(pix.shape[0]):
        k = pix[q]
        start = offsets[q]
        dt = t1 - t_prev[k]
        rel = _NO_EVENT if last[k] == _NO_EVENT else last[k] - t_prev[k]
        cnt, new_ref, new_last = _pixel_crossings(
            log0[k], log1[q], ref[k], rel, cpos[k], cneg[k], dt, refractory, t_out[start:], True
        )
        p = 1 if log1[q] >= log0[k] else -1
        for j in range(start, start + cnt):
            t_out[j] += t_prev[k]
            pix_out[j] = k
            pol_out[j] = p
        ref[k] = new_ref
        if new_last != _NO_EVENT:
            last[k] = new_last + t_prev[k]
        log0[k] = log1[q]
        t_prev[k] = t1


class PixelEventSimulator:
    """ESIM (the model of ``EventSimulator``, same crossings, refractory period and thresholds)
    in which every pixel has its own sampling times: ``step(values, pixels, t_us)`` gives the
    log intensity of some pixels at t_us, and each of them emits the events since its own
    previous sample. A pixel sampled at every step of ``EventSimulator`` gives the same
    events. No noise: the event camera adds it (``event_camera``)."""

    def __init__(
        self,
        height: int,
        width: int,
        contrast: float = 0.2,
        sigma: float = 0.03,
        refractory_us: int = 0,
        seed: int = 0,
        log_eps: float = 1e-3,
    ) -> None:
        base = EventSimulator(height, width, contrast, sigma, refractory_us, seed, log_eps=log_eps)
        self.height, self.width = base.height, base.width
        self.refractory_us = base.refractory_us
        self.log_eps = base.log_eps
        self.contrast_pos, self.contrast_neg = base.contrast_pos, base.contrast_neg
        n = self.height * self.width
        self._log0 = np.zeros(n)
        self._ref = np.zeros(n)
        self._last = np.full(n, _NO_EVENT, np.int64)
        self._t_prev = np.zeros(n, np.int64)
        self._started = False

    def reset(self, first_frame: np.ndarray, t_us: int) -> None:
        """first_frame (H, W) linear intensity: every pixel's reference and sample at t_us."""
        arr = np.asarray(first_frame, np.float64)
        if arr.shape != (self.height, self.width):
            raise ValueError(
                f"first_frame: expected shape ({self.height}, {self.width}), got {tuple(arr.shape)}"
            )
        self._log0 = np.log(arr.reshape(-1) + self.log_eps)
        self._ref = self._log0.copy()
        self._last[:] = _NO_EVENT
        self._t_prev[:] = int(t_us)
        self._started = True

    def step(self, values: np.ndarray, pixels: np.ndarray, t_us: int) -> Events:
        """values (K,) linear intensity of pixels (K,) int64 (row-major flat indices, unique)
        at t_us, later than each one's previous sample -> events x, y (E,) uint16, t (E,)
        int64, p (E,) int8, sorted by time (ties in pixel order)."""
        if not self._started:
            raise RuntimeError("PixelEventSimulator: call reset(first_frame, t_us) first")
        pix = np.ascontiguousarray(pixels, np.int64)
        t1 = int(t_us)
        if pix.size and int(self._t_prev[pix].max()) >= t1:
            raise ValueError(f"t_us: expected later than every pixel's previous sample, got {t1}")
        log1 = np.log(np.asarray(values, np.float64).reshape(-1) + self.log_eps)
        if log1.shape[0] != pix.shape[0]:
            raise ValueError(f"values: expected ({pix.shape[0]},) like pixels, got {log1.shape}")
        args = (
            pix,
            log1,
            self._log0,
            self._ref,
            self._last,
            self._t_prev,
            self.contrast_pos,
            self.contrast_neg,
            np.int64(t1),
            np.int64(self.refractory_us),
        )
        counts = _sparse_count(*args)
        offsets = np.zeros(counts.shape[0] + 1, np.int64)
        np.cumsum(counts, out=offsets[1:])
        total = int(offsets[-1])
        t_out = np.empty(total, np.int64)
        pix_out = np.empty(total, np.int64)
        pol_out = np.empty(total, np.int8)
        _sparse_write(*args, offsets, t_out, pix_out, pol_out)
        order = np.argsort(t_out, kind="stable")
        pix_out = pix_out[order]
        return (
            (pix_out % self.width).astype(np.uint16),
            (pix_out // self.width).astype(np.uint16),
            t_out[order],
            pol_out[order],
        )
