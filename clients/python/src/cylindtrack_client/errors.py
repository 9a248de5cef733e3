"""Errors as Python exceptions carrying the service's gRPC code and field.

Every error the service sends names what was wrong; for a bad value the
message starts with ``invalid <field>:`` (``invalid detections[2].score: ...``),
and `CylindtrackError.field` holds that field. Errors answered in-band on a
stream (one bad frame, the stream goes on) have ``in_band = True`` and the
frame's index.
"""

from __future__ import annotations

import re
from typing import Optional

_FIELD = re.compile(r"^invalid (?P<field>[^:]+): ")


class CylindtrackError(Exception):
    """An error from the service or about talking to it."""

    #: The gRPC code name, e.g. ``INVALID_ARGUMENT``.
    code: str = "UNKNOWN"
    #: The HTTP status, for a refusal over HTTP (`events.subscribe`).
    http_status: Optional[int] = None

    def __init__(
        self,
        message: str,
        *,
        code: Optional[str] = None,
        frame_index: Optional[int] = None,
        in_band: bool = False,
    ) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code
        self.message = message
        self.frame_index = frame_index
        self.in_band = in_band
        match = _FIELD.match(message)
        #: The field the service named (``detections[2].score``), if any.
        self.field: Optional[str] = match.group("field") if match else None

    def __str__(self) -> str:
        where = f" (frame {self.frame_index})" if self.frame_index is not None else ""
        return f"{self.code}: {self.message}{where}"


class InvalidArgument(CylindtrackError):
    code = "INVALID_ARGUMENT"


class FailedPrecondition(CylindtrackError):
    code = "FAILED_PRECONDITION"


class NotFound(CylindtrackError):
    code = "NOT_FOUND"


class AlreadyExists(CylindtrackError):
    code = "ALREADY_EXISTS"


class ResourceExhausted(CylindtrackError):
    code = "RESOURCE_EXHAUSTED"


class Unavailable(CylindtrackError):
    code = "UNAVAILABLE"


class Unauthenticated(CylindtrackError):
    code = "UNAUTHENTICATED"


class PermissionDenied(CylindtrackError):
    code = "PERMISSION_DENIED"


class DeadlineExceeded(CylindtrackError):
    code = "DEADLINE_EXCEEDED"


class Aborted(CylindtrackError):
    code = "ABORTED"


class Cancelled(CylindtrackError):
    code = "CANCELLED"


class Internal(CylindtrackError):
    code = "INTERNAL"


class ResumeError(CylindtrackError):
    """A reconnect found the session further back than the frames this
    stream still holds (raise ``resend_buffer``, or start the session anew)."""

    code = "DATA_LOSS"


_BY_CODE = {
    cls.code: cls
    for cls in (
        InvalidArgument,
        FailedPrecondition,
        NotFound,
        AlreadyExists,
        ResourceExhausted,
        Unavailable,
        Unauthenticated,
        PermissionDenied,
        DeadlineExceeded,
        Aborted,
        Cancelled,
        Internal,
    )
}


def error_for(code: str, message: str, **kwargs) -> CylindtrackError:
    """The exception class for a gRPC code name (`CylindtrackError` for the rest)."""
    cls = _BY_CODE.get(code)
    if cls is None:
        return CylindtrackError(message, code=code, **kwargs)
    return cls(message, **kwargs)


def from_rpc_error(error) -> CylindtrackError:
    """A `grpc.RpcError` as the matching `CylindtrackError`."""
    code = error.code()
    name = code.name if code is not None else "UNKNOWN"
    return error_for(name, error.details() or name)
