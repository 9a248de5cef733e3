"""A typed Python client of the cylindtrack tracking service.

>>> from cylindtrack_client import Client
>>> with Client("127.0.0.1:50051") as client, client.stream("robot-1/cam-0", width=3840, height=1920, fps=30) as s:
...     result = s.track(1, [(100, 800, 60, 160, 0.9, 3.2)])  # x, y, w, h, score[, depth]
...     print([(t.id, t.box) for t in result.tracks])
"""

from . import events
from ._build_info import PROTO_FILE, PROTO_SHA256, __version__
from .client import Client, Image, Tls, TrackStream
from .errors import (
    Aborted,
    AlreadyExists,
    Cancelled,
    CylindtrackError,
    DeadlineExceeded,
    FailedPrecondition,
    Internal,
    InvalidArgument,
    NotFound,
    PermissionDenied,
    ResourceExhausted,
    ResumeError,
    Unauthenticated,
    Unavailable,
)
from .types import (
    Box,
    Detection,
    FrameResult,
    HistoryFrame,
    HistoryTrack,
    MapMotion,
    Mounting,
    Pose,
    Session,
    Timings,
    Track,
)

__all__ = [
    "PROTO_FILE",
    "PROTO_SHA256",
    "__version__",
    "Client",
    "Image",
    "Tls",
    "TrackStream",
    "events",
    "Box",
    "Detection",
    "FrameResult",
    "HistoryFrame",
    "HistoryTrack",
    "MapMotion",
    "Mounting",
    "Pose",
    "Session",
    "Timings",
    "Track",
    "CylindtrackError",
    "Aborted",
    "AlreadyExists",
    "Cancelled",
    "DeadlineExceeded",
    "FailedPrecondition",
    "Internal",
    "InvalidArgument",
    "NotFound",
    "PermissionDenied",
    "ResourceExhausted",
    "ResumeError",
    "Unauthenticated",
    "Unavailable",
]
