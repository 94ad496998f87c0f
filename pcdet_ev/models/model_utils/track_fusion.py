"""TRACK_FUSION: the event head's motion blended with a tracker's, per class and track age.

An Ev3DOD model with ``MODEL.TRACK_FUSION`` (test time only; training is unchanged) moves each
box B0 by a blend of two estimates of the same motion: the V3D-EF head's, from the events of
[0, t), and the constant-velocity motion of the box's Kalman track over the past active frames
(``batch_dict['track_prior']``, as ``online_kalman_motion``). Per motion code (the head's
``encode_motion`` layout, in B0's frame)

    code_t = w * code_events + (1 - w) * t * code_track

with one weight for the translation and one for the heading change per class and track-age
bucket (the track's number of updates, cut at ``HITS_EDGES``; a tentative track has 0 updates
and no motion, so there w only scales the event motion). The weights are fitted by least
squares on the training split, not tuned on val (``tools/fit_track_fusion.py``,
``pcdet_ev.evaluation.track_fusion``): a young track knows little of the motion and the events
carry it; a long track's velocity is better than what 10-90 ms of events show.

The two estimates are independent, so where they disagree the blended box is likely off. With
``SCORE_DECAY`` (per class, per metre) each box's score at t is also scaled by

    exp(-a * || d_events - d_track ||)

with d the BEV displacements (metres) of the box over [0, t) by the head and by the track (a
tentative track's is zero). It is 1 at t = 0, so it ranks a box whose motion is uncertain below
one whose motion both sources agree on; ``a`` is fitted on the training split for the AP it
gives (``fit_score_decay``), like the weights.
"""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Sequence

import torch

from ...config import values
from ...config.errors import ConfigError
from ...config.keys import REQUIRED, Key, read

__all__ = ["TRACK_FUSION_KEYS", "TrackFusion"]

TRACK_FUSION_KEYS = {
    "HITS_EDGES": Key(
        "list of increasing int >= 1",
        REQUIRED,
        "the track-age buckets' lower edges (updates); bucket 0 is below the first edge (a "
        "tentative track)",
    ),
    "EVENT_WEIGHT": Key(
        "mapping class name -> {TRANSLATION: [w per bucket], HEADING: [w per bucket]}",
        REQUIRED,
        "the event motion's share, in [0, 1] (1 = the event head alone); every class of "
        "CLASS_NAMES",
    ),
    "SCORE_DECAY": Key(
        "mapping class name -> a >= 0 (per metre)",
        None,
        "scores times exp(-a * BEV distance between the head's and the track's displacement); "
        "every class of CLASS_NAMES",
        "scores unchanged",
    ),
}
_PARTS = ("TRANSLATION", "HEADING")


class TrackFusion:
    """The TRACK_FUSION section, checked: per (class, bucket) weights for the blend."""

    CONFIG_KEYS = TRACK_FUSION_KEYS

    def __init__(self, cfg: Mapping[str, Any], class_names: Sequence[str], where: str) -> None:
        values.check_keys(cfg, TRACK_FUSION_KEYS, where)
        edges = read(cfg, TRACK_FUSION_KEYS, "HITS_EDGES")
        if (
            not values.is_list(edges)
            or not edges
            or not all(values.is_int(e, numpy=False) and e >= 1 for e in edges)
            or any(b <= a for a, b in zip(edges, edges[1:]))
        ):
            raise values.fail(f"{where}.HITS_EDGES", "a list of increasing ints >= 1", edges)
        self.hits_edges: List[int] = [int(e) for e in edges]
        num_buckets = len(edges) + 1
        weights = read(cfg, TRACK_FUSION_KEYS, "EVENT_WEIGHT")
        if not isinstance(weights, Mapping):
            raise ConfigError(f"{where}.EVENT_WEIGHT: expected a mapping class -> weights")
        unknown = [c for c in weights if c not in class_names]
        missing = [c for c in class_names if c not in weights]
        if unknown or missing:
            raise ConfigError(
                f"{where}.EVENT_WEIGHT: expected one entry per class of CLASS_NAMES "
                f"{list(class_names)} (unknown: {unknown}, missing: {missing})"
            )
        table = torch.ones(len(class_names) + 1, num_buckets, 2)  # row 0: padding label
        for label, name in enumerate(class_names, start=1):
            entry = weights[name]
            if not isinstance(entry, Mapping) or set(entry) != set(_PARTS):
                raise ConfigError(
                    f"{where}.EVENT_WEIGHT.{name}: expected {{TRANSLATION: [...], HEADING: "
                    f"[...]}}, got {entry!r}"
                )
            for j, part in enumerate(_PARTS):
                weight_list = entry[part]
                if (
                    not values.is_list(weight_list)
                    or len(weight_list) != num_buckets
                    or not all(_is_number_in(v, 0.0, 1.0) for v in weight_list)
                ):
                    raise ConfigError(
                        f"{where}.EVENT_WEIGHT.{name}.{part}: expected {num_buckets} weights in "
                        f"[0, 1] (one per HITS_EDGES bucket), got {weight_list!r}"
                    )
                table[label, :, j] = torch.tensor([float(v) for v in weight_list])
        self.table = table  # (1 + classes, buckets, 2)
        self.score_decay = _score_decay(
            read(cfg, TRACK_FUSION_KEYS, "SCORE_DECAY"), class_names, where
        )

    @property
    def decays_scores(self) -> bool:
        """Whether SCORE_DECAY scales any class's scores."""
        return self.score_decay is not None and bool((self.score_decay > 0).any())

    def weights(self, labels: torch.Tensor, hits: torch.Tensor) -> torch.Tensor:
        """Event weights (B, R, 2) [translation, heading] of RoIs with labels (B, R) (1-based,
        0 padding) and their tracks' hits (B, R) (0: none or tentative)."""
        edges = torch.tensor(self.hits_edges, dtype=hits.dtype, device=hits.device)
        bucket = torch.bucketize(hits.contiguous(), edges, right=True)
        table = self.table.to(hits.device)
        return table[labels.long().clamp(0, table.shape[0] - 1), bucket]

    @staticmethod
    def fuse(
        codes: torch.Tensor, prior: torch.Tensor, weights: torch.Tensor, times: torch.Tensor
    ) -> torch.Tensor:
        """Blended codes (B, S, R, 4) from the head's codes (B, S, R, 4) of the windows times
        (B, S), the tracks' codes per period prior (B, R, >= 4) (motion_coding.prior_codes) and
        weights (B, R, 2) (``weights``)."""
        w = torch.cat((weights[..., 0:1].expand(-1, -1, 3), weights[..., 1:2]), dim=-1)
        w = w[:, None].to(codes.dtype)
        track = prior[:, None, :, 0:4].to(codes.dtype) * times[:, :, None, None].to(codes.dtype)
        return w * codes + (1.0 - w) * track

    def score_factor(
        self,
        codes: torch.Tensor,
        prior: torch.Tensor,
        times: torch.Tensor,
        rois: torch.Tensor,
        labels: torch.Tensor,
    ) -> torch.Tensor:
        """Score factors (B, S, R) exp(-a * disagreement) of the head's codes (B, S, R, 4) (before
        ``fuse``) against the tracks' codes per period prior (B, R, >= 4) over the windows times
        (B, S), for rois (B, R, 7) with labels (B, R) (1-based, 0 padding); all 1 without
        SCORE_DECAY."""
        if self.score_decay is None:
            return codes.new_ones(codes.shape[:3])
        track = prior[:, None, :, 0:2].to(codes.dtype) * times[:, :, None, None].to(codes.dtype)
        diag = torch.sqrt(rois[..., 3] ** 2 + rois[..., 4] ** 2).clamp(min=1e-3)
        # The codes are in B0's frame over its diagonal; a rotation keeps the distance.
        distance = torch.linalg.norm(codes[..., 0:2] - track, dim=-1)
        distance = distance * diag[:, None].to(codes.dtype)
        decay = self.score_decay.to(codes.device, codes.dtype)
        rate = decay[labels.long().clamp(0, decay.shape[0] - 1)]
        return torch.exp(-rate[:, None] * distance)

    def as_config(self, class_names: Sequence[str]) -> Dict[str, Any]:
        """The section back as a plain mapping (round-trips through the constructor)."""
        decay = {}
        if self.score_decay is not None:
            rates = [round(float(v), 4) for v in self.score_decay[1:]]
            decay = {"SCORE_DECAY": dict(zip(class_names, rates))}
        return {
            "HITS_EDGES": list(self.hits_edges),
            "EVENT_WEIGHT": {
                name: {
                    part: [round(float(v), 4) for v in self.table[label, :, j]]
                    for j, part in enumerate(_PARTS)
                }  # fmt: skip
                for label, name in enumerate(class_names, start=1)
            },
            **decay,
        }


def _score_decay(decay: Any, class_names: Sequence[str], where: str) -> Optional[torch.Tensor]:
    """SCORE_DECAY checked -> rates (1 + classes,) per metre (row 0: padding), or None."""
    if decay is None:
        return None
    if not isinstance(decay, Mapping) or set(decay) != set(class_names):
        raise ConfigError(
            f"{where}.SCORE_DECAY: expected one rate per class of CLASS_NAMES "
            f"{list(class_names)}, got {decay!r}"
        )
    bad = {c: v for c, v in decay.items() if not _is_number_in(v, 0.0, 1e3)}
    if bad:
        raise ConfigError(f"{where}.SCORE_DECAY: expected rates >= 0 (per metre), got {bad!r}")
    return torch.tensor([0.0] + [float(decay[c]) for c in class_names])


def _is_number_in(value: Any, low: float, high: float) -> bool:
    """A Python int or float (not a bool) in [low, high]."""
    return values.is_number(value, numpy=False) and values.in_range(value, low, high)
