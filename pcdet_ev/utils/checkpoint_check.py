"""Checks a checkpoint must pass before its weights are used (docs/BAD_INPUT.md, "Checkpoints").

A checkpoint that reads back is not yet a good one: flipped bytes in a record, a diverged run's
`inf` / NaN weights or weights cast to another dtype load without complaint and give boxes that
look normal or none at all. So, when loaded:

- the archive: every record of a zip checkpoint (torch >= 1.6) passes its CRC check, and a file
  that is neither a zip nor a legacy torch pickle is refused (``check_archive``);
- the state: ``model_state`` maps names to tensors, and every floating tensor is finite
  (``check_model_state``);
- against the model: each tensor's dtype is of the model's kind (floating, integer or bool;
  floating widths may differ, as fp16 exports do) (``check_dtypes``).

Each failure is one ValueError naming the file and the key.
"""

from __future__ import annotations

import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Union

import torch

__all__ = ["CorruptCheckpointError", "check_archive", "check_dtypes", "check_model_state"]

PathLike = Union[str, Path]
_LEGACY_MAGIC = b"\x80"  # a legacy torch file is a pickle: protocol 2+ opcode PROTO first


class CorruptCheckpointError(ValueError):
    """A file that is not a torch checkpoint, or one whose archive is damaged; the message
    names the file (readers re-raise it as it is)."""


def check_archive(path: PathLike) -> None:
    """Refuses a file that is not a torch checkpoint, or a zip one with a record failing its
    CRC check (ValueError naming the file and the record)."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(4)
    if zipfile.is_zipfile(path):
        try:
            with zipfile.ZipFile(path) as archive:
                bad = archive.testzip()
        except (zipfile.BadZipFile, OSError, EOFError, RuntimeError) as err:
            raise CorruptCheckpointError(
                f"{path}: the checkpoint archive is corrupt ({err})"
            ) from None
        if bad is not None:
            raise CorruptCheckpointError(
                f"{path}: the checkpoint archive is corrupt: record '{bad}' fails its CRC check "
                "(a damaged copy or an interrupted download?)"
            )
        return
    if not head.startswith(_LEGACY_MAGIC):
        raise CorruptCheckpointError(
            f"{path}: not a PyTorch checkpoint (neither a zip archive nor a legacy torch file; "
            f"it starts with {head!r})"
        )


def check_model_state(model_state: Any, source: str, key: str = "model_state") -> None:
    """`model_state` must map str names to tensors with finite floating values (ValueError
    naming `source` and the key)."""
    if not isinstance(model_state, Mapping):
        raise ValueError(
            f"{source}: '{key}' is a {type(model_state).__name__}, expected a dict of "
            "parameter name -> tensor"
        )
    for name, value in model_state.items():
        if not isinstance(value, torch.Tensor):
            raise ValueError(
                f"{source}: {key}['{name}'] is a {type(value).__name__}, expected a tensor"
            )
        if value.is_floating_point() or value.is_complex():
            bad = int((~torch.isfinite(value)).sum())
            if bad:
                raise ValueError(
                    f"{source}: {key}['{name}'] holds {bad} non-finite values (inf or NaN) of "
                    f"{value.numel()}: a diverged or damaged checkpoint"
                )


def _kind(dtype: torch.dtype) -> str:
    if dtype == torch.bool:
        return "bool"
    if dtype.is_floating_point:
        return "floating"
    if dtype.is_complex:
        return "complex"
    return "integer"


def check_dtypes(
    model_state: Mapping[str, torch.Tensor],
    reference: Mapping[str, torch.Tensor],
    source: str,
    key: str = "model_state",
) -> None:
    """Every tensor of `model_state` whose name the model has is of the model tensor's kind
    (floating, integer, bool; ValueError naming `source` and the key)."""
    for name, value in model_state.items():
        target = reference.get(name)
        if target is None or not isinstance(value, torch.Tensor):
            continue
        if _kind(value.dtype) != _kind(target.dtype):
            raise ValueError(
                f"{source}: {key}['{name}'] is {value.dtype}, but the model's is "
                f"{target.dtype} (weights cast to another type?)"
            )
