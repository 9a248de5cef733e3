#!/usr/bin/env bash
# k6 (tools/k6/track_stream.js) against `cylindtrack loadgen`, driving the
# same `cylindtrack serve` with the same load: SESSIONS concurrent closed-loop
# streams of FRAMES frames of DETECTIONS detections each, the very boxes
# loadgen sends (make_data.py --scene loadgen, loadgen's 2048x480 geometry).
# Runs alternate loadgen / k6 / k6 with DISCARD_RESPONSES=1, RUNS times, so
# that drift in the machine's speed falls on all alike; prints every run and
# the medians as a Markdown table.
#
#   tools/k6/compare_loadgen.sh [SESSIONS] [DETECTIONS] [FRAMES] [RUNS]   (16 20 500 3)
#
# BIN: the cylindtrack binary (target/release/cylindtrack if there, else
# target/debug/cylindtrack; the figures mean little for a debug build).
# K6: the k6 binary (.k6/bin/k6, from tools/k6/setup_k6.sh).
# STORE: the server's store URL (none: the figures compare the clients, not
# the store; `sqlite` for the default one under a scratch --data-dir).
# Loopback only: the server is started here on ephemeral ports.
set -euo pipefail
cd "$(dirname "$0")/../.."
SESSIONS="${1:-16}"
DETECTIONS="${2:-20}"
FRAMES="${3:-500}"
RUNS="${4:-3}"
if [ -z "${BIN:-}" ]; then
  BIN=target/release/cylindtrack
  [ -x "$BIN" ] || BIN=target/debug/cylindtrack
fi
K6="${K6:-.k6/bin/k6}"
STORE="${STORE:-none}"
[ -x "$BIN" ] || { echo "no $BIN: cargo build --release" >&2; exit 1; }
[ -x "$K6" ] || { echo "no $K6: bash tools/k6/setup_k6.sh" >&2; exit 1; }

WORK="$(mktemp -d)"
SERVER=""
trap '[ -n "$SERVER" ] && kill -TERM "$SERVER" 2>/dev/null; wait 2>/dev/null; rm -rf "$WORK"' EXIT

python3 tools/k6/make_data.py --scene loadgen --width 2048 --height 480 \
  --frames "$FRAMES" --detections "$DETECTIONS" --out "$WORK/frames.json" >&2

store_url="$STORE"
[ "$STORE" = sqlite ] && store_url="sqlite://$WORK/store.db"
CYLINDTRACK__LOG__LEVEL=warn "$BIN" serve --grpc-addr 127.0.0.1:0 --http-addr 127.0.0.1:0 \
  --data-dir "$WORK/data" --store-url "$store_url" > "$WORK/addr" 2> "$WORK/server.log" &
SERVER=$!
for _ in $(seq 1 600); do grep -q serving "$WORK/addr" 2>/dev/null && break; sleep 0.05; done
grep -q serving "$WORK/addr" || { echo "serve did not start:" >&2; cat "$WORK/server.log" >&2; exit 1; }
GRPC="$(sed -n 's/.*grpc=\([^ ]*\).*/\1/p' "$WORK/addr")"
HTTP="$(sed -n 's/.*http=\([^ ]*\).*/\1/p' "$WORK/addr")"

frames_total() {
  curl -s "http://$HTTP/metrics" | awk '$1 == "cylindtrack_frames_total" { print $2 }'
}

# Each run writes one JSON line: tool, frames/s, RTT p50/p99 and mean in us,
# answered frames, errors, the client's CPU seconds (user+sys) and the
# frames the server counted during the run.
run_loadgen() {
  local before after
  before="$(frames_total)"
  /usr/bin/time -f '%U %S' -o "$WORK/cpu" "$BIN" loadgen --target "$GRPC" --sessions "$SESSIONS" \
    --frames "$FRAMES" --detections "$DETECTIONS" --json > "$WORK/loadgen.json"
  after="$(frames_total)"
  python3 - "$WORK/loadgen.json" "$WORK/cpu" "$((after - before))" <<'EOF'
import json, sys
r = json.load(open(sys.argv[1]))
u, s = map(float, open(sys.argv[2]).read().split()[-2:])
print(json.dumps({"tool": "loadgen", "fps": r["frames_per_second"], "p50_us": r["latency_us"]["p50"],
                  "p99_us": r["latency_us"]["p99"], "mean_us": r["latency_us"]["mean"],
                  "answered": r["frames_answered"], "errors": sum(r["errors"].values()) + r["frames_unanswered"],
                  "cpu_s": u + s, "server_frames": int(sys.argv[3])}))
EOF
}

run_k6() { # tool-name discard(0|1) [frames]
  local before after rc=0
  before="$(frames_total)"
  /usr/bin/time -f '%U %S' -o "$WORK/cpu" "$K6" run --no-usage-report --quiet --no-color \
    --summary-export "$WORK/k6.json" -e TARGET="$GRPC" -e VUS="$SESSIONS" -e ITERATIONS=1 \
    -e FRAMES="${3:-$FRAMES}" -e DATA="$WORK/frames.json" -e DISCARD_RESPONSES="$2" \
    tools/k6/track_stream.js > "$WORK/k6.out" 2>&1 || rc=$?
  after="$(frames_total)"
  if [ "$rc" != 0 ]; then echo "k6 exited $rc:" >&2; tail -40 "$WORK/k6.out" >&2; fi
  python3 - "$1" "$WORK/k6.json" "$WORK/cpu" "$((after - before))" "$rc" <<'EOF'
import json, sys
m = json.load(open(sys.argv[2]))["metrics"]
u, s = map(float, open(sys.argv[3]).read().split()[-2:])
rtt = m["track_frame_rtt"]
errors = sum(m[k]["count"] for k in ("track_frame_errors", "track_frames_unanswered", "track_stream_errors"))
print(json.dumps({"tool": sys.argv[1], "fps": m["track_frames_answered"]["rate"], "p50_us": rtt["med"] * 1000,
                  "p99_us": rtt["p(99)"] * 1000, "mean_us": rtt["avg"] * 1000,
                  "answered": m["track_frames_answered"]["count"], "errors": errors + m["checks"]["fails"],
                  "cpu_s": u + s, "server_frames": int(sys.argv[4]), "exit": int(sys.argv[5])}))
EOF
}

: > "$WORK/runs.jsonl"
# k6's start (16 VUs each compiling the script, parsing the proto and the
# data file) costs CPU that no frame does: one stream of 1 frame per VU
# measures it, and the table's CPU column for k6 leaves it out.
run_k6 k6-start 0 1 | tee -a "$WORK/runs.jsonl" >&2
for r in $(seq 1 "$RUNS"); do
  echo "run $r/$RUNS" >&2
  run_loadgen | tee -a "$WORK/runs.jsonl" >&2
  run_k6 k6 0 | tee -a "$WORK/runs.jsonl" >&2
  run_k6 k6-discard 1 | tee -a "$WORK/runs.jsonl" >&2
done

python3 - "$WORK/runs.jsonl" "$SESSIONS" "$DETECTIONS" "$FRAMES" "$RUNS" "$BIN" "$("$K6" version | head -1)" "$STORE" <<'EOF'
import json, statistics, sys
path, sessions, dets, frames, runs, binary, k6v, store = sys.argv[1:9]
rows = [json.loads(l) for l in open(path)]
print(f"{sessions} sessions x {frames} frames x {dets} detections, {runs} runs each (medians; every run below)")
print(f"server: {binary} serve, store {store}; k6: {k6v}")
print()
start = [r["cpu_s"] for r in rows if r["tool"] == "k6-start"]
print(f"k6's start-up: {start[0]:.2f} CPU s (left out of the CPU column)")
print()
print("| client | frames/s | RTT p50 | RTT p99 | RTT mean | client CPU ms / frame | errors | server counted = answered |")
print("|---|---|---|---|---|---|---|---|")
names = {"loadgen": "`cylindtrack loadgen`", "k6": "k6 `track_stream.js`",
         "k6-discard": "k6, `DISCARD_RESPONSES=1`"}
for tool in ("loadgen", "k6", "k6-discard"):
    rs = [r for r in rows if r["tool"] == tool]
    med = lambda k: statistics.median(r[k] for r in rs)
    ms = lambda us: f"{us / 1000:.2f} ms"
    agree = all(r["server_frames"] == r["answered"] for r in rs)
    base = start[0] if tool.startswith("k6") else 0.0
    print(f"| {names[tool]} | {med('fps'):.0f} | {ms(med('p50_us'))} | {ms(med('p99_us'))} | {ms(med('mean_us'))} "
          f"| {1000 * statistics.median((r['cpu_s'] - base) / r['answered'] for r in rs):.3f} "
          f"| {sum(r['errors'] for r in rs)} | {'yes' if agree else 'NO'} |")
print()
for r in rows:
    print("  " + json.dumps(r))
bad = [r for r in rows if r["errors"] or r.get("exit", 0) or r["server_frames"] != r["answered"]]
sys.exit(1 if bad else 0)
EOF
