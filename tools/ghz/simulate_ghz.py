#!/usr/bin/env python3
"""Drive the Track RPC the way ghz drives a bidi call, with grpcio.

For machines without ghz. It reads the same ghz config (tools/ghz/track.json)
and data file (tools/ghz/track-data.json) and, per call, does what ghz's
worker does for a bidirectional method (runner/worker.go, makeBidiRequest):

  * render the data file's template actions once for the call
    ({{.RequestNumber}}, {{.UUID}}, {{.WorkerID}}, {{.Timestamp*}}, newUUID,
    randomString N, randomInt A B), parse the JSON array into TrackRequest
    messages (a single object counts as a one-element array);
  * open the stream and send every message of the array in order, without
    waiting for answers (--stream-call-count N sends N messages, cycling
    through the array as ghz's static message provider does;
    --stream-interval waits between sends), then half-close (CloseSend);
  * meanwhile receive until the server ends the stream, and take the call's
    status as the result.

On top of what ghz reports (call latency, status codes) it checks what ghz
cannot see: one response per frame message, in order, for the session the
call opened, and no in-band errors (TrackResponse.error; ghz counts those
calls as OK). Exit status 0 only when every call passes.

  .venv/bin/python tools/ghz/simulate_ghz.py --config tools/ghz/track.json --host 127.0.0.1:50051
  .venv/bin/python tools/ghz/simulate_ghz.py --config tools/ghz/track.json --spawn-server target/release/cylindtrack
"""

from __future__ import annotations

import argparse
import os
import collections
import itertools
import json
import random
import re
import signal
import statistics
import string
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
sys.path.insert(0, str(HERE.parent))
from client_example import load_stubs  # noqa: E402  (tools/client_example.py)

ACTION = re.compile(r"\{\{-?\s*(.*?)\s*-?\}\}")


def parse_duration(text) -> float:
    """Go durations as ghz takes them ("100ms", "20s", "1m30s"); numbers are seconds."""
    if text is None or text == "":
        return 0.0
    if isinstance(text, (int, float)):
        return float(text)
    units = {"ns": 1e-9, "us": 1e-6, "µs": 1e-6, "ms": 1e-3, "s": 1.0, "m": 60.0, "h": 3600.0}
    parts = re.findall(r"([0-9.]+)(ns|us|µs|ms|s|m|h)", text)
    if not parts or "".join(a + b for a, b in parts) != text:
        raise SystemExit(f"cannot parse duration {text!r}")
    return sum(float(a) * units[b] for a, b in parts)


def render(text: str, request_number: int, worker_id: str) -> str:
    """The subset of ghz's call template data (https://ghz.sh/docs/calldata)."""
    now = time.time()
    call_uuid = str(uuid.uuid4())
    values = {
        ".RequestNumber": str(request_number),
        ".WorkerID": worker_id,
        ".UUID": call_uuid,
        ".FullyQualifiedName": "cylindtrack.v1.TrackingService.Track",
        ".MethodName": "Track",
        ".ServiceName": "TrackingService",
        ".InputName": "TrackRequest",
        ".OutputName": "TrackResponse",
        ".IsClientStreaming": "true",
        ".IsServerStreaming": "true",
        ".Timestamp": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(now)),
        ".TimestampUnix": str(int(now)),
        ".TimestampUnixMilli": str(int(now * 1e3)),
        ".TimestampUnixNano": str(time.time_ns()),
    }

    def action(m: re.Match) -> str:
        words = m.group(1).split()
        if len(words) == 1 and words[0] in values:
            return values[words[0]]
        if words == ["newUUID"]:
            return str(uuid.uuid4())
        if words and words[0] == "randomString" and len(words) == 2:
            n = int(words[1])
            n = n if n > 0 else random.randint(2, 16)
            return "".join(random.choices(string.ascii_letters + string.digits, k=n))
        if words and words[0] == "randomInt" and len(words) == 3:
            return str(random.randrange(int(words[1]), int(words[2])))
        raise SystemExit(f"template action {m.group(0)!r} is not simulated here")

    return ACTION.sub(action, text)


@dataclass
class CallResult:
    request_number: int
    session_id: str
    code: str
    details: str
    seconds: float
    frames_sent: int
    responses: int
    problems: list[str] = field(default_factory=list)
    inband: collections.Counter = field(default_factory=collections.Counter)
    replayed: int = 0


def one_call(grpc, pb2, json_format, stub, data_text, request_number, worker_id, args) -> CallResult:
    rendered = render(data_text, request_number, worker_id) if "{{" in data_text else data_text
    doc = json.loads(rendered)
    if isinstance(doc, dict):
        doc = [doc]
    array = [json_format.ParseDict(m, pb2.TrackRequest()) for m in doc]
    if args.fixed_session:
        for m in array:
            if m.WhichOneof("kind") == "open":
                m.open.session_id = args.fixed_session
    # ghz's static message provider: the whole array once, or exactly
    # --stream-call-count messages, cycling through the array.
    if args.stream_call_count > 0:
        sends = list(itertools.islice(itertools.cycle(array), args.stream_call_count))
    else:
        sends = array
    frames = [m.frame.frame_index for m in sends if m.WhichOneof("kind") == "frame"]
    opened = next((m.open.session_id for m in sends if m.WhichOneof("kind") == "open"), "")

    def requests():
        for i, m in enumerate(sends):
            if i and args.stream_interval > 0:
                time.sleep(args.stream_interval)
            yield m
        # returning ends the iterator: grpcio half-closes (ghz: CloseSend)

    responses = []
    t0 = time.perf_counter()
    metadata = [("authorization", f"Bearer {args.api_key}")] if args.api_key else []
    call = stub.Track(requests(), timeout=args.timeout or None, metadata=metadata)
    try:
        for r in call:
            responses.append(r)
        code, details = call.code(), call.details() or ""
    except grpc.RpcError as e:
        code, details = e.code(), e.details() or ""
    seconds = time.perf_counter() - t0

    result = CallResult(request_number, opened, code.name, details, seconds, len(frames), len(responses))
    if len(responses) != len(frames):
        result.problems.append(f"{len(responses)} responses to {len(frames)} frames")
    for want, r in zip(frames, responses):
        if r.frame_index != want:
            result.problems.append(f"response for frame {r.frame_index} where frame {want} was due")
            break
    if any(r.session_id != opened for r in responses):
        result.problems.append("a response names another session")
    for r in responses:
        if r.HasField("error"):
            result.inband[r.error.code] += 1
        result.replayed += r.replayed
    return result


def spawn_server(binary: str):
    log = tempfile.NamedTemporaryFile(prefix="cylindtrack-serve-", suffix=".log", delete=False)
    proc = subprocess.Popen(
        [binary, "serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--store-url", "none"],
        stdout=subprocess.PIPE,
        stderr=log,
        text=True,
    )
    line = proc.stdout.readline()
    m = re.search(r"grpc=(\S+)", line)
    if not m:
        proc.kill()
        raise SystemExit(f"server did not announce its address (got {line!r}); log: {log.name}")
    return proc, m.group(1), log.name


def pct(values, q):
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))] if ordered else float("nan")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", help="a ghz JSON config (tools/ghz/track.json); flags below override it")
    p.add_argument("--host", help="host:port (config: host)")
    p.add_argument("--spawn-server", metavar="BIN", help="start `BIN serve` on 127.0.0.1:0 and SIGTERM it at the end")
    p.add_argument("-D", "--data-file", help="(config: data-file)")
    p.add_argument("-n", "--total", type=int, help="calls in all (config: total; ghz default 200)")
    p.add_argument("-c", "--concurrency", type=int, help="workers (config: concurrency; ghz default 50)")
    p.add_argument("--connections", type=int, help="channels shared by the workers (config: connections; default 1)")
    p.add_argument("--stream-call-count", type=int, help="messages per call, cycling the array (config)")
    p.add_argument("--stream-interval", help="pause between sends, e.g. 10ms (config)")
    p.add_argument("--timeout", help="per-call deadline, e.g. 20s; 0 for none (config: timeout; ghz default 20s)")
    p.add_argument("--fixed-session", metavar="ID", help="override the open's session id in every call")
    p.add_argument("--api-key", default=os.environ.get("CYLINDTRACK_API_KEY"), help="API key (ghz: --metadata)")
    p.add_argument("--allow-inband-errors", action="store_true", help="do not fail on TrackResponse.error")
    p.add_argument("--keep-sessions", action="store_true",
                   help="leave the sessions the calls opened on the server (default: close them at the end)")
    p.add_argument("--purge", action="store_true", help="close the sessions with purge: delete their stored history")
    p.add_argument("--quiet", action="store_true", help="no progress line on stderr")
    args = p.parse_args(argv)

    cfg = {}
    if args.config:
        cfg = json.loads(Path(args.config).read_text())
    call_name = cfg.get("call", "cylindtrack.v1.TrackingService.Track").replace("/", ".")
    if call_name != "cylindtrack.v1.TrackingService.Track":
        raise SystemExit(f"this simulator drives cylindtrack.v1.TrackingService.Track, not {call_name}")
    data_file = args.data_file or cfg.get("data-file") or str(HERE / "track-data.json")
    args.total = args.total or int(cfg.get("total", 200))
    args.concurrency = args.concurrency or int(cfg.get("concurrency", 50))
    args.connections = args.connections or int(cfg.get("connections", 1))
    if args.stream_call_count is None:
        args.stream_call_count = int(cfg.get("stream-call-count", 0))
    args.stream_interval = parse_duration(args.stream_interval or cfg.get("stream-interval", 0))
    args.timeout = parse_duration(args.timeout if args.timeout is not None else cfg.get("timeout", "20s"))
    if args.connections > args.concurrency:
        raise SystemExit("--connections cannot exceed --concurrency (as in ghz)")
    proto_root = ROOT / "proto"
    for path in cfg.get("import-paths", []):
        if (Path(path) / "cylindtrack/v1/tracking.proto").is_file():
            proto_root = Path(path)

    data_text = Path(data_file).read_text()
    if not data_text.startswith("["):
        print("note: ghz treats data as an array only when its first character is '['", file=sys.stderr)

    import grpc
    from google.protobuf import json_format

    pb2, pb2_grpc = load_stubs(proto_root)

    server = None
    host = args.host or cfg.get("host", "127.0.0.1:50051")
    if args.spawn_server:
        server, host, server_log = spawn_server(args.spawn_server)
        print(f"spawned {args.spawn_server} serve: grpc={host} (log {server_log})")

    # A local subchannel pool per channel: separate TCP connections, as ghz's --connections.
    options = [("grpc.use_local_subchannel_pool", 1)]
    channels = [grpc.insecure_channel(host, options=options) for _ in range(args.connections)]
    for ch in channels:
        grpc.channel_ready_future(ch).result(timeout=10)
    stubs = [pb2_grpc.TrackingServiceStub(ch) for ch in channels]

    counter = itertools.count()
    lock = threading.Lock()
    results: list[CallResult] = []

    def worker(w: int):
        # ghz: worker w uses connection w % connections, and takes the next
        # request number until -n calls have been made.
        while True:
            with lock:
                n = next(counter)
            if n >= args.total:
                return
            r = one_call(grpc, pb2, json_format, stubs[w % len(stubs)], data_text, n, f"g{w}c0", args)
            with lock:
                results.append(r)

    def progress(done: threading.Event):
        # A line a second on stderr, rewritten in place on a terminal.
        end = "\r" if sys.stderr.isatty() else "\n"
        while not done.wait(1.0):
            with lock:
                n, failed = len(results), sum(r.code != "OK" or bool(r.problems) for r in results)
            print(f"calls {n}/{args.total}, failed {failed}, {time.perf_counter() - started:.0f} s", end=end,
                  file=sys.stderr, flush=True)

    started = time.perf_counter()
    done = threading.Event()
    reporter = None if args.quiet else threading.Thread(target=progress, args=(done,), daemon=True)
    if reporter:
        reporter.start()
    with ThreadPoolExecutor(max_workers=args.concurrency) as pool:
        list(pool.map(worker, range(args.concurrency)))
    wall = time.perf_counter() - started
    done.set()
    if reporter:
        reporter.join()
        if sys.stderr.isatty():
            print(file=sys.stderr)

    open_sessions = None
    metadata = [("authorization", f"Bearer {args.api_key}")] if args.api_key else []
    try:
        open_sessions = len(stubs[0].ListSessions(pb2.ListSessionsRequest(), timeout=10, metadata=metadata).sessions)
    except grpc.RpcError:
        pass
    # The run's sessions would otherwise stay, idle and stored, until the
    # idle timeout (and in the store's listing after it).
    closed, close_errors = 0, collections.Counter()
    if not args.keep_sessions:
        for sid in sorted({r.session_id for r in results if r.session_id}):
            try:
                stubs[0].CloseSession(pb2.CloseSessionRequest(session_id=sid, purge=args.purge), timeout=10,
                                       metadata=metadata)
                closed += 1
            except grpc.RpcError as e:
                close_errors[e.code().name] += 1
    for ch in channels:
        ch.close()

    server_rc = None
    if server is not None:
        server.send_signal(signal.SIGTERM)
        try:
            server_rc = server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
            server_rc = "killed after 30 s"

    codes = collections.Counter(r.code for r in results)
    inband = sum((r.inband for r in results), collections.Counter())
    bad = [r for r in results if r.code != "OK" or r.problems or (r.inband and not args.allow_inband_errors)]
    lat = [r.seconds * 1e3 for r in results]
    frames = sum(r.frames_sent for r in results)
    responses = sum(r.responses for r in results)
    print("Summary (ghz-style, one call = one whole Track stream):")
    print(f"  Count:        {len(results)}  (-n {args.total}, -c {args.concurrency}, --connections {args.connections})")
    print(f"  Total:        {wall * 1e3:.2f} ms")
    if lat:
        print(f"  Slowest:      {max(lat):.2f} ms")
        print(f"  Fastest:      {min(lat):.2f} ms")
        print(f"  Average:      {statistics.fmean(lat):.2f} ms")
        print(f"  Requests/sec: {len(results) / wall:.2f}")
        print(f"  Latency:      p50 {pct(lat, 0.5):.2f} ms, p90 {pct(lat, 0.9):.2f} ms, p99 {pct(lat, 0.99):.2f} ms")
    print(f"  Status codes: {dict(codes)}")
    print("What ghz does not check:")
    print(f"  frames sent {frames}, responses {responses}, frames/s {frames / wall:.0f}")
    print(f"  in-band errors: {dict(inband) or 0}; replayed answers: {sum(r.replayed for r in results)}")
    sessions = len({r.session_id for r in results})
    print(f"  distinct sessions opened: {sessions}; sessions on the server after the run: {open_sessions}")
    if not args.keep_sessions:
        print(f"  sessions closed{' and purged' if args.purge else ''}: {closed}"
              + (f"; close errors: {dict(close_errors)}" if close_errors else ""))
    if server is not None:
        print(f"  server exit after SIGTERM: {server_rc}")
    for r in bad[:5]:
        print(
            f"  FAILED call #{r.request_number} session={r.session_id!r}: {r.code} {r.details!r} "
            f"{'; '.join(r.problems)} {dict(r.inband) or ''}".rstrip()
        )
    ok = not bad and len(results) == args.total and (server is None or server_rc == 0)
    print(f"simulate_ghz: {len(results) - len(bad)} passed, {len(bad)} failed")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
