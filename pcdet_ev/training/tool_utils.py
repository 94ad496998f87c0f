"""What tools/train.py and tools/test.py share: config loading, output folders, set-up."""

from __future__ import annotations

import argparse
import datetime
import os
import re
import sys
from pathlib import Path
from typing import Any, Optional, Tuple

from ..config import ROOT_DIR, load_config
from ..utils.cli import add_debug_argument, run_cli

__all__ = [
    "add_common_arguments",
    "add_oracle_cache_argument",
    "experiment_dir",
    "load_tool_config",
    "oracle_cache_dir",
    "track_prior_cache_dir",
    "run_tool",
    "setup_distributed",
]


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags train.py and test.py share (OpenPCDet's names); `--set` is added last by the tool."""
    parser.add_argument("--cfg_file", type=str, required=True, help="the config YAML")
    parser.add_argument(
        "--batch_size",
        type=int,
        default=None,
        help="total batch size (split over processes); default "
        "OPTIMIZATION.BATCH_SIZE_PER_GPU per process",
    )
    parser.add_argument("--workers", type=int, default=2, help="DataLoader workers per process")
    parser.add_argument("--extra_tag", type=str, default="default", help="experiment sub-folder")
    parser.add_argument("--ckpt", type=str, default=None, help="checkpoint to start from / test")
    parser.add_argument(
        "--launcher",
        choices=["none", "pytorch"],
        default="none",
        help="pytorch: started by torchrun (DDP: gloo on CPU, nccl on CUDA)",
    )
    parser.add_argument(
        "--tcp_port", type=int, default=18888, help="MASTER_PORT when torchrun did not set one"
    )
    parser.add_argument(
        "--local_rank",
        "--local-rank",
        type=int,
        default=None,
        help="set by the launcher (default: env LOCAL_RANK)",
    )
    parser.add_argument(
        "--output_dir",
        type=str,
        default=None,
        help="experiment folder (default output/<cfg path>/<extra_tag>)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch intra-op threads per process (default: torch's choice)",
    )
    parser.add_argument("--no_progress", action="store_true", help="no tqdm bars")
    add_debug_argument(parser)


def add_oracle_cache_argument(parser: argparse.ArgumentParser) -> None:
    """--oracle_cache: train.py's end-of-training evaluation and test.py read and write the same
    cache, so testing the checkpoint train.py just evaluated does not rerun oracle_sensor."""
    parser.add_argument(
        "--oracle_cache",
        default=str(ROOT_DIR / "output" / "cache" / "oracle_sensor"),
        help="folder of cached oracle_sensor predictions, keyed by the stage-1 weights and "
        "the data ('none': always recompute)",
    )


def oracle_cache_dir(args: argparse.Namespace) -> Optional[Path]:
    """The --oracle_cache folder, None for 'none' (eval_one_epoch's oracle_cache_dir)."""
    return None if args.oracle_cache == "none" else Path(args.oracle_cache)


def track_prior_cache_dir(args: argparse.Namespace) -> Optional[Path]:
    """Where MOTION_PRIOR models cache their track prior tables: beside the oracle cache
    (``<--oracle_cache>/../track_prior``), None with --oracle_cache none."""
    cache = oracle_cache_dir(args)
    return None if cache is None else cache.parent / "track_prior"


def load_tool_config(args: argparse.Namespace) -> Any:
    """`pcdet_ev.config.load_config` of --cfg_file and --set, with TAG and EXP_GROUP_PATH set
    as OpenPCDet's train.py does."""
    cfg = load_config(args.cfg_file, args.set_cfgs, getattr(args, "strict_official", False))
    path = Path(args.cfg_file)
    parts = path.with_suffix("").parts
    if "cfgs" in parts:  # the path below the last cfgs/ folder, as OpenPCDet's output layout
        idx = len(parts) - 1 - parts[::-1].index("cfgs")
        group = parts[idx + 1 : -1]
    else:
        group = ()
    cfg.TAG = path.stem
    cfg.EXP_GROUP_PATH = "/".join(group)
    return cfg


def experiment_dir(cfg: Any, args: argparse.Namespace) -> Path:
    """output/<cfg path below cfgs/ without .yaml>/<extra_tag> under the repo root, or
    --output_dir."""
    if args.output_dir:
        return Path(args.output_dir).resolve()
    group = Path(cfg.EXP_GROUP_PATH) if cfg.EXP_GROUP_PATH else Path()
    return ROOT_DIR / "output" / group / cfg.TAG / args.extra_tag


def setup_distributed(args: argparse.Namespace) -> Tuple[bool, int, int, int]:
    """(dist, world_size, rank, local_rank) for --launcher."""
    if args.launcher == "none":
        return False, 1, 0, 0
    from .distributed import init_dist_pytorch

    local_rank = args.local_rank
    if local_rank is None:
        local_rank = int(os.environ.get("LOCAL_RANK", 0))
    world, rank = init_dist_pytorch(args.tcp_port, local_rank)
    return True, world, rank, local_rank


def log_file_name(prefix: str) -> str:
    return f"{prefix}_{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}.txt"


def epoch_of_checkpoint(path: Path, state_epoch: Optional[int]) -> str:
    match = re.search(r"checkpoint_epoch_(\d+)", Path(path).name)
    if match:
        return match.group(1)
    return str(state_epoch) if state_epoch is not None else "no_number"


def run_tool(main_fn: Any, argv: Optional[list] = None) -> None:
    """Runs a tool's main and exits with its code (pcdet_ev.utils.cli.run_cli): a config, file
    or value problem prints one `error:` line, exit 2; `--debug` adds the traceback."""
    sys.exit(run_cli(main_fn, argv))
