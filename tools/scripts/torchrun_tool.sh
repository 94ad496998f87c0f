#!/usr/bin/env bash
# torchrun around one of the tools (gloo on CPU, nccl on CUDA), shared by dist_train.sh and
# dist_test.sh:  torchrun_tool.sh TOOL.py NPROC [tool args]
# Several machines: set NNODES, NODE_RANK and RDZV_ENDPOINT=host:port on each node.
set -euo pipefail
TOOL=${1:?usage: torchrun_tool.sh TOOL.py NPROC [args]}
NPROC=${2:?usage: torchrun_tool.sh TOOL.py NPROC [args]}
shift 2
HERE="$(cd "$(dirname "$0")/.." && pwd)"
PYTHON=${PYTHON:-python}
if [ -n "${RDZV_ENDPOINT:-}" ]; then
  exec "$PYTHON" -m torch.distributed.run --nproc_per_node "$NPROC" --nnodes "${NNODES:-1}" \
    --node_rank "${NODE_RANK:-0}" --rdzv_backend c10d --rdzv_endpoint "$RDZV_ENDPOINT" \
    "$HERE/$TOOL" --launcher pytorch "$@"
fi
PORT=${PORT:-$(( 29500 + RANDOM % 1000 ))}
exec "$PYTHON" -m torch.distributed.run --nproc_per_node "$NPROC" --master_port "$PORT" \
  "$HERE/$TOOL" --launcher pytorch "$@"
