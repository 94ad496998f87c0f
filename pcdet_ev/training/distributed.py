"""torch.distributed set-up for `--launcher pytorch` (torchrun): gloo on CPU, nccl on CUDA."""

from __future__ import annotations

import os
from typing import Any, List, Optional, Tuple

import torch
import torch.distributed as dist

from ..utils.common_utils import unwrap_model  # noqa: F401  (one home; re-exported)

__all__ = ["gather_objects", "get_dist_info", "init_dist_pytorch", "model_device", "unwrap_model"]


def init_dist_pytorch(
    tcp_port: Optional[int] = None, local_rank: Optional[int] = None, backend: Optional[str] = None
) -> Tuple[int, int]:
    """Joins the process group torchrun describes (RANK, WORLD_SIZE, MASTER_ADDR/PORT in the
    environment); returns (world_size, rank). Backend: nccl when CUDA is available, else gloo.
    `tcp_port` is used as MASTER_PORT only when torchrun did not set one."""
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        raise RuntimeError(
            "--launcher pytorch: RANK / WORLD_SIZE are not set; start the script with "
            "torchrun --nproc_per_node N (tools/scripts/dist_train.sh)"
        )
    os.environ.setdefault("MASTER_ADDR", "127.0.0.1")
    if tcp_port is not None:
        os.environ.setdefault("MASTER_PORT", str(tcp_port))
    if local_rank is None:
        local_rank = int(os.environ.get("LOCAL_RANK", 0))
    use_cuda = torch.cuda.is_available()
    backend = backend or ("nccl" if use_cuda else "gloo")
    if use_cuda:
        torch.cuda.set_device(local_rank % torch.cuda.device_count())
    if not dist.is_initialized():
        dist.init_process_group(backend=backend)
    return dist.get_world_size(), dist.get_rank()


def get_dist_info() -> Tuple[int, int]:
    """(rank, world_size); (0, 1) without torch.distributed."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def model_device(local_rank: int = 0) -> torch.device:
    """The device this process trains on: its CUDA device when there is one, else the CPU."""
    if torch.cuda.is_available():
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    return torch.device("cpu")


def gather_objects(obj: Any) -> List[Any]:
    """Every rank's `obj`, in rank order (just [obj] without torch.distributed)."""
    rank, world = get_dist_info()
    if world == 1:
        return [obj]
    out: List[Any] = [None] * world
    dist.all_gather_object(out, obj)
    return out
