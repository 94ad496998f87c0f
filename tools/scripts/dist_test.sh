#!/usr/bin/env bash
# DDP evaluation with torchrun (gloo on CPU, nccl on CUDA): one process per GPU or CPU slot.
#   tools/scripts/dist_test.sh NPROC --cfg_file cfgs/... [test.py flags]
# Several machines: set NNODES, NODE_RANK and RDZV_ENDPOINT=host:port on each, e.g.
#   NNODES=2 NODE_RANK=0 RDZV_ENDPOINT=10.0.0.1:29400 tools/scripts/dist_test.sh 8 --cfg_file ...
set -euo pipefail
NPROC=${1:?usage: dist_test.sh NPROC [test.py args]}
shift
HERE="$(cd "$(dirname "$0")/.." && pwd)"
PYTHON=${PYTHON:-python}
if [ -n "${RDZV_ENDPOINT:-}" ]; then
  exec "$PYTHON" -m torch.distributed.run --nproc_per_node "$NPROC" --nnodes "${NNODES:-1}" \
    --node_rank "${NODE_RANK:-0}" --rdzv_backend c10d --rdzv_endpoint "$RDZV_ENDPOINT" \
    "$HERE/test.py" --launcher pytorch "$@"
fi
PORT=${PORT:-$(( 29500 + RANDOM % 1000 ))}
exec "$PYTHON" -m torch.distributed.run --nproc_per_node "$NPROC" --master_port "$PORT" \
  "$HERE/test.py" --launcher pytorch "$@"
