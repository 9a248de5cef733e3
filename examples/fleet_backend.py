#!/usr/bin/env python3
"""A fleet backend: one cylindtrack stream per robot camera, kept up across
server restarts and failovers, every frame's tracks written to PostgreSQL.

Each camera runs in its own thread with its own `Track` stream (the client
package's `TrackStream`, which reconnects and replays by itself). Tracks go
to PostgreSQL in one transaction per batch of frames, together with the
camera's progress, so a backend that restarts goes on after the last frame
it stored and never writes a frame twice (rows are keyed by camera, frame
and track id; a retried batch changes nothing).

Frames come from MOTChallenge detection files here, one per camera
(`--camera robot-1/cam-0=det.txt`); a real backend would take them from its
robots instead.

  pip install ./clients/python psycopg[binary]
  python examples/fleet_backend.py --target 127.0.0.1:50051 \\
      --dsn postgresql://postgres@127.0.0.1:5432/test \\
      --camera robot-1/cam-0=det1.txt --camera robot-2/cam-0=det2.txt

Exit status: 0 when every camera's frames are stored, 1 otherwise (the
error is printed per camera).
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import threading
import time
from pathlib import Path

import psycopg

from cylindtrack_client import Client, CylindtrackError


def read_detections(path: Path) -> dict[int, list[tuple]]:
    """det.txt rows `frame,id,x,y,w,h,score[,-1,-1,-1[,depth]]` by frame."""
    frames: dict[int, list[tuple]] = {}
    for line in path.read_text().splitlines():
        cols = line.strip().split(",")
        if len(cols) < 7 or line.startswith("#"):
            continue
        depth = float(cols[10]) if len(cols) == 11 else math.nan
        frames.setdefault(int(float(cols[0])), []).append(tuple(float(c) for c in cols[2:7]) + (depth,))
    return frames


def create_tables(db: psycopg.Connection, table: str) -> None:
    with db.transaction():
        db.execute(
            f"""CREATE TABLE IF NOT EXISTS {table} (
                camera text NOT NULL, frame bigint NOT NULL, track_id bigint NOT NULL,
                x double precision, y double precision, w double precision, h double precision,
                score double precision, theta double precision, depth double precision, state text,
                PRIMARY KEY (camera, frame, track_id))"""
        )
        db.execute(
            f"CREATE TABLE IF NOT EXISTS {table}_progress (camera text PRIMARY KEY, last_frame bigint NOT NULL)"
        )


def stored_up_to(db: psycopg.Connection, table: str, camera: str) -> int:
    row = db.execute(f"SELECT last_frame FROM {table}_progress WHERE camera = %s", (camera,)).fetchone()
    return row[0] if row else 0


def store(db: psycopg.Connection, table: str, camera: str, results) -> None:
    """Frame answers (live or from history) and the camera's progress, in
    one transaction."""
    rows = [
        (camera, r.frame_index, t.id, t.box.x, t.box.y, t.box.w, t.box.h, t.score, t.theta, t.depth, t.state)
        for r in results
        for t in r.tracks
    ]
    with db.transaction(), db.cursor() as cur:
        cur.executemany(
            f"INSERT INTO {table} VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s) ON CONFLICT DO NOTHING", rows
        )
        cur.execute(
            f"""INSERT INTO {table}_progress VALUES (%s, %s)
                ON CONFLICT (camera) DO UPDATE SET last_frame = GREATEST({table}_progress.last_frame, EXCLUDED.last_frame)""",
            (camera, results[-1].frame_index),
        )


def catch_up(db, args, client: Client, camera: str, frames: dict, stored: int) -> int:
    """Brings the server's session and the database to the same frame after
    a restart of either; returns the last frame both have.

    The server's tracker may be behind what is stored (it was restored from
    a checkpoint older than the last stored frame): the frames after its
    checkpoint are tracked again, their answers already stored. Or it may be
    ahead (this backend stopped between tracking and storing): the answers of
    those frames come from the server's stored history (single precision)."""
    session = client.create_session(camera, width=args.width, height=args.height, fps=args.fps)
    tracked = session.last_frame or 0
    if tracked < stored:
        with client.stream(
            camera, width=args.width, height=args.height, fps=args.fps, reconnect_timeout=args.reconnect_timeout
        ) as stream:
            for index in range(tracked + 1, stored + 1):
                stream.track(index, frames.get(index, []))
        return stored
    if tracked > stored:
        missed = list(client.history(camera, from_frame=stored + 1, to_frame=tracked))
        if missed:
            store(db, args.table, camera, missed)
        if len(missed) < tracked - stored:
            print(f"{camera}: frames {stored + 1}..{tracked} were tracked but not all are in the server's history", file=sys.stderr)
    return tracked


def run_camera(args, client: Client, camera: str, det: Path, failures: dict) -> None:
    try:
        frames = read_detections(det)
        last = max(frames, default=0)
        # Autocommit, so that each `db.transaction()` is a transaction of its
        # own (inside an implicit one it would only be a savepoint, and nothing
        # would be stored until the end).
        with psycopg.connect(args.dsn, autocommit=True) as db:
            start = catch_up(db, args, client, camera, frames, stored_up_to(db, args.table, camera)) + 1
            stream = client.stream(
                camera, width=args.width, height=args.height, fps=args.fps, reconnect_timeout=args.reconnect_timeout
            )
            period = 1.0 / args.rate if args.rate > 0 else 0.0
            next_at = time.monotonic()
            with stream:
                batch = []
                for index in range(start, last + 1):
                    batch.append(stream.track(index, frames.get(index, [])))
                    if len(batch) == args.batch:
                        store(db, args.table, camera, batch)
                        batch = []
                    if period:
                        next_at += period
                        time.sleep(max(0.0, next_at - time.monotonic()))
                if batch:
                    store(db, args.table, camera, batch)
            print(f"{camera}: frames {start}..{last} stored, {stream.reconnects} reconnects", file=sys.stderr)
    except (CylindtrackError, psycopg.Error, OSError) as e:
        failures[camera] = e


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--target", default="127.0.0.1:50051")
    parser.add_argument("--api-key")
    parser.add_argument("--dsn", default="postgresql://postgres@127.0.0.1:5432/test")
    parser.add_argument("--table", default="fleet_tracks", help="table name (letters, digits, underscores)")
    parser.add_argument("--camera", action="append", required=True, metavar="ID=DET_TXT")
    parser.add_argument("--width", type=int, default=3840)
    parser.add_argument("--height", type=int, default=1920)
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--batch", type=int, default=10, help="frames per database transaction")
    parser.add_argument("--reconnect-timeout", type=float, default=60.0)
    parser.add_argument("--rate", type=float, default=0.0, help="frames per second per camera (0: as fast as answered)")
    args = parser.parse_args()
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", args.table):
        parser.error(f"--table {args.table!r}: letters, digits and underscores only")
    cameras = []
    for spec in args.camera:
        camera, sep, det = spec.partition("=")
        if not sep or not camera or not det:
            parser.error(f"--camera {spec!r}: expected ID=DET_TXT")
        cameras.append((camera, Path(det)))

    with psycopg.connect(args.dsn, autocommit=True) as db:
        create_tables(db, args.table)
    failures: dict = {}
    with Client(args.target, api_key=args.api_key) as client:
        threads = [threading.Thread(target=run_camera, args=(args, client, c, d, failures)) for c, d in cameras]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    for camera, error in failures.items():
        print(f"{camera}: {error}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
