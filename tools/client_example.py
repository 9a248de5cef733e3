#!/usr/bin/env python3
"""Stream a MOTChallenge detection file through a cylindtrack server.

A complete client of the bidirectional `Track` RPC, meant to be copied:

  1. generates the Python stubs from proto/cylindtrack/v1/tracking.proto with
     grpc_tools.protoc into a temporary directory (nothing generated is
     committed or left behind);
  2. reads a det.txt (`frame,id,x,y,w,h,score[,-1,-1,-1[,depth]]`, 7, 10 or
     11 columns, as `cylindtrack track --detections` does);
  3. opens a session (the stream's first message is `open`), then sends one
     `frame` message for every frame from 1 (or the first frame, if earlier)
     to the last, empty frames included, exactly as the offline command
     steps the tracker;
  4. reads the one response per frame, in order, and writes the tracks as
     MOTChallenge rows `frame,id,x,y,w,h,score,-1,-1,-1` with the offline
     command's formatting (boxes to 2 decimals, score to 4), so that
     `cylindtrack track` and this client give byte-identical files;
  5. half-closes the stream, reads until the server ends it (status OK) and
     closes the session.

A frame the server rejects comes back in-band (`TrackResponse.error`); the
client prints it and exits with status 1. A failed call (a gRPC status) also
exits 1.

Requirements: grpcio, grpcio-tools and protobuf (pinned in
tools/requirements.txt; `bash tools/setup_venv.sh` installs them into .venv).

Example:

  target/release/cylindtrack serve &      # grpc=127.0.0.1:50051
  .venv/bin/python tools/client_example.py --target 127.0.0.1:50051 \\
      --detections det.txt --width 3840 --height 1920 --fps 30 --out tracks.txt

Without --out the tracks go to stdout; the summary always goes to stderr.
"""

from __future__ import annotations

import argparse
import collections
import importlib
import os
import queue
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_PROTO_ROOT = Path(__file__).resolve().parent.parent / "proto"
PROTO_FILE = "cylindtrack/v1/tracking.proto"


class ClientError(Exception):
    """A problem to report in one line, exit status 1."""


def load_stubs(proto_root: Path):
    """Compiles the proto into a temporary directory and imports the modules."""
    from grpc_tools import protoc

    if not (proto_root / PROTO_FILE).is_file():
        raise ClientError(f"{proto_root / PROTO_FILE} not found (use --proto-root)")
    out = tempfile.mkdtemp(prefix="cylindtrack-stubs-")
    try:
        # grpc_tools ships the well-known types (google/protobuf/*.proto).
        well_known = Path(protoc.__file__).parent / "_proto"
        argv = [
            "grpc_tools.protoc",
            f"-I{proto_root}",
            f"-I{well_known}",
            f"--python_out={out}",
            f"--grpc_python_out={out}",
            PROTO_FILE,
        ]
        if protoc.main(argv) != 0:
            raise ClientError(f"grpc_tools.protoc failed on {proto_root / PROTO_FILE}")
        sys.path.insert(0, out)
        try:
            pb2 = importlib.import_module("cylindtrack.v1.tracking_pb2")
            pb2_grpc = importlib.import_module("cylindtrack.v1.tracking_pb2_grpc")
        finally:
            sys.path.remove(out)
    finally:
        # The modules are loaded; the generated files are not needed any more.
        shutil.rmtree(out, ignore_errors=True)
    return pb2, pb2_grpc


def read_detections(path: Path) -> dict[int, list[tuple]]:
    """det.txt rows grouped by frame: (x, y, w, h, score, depth or None).

    Same layout rules as the offline reader: blank lines and lines starting
    with '#' are skipped, 7, 10 or 11 comma-separated columns, depth in the
    11th. Value checks (w > 0, score in [0, 1], ...) are left to the server,
    which answers a bad frame with an in-band error naming the field.
    """
    frames: dict[int, list[tuple]] = {}
    try:
        text = path.read_text()
    except OSError as e:
        raise ClientError(f"cannot read {path}: {e}") from e
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        cols = [c.strip() for c in line.split(",")]
        if len(cols) not in (7, 10, 11):
            raise ClientError(f"{path}:{number}: expected 7, 10 or 11 comma-separated columns, found {len(cols)}")
        try:
            f = float(cols[0])
            x, y, w, h, score = (float(c) for c in cols[2:7])
            depth = float(cols[10]) if len(cols) == 11 else None
        except ValueError as e:
            raise ClientError(f"{path}:{number}: {e}") from e
        if f < 0 or not f.is_integer():
            raise ClientError(f"{path}:{number}: frame {cols[0]!r} is not a non-negative integer")
        frames.setdefault(int(f), []).append((x, y, w, h, score, depth))
    return frames


def format_rows(response) -> str:
    """One response's tracks as the offline command writes them."""
    return "".join(
        f"{response.frame_index},{t.id},{t.box.x:.2f},{t.box.y:.2f},{t.box.w:.2f},{t.box.h:.2f},"
        f"{t.score:.4f},-1,-1,-1\n"
        for t in response.tracks
    )


def parse_settings(pairs: list[str]) -> dict[str, str]:
    settings = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ClientError(f"--set {pair!r}: expected KEY=VALUE")
        settings[key.strip()] = value.strip()
    return settings


def percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def run(args) -> int:
    import grpc

    pb2, pb2_grpc = load_stubs(Path(args.proto_root))
    detections = read_detections(Path(args.detections))
    first = min(min(detections, default=1), 1)
    last = max(detections, default=0)

    def frame_request(index: int):
        items = []
        for x, y, w, h, score, depth in detections.get(index, ()):
            d = pb2.Detection(box=pb2.Box(x=x, y=y, w=w, h=h), score=score)
            if depth is not None:
                d.depth = depth
            items.append(d)
        frame = pb2.Frame(frame_index=index, detections=pb2.Detections(items=items))
        return pb2.TrackRequest(frame=frame)

    open_request = pb2.TrackRequest(
        open=pb2.SessionOpen(
            session_id=args.session,
            width=args.width,
            height=args.height,
            fps=args.fps,
            preset=args.preset,
            settings=parse_settings(args.set),
            input=pb2.INPUT_KIND_DETECTIONS,
        )
    )

    options = [("grpc.max_receive_message_length", 64 << 20), ("grpc.max_send_message_length", 64 << 20)]
    if args.tls_ca or args.tls_cert:
        read = lambda path: Path(path).read_bytes() if path else None
        credentials = grpc.ssl_channel_credentials(
            root_certificates=read(args.tls_ca),
            private_key=read(args.tls_key),
            certificate_chain=read(args.tls_cert),
        )
        channel = grpc.secure_channel(args.target, credentials, options=options)
    else:
        channel = grpc.insecure_channel(args.target, options=options)
    # The API key travels as call metadata on every call, as on any door.
    metadata = [("authorization", f"Bearer {args.api_key}")] if args.api_key else []
    try:
        grpc.channel_ready_future(channel).result(timeout=args.connect_timeout)
    except grpc.FutureTimeoutError as e:
        raise ClientError(f"cannot connect to {args.target} within {args.connect_timeout}s") from e
    stub = pb2_grpc.TrackingServiceStub(channel)

    # The request stream is a generator fed from a queue: `None` half-closes.
    outbox: queue.Queue = queue.Queue()

    def requests():
        while (item := outbox.get()) is not None:
            yield item

    rows: list[str] = []
    ids: set[int] = set()
    round_trips: list[float] = []
    server_us: list[int] = []
    sent_at: collections.deque = collections.deque()  # (frame_index, send time), in order

    call = stub.Track(requests(), timeout=args.timeout or None, metadata=metadata)
    try:
        outbox.put(open_request)

        def receive_one() -> None:
            expected, t0 = sent_at.popleft()
            response = next(call)
            round_trips.append(time.perf_counter() - t0)
            if response.HasField("error"):
                raise ClientError(
                    f"frame {response.frame_index} rejected: {response.error.code}: {response.error.message}"
                )
            if response.frame_index != expected:
                raise ClientError(f"expected the response to frame {expected}, got frame {response.frame_index}")
            rows.append(format_rows(response))
            ids.update(t.id for t in response.tracks)
            server_us.append(response.timings.server_us)

        for index in range(first, last + 1):
            # Keep at most `window` frames in flight: 1 is lockstep (the
            # round-trip is then pure network + server time).
            while len(sent_at) >= args.window:
                receive_one()
            sent_at.append((index, time.perf_counter()))
            outbox.put(frame_request(index))
        while sent_at:
            receive_one()
        outbox.put(None)  # half-close: the server ends the stream once all is answered
        extra = sum(1 for _ in call)
        if extra:
            raise ClientError(f"the server sent {extra} responses more than there were frames")
        if call.code() != grpc.StatusCode.OK:
            raise ClientError(f"stream ended with {call.code().name}: {call.details()}")
    except grpc.RpcError as e:
        raise ClientError(f"Track failed: {e.code().name}: {e.details()}") from e
    except StopIteration as e:
        raise ClientError(f"the stream ended after {len(rows)} of {last - first + 1} responses") from e
    finally:
        outbox.put(None)
        call.cancel()  # no-op once the call has finished

    if not args.keep_session:
        try:
            stub.CloseSession(pb2.CloseSessionRequest(session_id=args.session), timeout=10, metadata=metadata)
        except grpc.RpcError as e:
            print(f"warning: CloseSession: {e.code().name}: {e.details()}", file=sys.stderr)
    channel.close()

    text = "".join(rows)
    if args.out:
        out = Path(args.out)
        if out.parent != Path(""):
            out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f"{out.name}.tmp{os.getpid()}")
        tmp.write_text(text)
        tmp.replace(out)
    else:
        sys.stdout.write(text)

    frames = len(round_trips)
    print(
        f"cylindtrack client: frames={frames} rows={text.count(chr(10))} tracks={len(ids)} "
        f"rtt_p50_ms={1e3 * statistics.median(round_trips) if frames else float('nan'):.3f} "
        f"rtt_p99_ms={1e3 * percentile(round_trips, 0.99):.3f} "
        f"server_p50_us={statistics.median(server_us) if frames else float('nan'):.0f} "
        f"session={args.session}",
        file=sys.stderr,
    )
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--target", default="127.0.0.1:50051", help="server gRPC address, host:port")
    p.add_argument("--detections", required=True, help="MOTChallenge det.txt (7, 10 or 11 columns)")
    p.add_argument("--width", type=int, required=True, help="frame width in pixels")
    p.add_argument("--height", type=int, required=True, help="frame height in pixels")
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--preset", default="", help="gated, cylindtrack, bytetrack, deptr, ablation_N:M (default: the server's, gated)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="setting override (repeatable)")
    p.add_argument("--session", default=f"client-example/{os.getpid()}-{int(time.time())}", help="session id")
    p.add_argument("--out", help="tracks file (default: stdout)")
    p.add_argument("--window", type=int, default=1, help="frames in flight before waiting for answers (1: lockstep)")
    p.add_argument("--timeout", type=float, default=0.0, help="deadline of the whole stream, seconds (0: none)")
    p.add_argument("--connect-timeout", type=float, default=10.0, help="seconds to wait for the server")
    p.add_argument("--keep-session", action="store_true", help="do not close the session at the end")
    p.add_argument("--proto-root", default=str(DEFAULT_PROTO_ROOT), help="directory holding cylindtrack/v1/")
    p.add_argument("--api-key", default=os.environ.get("CYLINDTRACK_API_KEY"), help="API key (default: $CYLINDTRACK_API_KEY)")
    p.add_argument("--tls-ca", help="CA certificate (PEM) to verify the server with; turns TLS on")
    p.add_argument("--tls-cert", help="client certificate (PEM) for mutual TLS")
    p.add_argument("--tls-key", help="the client certificate's private key (PEM)")
    args = p.parse_args(argv)
    if args.window < 1:
        p.error("--window must be at least 1")
    if bool(args.tls_cert) != bool(args.tls_key):
        p.error("--tls-cert and --tls-key go together")
    try:
        return run(args)
    except ClientError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
