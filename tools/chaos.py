#!/usr/bin/env python3
"""Chaos: three `cylindtrack serve` replicas sharing one PostgreSQL database,
each through a test-owned TCP proxy (so one can be partitioned from the
database), behind a stand-in for the compose file's routing: Envoy's ring
hash on `x-session-id` with health ejection, done client-side here (a
session goes to its ring replica, or the next one alive). Under a steady
load of SESSIONS sessions, the harness
  - kills the owner of sessions with SIGKILL and restarts it (kill),
  - kills a replica and restarts PostgreSQL while its sessions are taken
    over (pg-restart),
  - partitions a replica from the database while it keeps its clients, then
    moves them (partition),
  - runs one replica with its wall clock ahead by SKEW seconds, within the
    documented bound (skew, the whole run),
and checks, per scenario and at the end:
  - every frame was answered, or refused with a status (and then re-sent):
    no frame without either (lost);
  - no session was owned twice: in every session's stored history, the
    writer's epoch never decreases with the frame index (a stale owner's
    write never lands after a takeover), and every frame 1..N is stored
    exactly once;
  - how long a takeover took (kill to the first answer from another
    replica).

  tools/chaos.py --sessions 24 --rounds 3 [--out FILE]

Needs PostgreSQL on 127.0.0.1:5432 (trust), gcc (the clock shim), and the
gRPC stubs' packages (.venv: grpcio, grpcio-tools, protobuf).
"""
from __future__ import annotations

import argparse, importlib, json, os, queue, random, re, selectors, shutil, signal, socket, subprocess, sys
import tempfile, threading, time, zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
p = argparse.ArgumentParser()
p.add_argument("--sessions", type=int, default=24)
p.add_argument("--frames", type=int, default=None,
               help="frames per session (default: enough to outlast every scenario)")
p.add_argument("--rate", type=float, default=20.0, help="frames/s per session")
p.add_argument("--rounds", type=int, default=2, help="times each scenario is tried")
p.add_argument("--lease", type=float, default=3.0, help="store.lease_secs")
p.add_argument("--skew", type=float, default=None, help="seconds replica 2's clock is ahead (default lease/4)")
p.add_argument("--bin", default=str(ROOT / "target/release/cylindtrack"))
p.add_argument("--out", default=None)
a = p.parse_args()
SKEW = a.lease / 4 if a.skew is None else a.skew
if a.frames is None:
    # The steady phase, then per round: kill (5 leases), PostgreSQL restart
    # (7.1), partition (8), with a margin.
    a.frames = int(a.rate * (max(10.0, a.lease * 4) + a.rounds * 20.1 * a.lease + 30))

work = Path(tempfile.mkdtemp(prefix="chaos-"))
gen = work / "gen"
gen.mkdir()
subprocess.run([sys.executable, "-m", "grpc_tools.protoc", f"-I{ROOT / 'proto'}", f"--python_out={gen}",
                f"--grpc_python_out={gen}", "cylindtrack/v1/tracking.proto"], check=True)
sys.path.insert(0, str(gen))
import grpc  # noqa: E402
pb = importlib.import_module("cylindtrack.v1.tracking_pb2")
pbg = importlib.import_module("cylindtrack.v1.tracking_pb2_grpc")

# --- the clock shim: CLOCK_REALTIME + CHAOS_SKEW_MS, for one replica --------
shim_c = work / "skew.c"
shim_c.write_text(r"""
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdlib.h>
#include <time.h>
static int (*real)(clockid_t, struct timespec *);
int clock_gettime(clockid_t id, struct timespec *ts) {
  if (!real) real = dlsym(RTLD_NEXT, "clock_gettime");
  int r = real(id, ts);
  if (r == 0 && id == CLOCK_REALTIME) {
    const char *s = getenv("CHAOS_SKEW_MS");
    long ms = s ? atol(s) : 0;
    long long ns = (long long)ts->tv_nsec + (ms % 1000) * 1000000LL;
    ts->tv_sec += ms / 1000 + ns / 1000000000LL;
    ts->tv_nsec = ns % 1000000000LL;
    if (ts->tv_nsec < 0) { ts->tv_nsec += 1000000000LL; ts->tv_sec -= 1; }
  }
  return r;
}
""")
shim = work / "skew.so"
subprocess.run(["gcc", "-shared", "-fPIC", "-O2", "-o", str(shim), str(shim_c), "-ldl"], check=True)

# --- the database -------------------------------------------------------------
DB = f"chaos_{os.getpid()}"
def psql(sql, db="postgres"):
    return subprocess.run(["psql", "-h", "127.0.0.1", "-U", "postgres", "-d", db, "-At", "-c", sql],
                          check=True, capture_output=True, text=True).stdout
psql(f"CREATE DATABASE {DB}")

def pg_restart():
    version = os.listdir("/etc/postgresql")[0]
    subprocess.run(["pg_ctlcluster", "--skip-systemctl-redirect", version, "main", "restart"], check=True,
                   capture_output=True)

# --- a TCP proxy per replica, which can cut the replica off the database ------
class Proxy(threading.Thread):
    def __init__(self):
        super().__init__(daemon=True)
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.cut = threading.Event()
        self.pairs: list[tuple[socket.socket, socket.socket]] = []
        self.lock = threading.Lock()

    def run(self):
        while True:
            client, _ = self.listener.accept()
            if self.cut.is_set():
                client.close()
                continue
            try:
                upstream = socket.create_connection(("127.0.0.1", 5432))
            except OSError:
                client.close()
                continue
            with self.lock:
                self.pairs.append((client, upstream))
            for src, dst in ((client, upstream), (upstream, client)):
                threading.Thread(target=self.pipe, args=(src, dst), daemon=True).start()

    def pipe(self, src, dst):
        try:
            while not self.cut.is_set():
                data = src.recv(65536)
                if not data:
                    break
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            try:
                s.close()
            except OSError:
                pass

    def partition(self):
        """Every open connection stalls (nothing forwarded, nothing closed),
        and new ones are refused: the replica's database calls hang, as
        behind a dead network path, until they time out."""
        self.cut.set()
        with self.lock:
            for c, u in self.pairs:
                for s in (c, u):
                    try:
                        s.shutdown(socket.SHUT_RDWR)
                    except OSError:
                        pass
            self.pairs.clear()

    def heal(self):
        self.cut.clear()

# --- replicas -----------------------------------------------------------------
class Replica:
    def __init__(self, index):
        self.index = index
        self.proxy = Proxy()
        self.proxy.start()
        self.proc = None
        self.grpc = None
        self.alive = False
        self.log = open(work / f"replica-{index}.log", "a")

    def start(self):
        env = dict(os.environ,
                   CYLINDTRACK__STORE__URL=f"postgres://postgres@127.0.0.1:{self.proxy.port}/{DB}",
                   CYLINDTRACK__STORE__LEASE_SECS=str(a.lease), CYLINDTRACK__STORE__HISTORY="all",
                   CYLINDTRACK__STORE__CHECKPOINT_EVERY="10", CYLINDTRACK__STORE__REPLICA_ID=f"r{self.index}",
                   CYLINDTRACK__SESSIONS__IDLE_TIMEOUT_SECS="5", CYLINDTRACK__SESSIONS__SWEEP_INTERVAL_SECS="0.5",
                   CYLINDTRACK__DETECTOR__MODEL="", CYLINDTRACK__LOG__LEVEL="info,audit=info")
        if self.index == 2:
            env.update(LD_PRELOAD=str(shim), CHAOS_SKEW_MS=str(int(SKEW * 1000)))
        port = getattr(self, "port", 0)
        self.proc = subprocess.Popen([a.bin, "serve", "--grpc-addr", f"127.0.0.1:{port}", "--http-addr", "127.0.0.1:0"],
                                     env=env, stdout=subprocess.PIPE, stderr=self.log, text=True)
        line = self.proc.stdout.readline()
        self.grpc = re.search(r"grpc=(\S+)", line).group(1)
        self.port = int(self.grpc.rsplit(":", 1)[1])
        self.alive = True

    def kill(self):
        self.alive = False
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()

    def stop(self):
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()

replicas = [Replica(i) for i in range(3)]
for r in replicas:
    r.start()

# --- clients: one thread per session, ring-hash routing with ejection ----------
stats_lock = threading.Lock()
events: list[dict] = []
def note(kind, **kw):
    with stats_lock:
        events.append({"t": time.time(), "kind": kind, **kw})

def detections(session, f):
    rnd = random.Random(zlib.crc32(f"{session}".encode()))
    people = [(rnd.uniform(0, 2048), rnd.uniform(-6, 6), rnd.uniform(2, 8)) for _ in range(8)]
    out = []
    for x0, v, d in people:
        x = (x0 + v * f) % 2048
        out.append(pb.Detection(box=pb.Box(x=x - 20, y=200, w=40, h=100), score=0.9, depth=d))
    return out

class Session(threading.Thread):
    def __init__(self, k):
        super().__init__(daemon=True)
        self.id = f"chaos-{k}"
        self.home = zlib.crc32(self.id.encode()) % 3
        self.answered: set[int] = set()
        self.refused: dict[str, int] = {}
        self.lost = 0
        self.resent = 0
        self.served_by: list[tuple[float, int]] = []
        self.done = False

    def route(self, avoid):
        for step in range(3):
            r = replicas[(self.home + step) % 3]
            if r.alive and r.index not in avoid:
                return r
        return None

    def refuse(self, code):
        with stats_lock:
            self.refused[code] = self.refused.get(code, 0) + 1

    def run(self):
        period = 1.0 / a.rate
        avoid: set[int] = set()
        while True:
            r = self.route(avoid)
            if r is None:
                avoid.clear()
                time.sleep(0.2)
                continue
            meta = (("x-session-id", self.id),)
            try:
                channel = grpc.insecure_channel(r.grpc)
                stub = pbg.TrackingServiceStub(channel)
                s = stub.CreateSession(pb.CreateSessionRequest(open=pb.SessionOpen(
                    session_id=self.id, width=2048, height=1024, fps=a.rate)), metadata=meta, timeout=10)
                start = (s.last_frame + 1) if s.HasField("last_frame") else 1
                if start > a.frames:
                    channel.close()
                    self.done = True
                    return
                self.resent += len([f for f in self.answered if f >= start])
                requests: queue.Queue = queue.Queue()
                requests.put(pb.TrackRequest(open=pb.SessionOpen(session_id=self.id)))
                responses = stub.Track(iter(requests.get, None), metadata=meta)
                for f in range(start, a.frames + 1):
                    if not r.alive:
                        # Ejected by the router: its streams are cut.
                        responses.cancel()
                        raise RuntimeError("ejected")
                    requests.put(pb.TrackRequest(frame=pb.Frame(frame_index=f,
                                                                detections=pb.Detections(items=detections(self.id, f)))))
                    resp = next(responses)
                    if resp.HasField("error"):
                        self.refuse(resp.error.code)
                        raise RuntimeError(resp.error.code)
                    if resp.frame_index != f:
                        self.lost += 1
                    self.answered.add(f)
                    with stats_lock:
                        self.served_by.append((time.time(), r.index))
                    time.sleep(period)
                requests.put(None)
                for _ in responses:
                    pass
                channel.close()
                self.done = True
                return
            except grpc.RpcError as e:
                self.refuse(e.code().name)
                avoid = {r.index} if e.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.ABORTED) else set()
                time.sleep(0.1)
            except RuntimeError:
                time.sleep(0.1)
            except StopIteration:
                # The stream ended with OK before the frame's answer: a lost frame.
                self.lost += 1
            finally:
                try:
                    channel.close()
                except Exception:
                    pass
            if random.random() < 0.5:
                avoid.clear()

sessions = [Session(k) for k in range(a.sessions)]
for s in sessions:
    s.start()

def owners():
    rows = psql(f"SELECT session_id, owner FROM sessions", DB)
    return dict(l.split("|", 1) for l in rows.splitlines() if "|" in l)

def takeover_time(victim, since):
    """Kill to the first answer, by another replica, for a session the
    victim served last before the kill."""
    with stats_lock:
        victims = [s for s in sessions if any(i == victim for t, i in s.served_by if t < since)
                   and [i for t, i in s.served_by if t < since][-1:] == [victim]]
        waits = []
        for s in victims:
            after = [t for t, i in s.served_by if t >= since and i != victim]
            if after:
                waits.append(after[0] - since)
    return (max(waits) if waits else None), len(victims)

def log_count(text_of):
    return sum((work / f"replica-{i}.log").read_text(errors="replace").count(text_of) for i in range(3))

def busiest(candidates):
    """The replica that owns the most sessions now (the one whose failure
    moves the most)."""
    held = list(owners().values())
    return max(candidates, key=lambda r: held.count(f"r{r.index}"))

results = {"kill": [], "pg-restart": [], "partition": []}
# A steady phase first: replica 2's clock runs SKEW ahead; within the bound
# no live owner loses a session to it.
time.sleep(max(10.0, a.lease * 4))
steady = {"seconds": max(10.0, a.lease * 4), "takeovers": log_count("session_takeover"),
          "fenced": log_count("lease lost to another replica")}
for round_ in range(a.rounds):
    # kill -9 of an owner under load, restarted after three leases.
    victim = busiest(replicas)
    t0 = time.time()
    victim.kill()
    note("kill", replica=victim.index)
    time.sleep(a.lease * 3)
    took, n = takeover_time(victim.index, t0)
    victim.start()
    results["kill"].append({"replica": victim.index, "sessions_moved": n, "takeover_s": took})
    time.sleep(a.lease * 2)

    # PostgreSQL restarted during the takeover of a killed replica's sessions.
    victim = busiest(replicas)
    t0 = time.time()
    victim.kill()
    time.sleep(a.lease * 1.1)
    pg_restart()
    note("pg-restart", replica=victim.index)
    time.sleep(a.lease * 4)
    took, n = takeover_time(victim.index, t0)
    victim.start()
    results["pg-restart"].append({"replica": victim.index, "sessions_moved": n, "takeover_s": took})
    time.sleep(a.lease * 2)

    # A replica partitioned from the database while its clients stay, then
    # ejected by the router (its /readyz says degraded), then healed.
    victim = busiest(replicas)
    t0 = time.time()
    victim.proxy.partition()
    note("partition", replica=victim.index)
    time.sleep(a.lease * 2)
    victim.alive = False  # the router ejects it: its clients move
    time.sleep(a.lease * 3)
    took, n = takeover_time(victim.index, t0 + a.lease * 2)
    victim.proxy.heal()
    time.sleep(a.lease)
    victim.alive = True
    results["partition"].append({"replica": victim.index, "sessions_moved": n, "takeover_s": took})
    time.sleep(a.lease * 2)

deadline = time.time() + a.frames / a.rate * 3 + 120
for s in sessions:
    s.join(timeout=max(1, deadline - time.time()))

# --- what held ------------------------------------------------------------------
history = psql("SELECT session_id, frame, epoch FROM track_history ORDER BY session_id, frame", DB)
by_session: dict[str, list[tuple[int, int]]] = {}
for line in history.splitlines():
    sid, frame, epoch = line.split("|")
    by_session.setdefault(sid, []).append((int(frame), int(epoch)))
owned_twice = 0
incomplete = 0
for s in sessions:
    rows = by_session.get(s.id, [])
    frames = [f for f, _ in rows]
    if frames != list(range(1, a.frames + 1)):
        incomplete += 1
    epochs = [e for _, e in rows]
    owned_twice += sum(1 for x, y in zip(epochs, epochs[1:]) if y < x)
fenced = 0
takeovers = 0
for r in replicas:
    r.stop()
for i in range(3):
    text = (work / f"replica-{i}.log").read_text(errors="replace")
    fenced += text.count("lease lost to another replica")
    takeovers += text.count("session_takeover")
psql(f"DROP DATABASE {DB} WITH (FORCE)")
report = {
    "sessions": a.sessions, "frames_per_session": a.frames, "rate": a.rate, "lease_secs": a.lease,
    "clock_skew_s_replica_2": SKEW, "rounds": a.rounds,
    "finished_sessions": sum(s.done for s in sessions),
    "frames_answered": sum(len(s.answered) for s in sessions),
    "frames_refused_with_status": {k: sum(s.refused.get(k, 0) for s in sessions)
                                   for k in sorted({k for s in sessions for k in s.refused})},
    "frames_lost": sum(s.lost for s in sessions),
    "frames_resent_after_resume": sum(s.resent for s in sessions),
    "sessions_with_incomplete_history": incomplete,
    "epoch_decreases_in_history": owned_twice,
    "fenced_leases_logged": fenced, "takeovers_logged": takeovers,
    "steady_phase_with_skew": steady,
    "scenarios": results,
}
print(json.dumps(report, indent=1))
if a.out:
    Path(a.out).write_text(json.dumps(report, indent=1) + "\n")
if not os.environ.get("CHAOS_KEEP"):
    shutil.rmtree(work, ignore_errors=True)
else:
    print(f"kept {work}", file=sys.stderr)
ok = (report["frames_lost"] == 0 and incomplete == 0 and owned_twice == 0
      and report["finished_sessions"] == a.sessions and steady["takeovers"] == 0 and steady["fenced"] == 0)
sys.exit(0 if ok else 1)
