"""Poses in, map-frame tracks out, the sessions' new fields, and the event
streams (`cylindtrack_client.events`) against real `cylindtrack serve`
processes; the SSE parser on its own."""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import tempfile
import threading
import unittest
from pathlib import Path

import cylindtrack_client as ct
from cylindtrack_client import events
from server import REPO, Server, binary, free_port, wait_until

WIDTH, HEIGHT, FPS = 3840, 1920, 30
# A 60 px wide box centred on the image's middle column: theta = 0.
CENTRE_X = WIDTH / 2 - 30
PX_PER_RAD = WIDTH / (2 * math.pi)


def at_theta(theta: float, depth: float):
    """A detection row whose centre is at longitude ``theta``."""
    return (WIDTH / 2 + theta * PX_PER_RAD - 30, 800, 60, 160, 0.9, depth)


def collect(stream: events.EventStream):
    """Reads ``stream`` to its end in a thread; ``.join()`` gives the events."""
    out: list = []
    failure: list = []

    def read():
        try:
            out.extend(stream)
        except Exception as e:  # noqa: BLE001 - handed to the test's thread
            failure.append(e)

    thread = threading.Thread(target=read, daemon=True)
    thread.start()

    class Reader:
        #: The events so far.
        events = out

        @staticmethod
        def join(timeout: float = 20.0):
            thread.join(timeout)
            if thread.is_alive():
                stream.close()
                raise AssertionError(f"the event stream did not end; got {out}")
            if failure:
                raise failure[0]
            return out

    return Reader()


class MapFrameTests(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp_dir = tempfile.TemporaryDirectory(prefix="cylindtrack-map-")
        cls.server = Server(Path(cls.tmp_dir.name) / "map").start()
        cls.client = ct.Client(cls.server.target)

    @classmethod
    def tearDownClass(cls):
        cls.client.close()
        cls.server.stop()
        cls.tmp_dir.cleanup()

    def test_poses_in_map_positions_out(self):
        x, y, yaw, r = 3.0, -2.0, 0.7, 4.0
        with self.client.stream("py/map", width=WIDTH, height=HEIGHT, fps=FPS, mounting=ct.Mounting()) as stream:
            first = stream.track(1, [(CENTRE_X, 800, 60, 160, 0.9, r)], pose=ct.Pose(x, y, yaw))
            self.assertEqual(first.pose, ct.Pose(x, y, yaw))
            (track,) = first.tracks
            self.assertEqual((track.theta, track.depth), (0.0, r))
            # By hand: the image centre faces the robot's heading, so the
            # track lies r metres along it: (3 + 4 cos 0.7, -2 + 4 sin 0.7).
            self.assertAlmostEqual(track.map.x, 6.059369, places=6)
            self.assertAlmostEqual(track.map.y, 0.576871, places=6)
            self.assertAlmostEqual(track.map.x, x + r * math.cos(yaw), places=9)
            self.assertAlmostEqual(track.map.y, y + r * math.sin(yaw), places=9)
            self.assertEqual((track.map.vx, track.map.vy), (0.0, 0.0))

            # The robot turns in place, 0.05 rad a frame to the left: a
            # standing person drifts right in the image by as much. The
            # ego yaw follows from the poses (none is sent), so the track
            # keeps its id and stands still in the map.
            for frame in range(2, 8):
                turned = yaw + 0.05 * (frame - 1)
                result = stream.track(frame, [at_theta(0.05 * (frame - 1), r)], pose={"x": x, "y": y, "yaw": turned})
                self.assertEqual(result.pose.yaw, turned)
                (track,) = result.tracks
                self.assertEqual(track.id, first.tracks[0].id)
                self.assertAlmostEqual(track.map.x, x + r * math.cos(yaw), places=6)
                self.assertAlmostEqual(track.map.y, y + r * math.sin(yaw), places=6)
                self.assertLess(math.hypot(track.map.vx, track.map.vy), 1e-6)

            # A frame without a pose places nothing.
            result = stream.track(8, [at_theta(0.3, r)])
            self.assertIsNone(result.pose)
            self.assertIsNone(result.tracks[0].map)
        self.assertTrue(self.client.close_session("py/map", purge=True))

    def test_a_mounted_camera_and_the_session_fields(self):
        mounting = ct.Mounting(yaw=math.pi / 2, x=0.2, y=-0.1)  # looking left
        session = self.client.create_session("py/mounted", width=WIDTH, height=HEIGHT, fps=FPS, mounting=mounting)
        self.assertEqual((session.mounting, session.pose, session.latency_us), (mounting, None, 0))
        pose, r = ct.Pose(10.0, 5.0, -0.4), 6.0
        theta = 0.3  # right of the image centre: clockwise of the camera's axis
        result = self.client.track_frame("py/mounted", 1, [at_theta(theta, r)], pose=(pose.x, pose.y, pose.yaw))
        (track,) = result.tracks
        # docs/method.md §12: c = p + R(yaw) m, phi = yaw + mounting.yaw - theta.
        cx = pose.x + math.cos(pose.yaw) * mounting.x - math.sin(pose.yaw) * mounting.y
        cy = pose.y + math.sin(pose.yaw) * mounting.x + math.cos(pose.yaw) * mounting.y
        phi = pose.yaw + mounting.yaw - track.theta
        self.assertAlmostEqual(track.theta, theta, places=9)
        self.assertAlmostEqual(track.map.x, cx + r * math.cos(phi), places=9)
        self.assertAlmostEqual(track.map.y, cy + r * math.sin(phi), places=9)

        session = self.client.get_session("py/mounted")
        self.assertEqual((session.mounting, session.pose, session.last_frame), (mounting, pose, 1))
        self.assertGreater(session.latency_us, 0)
        listed = {s.session_id: s for s in self.client.list_sessions()}["py/mounted"]
        self.assertEqual((listed.mounting, listed.pose), (mounting, pose))
        # An attach that leaves the mounting out keeps the session's; a
        # different one is refused.
        self.assertEqual(self.client.create_session("py/mounted").mounting, mounting)
        with self.assertRaises(ct.FailedPrecondition):
            self.client.create_session("py/mounted", mounting={"yaw": 0.0})

        # The stored history keeps the map positions (in single precision).
        wait_until(lambda: len(list(self.client.history("py/mounted"))) == 1, what="the stored frame")
        (stored,) = list(self.client.history("py/mounted"))[0].tracks
        self.assertAlmostEqual(stored.map.x, track.map.x, places=4)
        self.assertAlmostEqual(stored.map.y, track.map.y, places=4)
        self.assertTrue(self.client.close_session("py/mounted", purge=True))

    def test_the_frame_rate_is_measured(self):
        # Over windows of about two seconds.
        with self.client.stream("py/rate", width=WIDTH, height=HEIGHT, fps=FPS) as stream:
            for frame in range(1, 60):
                stream.track(frame, [], pose=(0.0, 0.0, 0.0))
                threading.Event().wait(0.04)
                if frame > 45 and self.client.get_session("py/rate").frame_rate > 0:
                    break
        rate = self.client.get_session("py/rate").frame_rate
        self.assertGreater(rate, 5)
        self.assertLess(rate, 30)
        self.client.close_session("py/rate", purge=True)

    def test_bad_poses_and_mountings_name_the_field(self):
        self.client.create_session("py/bad-pose", width=WIDTH, height=HEIGHT)
        for pose, where in [((1, 2), "pose"), ({"x": 1, "y": 2}, "pose.yaw"), ({"x": 1, "y": 2, "yaw": "0"}, "pose.yaw"), (3.0, "pose")]:
            with self.assertRaises(ValueError) as caught:
                self.client.track_frame("py/bad-pose", 1, [], pose=pose)
            self.assertTrue(str(caught.exception).startswith(where + ":"), str(caught.exception))
        with self.assertRaises(ValueError) as caught:
            self.client.create_session("py/bad-mounting", mounting={"z": 1.0})
        self.assertIn("mounting: unknown field 'z'", str(caught.exception))
        # The service's bounds: INVALID_ARGUMENT naming the field, on a
        # stream in-band, and the session unchanged.
        with self.assertRaises(ct.InvalidArgument) as caught:
            self.client.track_frame("py/bad-pose", 1, [], pose=(1e8, 0, 0))
        self.assertEqual(caught.exception.field, "frame.pose.x")
        with self.client.stream("py/bad-pose") as stream:
            with self.assertRaises(ct.InvalidArgument) as caught:
                stream.track(1, [], pose=ct.Pose(0, 0, 1e7))
            self.assertEqual((caught.exception.field, caught.exception.in_band), ("frame.pose.yaw", True))
            self.assertEqual(stream.track(1, [], pose=ct.Pose(0, 0, 1)).frame_index, 1)
        with self.assertRaises(ct.InvalidArgument) as caught:
            self.client.create_session("py/bad-mounting", width=WIDTH, height=HEIGHT, mounting=(0, 2000, 0))
        self.assertEqual(caught.exception.field, "mounting.x")
        self.client.close_session("py/bad-pose", purge=True)


class EventStreamTests(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp_dir = tempfile.TemporaryDirectory(prefix="cylindtrack-events-")
        cls.tmp = Path(cls.tmp_dir.name)

    @classmethod
    def tearDownClass(cls):
        cls.tmp_dir.cleanup()

    def test_a_subscriber_gets_every_frame_a_stream_sends_then_closed(self):
        sid = "py/events cam#0"  # percent-encoded on the way
        with Server(self.tmp / "events") as server, ct.Client(server.target) as client:
            tenant = events.subscribe(server.http_base, frames=True, timeout=20)
            tenant_reader = collect(tenant)
            client.create_session(sid, width=WIDTH, height=HEIGHT, fps=FPS)
            subscriber = events.subscribe(server.http_base, sid, timeout=20)
            reader = collect(subscriber)
            answers = []
            with client.stream(sid) as stream:
                for frame in range(1, 11):
                    pose = ct.Pose(0.1 * frame, 0.0, 0.0)  # driving forward
                    answers.append(stream.track(frame, [at_theta(0.2, 8.0 - 0.1 * frame)], pose=pose))
                # A late subscriber's first event is the latest frame.
                with events.subscribe(server.http_base, sid, timeout=20) as late:
                    latest = next(late)
                self.assertIsInstance(latest, events.FrameEvent)
                self.assertEqual(latest.frame_index, 10)
            self.assertTrue(client.close_session(sid))

            got = reader.join()
            frames = [e for e in got if isinstance(e, events.FrameEvent)]
            self.assertEqual([f.frame_index for f in frames], list(range(1, 11)))
            self.assertEqual(got[-1], events.Closed(sid, "closed"))
            self.assertEqual(len(got), 11)
            self.assertEqual(subscriber.last_event_id, "10")
            for event, answer in zip(frames, answers):
                self.assertIsInstance(event, ct.FrameResult)
                self.assertEqual((event.session_id, event.event_id), (sid, str(answer.frame_index)))
                self.assertEqual((event.width, event.height, event.has_image), (WIDTH, HEIGHT, False))
                self.assertEqual(event.pose, answer.pose)
                self.assertEqual(event.mot_rows(), answer.mot_rows())
                self.assertEqual(event.removed, answer.removed)
                # The JSON's numbers are the gRPC answer's, to the bit.
                self.assertEqual(event.tracks, answer.tracks)
            self.assertIsNotNone(frames[-1].tracks[0].map)

            # The tenant stream: the open, every frame, the close.
            wait_until(
                lambda: any(isinstance(e, events.SessionChange) and e.kind == "closed" for e in tenant_reader.events),
                what="the tenant stream's close",
            )
            tenant.close()
            seen = tenant_reader.join()
            changes = [(e.kind, e.session_id, e.tenant) for e in seen if isinstance(e, events.SessionChange)]
            self.assertEqual(changes, [("opened", sid, "default"), ("closed", sid, "default")])
            self.assertEqual([e.frame_index for e in seen if isinstance(e, events.FrameEvent)], list(range(1, 11)))

    def test_refusals_raise_the_services_error(self):
        keys = self.tmp / "keys.toml"
        made = subprocess.run([binary(), "keygen", "--name", "py", "--tenant", "fleet-a"], capture_output=True, text=True, check=True)
        keys.write_text(made.stdout)
        key = re.search(r"(ct_[0-9a-f]+)", made.stderr).group(1)
        with Server(self.tmp / "events-keys", env={"CYLINDTRACK__AUTH__KEYS_FILE": str(keys)}) as server:
            base = server.http_base
            for api_key in (None, "ct_" + "0" * 64):
                with self.assertRaises(ct.Unauthenticated) as caught:
                    events.subscribe(base, api_key=api_key)
                self.assertEqual((caught.exception.code, caught.exception.http_status), ("UNAUTHENTICATED", 401))
            with self.assertRaises(ct.NotFound) as caught:
                events.subscribe(base, "py/nobody", api_key=key)
            self.assertIn('no session "py/nobody"', str(caught.exception))
            with ct.Client(server.target, api_key=key) as client:
                client.create_session("py/keyed", width=WIDTH, height=HEIGHT)
                with events.subscribe(base, "py/keyed", api_key=key, timeout=0.5) as stream:
                    # No frame yet, and no keep-alive within half a second.
                    with self.assertRaises(ct.DeadlineExceeded):
                        next(stream)
                with events.subscribe(base, "py/keyed", api_key=key, timeout=20) as stream:
                    # close() from another thread ends a blocked reader.
                    reader = collect(stream)
                    threading.Event().wait(0.2)
                    stream.close()
                    self.assertEqual(reader.join(), [])
        with self.assertRaises(ct.Unavailable):
            events.subscribe(f"http://127.0.0.1:{free_port()}", timeout=2)
        with self.assertRaises(ValueError):
            events.subscribe("http://127.0.0.1:1", "py/s", frames=True)
        with self.assertRaises(ValueError):
            events.subscribe("ftp://127.0.0.1:1")

    def test_events_over_mutual_tls(self):
        certs = self.tmp / "certs"
        subprocess.run(["bash", str(REPO / "tools" / "make_test_certs.sh"), str(certs)], check=True, capture_output=True)
        env = {
            "CYLINDTRACK__TLS__CERT": str(certs / "server.pem"),
            "CYLINDTRACK__TLS__KEY": str(certs / "server.key"),
            "CYLINDTRACK__TLS__CLIENT_CA": str(certs / "ca.pem"),
            "CYLINDTRACK__TLS__REQUIRE_CLIENT_CERT": "true",
        }
        with Server(self.tmp / "events-tls", env=env) as server:
            tls = ct.Tls(ca=certs / "ca.pem", cert=certs / "client.pem", key=(certs / "client.key").read_bytes(), server_name="localhost")
            with ct.Client(server.target, tls=tls) as client:
                client.create_session("py/tls", width=WIDTH, height=HEIGHT)
                client.track_frame("py/tls", 1, [at_theta(0.0, 3.0)], pose=(1.0, 1.0, 0.0))
                with events.subscribe(server.http_base, "py/tls", tls=tls, timeout=20) as stream:
                    first = next(stream)
                self.assertEqual((first.frame_index, first.tracks[0].map.x), (1, 4.0))
            # Without the client certificate the handshake fails.
            with self.assertRaises(ct.Unavailable):
                events.subscribe(server.http_base, "py/tls", tls=ct.Tls(ca=certs / "ca.pem", server_name="localhost"), timeout=5)


    def test_the_readme_events_example_runs(self):
        readme = (REPO / "clients" / "python" / "README.md").read_text()
        section = readme[readme.index("### Event streams") :]
        code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
        with Server(self.tmp / "events-readme") as server:
            env = {**os.environ, "CYLINDTRACK_TARGET": server.target, "CYLINDTRACK_HTTP": server.http_base}
            out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
        self.assertEqual(out.returncode, 0, out.stderr)
        lines = out.stdout.splitlines()
        self.assertEqual(lines[:20], [f"{frame} [(1, 19.2, -3.5)]" for frame in range(1, 21)])
        self.assertEqual(lines[20:], ["Closed(session_id='robot-17/cam-0', reason='closed')"])


class ServerSentEventParsing(unittest.TestCase):
    def parse(self, *chunks: bytes):
        return list(events.parse_sse(chunks))

    def test_fields_comments_ids_and_line_ends(self):
        got = self.parse(
            b"\xef\xbb",  # a byte order mark, split
            b"\xbf: a comment\r",
            b"\nevent: frame\rid: 7\r\ndata: {\"a\":\n",
            b"data:1}\r",
            b"\r\n",
            b"data\n\nretry: 2500\nretry: soon\nfoo: bar\nevent: x\ndata:  two\n\n",
            b"id: 8\0\ndata: no id change\n\n",
            b"data: an unended event",
        )
        self.assertEqual(
            got,
            [
                events.ServerSentEvent("frame", '{"a":\n1}', "7"),
                events.ServerSentEvent("message", "", "7"),
                events.ServerSentEvent("x", " two", "7", 2500),
                events.ServerSentEvent("message", "no id change", "7", 2500),
            ],
        )
        # An event without data is not dispatched, but its id stays.
        self.assertEqual(self.parse(b"id: 3\nevent: frame\n\ndata: d\n\n"), [events.ServerSentEvent("message", "d", "3")])
        # One byte at a time gives the same as one chunk.
        body = b"event: skipped\r\ndata: {\"skipped\": 4}\r\n\r\n:keep-alive\r\r"
        self.assertEqual(self.parse(*[body[i : i + 1] for i in range(len(body))]), self.parse(body))

    def test_typed_events(self):
        self.assertEqual(events.typed_event(events.ServerSentEvent("skipped", '{"skipped": 4}')), events.Skipped(4))
        self.assertEqual(
            events.typed_event(events.ServerSentEvent("closed", '{"session_id": "a/b", "reason": "evicted"}')),
            events.Closed("a/b", "evicted"),
        )
        change = '{"kind": "lost", "tenant": "t", "session_id": "s", "unix_ms": 5}'
        self.assertEqual(events.typed_event(events.ServerSentEvent("session", change)), events.SessionChange("lost", "t", "s", 5))
        other = events.ServerSentEvent("something-new", "{}")
        self.assertIs(events.typed_event(other), other)
        with self.assertRaises(ct.CylindtrackError) as caught:
            events.typed_event(events.ServerSentEvent("frame", "{not json", "3"))
        self.assertIn("'frame' event (id 3)", str(caught.exception))


if __name__ == "__main__":
    unittest.main()
