"""Training curves: TensorBoard's SummaryWriter when `tensorboard` is installed, else a CSV.

Either way the curves go to `<output>/tensorboard/`; the CSV (`scalars.csv`: tag, step, value,
wall time) is written too, so a run can be plotted without TensorBoard.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path
from typing import Any, Optional

__all__ = ["ScalarLog"]


class ScalarLog:
    """`add_scalar(tag, value, step)` to tensorboard/ (if installed) and tensorboard/scalars.csv."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._writer: Optional[Any] = None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard is optional: pip install tensorboard
            SummaryWriter = None
        if SummaryWriter is not None:
            self._writer = SummaryWriter(log_dir=str(self.log_dir))
        self._csv_file = open(self.log_dir / "scalars.csv", "a", newline="")
        self._csv = csv.writer(self._csv_file)
        self._last_flush = time.time()

    def add_scalar(self, tag: str, value: float, step: int) -> None:
        if self._writer is not None:
            self._writer.add_scalar(tag, value, step)
        self._csv.writerow([tag, int(step), f"{float(value):.6g}", f"{time.time():.3f}"])
        if time.time() - self._last_flush > 10:
            self.flush()

    def flush(self) -> None:
        self._csv_file.flush()
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        self.flush()
        self._csv_file.close()
        if self._writer is not None:
            self._writer.close()
