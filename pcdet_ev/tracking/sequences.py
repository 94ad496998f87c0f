"""Frames of a split ordered by sequence: neighbour lookups for the baselines and the walks of
the Kalman tracker (by ``sequence_name`` and ``sample_idx``)."""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from ..utils.frames import frame_id_of

__all__ = ["FrameTable", "ordered_sequences", "sample_index"]


def sample_index(info: Mapping[str, Any]) -> int:
    """info["sample_idx"] as an int, or ValueError naming the frame."""
    try:
        return int(info["sample_idx"])
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"info of frame '{frame_id_of(info)}': field 'sample_idx' must be an integer frame "
            f"number to find neighbouring frames, got {info['sample_idx']!r}"
        ) from err


class FrameTable:
    """Infos indexed by frame id and by (sequence_name, sample_idx) for neighbour lookups."""

    def __init__(self, infos: Sequence[Mapping[str, Any]], context: Sequence[Mapping[str, Any]]):
        self.frame_ids: List[str] = []
        self.by_seq: Dict[Tuple[str, int], Mapping[str, Any]] = {}
        seen = set()
        for label, group in (("infos", infos), ("context_infos", context)):
            if not isinstance(group, (list, tuple)):
                raise ValueError(f"{label}: expected a list of info dicts")
            for i, info in enumerate(group):
                if not isinstance(info, Mapping):
                    raise ValueError(f"{label}[{i}]: expected an info dict")
                frame_id = frame_id_of(info)
                if frame_id in seen:
                    if label == "context_infos":
                        continue  # context may repeat frames that are predicted
                    raise ValueError(f"{label}[{i}]: frame '{frame_id}' appears twice")
                seen.add(frame_id)
                if label == "infos":
                    self.frame_ids.append(frame_id)
                if "sequence_name" in info and "sample_idx" in info:
                    try:
                        key = (str(info["sequence_name"]), sample_index(info))
                    except ValueError:
                        continue  # neighbour() reports it if a baseline needs it
                    self.by_seq[key] = info

    def neighbour(
        self, info: Mapping[str, Any], step: int, max_gap: int
    ) -> Tuple[Optional[Mapping[str, Any]], int]:
        """The nearest info `step` (+1 next, -1 previous) direction within max_gap samples."""
        if "sequence_name" not in info or "sample_idx" not in info:
            raise ValueError(
                f"info of frame '{frame_id_of(info)}': needs 'sequence_name' and 'sample_idx' "
                "to find its neighbouring frames"
            )
        seq, idx = str(info["sequence_name"]), sample_index(info)
        for gap in range(1, max_gap + 1):
            other = self.by_seq.get((seq, idx + step * gap))
            if other is not None:
                return other, gap
        return None, 0


def ordered_sequences(
    infos: Sequence[Mapping[str, Any]], table: FrameTable
) -> Dict[str, List[Tuple[int, Mapping[str, Any]]]]:
    """{sequence_name: [(sample_idx, info)] sorted} of every predicted and context frame."""
    for info in infos:
        if "sequence_name" not in info or "sample_idx" not in info:
            raise ValueError(
                f"info of frame '{frame_id_of(info)}': needs 'sequence_name' and 'sample_idx' "
                "to order the frames of its sequence"
            )
        sample_index(info)
    by_seq: Dict[str, List[Tuple[int, Mapping[str, Any]]]] = {}
    for (seq, idx), info in table.by_seq.items():
        by_seq.setdefault(seq, []).append((idx, info))
    return {seq: sorted(frames, key=lambda item: item[0]) for seq, frames in by_seq.items()}
