#!/usr/bin/env bash
# The whole path from nothing (make demo-train): collect, train, serve, run a client, on loopback.
#   1. collect a few expert demonstrations on dexart-bucket (kf-collect -> zarr)
#   2. train the `tiny` KoopmanFlow on them (kf-train, resumable)
#   3. serve the checkpoint (kf-serve, Zenoh on 127.0.0.1)
#   4. run a client on dexart-bucket against it (kf-client), printing the summary
# The policy is tiny and trained for a minute: it shows the path working, not the task solved (the
# bundled checkpoint is what `make demo` serves). Outputs under runs/demo-train/.
set -euo pipefail
BIN=${BIN:-.venv/bin}
OUT=${OUT:-runs/demo-train}
EPISODES=${EPISODES:-8}
STEPS=${STEPS:-300}
PORT=${PORT:-$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}
export MUJOCO_GL=${MUJOCO_GL:-egl} RERUN_ANALYTICS=false
mkdir -p "$OUT"

if [ ! -d "$OUT/bucket.zarr" ]; then
  echo "== 1/4 kf-collect: $EPISODES expert episodes of dexart-bucket"
  "$BIN/kf-collect" --env dexart-bucket --episodes "$EPISODES" --out "$OUT/bucket.zarr" --seed 0
fi
echo "== 2/4 kf-train: tiny, $STEPS steps"
"$BIN/kf-train" --data "$OUT/bucket.zarr" --config tiny --out "$OUT/run" --steps "$STEPS" --name demo-bucket

echo "== 3/4 kf-serve on tcp/127.0.0.1:$PORT"
"$BIN/kf-serve" --ckpt "$OUT/run" --listen "tcp/127.0.0.1:$PORT" --threads 1 > "$OUT/serve.log" 2>&1 &
SERVER=$!
trap 'kill -INT $SERVER 2>/dev/null; wait $SERVER 2>/dev/null || true' EXIT

echo "== 4/4 kf-client --env dexart-bucket"
"$BIN/kf-client" --env dexart-bucket --episodes 2 --connect "tcp/127.0.0.1:$PORT" --key kf/demo-bucket \
  --connect-timeout 60 --json "$OUT/client.json"
echo "server log: $OUT/serve.log; client summary: $OUT/client.json"
