"""``camera.shade_hits`` as one numba loop, for world v2's tiled renderer (the event camera
shades every pixel thousands of times a second, and the numpy version's temporaries were a
third of a render). The same rules and constants: sky gradient, ground albedo times the sun
term, box albedo times the face checker times the Lambert term. World v1 keeps
``shade_hits`` itself (bit-for-bit reproducible from its seeds); ``tests/test_synthetic_camera``
checks the two agree.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .camera import AMBIENT, FACE_CELL_M, SUN_DIRECTION

__all__ = ["shade_rays"]


@njit(cache=True)
def _shade_kernel(origins, dirs, dist, hit, normals, boxes, box_albedo, ground_albedo, sun, out):
    ambient = AMBIENT  # a global constant, frozen into the compiled kernel
    sun_ground = ambient + (1 - ambient) * max(0.0, sun[2])
    for i in range(dirs.shape[0]):
        k = hit[i]
        if k == -1:
            out[i] = ground_albedo[i] * sun_ground
            continue
        if k < 0:
            out[i] = 0.55 + 0.35 * min(max(dirs[i, 2], 0.0), 1.0)
            continue
        n0, n1, n2 = normals[i, 0], normals[i, 1], normals[i, 2]
        lambert = max(n0 * sun[0] + n1 * sun[1] + n2 * sun[2], 0.0)
        c, s = math.cos(boxes[k, 6]), math.sin(boxes[k, 6])
        r0 = origins[i, 0] + dist[i] * dirs[i, 0] - boxes[k, 0]
        r1 = origins[i, 1] + dist[i] * dirs[i, 1] - boxes[k, 1]
        r2 = origins[i, 2] + dist[i] * dirs[i, 2] - boxes[k, 2]
        local = (r0 * c + r1 * s, -r0 * s + r1 * c, r2)
        n_local = (abs(n0 * c + n1 * s), abs(-n0 * s + n1 * c), abs(n2))
        # the face's axis: the largest normal component, the first on ties (np.argmax)
        axis = 0
        if n_local[1] > n_local[axis]:
            axis = 1
        if n_local[2] > n_local[axis]:
            axis = 2
        total = 0
        for a in range(3):
            if a != axis:
                total += np.int64(math.floor((local[a] + boxes[k, 3 + a] / 2) / FACE_CELL_M))
        pattern = 1.0 if total % 2 == 0 else 0.7
        out[i] = box_albedo[k] * pattern * (ambient + (1 - ambient) * lambert)


def shade_rays(
    origins: np.ndarray,
    dirs: np.ndarray,
    dist: np.ndarray,
    hit: np.ndarray,
    normals: np.ndarray,
    boxes: np.ndarray,
    box_albedo: np.ndarray,
    ground_albedo: np.ndarray,
) -> np.ndarray:
    """Radiance (R,) float64 of rays origins, dirs (R, 3) float64 with their hits (dist (R,),
    hit (R,) int64 as ``cast_rays``, normals (R, 3)) against boxes (M, 7) of albedo (M,);
    ground_albedo (R,) is read where hit == -1 (``camera.shade_hits``'s rules)."""
    out = np.empty(dirs.shape[0])
    _shade_kernel(
        np.ascontiguousarray(origins, np.float64),
        np.ascontiguousarray(dirs, np.float64),
        np.ascontiguousarray(dist, np.float64),
        np.ascontiguousarray(hit, np.int64),
        np.ascontiguousarray(normals, np.float64),
        np.ascontiguousarray(boxes, np.float64).reshape(-1, 7),
        np.ascontiguousarray(box_albedo, np.float64),
        np.ascontiguousarray(ground_albedo, np.float64),
        np.ascontiguousarray(SUN_DIRECTION, np.float64),
        out,
    )
    return out
