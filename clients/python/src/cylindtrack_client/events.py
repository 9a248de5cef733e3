"""Watching sessions live: the service's server-sent event streams over HTTP,
with the standard library only.

>>> from cylindtrack_client import events
>>> with events.subscribe("http://127.0.0.1:8080", "robot-17/cam-0", api_key=key) as stream:
...     for event in stream:
...         if isinstance(event, events.FrameEvent):
...             print(event.frame_index, [(t.id, t.map) for t in event.tracks])

`subscribe` connects at once: a refused subscription (a bad key, an unknown
session, too many subscribers) raises the package's `CylindtrackError` for
the service's JSON ``{code, message}`` (`Unauthenticated`, `NotFound`,
`ResourceExhausted`, ...). The events are typed:

* `FrameEvent`: one answered frame of a session. It is a `FrameResult`
  (``tracks`` are `Track` objects, with ``map``; ``mot_rows()`` works) plus
  ``has_image``, ``width``, ``height`` and the event's ``event_id``. The
  first event of a session stream is the session's latest frame, if any.
* `Skipped`: this subscriber fell a whole buffer behind and missed ``n``
  frames (what it does receive stays in order).
* `Closed`: the session was closed, evicted or lost to another replica;
  the stream ends after it.
* `SessionChange`: on the tenant stream, a session ``opened``, ``closed``,
  ``evicted`` or ``lost``.
* `ServerSentEvent`: any event type this version does not know, raw.

The stream does not reconnect by itself (the service sends no backlog: a
new subscription starts again from the latest frame).
"""

from __future__ import annotations

import http.client
import json
import os
import socket
import ssl
import tempfile
import threading
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterable, Iterator, Optional, Union

from .errors import CylindtrackError, DeadlineExceeded, Unavailable, error_for
from .types import FrameResult, Pose, Timings, Track

__all__ = [
    "Closed",
    "Event",
    "EventStream",
    "FrameEvent",
    "ServerSentEvent",
    "SessionChange",
    "Skipped",
    "parse_sse",
    "subscribe",
    "typed_event",
]


# Server-sent events, as the WHATWG HTML standard parses them ---------------


@dataclass(frozen=True)
class ServerSentEvent:
    """One event as sent: its type (``message`` when unnamed), its data (the
    ``data:`` lines joined with newlines) and the last ``id:`` seen."""

    event: str
    data: str
    id: Optional[str] = None
    #: The ``retry:`` the stream asked for last, milliseconds.
    retry_ms: Optional[int] = None


def _lines(chunks: Iterable[bytes]) -> Iterator[str]:
    """Lines ended by CRLF, LF or CR, whatever the chunks' boundaries; an
    unended last line is dropped (an event must end with a blank line)."""
    buffer = b""
    first = True
    for chunk in chunks:
        if not chunk:
            continue
        buffer += chunk
        if first:
            if len(buffer) < 3 and b"\xef\xbb\xbf".startswith(buffer):
                continue
            if buffer.startswith(b"\xef\xbb\xbf"):
                buffer = buffer[3:]
            first = False
        start = 0
        while True:
            cr = buffer.find(b"\r", start)
            lf = buffer.find(b"\n", start)
            if cr < 0 and lf < 0:
                break
            if lf >= 0 and (cr < 0 or lf < cr):
                yield buffer[start:lf].decode("utf-8", "replace")
                start = lf + 1
                continue
            # A CR: a CRLF if an LF follows, which may be in the next chunk.
            if cr + 1 == len(buffer):
                break
            yield buffer[start:cr].decode("utf-8", "replace")
            start = cr + 2 if buffer[cr + 1 : cr + 2] == b"\n" else cr + 1
        buffer = buffer[start:]
    if buffer.endswith(b"\r"):
        yield buffer[:-1].decode("utf-8", "replace")


def parse_sse(chunks: Iterable[bytes]) -> Iterator[ServerSentEvent]:
    """The events of a ``text/event-stream`` body, given as byte chunks of
    any size: comments (``:``) skipped, multi-line ``data:`` joined, ``id:``
    kept from event to event, ``retry:`` noted, unknown fields ignored, an
    event without data not dispatched."""
    event, data, last_id, retry = "", [], None, None
    for line in _lines(chunks):
        if not line:
            if data:
                yield ServerSentEvent(event or "message", "\n".join(data), last_id, retry)
            event, data = "", []
            continue
        if line.startswith(":"):
            continue
        name, colon, value = line.partition(":")
        if colon and value.startswith(" "):
            value = value[1:]
        if name == "event":
            event = value
        elif name == "data":
            data.append(value)
        elif name == "id":
            if "\0" not in value:
                last_id = value
        elif name == "retry":
            if value.isascii() and value.isdigit():
                retry = int(value)


# Typed events ---------------------------------------------------------------


@dataclass(frozen=True)
class FrameEvent(FrameResult):
    """One answered frame: a `FrameResult` (``session_id``, ``frame_index``,
    ``tracks`` as `Track`, ``removed``, ``timings``, ``pose``) plus the
    frame's size, whether ``GET /v1/sessions/{id}/image`` holds its image,
    and the event's ``id:`` (the frame index)."""

    has_image: bool = False
    width: int = 0
    height: int = 0
    event_id: Optional[str] = None

    @staticmethod
    def from_json(d: Dict[str, Any], event_id: Optional[str] = None) -> "FrameEvent":
        return FrameEvent(
            session_id=d["session_id"],
            frame_index=int(d["frame_index"]),
            tracks=[Track.from_json(t) for t in d.get("tracks", [])],
            removed=[int(i) for i in d.get("removed", [])],
            timings=Timings.from_json(d.get("timings")),
            replayed=bool(d.get("replayed", False)),
            pose=Pose.from_json(d.get("pose")),
            has_image=bool(d.get("has_image", False)),
            width=int(d.get("width", 0)),
            height=int(d.get("height", 0)),
            event_id=event_id,
        )


@dataclass(frozen=True)
class Skipped:
    """This subscriber fell a whole buffer behind and missed ``n`` frames."""

    n: int


@dataclass(frozen=True)
class Closed:
    """The session is gone from this replica: ``reason`` is ``closed``,
    ``evicted`` or ``lost`` (taken over by another replica). The stream ends."""

    session_id: str
    reason: str


@dataclass(frozen=True)
class SessionChange:
    """A session of the tenant ``opened``, ``closed``, ``evicted`` or
    ``lost`` (``kind``), at ``unix_ms``."""

    kind: str
    tenant: str
    session_id: str
    unix_ms: int


Event = Union[FrameEvent, Skipped, Closed, SessionChange, ServerSentEvent]


def typed_event(raw: ServerSentEvent) -> Event:
    """The typed event for a raw one (the raw one for an unknown type)."""
    if raw.event not in ("frame", "skipped", "closed", "session"):
        return raw
    try:
        d = json.loads(raw.data)
        if raw.event == "frame":
            return FrameEvent.from_json(d, raw.id)
        if raw.event == "skipped":
            return Skipped(int(d["skipped"]))
        if raw.event == "closed":
            return Closed(d["session_id"], d["reason"])
        return SessionChange(d["kind"], d["tenant"], d["session_id"], int(d["unix_ms"]))
    except (ValueError, KeyError, TypeError) as e:
        raise CylindtrackError(
            f"a {raw.event!r} event (id {raw.id}) that does not parse: {type(e).__name__}: {e}: {raw.data[:200]!r}",
            code="INTERNAL",
        ) from None


# The connection -------------------------------------------------------------

_STATUS_CODES = {
    400: "INVALID_ARGUMENT",
    401: "UNAUTHENTICATED",
    403: "PERMISSION_DENIED",
    404: "NOT_FOUND",
    409: "FAILED_PRECONDITION",
    429: "RESOURCE_EXHAUSTED",
    500: "INTERNAL",
    503: "UNAVAILABLE",
    504: "DEADLINE_EXCEEDED",
}


class _HTTPSConnection(http.client.HTTPSConnection):
    """HTTPS whose certificate is checked against ``server_name`` (e.g. when
    connecting by IP), as `Tls.server_name` does for gRPC."""

    def __init__(self, host, port, *, server_name: Optional[str], **kwargs):
        super().__init__(host, port, **kwargs)
        self._server_name = server_name

    def connect(self) -> None:
        http.client.HTTPConnection.connect(self)
        self.sock = self._context.wrap_socket(self.sock, server_hostname=self._server_name or self.host)


def _pem(value) -> Optional[bytes]:
    if value is None or isinstance(value, bytes):
        return value
    return Path(value).read_bytes()


def _ssl_context(tls) -> ssl.SSLContext:
    """An `ssl.SSLContext` for a `Tls` (one given as is)."""
    if isinstance(tls, ssl.SSLContext):
        return tls
    context = ssl.create_default_context()
    if tls.ca is not None:
        context.load_verify_locations(cadata=_pem(tls.ca).decode())
    if tls.cert is not None or tls.key is not None:
        if tls.cert is None or tls.key is None:
            raise ValueError("tls: a client certificate needs both cert and key")
        # load_cert_chain reads files only: PEM bytes go through private
        # temporary ones.
        with tempfile.TemporaryDirectory(prefix="cylindtrack-tls-") as tmp:
            paths = []
            for name, value in (("cert.pem", tls.cert), ("key.pem", tls.key)):
                path = os.path.join(tmp, name)
                with open(os.open(path, os.O_WRONLY | os.O_CREAT, 0o600), "wb") as f:
                    f.write(_pem(value))
                paths.append(path)
            context.load_cert_chain(*paths)
    return context


def _url(http_base: str, session_id: Optional[str], frames: bool) -> urllib.parse.SplitResult:
    base = http_base if "://" in http_base else "http://" + http_base
    parts = urllib.parse.urlsplit(base)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ValueError(f"http_base must be http://host:port or https://host:port, got {http_base!r}")
    prefix = parts.path.rstrip("/")
    if session_id is not None:
        if not session_id:
            raise ValueError("session_id: empty (None for the tenant's stream)")
        path = f"{prefix}/v1/sessions/{urllib.parse.quote(session_id, safe='')}/events"
        query = ""
    else:
        path = f"{prefix}/v1/events"
        query = "frames=true" if frames else ""
    return parts._replace(path=path, query=query, fragment="")


class EventStream:
    """An open event stream: iterate it for its events (it ends after a
    `Closed` event, when the server ends it, or on `close`); `close` (or the
    ``with`` block's end) hangs up, from any thread."""

    def __init__(self, connection: http.client.HTTPConnection, sock, response: http.client.HTTPResponse, url: str, timeout):
        self.url = url
        self._connection = connection
        self._response = response
        # Kept apart: the connection lets go of its socket when the response
        # says it will close.
        self._sock = sock
        self._timeout = timeout
        # http.client is not thread-safe: a close() from another thread only
        # shuts the socket down (the blocked read then ends), and the reader
        # lets go of the response when its read returns.
        self._lock = threading.Lock()
        self._reading = False
        self._closed = False
        self._events = self._read()
        #: The ``id:`` of the last event received (a frame's index).
        self.last_event_id: Optional[str] = None

    def __enter__(self) -> "EventStream":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __iter__(self) -> Iterator[Event]:
        return self

    def __next__(self) -> Event:
        with self._lock:
            if self._reading:
                raise RuntimeError("an EventStream is read by one thread at a time")
            self._reading = True
        try:
            return next(self._events)
        finally:
            with self._lock:
                self._reading = False
                if self._closed:
                    self._release()

    def _chunks(self) -> Iterator[bytes]:
        while not self._closed:
            try:
                chunk = self._response.read1(65536)
            except Exception as e:
                if self._closed:
                    return
                if isinstance(e, (socket.timeout, TimeoutError)):
                    raise DeadlineExceeded(
                        f"no event or keep-alive from {self.url} within timeout={self._timeout} s"
                    ) from None
                if isinstance(e, (OSError, ValueError, http.client.HTTPException)):
                    raise Unavailable(f"the event stream from {self.url} broke: {type(e).__name__}: {e}") from None
                raise
            if not chunk:
                return
            yield chunk

    def _read(self) -> Iterator[Event]:
        try:
            for raw in parse_sse(self._chunks()):
                self.last_event_id = raw.id
                event = typed_event(raw)
                if isinstance(event, Closed):
                    # The service ends the stream after it: hang up now.
                    self.close()
                    yield event
                    return
                yield event
        finally:
            self.close()

    def close(self) -> None:
        """Hangs up (a reader blocked in another thread gets the end of the
        stream)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if self._sock is not None:
                try:
                    # The plain socket's shutdown, also under TLS: it ends a
                    # read blocked in another thread without touching the
                    # TLS state that read is using.
                    socket.socket.shutdown(self._sock, socket.SHUT_RDWR)
                except OSError:
                    pass
            if not self._reading:
                self._release()

    def _release(self) -> None:
        self._response.close()
        self._connection.close()


def subscribe(
    http_base: str,
    session_id: Optional[str] = None,
    *,
    api_key: Optional[str] = None,
    frames: bool = False,
    tenant: Optional[str] = None,
    tls=None,
    timeout: Optional[float] = 60.0,
) -> EventStream:
    """Subscribes to a session's frames (``GET /v1/sessions/{id}/events``),
    or with no ``session_id`` to the tenant's session changes
    (``GET /v1/events``; ``frames=True``: with every frame of every session).

    ``http_base`` is the service's HTTP door (``http://host:8080``, or
    ``https://`` with TLS on; a path prefix is kept for a proxy). ``api_key``
    goes as ``authorization: Bearer <key>``; ``tenant`` is the
    ``x-cylindtrack-tenant`` an admin key names; ``tls`` is a `Tls` (as for
    the gRPC client: ``ca``, ``cert``/``key`` for mutual TLS, ``server_name``)
    or an `ssl.SSLContext`. ``timeout`` bounds the connection and every wait
    for the next bytes, in seconds: keep it above the service's
    ``events.keepalive_secs`` (15 s by default); ``None`` waits for ever.

    Raises the `CylindtrackError` for the service's answer when it refuses
    (`Unauthenticated`, `NotFound`, ...), `Unavailable` when nothing answers.
    """
    if session_id is not None and frames:
        raise ValueError("frames: only for the tenant stream (session_id=None); a session stream always carries frames")
    parts = _url(http_base, session_id, frames)
    url = urllib.parse.urlunsplit(parts)
    target = parts.path + (f"?{parts.query}" if parts.query else "")
    port = parts.port
    if parts.scheme == "https" or tls is not None:
        if parts.scheme != "https":
            raise ValueError(f"tls: given for {http_base!r}; use an https:// address")
        context = _ssl_context(tls) if tls is not None else ssl.create_default_context()
        server_name = getattr(tls, "server_name", None)
        connection: http.client.HTTPConnection = _HTTPSConnection(
            parts.hostname, port, server_name=server_name, timeout=timeout, context=context
        )
    else:
        connection = http.client.HTTPConnection(parts.hostname, port, timeout=timeout)
    headers = {"accept": "text/event-stream", "cache-control": "no-cache"}
    if api_key:
        headers["authorization"] = f"Bearer {api_key}"
    if tenant:
        headers["x-cylindtrack-tenant"] = tenant
    try:
        connection.request("GET", target, headers=headers)
        sock = connection.sock
        response = connection.getresponse()
    except (socket.timeout, TimeoutError):
        connection.close()
        raise DeadlineExceeded(f"{url} did not answer within {timeout} s") from None
    except (OSError, http.client.HTTPException) as e:
        connection.close()
        raise Unavailable(f"cannot reach {url}: {type(e).__name__}: {e}") from None
    if response.status != 200:
        try:
            body = response.read(65536)
        except (OSError, http.client.HTTPException):
            body = b""
        connection.close()
        raise _http_error(response, body, url)
    content_type = response.getheader("content-type", "")
    if not content_type.startswith("text/event-stream"):
        connection.close()
        raise CylindtrackError(
            f"{url} answered {content_type or 'no content type'}, not an event stream", code="INTERNAL"
        )
    return EventStream(connection, sock, response, url, timeout)


def _http_error(response: http.client.HTTPResponse, body: bytes, url: str) -> CylindtrackError:
    """The service's ``{code, message}`` as its exception (the HTTP status's
    code when the body is not that)."""
    try:
        d = json.loads(body)
        code, message = d["code"], d["message"]
        if not isinstance(code, str) or not isinstance(message, str):
            raise TypeError
    except (ValueError, KeyError, TypeError):
        code = _STATUS_CODES.get(response.status, "UNKNOWN")
        text = body.decode("utf-8", "replace").strip()[:300]
        message = f"{url} answered {response.status} {response.reason}" + (f": {text}" if text else "")
    error = error_for(code, message)
    error.http_status = response.status
    return error
