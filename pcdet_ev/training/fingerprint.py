"""`active_fingerprint`: the cache key of everything computed from a stage-1 detector's
active-time boxes (the oracle_sensor predictions, the track-prior table)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch

from ..utils.common_utils import unwrap_model
from ..utils.frames import frame_id_of

__all__ = ["active_fingerprint"]


def active_fingerprint(model: torch.nn.Module, dataset: Any) -> str:
    """sha1 of what the active-time detections depend on: the stage-1 weights (those of
    `model.active_state_dict()` where the model has it, e.g. Ev3DOD's frozen stage 1) and the
    dataset's frames and point / image processing, so a stage-1 detector and an Ev3DOD built on
    it share their `oracle_sensor` predictions."""
    model = unwrap_model(model)
    state = model.active_state_dict() if hasattr(model, "active_state_dict") else model.state_dict()
    digest = hashlib.sha1()
    for key in sorted(state):
        if key == "global_step":
            continue
        digest.update(key.encode())
        digest.update(state[key].detach().float().cpu().numpy().tobytes())
    cfg = dataset.dataset_cfg
    facts = {
        "root": str(Path(dataset.root_path).resolve()),
        "frames": [frame_id_of(info) for info in dataset.infos],
        **{
            k: cfg.get(k)
            for k in (
                "POINT_CLOUD_RANGE",
                "DATA_PROCESSOR",
                "POINT_FEATURE_ENCODING",
                "IMAGE_SCALE",
            )
        },
    }
    digest.update(json.dumps(facts, sort_keys=True, default=str).encode())
    return digest.hexdigest()[:16]
