"""Dataset preparation: ``python tools/create_data.py ev_synth --out DIR [generator options]``.

``ev_synth`` forwards its options to ``python -m pcdet_ev.datasets.synthetic`` (same code; a
non-empty --out is refused unless --overwrite). A bad argument prints one `error: ...` line and
exits with code 2 (--debug or PCDET_EV_DEBUG=1: with the traceback).
"""

from __future__ import annotations

import sys
from typing import List, Optional

from pcdet_ev.utils.cli import run_cli


def main(argv: Optional[List[str]] = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: create_data.py ev_synth --out DIR [--cfg CFG] [--sequences N] [--frames F] "
              "[--seed S] [--workers W] [--val N] [--oracle] [--voxels] [--overwrite] [--debug] "
              "(ev_synth --help: every option)")  # fmt: skip
        return
    kind, rest = argv[0], argv[1:]
    if kind == "ev_synth":
        from pcdet_ev.datasets.synthetic.__main__ import main as synth_main

        synth_main(rest, prog="create_data.py ev_synth")
        return
    raise ValueError(f"create_data.py: unknown dataset {kind!r} (known: ev_synth)")


if __name__ == "__main__":
    sys.exit(run_cli(main))
