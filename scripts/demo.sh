#!/usr/bin/env bash
# The main job (make demo): serve the bundled checkpoint and run a client on dexart-bucket, on
# loopback, with a Rerun recording of the v_inv / v_var decomposition.
#   1. kf-serve the bundled dexart-bucket policy (checkpoints/dexart-bucket-small), Zenoh on 127.0.0.1,
#      saving every chunk's energies to Rerun
#   2. kf-client --env dexart-bucket: episodes against it, camera / point cloud / actions / events
#      into the same recording; prints success, lengths and latency percentiles
#   3. kf-analyze the recording: Event/Away ratio, correlations, and the figure
# Outputs under runs/demo/. Watch it: `rerun runs/demo/client.rrd runs/demo/server.*.rrd`
# (or live: README "Watching the decomposition live in Rerun").
set -euo pipefail
BIN=${BIN:-.venv/bin}
OUT=${OUT:-runs/demo}
CKPT=${CKPT:-checkpoints/dexart-bucket-small}
EPISODES=${EPISODES:-3}
PORT=${PORT:-$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}
export MUJOCO_GL=${MUJOCO_GL:-egl} RERUN_ANALYTICS=false
mkdir -p "$OUT"
rm -f "$OUT"/server.*.rrd "$OUT/client.rrd"

echo "== 1/3 kf-serve $CKPT on tcp/127.0.0.1:$PORT (Rerun: $OUT/server.<recording>.rrd)"
"$BIN/kf-serve" --ckpt "$CKPT" --listen "tcp/127.0.0.1:$PORT" --threads 1 --rerun "save:$OUT/server.rrd" \
  > "$OUT/serve.log" 2>&1 &
SERVER=$!
trap 'kill -INT $SERVER 2>/dev/null; wait $SERVER 2>/dev/null || true' EXIT

echo "== 2/3 kf-client --env dexart-bucket, $EPISODES episodes (Rerun: $OUT/client.rrd)"
"$BIN/kf-client" --env dexart-bucket --episodes "$EPISODES" --connect "tcp/127.0.0.1:$PORT" --seed 100000 \
  --connect-timeout 60 --image --rerun "save:$OUT/client.rrd" --json "$OUT/client.json"
kill -INT $SERVER; wait $SERVER 2>/dev/null || true; trap - EXIT   # flushes the server's recording

echo "== 3/3 kf-analyze"
"$BIN/kf-analyze" "$OUT/client.rrd" "$OUT"/server.*.rrd --json "$OUT/analysis.json" --png "$OUT/energies.png"
echo "summary: $OUT/client.json; analysis: $OUT/analysis.json, $OUT/energies.png; server log: $OUT/serve.log"
echo "watch it: $BIN/rerun $OUT/client.rrd $OUT/server.*.rrd"
