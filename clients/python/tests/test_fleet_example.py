"""examples/fleet_backend.py against a real server and PostgreSQL on
127.0.0.1:5432 (database `test`, as .ci/run makes sure): two cameras, the
server killed and restarted mid-run, the backend itself stopped and started
again; the database must hold exactly what offline `track` writes."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import unittest
import uuid
from pathlib import Path

import psycopg

from server import REPO, Server, free_port, wait_until
from test_client import FPS, HEIGHT, WIDTH, Scene

DSN = os.environ.get("CYLINDTRACK_TEST_DSN", "postgresql://postgres@127.0.0.1:5432/test")
EXAMPLE = REPO / "examples" / "fleet_backend.py"


class FleetBackendTests(unittest.TestCase):
    def setUp(self):
        self.tmp_dir = tempfile.TemporaryDirectory(prefix="cylindtrack-fleet-")
        self.tmp = Path(self.tmp_dir.name)
        self.table = f"fleet_{uuid.uuid4().hex[:12]}"
        self.db = psycopg.connect(DSN, autocommit=True)

    def tearDown(self):
        self.db.execute(f"DROP TABLE IF EXISTS {self.table}")
        self.db.execute(f"DROP TABLE IF EXISTS {self.table}_progress")
        self.db.close()
        self.tmp_dir.cleanup()

    def backend(self, target: str, cameras: dict, *extra: str) -> subprocess.Popen:
        args = [sys.executable, str(EXAMPLE), "--target", target, "--dsn", DSN, "--table", self.table]
        args += ["--width", str(WIDTH), "--height", str(HEIGHT), "--fps", str(FPS), *extra]
        for camera, det in cameras.items():
            args += ["--camera", f"{camera}={det}"]
        return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def progress(self, camera: str) -> int:
        row = self.db.execute(f"SELECT last_frame FROM {self.table}_progress WHERE camera = %s", (camera,)).fetchone()
        return row[0] if row else 0

    def stored_rows(self, camera: str) -> str:
        rows = self.db.execute(
            f"SELECT frame, track_id, x, y, w, h, score FROM {self.table} WHERE camera = %s ORDER BY frame, track_id",
            (camera,),
        ).fetchall()
        return "".join(f"{f},{i},{x:.2f},{y:.2f},{w:.2f},{h:.2f},{s:.4f},-1,-1,-1\n" for f, i, x, y, w, h, s in rows)

    def test_two_cameras_through_a_server_kill_and_a_backend_restart(self):
        for n in (1, 2):
            (self.tmp / f"s{n}").mkdir()
        scenes = {f"robot-{n}/cam-0": Scene(self.tmp / f"s{n}", objects=12, frames=240, seed=20 + n) for n in (1, 2)}
        # The first run of the backend stops after frame 60 of each camera.
        first = {}
        for camera, scene in scenes.items():
            short = self.tmp / f"{camera.replace('/', '_')}-60.txt"
            short.write_text("".join(l + "\n" for l in scene.det.read_text().splitlines() if int(l.split(",")[0]) <= 60))
            first[camera] = short
        full = {camera: scene.det for camera, scene in scenes.items()}

        port = free_port()
        env = {"CYLINDTRACK__STORE__CHECKPOINT_EVERY": "7"}
        server = Server(self.tmp / "server", port=port, env=env).start()
        try:
            run = self.backend(server.target, first)
            _, err = run.communicate(timeout=120)
            self.assertEqual(run.returncode, 0, err)
            self.assertEqual([self.progress(c) for c in scenes], [60, 60])
            # The server dies without a final checkpoint: it comes back at
            # frame 56, behind the database; the backend tracks 57..60 again.
            server.kill()
            server = Server(self.tmp / "server", port=port, env=env).start()
            # Frames 51..60 of one camera "were never stored": the backend
            # takes them from the server's history.
            self.db.execute(f"DELETE FROM {self.table} WHERE camera = 'robot-2/cam-0' AND frame > 50")
            self.db.execute(f"UPDATE {self.table}_progress SET last_frame = 50 WHERE camera = 'robot-2/cam-0'")

            # 60 frames/s: the kill below comes with 2 s of frames still to send.
            run = self.backend(server.target, full, "--rate", "60")
            wait_until(lambda: min(self.progress(c) for c in scenes) >= 120, timeout=60, what="frame 120 stored")
            server.kill()
            server = Server(self.tmp / "server", port=port, env=env).start()
            _, err = run.communicate(timeout=120)
            self.assertEqual(run.returncode, 0, err)
            self.assertEqual(err.count("1 reconnects"), 2, err)
        finally:
            server.stop()

        by_frame_and_id = lambda line: tuple(int(v) for v in line.split(",")[:2])  # noqa: E731
        for camera, scene in scenes.items():
            # The database keeps rows by frame and id, offline in the tracker's order.
            got = self.stored_rows(camera)
            want = "".join(l + "\n" for l in sorted(scene.offline.splitlines(), key=by_frame_and_id))
            if camera == "robot-2/cam-0":
                # History is single precision: frames 51..60 agree to 0.01 px.
                got_lines, want_lines = got.splitlines(), want.splitlines()
                self.assertEqual(len(got_lines), len(want_lines))
                for g, w in zip(got_lines, want_lines):
                    gv, wv = g.split(","), w.split(",")
                    if 51 <= int(wv[0]) <= 60:
                        self.assertEqual(gv[:2], wv[:2])
                        for a, b in zip(gv[2:7], wv[2:7]):
                            self.assertAlmostEqual(float(a), float(b), delta=0.011)
                    else:
                        self.assertEqual(g, w)
            else:
                self.assertEqual(got, want)


if __name__ == "__main__":
    unittest.main()
