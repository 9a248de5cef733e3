"""The client package against real `cylindtrack serve` processes.

Run by tests/python_package.rs (which builds and installs the wheel first);
by hand: CYLINDTRACK_BIN=target/debug/cylindtrack PYTHONPATH=<site> python -m
unittest discover -s clients/python/tests.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import subprocess
import sys
import tempfile
import unittest
from pathlib import Path

import numpy as np

import cylindtrack_client as ct
from server import REPO, LossyProxy, Server, binary, free_port, wait_until

WIDTH, HEIGHT, FPS = 3840, 1920, 30


def run(*args: str) -> str:
    out = subprocess.run([binary(), *args], capture_output=True, text=True)
    if out.returncode != 0:
        raise AssertionError(f"cylindtrack {' '.join(args)} failed: {out.stderr}")
    return out.stdout


class Scene:
    """A synthetic panorama (objects crossing the seam) and what the offline
    command makes of it: the reference every online answer must equal."""

    def __init__(self, tmp: Path, objects: int = 20, frames: int = 120, seed: int = 11):
        self.det = tmp / "det.txt"
        run("bench", "scene", "--objects", str(objects), "--frames", str(frames), "--seed", str(seed), "--out", str(self.det))
        offline = tmp / "offline.txt"
        run("track", "--width", str(WIDTH), "--height", str(HEIGHT), "--fps", str(FPS), "--detections", str(self.det), "--out", str(offline))
        self.offline = offline.read_text()
        self.rows: dict[int, list[list[float]]] = {}
        for line in self.det.read_text().splitlines():
            cols = line.split(",")
            depth = float(cols[10]) if len(cols) == 11 else math.nan
            self.rows.setdefault(int(cols[0]), []).append([float(c) for c in cols[2:7]] + [depth])
        self.last = max(self.rows)

    def detections(self, frame: int) -> np.ndarray:
        return np.array(self.rows.get(frame, []), dtype=float).reshape(-1, 6)

    def offline_rows(self, frame: int) -> str:
        return "".join(l + "\n" for l in self.offline.splitlines() if l.startswith(f"{frame},"))


class ClientTests(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp_dir = tempfile.TemporaryDirectory(prefix="cylindtrack-client-")
        cls.tmp = Path(cls.tmp_dir.name)
        cls.scene = Scene(cls.tmp)

    @classmethod
    def tearDownClass(cls):
        cls.tmp_dir.cleanup()

    def server(self, name: str, **kwargs) -> Server:
        return Server(self.tmp / name, **kwargs)

    def test_the_package_is_built_from_this_proto_and_version(self):
        proto = REPO / "proto" / ct.PROTO_FILE
        self.assertEqual(ct.PROTO_SHA256, hashlib.sha256(proto.read_bytes()).hexdigest())
        cargo = (REPO / "Cargo.toml").read_text()
        self.assertEqual(ct.__version__, re.search(r'^version = "([^"]+)"', cargo, re.M).group(1))

    def test_a_stream_gives_exactly_what_offline_track_writes(self):
        with self.server("offline") as server, ct.Client(server.target) as client:
            out = []
            with client.stream("py/offline", width=WIDTH, height=HEIGHT, fps=FPS) as stream:
                # Pipelined: every frame sent before the first answer is read.
                for frame in range(1, self.scene.last + 1):
                    stream.send(frame, self.scene.detections(frame))
                for result in stream:
                    out.append(result.mot_rows())
            self.assertEqual("".join(out), self.scene.offline)
            self.assertGreater(self.scene.offline.count("\n"), 1000)
            self.assertTrue(client.close_session("py/offline", purge=True))

    def test_sessions_unary_frames_and_history(self):
        with self.server("unary") as server, ct.Client(server.target) as client:
            session = client.create_session("py/unary", width=WIDTH, height=HEIGHT, fps=FPS)
            self.assertEqual((session.width, session.status, session.last_frame), (WIDTH, "active", None))
            answers = {}
            for frame in range(1, 21):
                answers[frame] = client.track_frame("py/unary", frame, self.scene.detections(frame))
                self.assertEqual(answers[frame].mot_rows(), self.scene.offline_rows(frame))
            self.assertEqual(client.get_session("py/unary").last_frame, 20)
            self.assertIn("py/unary", [s.session_id for s in client.list_sessions()])
            # History is written behind the frame path; wait for all of it.
            wait_until(lambda: len(list(client.history("py/unary"))) == 20, what="20 stored frames")
            history = list(client.history("py/unary", from_frame=5, to_frame=12, page_size=3))
            self.assertEqual([f.frame_index for f in history], list(range(5, 13)))
            for f in history:
                live = {t.id: t for t in answers[f.frame_index].tracks}
                self.assertEqual({t.id for t in f.tracks}, set(live))
                for t in f.tracks:
                    self.assertAlmostEqual(t.box.x, live[t.id].box.x, places=2)
            self.assertTrue(client.close_session("py/unary", purge=True))
            with self.assertRaises(ct.NotFound) as caught:
                client.get_session("py/unary")
            self.assertEqual(caught.exception.code, "NOT_FOUND")

    def test_a_bad_frame_raises_in_band_and_the_stream_goes_on(self):
        with self.server("in-band") as server, ct.Client(server.target) as client:
            with client.stream("py/in-band", width=WIDTH, height=HEIGHT, fps=FPS) as stream:
                stream.track(1, [(100, 800, 60, 160, 0.9)])
                with self.assertRaises(ct.InvalidArgument) as caught:
                    stream.track(2, [(100, 800, 60, 160, 0.9), (300, 800, 60, 160, 1.5)])
                e = caught.exception
                self.assertEqual((e.field, e.frame_index, e.in_band), ("detections[1].score", 2, True))
                # The refused frame changed nothing: frame 1 is still the
                # last, so sending it again replays its answer, and an
                # earlier index is out of order.
                self.assertTrue(stream.track(1, [(100, 800, 60, 160, 0.9)]).replayed)
                with self.assertRaises(ct.FailedPrecondition):
                    stream.track(0, [])
                result = stream.track(2, [(102, 800, 60, 160, 0.9)])
                self.assertEqual([t.id for t in result.tracks], [1])
            # Invalid input outside a stream is a status naming the field.
            with self.assertRaises(ct.InvalidArgument) as caught:
                client.create_session("py/bad", width=0, height=HEIGHT)
            self.assertIn("width", str(caught.exception))
            with self.assertRaises(ValueError):
                client.track_frame("py/in-band", 3, [(1, 2, 3)])

    def test_reconnect_after_kill_resumes_from_the_checkpoint(self):
        port = free_port()
        env = {"CYLINDTRACK__STORE__CHECKPOINT_EVERY": "7"}
        server = self.server("kill", port=port, env=env).start()
        try:
            with ct.Client(server.target) as client:
                out = []
                with client.stream("py/kill", width=WIDTH, height=HEIGHT, fps=FPS, reconnect_timeout=60) as stream:
                    for frame in range(1, self.scene.last + 1):
                        if frame == 41:
                            server.kill()
                            server = self.server("kill", port=port, env=env).start()
                        out.append(stream.track(frame, self.scene.detections(frame)).mot_rows())
                    self.assertEqual(stream.reconnects, 1)
                    # Checkpoints every 7 frames: frame 35 was the last before the kill.
                    self.assertEqual(stream.resumed_from_frame, 35)
                self.assertEqual("".join(out), self.scene.offline)
        finally:
            server.stop()

    def test_a_lost_answer_is_replayed_after_the_reconnect(self):
        with self.server("replay") as server:
            proxy = LossyProxy(server.port)
            try:
                with ct.Client(proxy.target) as client, ct.Client(server.target) as direct:
                    with client.stream("py/replay", width=WIDTH, height=HEIGHT, fps=FPS) as stream:
                        for frame in range(1, 21):
                            self.assertEqual(stream.track(frame, self.scene.detections(frame)).mot_rows(), self.scene.offline_rows(frame))
                        proxy.losing.set()
                        stream.send(21, self.scene.detections(21))
                        # The server tracked frame 21; its answer went nowhere.
                        wait_until(lambda: direct.get_session("py/replay").last_frame == 21, what="frame 21 tracked")
                        proxy.cut()
                        result = stream.receive()
                        self.assertTrue(result.replayed)
                        self.assertEqual(result.mot_rows(), self.scene.offline_rows(21))
                        self.assertEqual(stream.reconnects, 1)
                        # And the session goes on as if nothing happened.
                        self.assertEqual(stream.track(22, self.scene.detections(22)).mot_rows(), self.scene.offline_rows(22))
            finally:
                proxy.close()

    def test_no_server_is_unavailable(self):
        target = f"127.0.0.1:{free_port()}"
        with ct.Client(target, timeout=2) as client:
            with self.assertRaises(ct.Unavailable):
                client.list_sessions()
            with self.assertRaises(ct.Unavailable):
                client.stream("py/none", width=WIDTH, height=HEIGHT, reconnect=False).track(1, [])
            with self.assertRaises(ct.Unavailable) as caught:
                client.stream("py/none", width=WIDTH, height=HEIGHT, reconnect_timeout=1).track(1, [])
            self.assertIn("could not reconnect within", str(caught.exception))

    def test_api_keys(self):
        keys = self.tmp / "keys.toml"
        made = subprocess.run([binary(), "keygen", "--name", "py", "--tenant", "fleet-a"], capture_output=True, text=True, check=True)
        keys.write_text(made.stdout)
        key = re.search(r"(ct_[0-9a-f]+)", made.stderr).group(1)
        with self.server("keys", env={"CYLINDTRACK__AUTH__KEYS_FILE": str(keys)}) as server:
            with ct.Client(server.target) as anonymous, self.assertRaises(ct.Unauthenticated):
                anonymous.list_sessions()
            with ct.Client(server.target, api_key="ct_" + "0" * 64) as wrong, self.assertRaises(ct.Unauthenticated):
                wrong.list_sessions()
            with ct.Client(server.target, api_key=key) as client:
                with client.stream("py/keys", width=WIDTH, height=HEIGHT, fps=FPS) as stream:
                    self.assertEqual(len(stream.track(1, [(100, 800, 60, 160, 0.9)]).tracks), 1)
                self.assertEqual([(s.session_id, s.tenant) for s in client.list_sessions()], [("py/keys", "fleet-a")])

    def test_tls_and_mutual_tls(self):
        certs = self.tmp / "certs"
        subprocess.run(["bash", str(REPO / "tools" / "make_test_certs.sh"), str(certs)], check=True, capture_output=True)
        env = {
            "CYLINDTRACK__TLS__CERT": str(certs / "server.pem"),
            "CYLINDTRACK__TLS__KEY": str(certs / "server.key"),
            "CYLINDTRACK__TLS__CLIENT_CA": str(certs / "ca.pem"),
            "CYLINDTRACK__TLS__REQUIRE_CLIENT_CERT": "true",
        }
        with self.server("tls", env=env) as server:
            target = f"localhost:{server.port}"
            mutual = ct.Tls(ca=certs / "ca.pem", cert=certs / "client.pem", key=(certs / "client.key").read_bytes())
            with ct.Client(target, tls=mutual) as client:
                with client.stream("py/tls", width=WIDTH, height=HEIGHT, fps=FPS) as stream:
                    self.assertEqual(len(stream.track(1, [(100, 800, 60, 160, 0.9)]).tracks), 1)
            # By IP, the name checked is overridden to the certificate's.
            by_ip = ct.Tls(ca=certs / "ca.pem", cert=certs / "client.pem", key=certs / "client.key", server_name="localhost")
            with ct.Client(server.target, tls=by_ip) as client:
                self.assertIn("py/tls", [s.session_id for s in client.list_sessions()])
            # Without a client certificate, or without TLS, nothing gets through.
            for tls in (ct.Tls(ca=certs / "ca.pem"), None):
                with ct.Client(target, tls=tls, timeout=5) as client, self.assertRaises(ct.Unavailable):
                    client.list_sessions()

    def test_the_readme_example_runs(self):
        readme = (REPO / "clients" / "python" / "README.md").read_text()
        code = re.search(r"```python\n(.*?)```", readme, re.S).group(1)
        self.assertLessEqual(len(code.strip().splitlines()), 12)
        with self.server("readme") as server:
            out = subprocess.run(
                [sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, "CYLINDTRACK_TARGET": server.target}
            )
            self.assertEqual(out.returncode, 0, out.stderr)
            lines = out.stdout.splitlines()
            self.assertEqual(len(lines), 30)
            # One person across the seam keeps one id from frame 3 on (a
            # track is confirmed on its second frame).
            ids = {re.findall(r"\((\d+),", line)[0] for line in lines[2:] if "(" in line}
            self.assertEqual(ids, {"1"})


if __name__ == "__main__":
    unittest.main()
