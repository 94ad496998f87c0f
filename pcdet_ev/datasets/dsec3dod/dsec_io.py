"""Readers of the raw DSEC files: `events.h5`, `rectify_map.h5` and `cam_to_cam.yaml`.

events.h5 (uzh-rpg/DSEC README): datasets `/events/{p,t,x,y}` (t in us relative to `/t_offset`,
x column, y row, unrectified 640x480), `/ms_to_idx` with t[ms_to_idx[ms]] >= 1000 ms and
t[ms_to_idx[ms] - 1] < 1000 ms, and `/t_offset` (us) to add to t for the timestamps shared with
images and disparity. The files are Blosc/zstd compressed: reading needs `hdf5plugin`, which
this module imports with h5py (the `dsec` extra: `pip install pcdet_ev[dsec]`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Dict, Optional, Tuple, Union

import numpy as np
import yaml

from pcdet_ev.datasets.events import Events, as_timestamp_us

__all__ = [
    "DSECEventSlicer",
    "CameraIntrinsics",
    "CamToCam",
    "compute_ms_to_idx",
    "read_rectify_map",
    "rectify_events",
    "read_cam_to_cam",
    "DSEC_EVENT_HEIGHT",
    "DSEC_EVENT_WIDTH",
]

PathLike = Union[str, os.PathLike]
DSEC_EVENT_HEIGHT = 480
DSEC_EVENT_WIDTH = 640


def _import_h5py():
    try:
        import h5py
    except ImportError as err:
        raise ImportError(
            "reading DSEC .h5 files needs h5py and hdf5plugin: pip install 'pcdet_ev[dsec]'"
        ) from err
    try:
        import hdf5plugin  # noqa: F401 - registers the Blosc filter the DSEC files use
    except ImportError:
        pass  # uncompressed files still read; compressed ones fail with a message below
    return h5py


def _check_file(path: PathLike, what: str) -> str:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: {what} not found")
    return path


def _open_h5(path: str):
    h5py = _import_h5py()
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise ValueError(
            f"{path}: not a readable HDF5 file (truncated or corrupt?): {err}"
        ) from None


def _read(path: str, dataset: Any, name: str, index: Any = ()) -> np.ndarray:
    """dataset[index] with h5py's low-level errors turned into one naming file and dataset."""
    try:
        return np.asarray(dataset[index])
    except (OSError, ValueError) as err:
        hint = ""
        message = str(err).lower()
        # A filter that is not registered (no hdf5plugin) vs one that fails on corrupt bytes.
        if "not registered" in message or "can't open directory" in message:
            hint = " (a compression filter is missing: pip install hdf5plugin)"
        raise ValueError(
            f"{path}: cannot read dataset '{name}'{hint} (truncated or corrupt?): {err}"
        ) from None


def _dataset(path: str, h5: Any, name: str):
    h5py = _import_h5py()
    try:
        node = h5.get(name)
    except (OSError, KeyError, ValueError) as err:
        raise ValueError(f"{path}: cannot read '{name}' (truncated or corrupt?): {err}") from None
    if node is None:
        raise ValueError(f"{path}: missing dataset '{name}' (keys: {list(h5.keys())})")
    if not isinstance(node, h5py.Dataset):
        raise ValueError(f"{path}: '{name}' is not a dataset")
    return node


def compute_ms_to_idx(t_us: Any) -> np.ndarray:
    """t (N,) non-decreasing integer us >= 0 -> ms_to_idx (floor(t[-1] / 1000) + 1,) int64.

    ms_to_idx[ms] is the first index with t >= 1000 ms (DSEC's definition); empty t gives an
    empty vector.
    """
    t = np.asarray(t_us)
    if t.ndim != 1 or t.dtype.kind not in "iu":
        raise ValueError(f"t_us: expected a 1-D integer array, got {t.dtype} {t.shape}")
    if t.shape[0] == 0:
        return np.zeros(0, np.int64)
    t = t.astype(np.int64, copy=False)
    if int(t[0]) < 0:
        raise ValueError(f"t_us: expected timestamps >= 0, got {int(t[0])}")
    if np.any(t[1:] < t[:-1]):
        raise ValueError("t_us: timestamps must be non-decreasing")
    ms = np.arange(int(t[-1]) // 1000 + 1, dtype=np.int64)
    return np.searchsorted(t, ms * 1000, side="left").astype(np.int64)


class DSECEventSlicer:
    """Events of a DSEC `events.h5` in half-open windows [t0, t1) of absolute time (us).

    As uzh-rpg/DSEC `EventSlicer`: ms_to_idx gives conservative index bounds (floor / ceil
    milliseconds), then the chunk's timestamps are trimmed exactly. Unlike it, a window partly or
    wholly outside the recording returns the events inside it (possibly none) instead of None,
    and t0 == t1 is a valid empty window. Checked on the way: ms_to_idx against t at the chunk
    bounds, t non-decreasing within the chunk, and the events against the sensor size.
    The file is reopened per process (and after pickling), so a slicer can be handed to
    DataLoader workers, forked or spawned.
    """

    def __init__(
        self, h5_path: PathLike, height: int = DSEC_EVENT_HEIGHT, width: int = DSEC_EVENT_WIDTH
    ) -> None:
        self.path = _check_file(h5_path, "DSEC events file")
        self.height, self.width = int(height), int(width)
        self._h5 = None
        self._pid: Optional[int] = None
        try:
            self._read_header(self._file())
        except Exception:
            self.close()  # do not leave the handle of a rejected file open
            raise

    def _read_header(self, h5: Any) -> None:
        self._lengths = {}
        for key in ("p", "t", "x", "y"):
            node = _dataset(self.path, h5, f"events/{key}")
            if node.ndim != 1:
                raise ValueError(f"{self.path}: 'events/{key}' must be 1-D, got shape {node.shape}")
            self._lengths[key] = node.shape[0]
        if len(set(self._lengths.values())) != 1:
            raise ValueError(f"{self.path}: events/p, t, x, y differ in length: {self._lengths}")
        self.num_events = self._lengths["t"]
        if _dataset(self.path, h5, "events/t").dtype.kind not in "iu":
            raise ValueError(f"{self.path}: 'events/t' must hold integer microseconds")
        ms_to_idx = _read(self.path, _dataset(self.path, h5, "ms_to_idx"), "ms_to_idx")
        if ms_to_idx.ndim != 1 or ms_to_idx.dtype.kind not in "iu":
            raise ValueError(
                f"{self.path}: 'ms_to_idx' must be a 1-D integer vector, got "
                f"{ms_to_idx.dtype} {ms_to_idx.shape}"
            )
        ms_to_idx = ms_to_idx.astype(np.int64)
        if ms_to_idx.shape[0] and (
            np.any(np.diff(ms_to_idx) < 0) or ms_to_idx[0] < 0 or ms_to_idx[-1] > self.num_events
        ):
            raise ValueError(
                f"{self.path}: 'ms_to_idx' must be non-decreasing within [0, {self.num_events}]"
            )
        self.ms_to_idx = ms_to_idx
        # t_offset is optional in the official slicer too (0 when absent).
        if "t_offset" in h5:
            offset = _read(self.path, _dataset(self.path, h5, "t_offset"), "t_offset")
            if offset.size != 1 or offset.dtype.kind not in "iu":
                raise ValueError(f"{self.path}: 't_offset' must be one integer, got {offset!r}")
            self.t_offset = int(offset.reshape(()))
        else:
            self.t_offset = 0

    def _file(self):
        if self._h5 is None or self._pid != os.getpid():
            self._h5 = _open_h5(self.path)
            self._pid = os.getpid()
        return self._h5

    def __getstate__(self) -> Dict[str, Any]:
        # An h5py handle cannot be pickled (spawned DataLoader workers): reopen on first use.
        state = dict(self.__dict__)
        state["_h5"], state["_pid"] = None, None
        return state

    def close(self) -> None:
        if self._h5 is not None and self._pid == os.getpid():
            self._h5.close()
        self._h5 = None

    def __enter__(self) -> DSECEventSlicer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def time_range_us(self) -> Tuple[int, int]:
        """(first, last) absolute event timestamps in us; (t_offset, t_offset) when empty."""
        if self.num_events == 0:
            return self.t_offset, self.t_offset
        t = _dataset(self.path, self._file(), "events/t")
        first = int(_read(self.path, t, "events/t", 0))
        last = int(_read(self.path, t, "events/t", self.num_events - 1))
        return first + self.t_offset, last + self.t_offset

    def _index_bounds(self, rel0: int, rel1: int) -> Tuple[int, int, Optional[int], Optional[int]]:
        """Conservative [i0, i1) from ms_to_idx, with the ms whose invariant fixes each bound."""
        n, table = self.num_events, self.ms_to_idx
        if table.shape[0] == 0:
            return 0, n, None, None
        # Integer floor / ceil: exact for any timestamp (no float rounding).
        ms0 = rel0 // 1000
        ms1 = -((-rel1) // 1000)
        # Before the table: start at 0; beyond it: its last entry (all earlier events are
        # < 1000 * (len - 1) <= rel0). End beyond the table: the end of the file.
        if ms0 < 0:
            i0, ms0_used = 0, None
        else:
            ms0_used = min(ms0, table.shape[0] - 1)
            i0 = int(table[ms0_used])
        if ms1 >= table.shape[0]:
            i1, ms1_used = n, None
        else:
            ms1_used = max(ms1, 0)
            i1 = int(table[ms1_used])
        return i0, max(i0, i1), ms0_used, ms1_used

    def get_events(self, t0_us: int, t1_us: int) -> Events:
        """Events with t0_us <= t < t1_us (absolute us, t_offset included) -> Events, t int64."""
        t0, t1 = as_timestamp_us(t0_us, "t0_us"), as_timestamp_us(t1_us, "t1_us")
        if t1 < t0:
            raise ValueError(f"t0_us, t1_us: expected t0_us <= t1_us, got [{t0}, {t1})")
        if t1 == t0 or self.num_events == 0:
            return Events.empty()
        rel0, rel1 = t0 - self.t_offset, t1 - self.t_offset
        i0, i1, ms0, ms1 = self._index_bounds(rel0, rel1)
        h5 = self._file()
        t_node = _dataset(self.path, h5, "events/t")
        # One extra timestamp on each side checks ms_to_idx's invariant at both bounds.
        lo, hi = max(i0 - 1, 0), min(i1 + 1, self.num_events)
        chunk = _read(self.path, t_node, "events/t", slice(lo, hi)).astype(np.int64)
        self._check_table(chunk, lo, i0, ms0)
        self._check_table(chunk, lo, i1, ms1)
        if chunk.shape[0] > 1 and np.any(chunk[1:] < chunk[:-1]):
            raise ValueError(
                f"{self.path}: 'events/t' decreases within indices [{lo}, {hi}); "
                "timestamps must be non-decreasing"
            )
        j0, j1 = np.searchsorted(chunk, [rel0, rel1], side="left")
        a, b = lo + int(j0), lo + int(j1)
        if a >= b:
            return Events.empty()
        arrays = {
            key: _read(
                self.path, _dataset(self.path, h5, f"events/{key}"), f"events/{key}", slice(a, b)
            )
            for key in ("x", "y", "p")
        }
        try:
            events = Events(arrays["x"], arrays["y"], chunk[j0:j1] + self.t_offset, arrays["p"])
        except ValueError as err:
            raise ValueError(f"{self.path}: events [{a}, {b}): {err}") from None
        return events.validate(self.height, self.width, f"{self.path}: events [{t0}, {t1})")

    def _check_table(self, chunk: np.ndarray, lo: int, index: int, ms: Optional[int]) -> None:
        if ms is None:
            return
        bound = 1000 * ms
        k = index - lo
        # Entries beyond the table's last millisecond are only lower bounds; check what holds.
        ok_after = k >= chunk.shape[0] or chunk[k] >= bound
        ok_before = k <= 0 or chunk[k - 1] < bound
        if not (ok_after and ok_before):
            raise ValueError(
                f"{self.path}: 'ms_to_idx'[{ms}] = {index} does not match 'events/t' (expected "
                f"t[{index}] >= {bound} > t[{index - 1}]); the file is inconsistent"
            )


def read_rectify_map(
    path: PathLike, height: int = DSEC_EVENT_HEIGHT, width: int = DSEC_EVENT_WIDTH
) -> np.ndarray:
    """DSEC `rectify_map.h5`, dataset `rectify_map` -> (height, width, 2) float32 (x, y)."""
    path = _check_file(path, "DSEC rectify map")
    with _open_h5(path) as h5:
        node = _dataset(path, h5, "rectify_map")
        data = _read(path, node, "rectify_map")
    if data.shape != (height, width, 2) or data.dtype.kind != "f":
        raise ValueError(
            f"{path}: 'rectify_map' expected float ({height}, {width}, 2), got {data.dtype} "
            f"{data.shape}"
        )
    if not np.all(np.isfinite(data)):
        raise ValueError(f"{path}: 'rectify_map' holds non-finite values")
    return data.astype(np.float32, copy=False)


def rectify_events(x: Any, y: Any, rectify_map: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """x, y (N,) integer raw pixels, rectify_map (H, W, 2) -> x_rect, y_rect (N,) float.

    As DSEC `Sequence.rectify_events`: (x_rect, y_rect) = rectify_map[y, x].
    """
    rmap = np.asarray(rectify_map)
    if rmap.ndim != 3 or rmap.shape[2] != 2:
        raise ValueError(f"rectify_map: expected shape (H, W, 2), got {rmap.shape}")
    height, width = rmap.shape[:2]
    xs, ys = np.asarray(x), np.asarray(y)
    for name, arr, size in (("x", xs, width), ("y", ys, height)):
        if arr.ndim != 1 or arr.dtype.kind not in "iu":
            raise ValueError(f"{name}: expected (N,) integer pixels, got {arr.dtype} {arr.shape}")
        if arr.shape[0] and (int(arr.min()) < 0 or int(arr.max()) >= size):
            raise ValueError(f"{name}: pixels outside [0, {size}) of the rectify map")
    if xs.shape != ys.shape:
        raise ValueError(f"x, y: expected the same length, got {xs.shape[0]} and {ys.shape[0]}")
    xy = rmap[ys, xs]
    return xy[:, 0].copy(), xy[:, 1].copy()


@dataclass(frozen=True)
class CameraIntrinsics:
    """One `intrinsics.camX` entry: camera_matrix (4,) [fx, fy, cx, cy] float64, resolution
    (width, height), distortion_coeffs (k,) float64 or None (rectified cameras have none)."""

    camera_matrix: np.ndarray
    resolution: Tuple[int, int]
    distortion_coeffs: Optional[np.ndarray] = None
    distortion_model: Optional[str] = None

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the usual name of the matrix
        """(3, 3) float64 pinhole matrix."""
        fx, fy, cx, cy = self.camera_matrix
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class CamToCam:
    """DSEC `cam_to_cam.yaml`: cam0 event left, cam1 frame left, cam2 frame right, cam3 event
    right; camRectX the rectified camX.

    intrinsics: name -> CameraIntrinsics; extrinsics: `T_XY` (4, 4) float64 taking points from
    camY to camX, `R_rectX` (3, 3) float64 camX -> camRectX; disparity_to_depth: `cams_03`,
    `cams_12` (4, 4) float64 OpenCV Q matrices.
    """

    intrinsics: Dict[str, CameraIntrinsics]
    extrinsics: Dict[str, np.ndarray]
    disparity_to_depth: Dict[str, np.ndarray]

    def baseline_m(self, pair: str = "cams_12") -> float:
        """Stereo baseline 1 / Q[3, 2] of a disparity_to_depth pair."""
        return float(1.0 / self.disparity_to_depth[pair][3, 2])

    def event_to_frame_homography(self) -> np.ndarray:
        """(3, 3) float64 map of rectified event pixels (camRect0) to camRect1 pixels:
        K_r1 R_rect1 R_10 R_rect0^-1 K_r0^-1 (rotation only; exact at infinite depth)."""
        ext = self.extrinsics
        rotation = ext["R_rect1"] @ ext["T_10"][:3, :3] @ ext["R_rect0"].T
        return (
            self.intrinsics["camRect1"].K @ rotation @ np.linalg.inv(self.intrinsics["camRect0"].K)
        )


def _matrix(path: str, key: str, value: Any, shape: Tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: '{key}' expected numbers of shape {shape}") from None
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise ValueError(
            f"{path}: '{key}' expected finite numbers of shape {shape}, got {arr.shape}"
        )
    return arr


def _section(path: str, doc: Dict[str, Any], key: str) -> Dict[str, Any]:
    value = doc.get(key)
    if not isinstance(value, dict):
        raise ValueError(f"{path}: missing section '{key}' (found {sorted(doc)})")
    return value


def read_cam_to_cam(path: PathLike) -> CamToCam:
    """DSEC `cam_to_cam.yaml` -> CamToCam (numpy float64 arrays); errors name file and key."""
    path = _check_file(path, "DSEC cam_to_cam.yaml")
    try:
        with open(path, encoding="utf-8") as handle:
            doc = yaml.safe_load(handle)
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not a readable YAML file: {err}") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a YAML mapping at the top level")

    intrinsics = {}
    for name, entry in _section(path, doc, "intrinsics").items():
        key = f"intrinsics.{name}"
        if not isinstance(entry, dict) or "camera_matrix" not in entry or "resolution" not in entry:
            raise ValueError(f"{path}: '{key}' needs camera_matrix and resolution")
        resolution = _matrix(path, f"{key}.resolution", entry["resolution"], (2,))
        if np.any(resolution < 1) or np.any(resolution != np.round(resolution)):
            raise ValueError(f"{path}: '{key}.resolution' expected positive integers [w, h]")
        distortion = entry.get("distortion_coeffs")
        if distortion is not None:
            distortion = np.asarray(distortion, dtype=np.float64).reshape(-1)
        intrinsics[str(name)] = CameraIntrinsics(
            camera_matrix=_matrix(path, f"{key}.camera_matrix", entry["camera_matrix"], (4,)),
            resolution=(int(resolution[0]), int(resolution[1])),
            distortion_coeffs=distortion,
            distortion_model=entry.get("distortion_model"),
        )

    extrinsics = {}
    for name, value in _section(path, doc, "extrinsics").items():
        name = str(name)
        if name.startswith("T_"):
            extrinsics[name] = _matrix(path, f"extrinsics.{name}", value, (4, 4))
        elif name.startswith("R_rect"):
            extrinsics[name] = _matrix(path, f"extrinsics.{name}", value, (3, 3))
    q_matrices = {
        str(name): _matrix(path, f"disparity_to_depth.{name}", value, (4, 4))
        for name, value in _section(path, doc, "disparity_to_depth").items()
    }
    return CamToCam(intrinsics, extrinsics, q_matrices)
