"""DynMeanVFE / DynPillarVFE against per-voxel Python references, edge cases included (points on
the range's far edge, below and above it in z, an empty batch)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pcdet_ev.models.backbones_3d.vfe import DynamicMeanVFE, DynamicPillarVFE

PCR = [0.0, -4.0, -2.0, 8.0, 4.0, 4.0]
VOXEL = [0.5, 0.5, 0.75]
GRID = [16, 16, 8]


def cloud(n=600, seed=0):
    rng = np.random.default_rng(seed)
    pts = np.column_stack(
        [
            rng.integers(0, 2, n),
            rng.uniform(-0.5, 8.5, n),
            rng.uniform(-4.5, 4.5, n),
            rng.uniform(-2.5, 4.5, n),
            rng.uniform(0, 1, (n, 2)),
        ]
    )
    pts[:5, 1] = 8.0  # on the far edge: outside (floor gives cell 16)
    pts[5:10, 3] = -2.0  # on the floor: inside
    pts[10:20] = pts[20]  # duplicates in one voxel
    return torch.tensor(pts, dtype=torch.float32)


def voxel_of(p, axes):
    return tuple(int(math.floor((p[1 + a] - PCR[a]) / VOXEL[a])) for a in axes)


def test_dyn_mean_vfe_equals_the_mean_per_voxel():
    pts = cloud()
    vfe = DynamicMeanVFE({}, 5, VOXEL, GRID, PCR)
    out = vfe({"points": pts.clone()})
    groups = {}
    for p in pts.numpy():
        c = voxel_of(p, range(3))
        if all(0 <= c[a] < GRID[a] for a in range(3)):
            groups.setdefault((int(p[0]), *c), []).append(p[1:])
    keys = sorted(groups)  # (b, x, y, z): the key order
    coords = out["voxel_coords"].numpy()
    assert [(b, x, y, z) for b, z, y, x in coords.tolist()] == keys
    want = np.array([np.mean(groups[k], axis=0) for k in keys])
    np.testing.assert_allclose(out["voxel_features"].numpy(), want, rtol=1e-5, atol=1e-6)
    assert out["voxel_coords"].dtype == torch.int32


def reference_pillars(pts, layers, use_abs=True, with_distance=False):
    """Per pillar, PFN layers (eval mode) as plain loops: {(b, x, y): feature}."""
    groups = {}
    for p in pts.numpy().astype(np.float64):
        c = voxel_of(p, range(2))
        if all(0 <= c[a] < GRID[a] for a in range(2)):
            groups.setdefault((int(p[0]), *c), []).append(p)
    out = {}
    for key, rows in groups.items():
        rows = np.array(rows)
        xyz = rows[:, 1:4]
        centre = [
            key[1] * VOXEL[0] + VOXEL[0] / 2 + PCR[0],
            key[2] * VOXEL[1] + VOXEL[1] / 2 + PCR[1],
            VOXEL[2] / 2 + PCR[2],
        ]
        raw = rows[:, 1:] if use_abs else rows[:, 4:]
        feats = [raw, xyz - xyz.mean(axis=0), xyz - np.array(centre)]
        if with_distance:
            feats.append(np.linalg.norm(xyz, axis=1, keepdims=True))
        x = np.concatenate(feats, axis=1)
        for i, layer in enumerate(layers):
            w = layer.linear.weight.detach().double().numpy()
            y = x @ w.T
            if layer.norm is not None:
                n = layer.norm
                y = (y - n.running_mean.double().numpy()) / np.sqrt(
                    n.running_var.double().numpy() + n.eps
                )
                y = y * n.weight.detach().double().numpy() + n.bias.detach().double().numpy()
            y = np.maximum(y, 0)
            top = y.max(axis=0)
            x = (
                top
                if i == len(layers) - 1
                else np.concatenate([y, np.repeat(top[None], len(y), 0)], axis=1)
            )
        out[key] = x
    return out


@pytest.mark.parametrize("use_abs,with_distance", [(True, False), (False, True)])
def test_dyn_pillar_vfe_equals_a_per_pillar_reference(use_abs, with_distance):
    torch.manual_seed(0)
    cfg = {"USE_ABSLOTE_XYZ": use_abs, "WITH_DISTANCE": with_distance, "NUM_FILTERS": [32, 16]}
    vfe = DynamicPillarVFE(cfg, 5, VOXEL, GRID, PCR).eval()
    for layer in vfe.pfn_layers:  # non-trivial running statistics
        layer.norm.running_mean.uniform_(-0.2, 0.2)
        layer.norm.running_var.uniform_(0.5, 2.0)
        layer.norm.weight.data.uniform_(0.5, 1.5)
        layer.norm.bias.data.uniform_(-0.1, 0.1)
    pts = cloud(seed=1)
    pts[30:35, 3] = 9.0  # far above the range: a pillar spans all z
    with torch.no_grad():
        out = vfe({"points": pts.clone()})
    ref = reference_pillars(pts, vfe.pfn_layers, use_abs, with_distance)
    keys = sorted(ref)
    coords = out["voxel_coords"].numpy()
    assert np.all(coords[:, 1] == 0)
    assert [(b, x, y) for b, _, y, x in coords.tolist()] == keys
    np.testing.assert_allclose(
        out["pillar_features"].numpy(), np.array([ref[k] for k in keys]), rtol=1e-4, atol=1e-5
    )
    assert out["voxel_features"] is out["pillar_features"]


def test_no_points_gives_no_voxels():
    empty = torch.zeros(0, 6)
    out = DynamicMeanVFE({}, 5, VOXEL, GRID, PCR)({"points": empty})
    assert out["voxel_features"].shape == (0, 5) and out["voxel_coords"].shape == (0, 4)
    vfe = DynamicPillarVFE({"NUM_FILTERS": [8, 8]}, 5, VOXEL, GRID, PCR).eval()
    out = vfe({"points": empty})
    assert out["pillar_features"].shape == (0, 8)
    with pytest.raises(ValueError, match=r"points: expected shape \(N, 6\)"):
        vfe({"points": torch.zeros(3, 4)})
