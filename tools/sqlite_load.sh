#!/usr/bin/env bash
# SQLite under a fleet's write load: `cylindtrack serve` (release, SQLite,
# history = all) takes SESSIONS streams at RATE frames/s each from
# `cylindtrack loadgen` while a second client opens and closes sessions over
# HTTP the whole time (each one a write transaction beside the history
# writer's and the lease renewer's). Reports the frames/s reached, the store's
# write errors and drops, and the database's size under a retention bound.
#
#   tools/sqlite_load.sh [SESSIONS] [RATE] [SECONDS] [HISTORY_MAX_BYTES]
set -euo pipefail
cd "$(dirname "$0")/.."
SESSIONS="${1:-16}"
RATE="${2:-62.5}"
SECONDS_RUN="${3:-20}"
MAX_BYTES="${4:-4000000}"
BIN=./target/release/cylindtrack
WORK="$(mktemp -d)"
trap 'kill "${SERVER:-0}" "${CHURN:-0}" 2>/dev/null || true; rm -rf "$WORK"' EXIT
FRAMES="$(python3 -c "print(int($RATE * $SECONDS_RUN))")"

CYLINDTRACK__STORE__URL="sqlite://$WORK/load.db" CYLINDTRACK__STORE__HISTORY=all \
  CYLINDTRACK__STORE__HISTORY_MAX_BYTES="$MAX_BYTES" CYLINDTRACK__LOG__LEVEL=warn \
  "$BIN" serve --grpc-addr 127.0.0.1:0 --http-addr 127.0.0.1:0 > "$WORK/addr" 2> "$WORK/server.log" &
SERVER=$!
for _ in $(seq 1 600); do grep -q serving "$WORK/addr" 2>/dev/null && break; sleep 0.05; done
grpc="$(sed -n 's/.*grpc=\([^ ]*\).*/\1/p' "$WORK/addr")"
http="$(sed -n 's/.*http=\([^ ]*\).*/\1/p' "$WORK/addr")"

python3 - "$http" > "$WORK/churn.txt" <<'PY' &
import http.client, json, sys, time
host, port = sys.argv[1].split(":")
done = 0
deadline = time.time() + 600
while time.time() < deadline:
    c = http.client.HTTPConnection(host, int(port), timeout=10)
    sid = f"churn-{done}"
    c.request("POST", "/v1/sessions", json.dumps({"session_id": sid, "width": 2048, "height": 480}),
              {"content-type": "application/json"})
    c.getresponse().read()
    c.request("DELETE", f"/v1/sessions/{sid}")
    c.getresponse().read()
    done += 1
    print(done, flush=True)
    time.sleep(0.02)
PY
CHURN=$!
"$BIN" loadgen --target "$grpc" --sessions "$SESSIONS" --frames "$FRAMES" --rate "$RATE" --detections 20 --json > "$WORK/load.json"
kill "$CHURN" 2>/dev/null || true
sleep 6  # one retention pass after the load
curl -s "http://$http/metrics" > "$WORK/metrics"
kill -TERM "$SERVER"; wait "$SERVER" || true
python3 - "$WORK" <<'PY'
import json, os, sys
work = sys.argv[1]
load = json.load(open(f"{work}/load.json"))
metrics = {}
for line in open(f"{work}/metrics"):
    if line.startswith("cylindtrack_store_"):
        name, value = line.rsplit(" ", 1)
        metrics[name] = float(value)
churn = open(f"{work}/churn.txt").read().split()
size = sum(os.path.getsize(f"{work}/{f}") for f in os.listdir(work) if f.startswith("load.db"))
print(json.dumps({
    "sessions": load["sessions"], "frames_per_second": round(load["frames_per_second"]),
    "frames": load["frames"] if "frames" in load else None, "errors": load["errors"],
    "sessions_opened_and_closed": int(churn[-1]) if churn else 0,
    "store_write_errors": metrics.get("cylindtrack_store_write_errors_total"),
    "store_dropped": metrics.get("cylindtrack_store_dropped_total"),
    "history_rows": metrics.get("cylindtrack_store_history_rows_total"),
    "retention_deleted": metrics.get("cylindtrack_store_retention_deleted_total"),
    "database_bytes_after_drain": size,
}))
PY
