"""Copy a training checkpoint without its optimizer state, for shipping under checkpoints/.

    python tools/ship_checkpoint.py output/.../ckpt/checkpoint_epoch_8.pth \\
        checkpoints/ev_synth_models/centerpoint_res.pth

The result is still OpenPCDet's checkpoint dict (epoch, it, model_state, version;
optimizer_state None), so `tools/test.py --ckpt` and `--pretrained_model` read it; it cannot
resume training (no optimizer state). `--half` stores the float weights as float16 (half the
size; loading casts them back to the model's float32), for models above the 20 MB the
repository ships; evaluate the shipped file itself for the figures you publish. A missing or
unreadable checkpoint, or an existing dst without `--overwrite`, prints one `error: ...` line
and exits with code 2 (--debug or PCDET_EV_DEBUG=1: with the traceback).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pcdet_ev.training.checkpoint import read_checkpoint, save_checkpoint
from pcdet_ev.training.tool_utils import run_tool
from pcdet_ev.utils.cli import add_debug_argument


def main(argv: list) -> None:
    parser = argparse.ArgumentParser(description="Strip a checkpoint's optimizer state")
    parser.add_argument("src")
    parser.add_argument("dst")
    parser.add_argument("--half", action="store_true", help="store float weights as float16")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dst")
    add_debug_argument(parser)
    args = parser.parse_args(argv)
    state = read_checkpoint(args.src)
    dst = Path(args.dst)
    if dst.exists() and not args.overwrite:
        raise FileExistsError(f"{dst}: exists (pass --overwrite to replace it)")
    state["optimizer_state"] = None
    # pcdet_ev < 0.2 also stored every module under module_list.N: the weights once suffice
    state["model_state"] = {
        k: (v.half() if args.half and v.is_floating_point() else v)
        for k, v in state["model_state"].items()
        if not k.startswith("module_list.")
    }
    path = save_checkpoint(state, Path(args.dst))
    size = path.stat().st_size / 2**20
    print(f"{path}: epoch {state.get('epoch')}, iteration {state.get('it')}, {size:.1f} MB")


if __name__ == "__main__":
    run_tool(main, sys.argv[1:])
