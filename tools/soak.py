#!/usr/bin/env python3
"""Soak: `cylindtrack serve` (release, SQLite, history = all, a retention
bound) under `cylindtrack loadgen` for a long run, sampled every INTERVAL s.

Reports, as JSON (and a markdown table with --markdown FILE):
- errors and lost frames: loadgen's errors and unanswered frames, the
  store's write errors, dropped and fenced rows;
- RSS over time and its least-squares slope after the warm-up, next to the
  bound of SQLite's page cache (cache pages x page size x pool connections,
  read from the database), which fills during the first minutes;
- the server's frame latency p50/p99 per interval (from the deltas of the
  cylindtrack_frame_seconds histogram: bucket upper bounds);
- the database's size over time under store.history_max_bytes.

  tools/soak.py --sessions 500 --detections 20 --rate 2 --minutes 30
"""
import argparse, json, os, re, signal, sqlite3, subprocess, sys, tempfile, time, urllib.request

p = argparse.ArgumentParser()
p.add_argument("--sessions", type=int, default=500)
p.add_argument("--detections", type=int, default=20)
p.add_argument("--rate", type=float, default=2.0, help="frames/s per session")
p.add_argument("--minutes", type=float, default=30.0)
p.add_argument("--warmup-minutes", type=float, default=5.0)
p.add_argument("--interval", type=float, default=15.0)
p.add_argument("--history-max-bytes", type=int, default=256_000_000)
p.add_argument("--history", default="all", choices=["all", "none"], help="store.history")
p.add_argument("--bin", default="./target/release/cylindtrack")
p.add_argument("--out", default=None, help="write the JSON report here")
p.add_argument("--markdown", default=None, help="write a markdown summary here")
a = p.parse_args()

work = tempfile.mkdtemp(prefix="soak-")
db = f"{work}/soak.db"
env = dict(os.environ,
           CYLINDTRACK__STORE__URL=f"sqlite://{db}", CYLINDTRACK__STORE__HISTORY=a.history,
           CYLINDTRACK__STORE__HISTORY_MAX_BYTES=str(a.history_max_bytes),
           CYLINDTRACK__LIMITS__MAX_SESSIONS=str(max(20000, a.sessions * 2)),
           CYLINDTRACK__LOG__LEVEL="warn", CYLINDTRACK__DETECTOR__MODEL="")
server = subprocess.Popen([a.bin, "serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0"],
                          env=env, stdout=subprocess.PIPE, stderr=open(f"{work}/server.log", "w"), text=True)
line = server.stdout.readline()
grpc = re.search(r"grpc=(\S+)", line).group(1)
http = re.search(r"http=(\S+)", line).group(1)

def metrics():
    text = urllib.request.urlopen(f"http://{http}/metrics", timeout=10).read().decode()
    out = {}
    for l in text.splitlines():
        if l and not l.startswith("#"):
            name, value = l.rsplit(" ", 1)
            out[name] = float(value)
    return out

def rss_bytes(pid):
    for l in open(f"/proc/{pid}/status"):
        if l.startswith("VmRSS:"):
            return int(l.split()[1]) * 1024
    return 0

def db_bytes():
    return sum(os.path.getsize(f"{work}/{f}") for f in os.listdir(work) if f.startswith("soak.db"))

def quantile(buckets_now, buckets_before, q):
    """Upper bound of the bucket holding quantile q of the interval's frames."""
    deltas = sorted((le, buckets_now[le] - buckets_before.get(le, 0.0)) for le in buckets_now)
    total = deltas[-1][1] if deltas else 0
    if total <= 0:
        return None
    for le, count in deltas:
        if count >= q * total:
            return le
    return deltas[-1][0]

def buckets(m):
    out = {}
    for k, v in m.items():
        mm = re.match(r'cylindtrack_frame_seconds_bucket\{le="([^"]+)"\}', k)
        if mm:
            out[float("inf") if mm.group(1) == "+Inf" else float(mm.group(1))] = v
    return out

frames = int(a.rate * a.minutes * 60)
load = subprocess.Popen([a.bin, "loadgen", "--target", grpc, "--sessions", str(a.sessions), "--frames", str(frames),
                         "--rate", str(a.rate), "--detections", str(a.detections), "--json"],
                        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
start = time.time()
samples = []
before = buckets(metrics())
while load.poll() is None:
    time.sleep(a.interval)
    try:
        m = metrics()
    except Exception as e:  # the report says so; the run goes on
        samples.append({"t_s": round(time.time() - start, 1), "error": str(e)})
        continue
    now = buckets(m)
    samples.append({
        "t_s": round(time.time() - start, 1),
        "rss_mib": round(rss_bytes(server.pid) / 2**20, 2),
        "db_mib": round(db_bytes() / 2**20, 2),
        "frames_total": m.get("cylindtrack_frames_total", 0),
        "p50_ms": (lambda v: None if v is None else v * 1000)(quantile(now, before, 0.5)),
        "p99_ms": (lambda v: None if v is None else v * 1000)(quantile(now, before, 0.99)),
        "active_sessions": m.get("cylindtrack_active_sessions", 0),
    })
    before = now
out, err = load.communicate()
report_load = json.loads(out) if out.strip() else {"error": err}
final = metrics()
# SQLite's page cache bound, from the database's own settings.
con = sqlite3.connect(db)
page_size = con.execute("PRAGMA page_size").fetchone()[0]
cache_size = con.execute("PRAGMA cache_size").fetchone()[0]
con.close()
cache_bytes_per_connection = -cache_size * 1024 if cache_size < 0 else cache_size * page_size
server.send_signal(signal.SIGTERM)
server.wait(timeout=60)

warm = [s for s in samples if "rss_mib" in s and s["t_s"] >= a.warmup_minutes * 60]
def slope(points):
    if len(points) < 2:
        return None
    xs = [s["t_s"] / 60 for s in points]
    ys = [s["rss_mib"] for s in points]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    sxx = sum((x - mx) ** 2 for x in xs)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx if sxx else None
p99s = [s["p99_ms"] for s in samples if s.get("p99_ms") is not None]
report = {
    "history": a.history, "sessions": a.sessions, "detections": a.detections, "rate_per_session": a.rate, "minutes": a.minutes,
    "frames_planned": a.sessions * frames,
    "frames_answered": report_load.get("frames_answered"), "frames_unanswered": report_load.get("frames_unanswered"),
    "loadgen_errors": report_load.get("errors"), "loadgen_latency_us": report_load.get("latency_us"),
    "store_write_errors": final.get("cylindtrack_store_write_errors_total"),
    "store_dropped": final.get("cylindtrack_store_dropped_total"),
    "store_fenced": final.get("cylindtrack_store_fenced_total"),
    "history_rows": final.get("cylindtrack_store_history_rows_total"),
    "retention_deleted": final.get("cylindtrack_store_retention_deleted_total"),
    "rss_mib_first": warm[0]["rss_mib"] if warm else None, "rss_mib_last": warm[-1]["rss_mib"] if warm else None,
    "rss_slope_mib_per_min_after_warmup": slope(warm),
    "sqlite_page_cache_bound_mib_per_connection": round(cache_bytes_per_connection / 2**20, 2),
    "db_mib_max": max((s["db_mib"] for s in samples if "db_mib" in s), default=None),
    "history_max_mib": round(a.history_max_bytes / 2**20, 1),
    "p99_ms_max_interval": max(p99s, default=None), "p99_ms_median_interval": sorted(p99s)[len(p99s) // 2] if p99s else None,
    "samples": samples,
}
text = json.dumps(report, indent=1)
if a.out:
    open(a.out, "w").write(text + "\n")
print(json.dumps({k: v for k, v in report.items() if k != "samples"}, indent=1))
if a.markdown:
    with open(a.markdown, "w") as f:
        f.write("| t (min) | RSS MiB | DB MiB | p50 ms | p99 ms |\n|---|---|---|---|---|\n")
        for s in samples:
            if "rss_mib" in s and (int(s["t_s"]) // 60) % 2 == 0 and int(s["t_s"]) % 60 < a.interval:
                f.write(f"| {s['t_s']/60:.0f} | {s['rss_mib']} | {s['db_mib']} | {s['p50_ms']} | {s['p99_ms']} |\n")
ok = (report["frames_unanswered"] == 0 and not report["loadgen_errors"]
      and not report["store_write_errors"] and not report["store_dropped"])
sys.exit(0 if ok else 1)
