"""The client: a channel, the session calls, and `TrackStream`."""

from __future__ import annotations

import collections
import queue
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Deque, Dict, Iterator, List, Mapping, Optional, Tuple, Union

import grpc

from ._proto import tracking_pb2 as pb
from ._proto import tracking_pb2_grpc as pb_grpc
from .errors import CylindtrackError, ResumeError, Unavailable, error_for, from_rpc_error
from .types import (
    FrameResult,
    HistoryFrame,
    Mounting,
    MountingLike,
    Pose,
    PoseLike,
    Session,
    Timings,
    detections_to_proto,
    input_kind,
)

PathOrBytes = Union[str, Path, bytes, None]

_IMAGE_FORMATS = {"jpeg": pb.IMAGE_FORMAT_JPEG, "png": pb.IMAGE_FORMAT_PNG, "rgb8": pb.IMAGE_FORMAT_RGB8}


def _read(value: PathOrBytes) -> Optional[bytes]:
    if value is None or isinstance(value, bytes):
        return value
    return Path(value).read_bytes()


@dataclass(frozen=True)
class Tls:
    """TLS towards the service: ``ca`` verifies the server (the system's roots
    when absent); ``cert`` and ``key`` are the client's own, for mutual TLS.
    Each is a path or the PEM bytes. ``server_name`` overrides the name the
    certificate is checked against (e.g. when connecting by IP)."""

    ca: PathOrBytes = None
    cert: PathOrBytes = None
    key: PathOrBytes = None
    server_name: Optional[str] = None


@dataclass(frozen=True)
class Image:
    """An image frame: ``jpeg`` or ``png`` bytes, or raw ``rgb8`` with its size."""

    data: bytes
    format: str = "jpeg"
    width: int = 0
    height: int = 0

    @staticmethod
    def from_array(array) -> "Image":
        """An ``H x W x 3`` uint8 array (numpy) as raw RGB8."""
        height, width, channels = array.shape
        if channels != 3 or str(array.dtype) != "uint8":
            raise ValueError(f"an image array is H x W x 3 uint8, got shape {array.shape} of {array.dtype}")
        return Image(array.tobytes(), "rgb8", width, height)

    def to_proto(self) -> pb.Image:
        try:
            fmt = _IMAGE_FORMATS[self.format]
        except KeyError:
            raise ValueError(f"image format must be jpeg, png or rgb8, got {self.format!r}") from None
        return pb.Image(format=fmt, data=self.data, width=self.width, height=self.height)


def _frame(frame_index: int, detections, ego_yaw, image: Optional[Image], timestamp, pose=None) -> pb.Frame:
    frame = pb.Frame(frame_index=frame_index)
    if ego_yaw is not None:
        frame.ego_yaw = ego_yaw
    if pose is not None:
        frame.pose.CopyFrom(Pose.of(pose).to_proto())
    if timestamp is not None:
        frame.timestamp = timestamp
    if image is not None:
        if detections is not None:
            raise ValueError("a frame carries detections or an image, not both")
        frame.image.CopyFrom(image.to_proto())
    else:
        frame.detections.CopyFrom(pb.Detections(items=detections_to_proto(detections)))
    return frame


def _result_or_raise(response: pb.TrackResponse) -> FrameResult:
    if response.HasField("error"):
        raise error_for(
            response.error.code, response.error.message, frame_index=response.frame_index, in_band=True
        )
    return FrameResult.from_proto(response)


class Client:
    """A connection to one cylindtrack service (or the balancer before its
    replicas). Thread-safe; one per process is enough."""

    def __init__(
        self,
        target: str = "127.0.0.1:50051",
        *,
        api_key: Optional[str] = None,
        tls: Optional[Tls] = None,
        timeout: float = 30.0,
        max_message_bytes: int = 64 << 20,
    ) -> None:
        self.target = target
        self.timeout = timeout
        options: List[Tuple[str, object]] = [
            ("grpc.max_receive_message_length", max_message_bytes),
            ("grpc.max_send_message_length", max_message_bytes),
            # A replica that restarts is back within a second or two; the
            # default backoff (1 s, growing to 120 s) would wait far longer.
            ("grpc.initial_reconnect_backoff_ms", 100),
            ("grpc.max_reconnect_backoff_ms", 2000),
        ]
        if tls is not None:
            if tls.server_name:
                options.append(("grpc.ssl_target_name_override", tls.server_name))
            credentials = grpc.ssl_channel_credentials(
                root_certificates=_read(tls.ca), private_key=_read(tls.key), certificate_chain=_read(tls.cert)
            )
            self._channel = grpc.secure_channel(target, credentials, options=options)
        else:
            self._channel = grpc.insecure_channel(target, options=options)
        self._stub = pb_grpc.TrackingServiceStub(self._channel)
        self._metadata: Tuple[Tuple[str, str], ...] = (("authorization", f"Bearer {api_key}"),) if api_key else ()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._channel.close()

    def _call(self, method, request, *, wait_for_ready: bool = False, timeout: Optional[float] = None):
        try:
            return method(
                request,
                timeout=self.timeout if timeout is None else timeout,
                metadata=self._metadata,
                wait_for_ready=wait_for_ready,
            )
        except grpc.RpcError as e:
            raise from_rpc_error(e) from None

    # Sessions -------------------------------------------------------------

    def create_session(
        self,
        session_id: str,
        *,
        width: int = 0,
        height: int = 0,
        fps: float = 0.0,
        preset: str = "",
        settings: Optional[Mapping[str, str]] = None,
        input: str = "detections",
        mounting: Optional[MountingLike] = None,
    ) -> Session:
        """Creates the session, or attaches to it if it exists (then width and
        height may be 0, and the rest must match what it was opened with).
        ``mounting`` is where the camera sits on the robot (`Mounting`, a
        mapping with any of ``yaw, x, y`` or a tuple ``(yaw, x, y)``), for
        the tracks' map-frame positions; absent: the robot's origin, image
        centre forward (on an attach: whatever the session has)."""
        open_ = _open(session_id, width, height, fps, preset, settings, input, mounting)
        return Session.from_proto(self._call(self._stub.CreateSession, pb.CreateSessionRequest(open=open_)))

    def get_session(self, session_id: str) -> Session:
        return Session.from_proto(self._call(self._stub.GetSession, pb.GetSessionRequest(session_id=session_id)))

    def list_sessions(self) -> List[Session]:
        response = self._call(self._stub.ListSessions, pb.ListSessionsRequest())
        return [Session.from_proto(s) for s in response.sessions]

    def close_session(self, session_id: str, *, purge: bool = False) -> bool:
        """Closes the session; ``purge`` also deletes its stored rows,
        checkpoints and history. False when there was nothing to close."""
        request = pb.CloseSessionRequest(session_id=session_id, purge=purge)
        return self._call(self._stub.CloseSession, request).closed

    def track_frame(
        self,
        session_id: str,
        frame_index: int,
        detections=None,
        *,
        ego_yaw: Optional[float] = None,
        image: Optional[Image] = None,
        timestamp: Optional[float] = None,
        pose: Optional[PoseLike] = None,
    ) -> FrameResult:
        """One frame without a stream (an HTTP-like round trip per frame).
        ``pose`` is the robot's pose in the map frame (`Pose`, a mapping or a
        tuple ``(x, y, yaw)``): tracks with depth then carry ``map``."""
        frame = _frame(frame_index, detections, ego_yaw, image, timestamp, pose)
        response = self._call(self._stub.TrackFrame, pb.TrackFrameRequest(session_id=session_id, frame=frame))
        return _result_or_raise(response)

    def history(
        self, session_id: str, *, from_frame: int = 0, to_frame: Optional[int] = None, page_size: int = 0
    ) -> Iterator[HistoryFrame]:
        """The stored tracks of every frame in ``[from_frame, to_frame]``,
        page after page."""
        next_from: Optional[int] = from_frame
        while next_from is not None:
            request = pb.TrackHistoryRequest(session_id=session_id, from_frame=next_from, limit=page_size)
            if to_frame is not None:
                request.to_frame = to_frame
            page = self._call(self._stub.GetTrackHistory, request)
            for f in page.frames:
                yield HistoryFrame.from_proto(f)
            next_from = page.next_from_frame if page.HasField("next_from_frame") else None

    # Streams --------------------------------------------------------------

    def stream(
        self,
        session_id: str,
        *,
        width: int = 0,
        height: int = 0,
        fps: float = 0.0,
        preset: str = "",
        settings: Optional[Mapping[str, str]] = None,
        input: str = "detections",
        mounting: Optional[MountingLike] = None,
        reconnect: bool = True,
        reconnect_timeout: float = 30.0,
        resend_buffer: int = 1024,
    ) -> "TrackStream":
        """Opens (or attaches to) a session on a `Track` stream (``mounting``
        as in `create_session`). See `TrackStream` for what ``reconnect``
        does."""
        open_ = _open(session_id, width, height, fps, preset, settings, input, mounting)
        return TrackStream(self, open_, reconnect, reconnect_timeout, resend_buffer)


def _open(session_id, width, height, fps, preset, settings, input, mounting=None) -> pb.SessionOpen:
    open_ = pb.SessionOpen(
        session_id=session_id,
        width=width,
        height=height,
        fps=fps,
        preset=preset,
        settings=dict(settings or {}),
        input=input_kind(input),
    )
    if mounting is not None:
        open_.mounting.CopyFrom(Mounting.of(mounting).to_proto())
    return open_


_END = object()
_LOST = "lost"
_DELIVER = "deliver"
_DISCARD = "discard"


class TrackStream:
    """One session on a bidirectional `Track` stream: `send` frames, `receive`
    their answers in order (or `track` for both), `close` at the end.

    In-band errors (a bad frame) raise the matching `CylindtrackError` with
    ``in_band = True`` from `receive`; the stream goes on.

    With ``reconnect`` on, a broken stream (the server restarted, a replica
    failed over, the network dropped) is reopened within
    ``reconnect_timeout`` seconds, and the session picks up where the
    server's tracker is:

    * frames the server had not tracked are sent again;
    * the unanswered frame the server tracked last is sent again, and the
      server replays its answer (``replayed = True``) without tracking it
      twice;
    * a session restored from a checkpoint older than the frames already
      answered gets those frames again (kept in a buffer of
      ``resend_buffer`` frames), so its tracker ends where it was; their
      answers are not delivered twice;
    * an unanswered frame the server tracked before its last one cannot be
      replayed: it is delivered with ``answer_lost = True`` and no tracks
      (only when several frames are in flight).
    """

    def __init__(self, client: Client, open_: pb.SessionOpen, reconnect: bool, reconnect_timeout: float, resend_buffer: int):
        self._client = client
        self._open = open_
        self._reconnect_enabled = reconnect
        self._reconnect_timeout = reconnect_timeout
        self._resend_buffer = max(1, resend_buffer)
        # Every frame sent, answered or not, oldest first; answered ones past
        # the buffer's size are dropped.
        self._sent: Deque[Tuple[int, pb.TrackRequest]] = collections.deque()
        self._pending: Deque[int] = collections.deque()
        self._dropped_upto: Optional[int] = None
        self._expect: Deque[Tuple[str, int]] = collections.deque()
        self._closed = False
        #: Times the stream was reopened.
        self.reconnects = 0
        #: On a session restored from a checkpoint: that checkpoint's frame.
        self.resumed_from_frame: Optional[int] = None
        self._connect()

    @property
    def session_id(self) -> str:
        return self._open.session_id

    def __enter__(self) -> "TrackStream":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.close()
        else:
            self.cancel()

    def _connect(self) -> None:
        self._outbox: "queue.Queue" = queue.Queue()
        self._outbox.put(pb.TrackRequest(open=self._open))
        self._call = self._client._stub.Track(
            iter(self._outbox.get, _END), metadata=self._client._metadata
        )

    def send(
        self,
        frame_index: int,
        detections=None,
        *,
        ego_yaw: Optional[float] = None,
        image: Optional[Image] = None,
        timestamp: Optional[float] = None,
        pose: Optional[PoseLike] = None,
    ) -> None:
        """Queues one frame; its answer comes from `receive`, in order.
        ``pose``: the robot's pose in the map frame, as in
        `Client.track_frame`."""
        if self._closed:
            raise RuntimeError("the stream is closed")
        request = pb.TrackRequest(frame=_frame(frame_index, detections, ego_yaw, image, timestamp, pose))
        self._sent.append((frame_index, request))
        self._pending.append(frame_index)
        self._expect.append((_DELIVER, frame_index))
        self._trim()
        self._outbox.put(request)

    def _trim(self) -> None:
        # Unanswered frames stay whatever the buffer's size.
        oldest_pending = self._pending[0] if self._pending else None
        while len(self._sent) > self._resend_buffer and self._sent[0][0] != oldest_pending:
            self._dropped_upto = self._sent.popleft()[0]

    def receive(self) -> FrameResult:
        """The next frame's answer (blocks until it comes)."""
        if not self._pending:
            raise RuntimeError("no frame is waiting for an answer")
        while True:
            kind, index = self._expect[0]
            if kind == _LOST:
                self._expect.popleft()
                self._pending.popleft()
                return FrameResult(self.session_id, index, [], [], Timings(), answer_lost=True)
            try:
                response = next(self._call)
            except StopIteration:
                broken: CylindtrackError = Unavailable(
                    f"the server ended the stream with {len(self._pending)} frames unanswered"
                )
            except grpc.RpcError as e:
                broken = from_rpc_error(e)
            else:
                kind, index = self._expect.popleft()
                if response.frame_index != index:
                    raise CylindtrackError(
                        f"an answer for frame {response.frame_index} where frame {index} was due", code="INTERNAL"
                    )
                if response.HasField("resumed_from_frame"):
                    self.resumed_from_frame = response.resumed_from_frame
                if kind == _DISCARD:
                    continue
                self._pending.popleft()
                self._trim()
                return _result_or_raise(response)
            if not (self._reconnect_enabled and broken.code == "UNAVAILABLE"):
                raise broken
            self._reconnect(broken)

    def track(self, frame_index: int, detections=None, **kwargs) -> FrameResult:
        """`send` then `receive`: one frame in flight."""
        self.send(frame_index, detections, **kwargs)
        return self.receive()

    def __iter__(self) -> Iterator[FrameResult]:
        """The answers of every frame sent so far and not yet received."""
        while self._pending:
            yield self.receive()

    def _reconnect(self, cause: CylindtrackError) -> None:
        self._call.cancel()
        deadline = time.monotonic() + self._reconnect_timeout
        o = self._open
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise Unavailable(f"could not reconnect within {self._reconnect_timeout} s ({cause.message})")
            try:
                # Create-or-attach restores a stored session and says where
                # its tracker is.
                session = self._client._call(
                    self._client._stub.CreateSession,
                    pb.CreateSessionRequest(open=o),
                    wait_for_ready=True,
                    timeout=remaining,
                )
                break
            except CylindtrackError as e:
                if e.code not in ("UNAVAILABLE", "DEADLINE_EXCEEDED"):
                    raise
                time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))
        last = session.last_frame if session.HasField("last_frame") else None
        if session.HasField("resumed_from_frame"):
            self.resumed_from_frame = session.resumed_from_frame
        if self._dropped_upto is not None and (last is None or self._dropped_upto > last):
            raise ResumeError(
                f"session {self.session_id!r} is at frame {last} but this stream keeps frames only after "
                f"{self._dropped_upto} (resend_buffer={self._resend_buffer})"
            )
        pending = set(self._pending)
        self._expect.clear()
        resend: List[pb.TrackRequest] = []
        for index, request in self._sent:
            if last is not None and index < last:
                if index in pending:
                    self._expect.append((_LOST, index))
            elif last is not None and index == last:
                if index in pending:
                    self._expect.append((_DELIVER, index))
                    resend.append(request)
            else:
                self._expect.append((_DELIVER if index in pending else _DISCARD, index))
                resend.append(request)
        self._connect()
        for request in resend:
            self._outbox.put(request)
        self.reconnects += 1

    def close(self, *, close_session: bool = False, purge: bool = False) -> List[FrameResult]:
        """Half-closes the stream and returns the answers not yet received;
        ``close_session`` also closes the session (``purge``: and deletes its
        stored state)."""
        results: List[FrameResult] = []
        if not self._closed:
            results = list(self)
            self._closed = True
            self._outbox.put(_END)
            try:
                for _ in self._call:
                    pass
            except grpc.RpcError as e:
                raise from_rpc_error(e) from None
        if close_session:
            self._client.close_session(self.session_id, purge=purge)
        return results

    def cancel(self) -> None:
        """Drops the stream at once (unanswered frames stay unanswered)."""
        self._closed = True
        self._outbox.put(_END)
        self._call.cancel()
