#!/usr/bin/env python3
"""Fairness: one abusive caller beside one well-behaved tenant, per shared
resource, against `cylindtrack serve` (release) on loopback.

For every resource the server is started fresh twice per round, once with
the well-behaved tenant alone and once with the abuser beside it, rounds
interleaved; the well-behaved tenant streams frames of 20 detections over
HTTP at a fixed rate on one keep-alive connection and times each answer.
Reported per resource (medians over rounds): the well-behaved tenant's p50
and p99 with and without the abuser and their ratio, its errors and what it
received (events, publishes), the abuser's requests and refusals, and after
the abuse run the server's RSS, the size of /metrics and of its log.

Resources and their abusers:
  labels       no credential, random 8000-byte methods and random paths
               (metric labels, refusal log lines)
  bus          a 65536x4096 session whose frames carry 4096 detections,
               each event over NATS's max_payload (needs NATS on 4222)
  decode       16 sessions posting 3840x1920 PNGs at once, 16 declared
               8192x8192 (the decode memory budget, the pixel limit)
  subscribers  the abuser tenant opening event streams past its quota
  sessions     the abuser tenant opening sessions past its quota

  tools/bench_fairness.py --seconds 15 --rounds 2 --markdown docs/results/fairness.md
"""
import argparse, hashlib, http.client, io, json, os, random, re, secrets, socket, statistics, struct, subprocess
import sys, tempfile, threading, time, urllib.request, zlib

p = argparse.ArgumentParser()
p.add_argument("--bin", default="./target/release/cylindtrack")
p.add_argument("--seconds", type=float, default=15.0, help="length of each run")
p.add_argument("--rounds", type=int, default=2)
p.add_argument("--fps", type=float, default=50.0, help="the well-behaved tenant's frame rate")
p.add_argument("--resources", default="labels,bus,decode,subscribers,sessions")
p.add_argument("--abuse-rate", type=float, default=1000.0,
               help="the abuser's requests per second, all its threads together (bus: frames/s, 1/200 of it)")
p.add_argument("--nats", default="127.0.0.1:4222")
p.add_argument("--out", default=None, help="write the JSON report here")
p.add_argument("--markdown", default=None, help="write a markdown table here")
a = p.parse_args()

WORK = tempfile.mkdtemp(prefix="fairness-")
KEYS = {role: secrets.token_urlsafe(32) for role in ("admin", "good", "abuser")}


def keys_file():
    path = f"{WORK}/keys.toml"
    with open(path, "w") as f:
        for name, tenant, role in (("admin", "ops", "admin"), ("good", "good", "writer"), ("abuser", "bad", "writer")):
            sha = hashlib.sha256(KEYS[name].encode()).hexdigest()
            f.write(f'[[keys]]\nname = "{name}"\nsha256 = "{sha}"\ntenant = "{tenant}"\nrole = "{role}"\n\n')
    return path


def config(resource):
    lines = [
        "[store]", 'url = "none"',
        "[log]", 'level = "info"',
        "[auth]", f'keys_file = "{keys_file()}"',
        "[limits]", "max_sessions = 200", "max_sessions_per_tenant = 50",
        "[events]", "max_subscribers = 100", "max_subscribers_per_tenant = 50",
        "max_subscribers_per_identity = 50",
        "[detector]", f'model = "{"models/reference/detector.onnx" if resource == "decode" else ""}"',
    ]
    if resource == "bus":
        lines += ["[nats]", f'url = "nats://{a.nats}"', f'subject_prefix = "fair{os.getpid()}"',
                  f'stream = "FAIR{os.getpid()}"', "max_age_secs = 300.0", "duplicate_window_secs = 60.0"]
    path = f"{WORK}/{resource}.toml"
    open(path, "w").write("\n".join(lines) + "\n")
    return path


class Server:
    def __init__(self, resource):
        self.log_path = f"{WORK}/{resource}-{time.monotonic_ns()}.log"
        self.proc = subprocess.Popen(
            [a.bin, "serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--config", config(resource)],
            stdout=subprocess.PIPE, stderr=open(self.log_path, "w"), text=True)
        line = self.proc.stdout.readline()
        m = re.search(r"http=(\S+)", line)
        if not m:
            sys.exit(f"the server did not start: {line!r}; see {self.log_path}")
        self.host, port = m.group(1).rsplit(":", 1)
        self.port = int(port)

    def conn(self):
        return http.client.HTTPConnection(self.host, self.port, timeout=30)

    def request(self, method, path, key=None, body=None, content_type="application/json", conn=None):
        c = conn or self.conn()
        headers = {"content-type": content_type}
        if key:
            headers["authorization"] = f"Bearer {KEYS[key]}"
        c.request(method, path, body=body, headers=headers)
        r = c.getresponse()
        data = r.read()
        if conn is None:
            c.close()
        return r.status, data

    def metrics(self):
        return self.request("GET", "/metrics", key="admin")[1].decode()

    def rss(self):
        for l in open(f"/proc/{self.proc.pid}/status"):
            if l.startswith("VmRSS:"):
                return int(l.split()[1]) * 1024
        return 0

    def stop(self):
        self.proc.terminate()
        self.proc.wait(timeout=30)


def metric(text, name):
    total = 0.0
    for l in text.splitlines():
        if l.startswith(name) and (l[len(name)] in " {"):
            total += float(l.rsplit(" ", 1)[1])
    return total


def detections(frame, n, width=2048, height=480, w=40.0, h=90.0):
    step = width / n
    return [{"box": {"x": (k * step + frame * 0.5) % (width - w), "y": height * 0.3, "w": min(w, step * 0.9), "h": h},
             "score": 0.9, "depth": 3.0 + k % 5} for k in range(n)]


def create(server, key, sid, width=2048, height=480, input="detections", conn=None):
    body = json.dumps({"session_id": sid, "width": width, "height": height, "input": input})
    return server.request("POST", "/v1/sessions", key=key, body=body, conn=conn)


class Subscriber(threading.Thread):
    """One SSE stream, counting frame events until told to stop."""

    def __init__(self, server, key, path):
        super().__init__(daemon=True)
        self.sock = socket.create_connection((server.host, server.port), timeout=30)
        auth = f"authorization: Bearer {KEYS[key]}\r\n" if key else ""
        self.sock.sendall(f"GET {path} HTTP/1.1\r\nhost: x\r\naccept: text/event-stream\r\n{auth}\r\n".encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                break
            head += chunk
        self.status = int(head.split()[1]) if head else 0
        self.frames = head.count(b"event: frame")
        self.stopped = False

    def run(self):
        self.sock.settimeout(1.0)
        while not self.stopped and self.status == 200:
            try:
                chunk = self.sock.recv(65536)
            except socket.timeout:
                continue
            except OSError:
                break
            if not chunk:
                break
            self.frames += chunk.count(b"event: frame")

    def close(self):
        self.stopped = True
        try:
            self.sock.close()
        except OSError:
            pass


def well_behaved(server, seconds, out):
    """The tenant that plays fair: one session, frames at a fixed rate."""
    conn = server.conn()
    create(server, "good", "good/cam-0", conn=conn)
    latencies, errors, frame = [], 0, 0
    start = time.monotonic()
    while time.monotonic() - start < seconds:
        frame += 1
        due = start + frame / a.fps
        pause = due - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        body = json.dumps({"frame_index": frame, "detections": detections(frame, 20)})
        t = time.perf_counter()
        try:
            status, _ = server.request("POST", "/v1/sessions/good%2Fcam-0/frames", key="good", body=body, conn=conn)
        except (OSError, http.client.HTTPException):
            status = 0
            conn = server.conn()
        latencies.append(time.perf_counter() - t)
        errors += status != 200
    out.update(frames=frame, errors=errors, latencies=latencies)


def png(width, height):
    """A valid, well-compressed RGB PNG (zlib of a flat image)."""
    raw = b"".join(b"\0" + bytes([90, 120, 150]) * width for _ in range(height))
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


class Abuser:
    def __init__(self, server, resource):
        self.server, self.resource = server, resource
        self.stop, self.requests, self.refused, self.threads, self.held = False, 0, 0, [], []
        self.lock = threading.Lock()
        self.rate = a.abuse_rate / 200 if resource == "bus" else a.abuse_rate
        self.started = time.monotonic()

    def pace(self):
        """Holds all the abuser's threads together to `rate` requests a second."""
        with self.lock:
            due = self.started + self.requests / self.rate
        pause = due - time.monotonic()
        if pause > 0:
            time.sleep(pause)

    def count(self, status):
        with self.lock:
            self.requests += 1
            self.refused += status >= 400 or status == 0

    def labels(self):
        rng = random.Random()
        # Distinct 8000-byte methods without paying for 8000 random draws each.
        stems = ["".join(rng.choice("ABCDEFGHIJKLMNOPQRSTUVWXYZ") for _ in range(7984)) for _ in range(8)]
        while not self.stop:
            self.pace()
            method = f"{rng.choice(stems)}{rng.getrandbits(64):016X}"
            path = f"/v1/sessions/{rng.getrandbits(64):x}/x{rng.getrandbits(32):x}"
            try:
                with socket.create_connection((self.server.host, self.server.port), timeout=10) as s:
                    s.sendall(f"{method} {path} HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n".encode())
                    reply = s.recv(64)
                self.count(int(reply.split()[1]) if reply else 0)
            except (OSError, ValueError, IndexError):
                self.count(0)

    def bus(self):
        conn = self.server.conn()
        create(self.server, "abuser", "wide", width=65536, height=4096, conn=conn)
        frame = 0
        while not self.stop:
            self.pace()
            frame += 1
            body = json.dumps({"frame_index": frame, "detections": detections(frame, 4096, 65536, 4096, 15.0, 100.0)})
            try:
                self.count(self.server.request("POST", "/v1/sessions/wide/frames", key="abuser", body=body, conn=conn)[0])
            except (OSError, http.client.HTTPException):
                self.count(0)
                conn = self.server.conn()

    def decode(self, k):
        conn = self.server.conn()
        big = k % 2 == 1
        sid = f"img-{k}"
        (w, h) = (8192, 8192) if big else (3840, 1920)
        create(self.server, "abuser", sid, width=w, height=h, input="images", conn=conn)
        data = PNGS[(w, h)]
        frame = 0
        while not self.stop:
            self.pace()
            frame += 1
            try:
                status, _ = self.server.request("POST", f"/v1/sessions/{sid}/images?frame_index={frame}", key="abuser",
                                                body=data, content_type="image/png", conn=conn)
                self.count(status)
            except (OSError, http.client.HTTPException):
                self.count(0)
                conn = self.server.conn()

    def subscribers(self):
        create(self.server, "abuser", "watched")
        for _ in range(80):
            s = Subscriber(self.server, "abuser", "/v1/events?frames=true")
            self.count(s.status)
            if s.status == 200:
                self.held.append(s)
            else:
                s.close()
        while not self.stop:
            time.sleep(0.1)

    def sessions(self):
        conn = self.server.conn()
        k = 0
        while not self.stop and k < 10000:
            self.pace()
            k += 1
            try:
                self.count(create(self.server, "abuser", f"squat-{k}", conn=conn)[0])
            except (OSError, http.client.HTTPException):
                self.count(0)
                conn = self.server.conn()

    def start(self):
        if self.resource == "labels":
            targets = [self.labels, self.labels]
        elif self.resource == "decode":
            targets = [lambda k=k: self.decode(k) for k in range(32)]
        else:
            targets = [getattr(self, self.resource)]
        for t in targets:
            th = threading.Thread(target=t, daemon=True)
            th.start()
            self.threads.append(th)
        # Let the abuse take hold before the well-behaved tenant starts.
        time.sleep(1.0)

    def end(self):
        self.stop = True
        for th in self.threads:
            th.join(timeout=60)
        for s in self.held:
            s.close()


PNGS = {}


def quantile(values, q):
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))] if s else float("nan")


def run(resource, abused):
    server = Server(resource)
    log_before = os.path.getsize(server.log_path)
    abuser = Abuser(server, resource) if abused else None
    try:
        if abuser:
            abuser.start()
        watcher = None
        if resource == "subscribers":
            create(server, "good", "good/cam-0")
            watcher = Subscriber(server, "good", "/v1/sessions/good%2Fcam-0/events")
            watcher.start()
        published_before = metric(server.metrics(), "cylindtrack_nats_published_total")
        out = {}
        well_behaved(server, a.seconds, out)
        time.sleep(0.5)
        text = server.metrics()
        result = {
            "resource": resource, "abused": abused,
            "p50_ms": 1000 * quantile(out["latencies"], 0.50), "p99_ms": 1000 * quantile(out["latencies"], 0.99),
            "frames": out["frames"], "errors": out["errors"],
        }
        if watcher:
            result["subscribe_status"] = watcher.status
            result["events_received"] = watcher.frames
            watcher.close()
        if resource == "bus":
            deadline = time.monotonic() + 20
            while metric(text, "cylindtrack_nats_queue_depth") > 0 and time.monotonic() < deadline:
                time.sleep(0.5)
                text = server.metrics()
            result["published"] = metric(text, "cylindtrack_nats_published_total") - published_before
            result["bus_dropped"] = metric(text, "cylindtrack_nats_dropped_total")
            result["bus_queue_after"] = metric(text, "cylindtrack_nats_queue_depth")
        if abuser:
            abuser.end()
            result["abuser_requests"] = abuser.requests
            result["abuser_refused"] = abuser.refused
            time.sleep(1.0)
            text = server.metrics()
        result["quota_refusals"] = metric(text, "cylindtrack_quota_refusals_total")
        result["rss_mb"] = server.rss() / 1e6
        result["metrics_kb"] = len(text) / 1e3
        result["log_kb"] = (os.path.getsize(server.log_path) - log_before) / 1e3
        return result
    finally:
        if abuser and not abuser.stop:
            abuser.end()
        server.stop()


def nats_up():
    host, port = a.nats.rsplit(":", 1)
    try:
        socket.create_connection((host, int(port)), timeout=1).close()
        return True
    except OSError:
        return False


resources = [r for r in a.resources.split(",") if r]
if "bus" in resources and not nats_up():
    print(f"bench_fairness: no NATS on {a.nats}; skipping the bus", file=sys.stderr)
    resources.remove("bus")
if "decode" in resources:
    PNGS[(3840, 1920)] = png(3840, 1920)
    PNGS[(8192, 8192)] = png(8192, 8192)

rows = []
for resource in resources:
    runs = {False: [], True: []}
    for r in range(a.rounds):
        for abused in (False, True):
            result = run(resource, abused)
            runs[abused].append(result)
            print(json.dumps(result), file=sys.stderr)
    row = {"resource": resource}
    for abused, name in ((False, "alone"), (True, "abused")):
        for k in runs[abused][0]:
            if isinstance(runs[abused][0][k], (int, float)) and not isinstance(runs[abused][0][k], bool):
                row[f"{name}_{k}"] = statistics.median(x[k] for x in runs[abused])
    row["p99_ratio"] = row["abused_p99_ms"] / row["alone_p99_ms"]
    row["p50_ratio"] = row["abused_p50_ms"] / row["alone_p50_ms"]
    rows.append(row)

report = {"seconds": a.seconds, "rounds": a.rounds, "fps": a.fps, "cores": os.cpu_count(), "rows": rows}
print(json.dumps(report, indent=1))
if a.out:
    json.dump(report, open(a.out, "w"), indent=1)
if a.markdown:
    with open(a.markdown, "w") as f:
        f.write(f"Well-behaved tenant: one session, 20 detections a frame, {a.fps:g} frames/s over HTTP for "
                f"{a.seconds:g} s; the abuser at {a.abuse_rate:g} requests/s (the bus: {a.abuse_rate / 200:g} "
                f"frames/s); medians of {a.rounds} interleaved rounds; {os.cpu_count()} cores, release build, "
                f"clients and server on one machine.\n\n"
                f"`python3 tools/bench_fairness.py --seconds {a.seconds:g} --rounds {a.rounds} "
                f"--abuse-rate {a.abuse_rate:g}`\n\n")
        f.write("| resource | p50 alone / abused (ms) | p99 alone / abused (ms) | p99 ratio | good errors | "
                "abuser requests / refused | RSS after (MB) | /metrics after (kB) | log written (kB) | other |\n")
        f.write("|---|---|---|---|---|---|---|---|---|---|\n")
        for r in rows:
            other = []
            if "abused_events_received" in r:
                other.append(f"events received {r['abused_events_received']:.0f} of {r['abused_frames']:.0f}, "
                             f"subscribe {r['abused_subscribe_status']:.0f}")
            if "abused_published" in r:
                other.append(f"published {r['abused_published']:.0f} (alone {r['alone_published']:.0f}), "
                             f"dropped {r['abused_bus_dropped']:.0f}, queue after {r['abused_bus_queue_after']:.0f}")
            f.write(f"| {r['resource']} | {r['alone_p50_ms']:.2f} / {r['abused_p50_ms']:.2f} | "
                    f"{r['alone_p99_ms']:.2f} / {r['abused_p99_ms']:.2f} | {r['p99_ratio']:.2f} | "
                    f"{r['abused_errors']:.0f} | {r['abused_abuser_requests']:.0f} / {r['abused_abuser_refused']:.0f} | "
                    f"{r['abused_rss_mb']:.0f} (alone {r['alone_rss_mb']:.0f}) | "
                    f"{r['abused_metrics_kb']:.0f} (alone {r['alone_metrics_kb']:.0f}) | "
                    f"{r['abused_log_kb']:.0f} | {'; '.join(other)} |\n")
