#!/usr/bin/env bash
# DDP training with torchrun (gloo on CPU, nccl on CUDA), one process per CPU slot or GPU:
#   tools/scripts/dist_train.sh NPROC --cfg_file cfgs/... [train.py flags]
# Several machines: set NNODES, NODE_RANK and RDZV_ENDPOINT=host:port on each, e.g.
#   NNODES=2 NODE_RANK=0 RDZV_ENDPOINT=10.0.0.1:29400 tools/scripts/dist_train.sh 8 --cfg_file ...
exec "$(dirname "$0")/torchrun_tool.sh" train.py "$@"
