"""Plain, typed values in and out of the service (no protobuf in sight)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence

from ._proto import tracking_pb2 as pb

_STATE_NAMES = {
    pb.TRACK_STATE_TRACKED: "tracked",
    pb.TRACK_STATE_LOST: "lost",
    pb.TRACK_STATE_REMOVED: "removed",
}
_INPUT_KINDS = {"detections": pb.INPUT_KIND_DETECTIONS, "images": pb.INPUT_KIND_IMAGES}
_INPUT_NAMES = {pb.INPUT_KIND_UNSPECIFIED: "detections", pb.INPUT_KIND_DETECTIONS: "detections", pb.INPUT_KIND_IMAGES: "images"}
_SESSION_STATUS = {pb.SESSION_STATUS_ACTIVE: "active", pb.SESSION_STATUS_STORED: "stored"}


@dataclass(frozen=True)
class Box:
    """Top-left corner and size in pixels; ``x < 0`` or ``x + w > width``
    wraps the panorama's seam."""

    x: float
    y: float
    w: float
    h: float

    @staticmethod
    def from_proto(b: pb.Box) -> "Box":
        return Box(b.x, b.y, b.w, b.h)


@dataclass(frozen=True)
class Detection:
    box: Box
    score: float
    #: Metres from the camera.
    depth: Optional[float] = None
    class_id: Optional[int] = None
    embedding: Optional[Sequence[float]] = None

    @staticmethod
    def xywh(x: float, y: float, w: float, h: float, score: float, depth: Optional[float] = None) -> "Detection":
        return Detection(Box(x, y, w, h), score, depth)

    def to_proto(self) -> pb.Detection:
        d = pb.Detection(box=pb.Box(x=self.box.x, y=self.box.y, w=self.box.w, h=self.box.h), score=self.score)
        if self.depth is not None:
            d.depth = self.depth
        if self.class_id is not None:
            d.class_id = self.class_id
        if self.embedding is not None:
            d.embedding.extend(self.embedding)
        return d


def detections_to_proto(detections) -> List[pb.Detection]:
    """`Detection`s, or rows ``x, y, w, h, score[, depth]`` (a list of tuples
    or a numpy array of shape ``(N, 5)`` or ``(N, 6)``; a NaN depth is no
    depth)."""
    if detections is None:
        return []
    if hasattr(detections, "tolist"):
        detections = detections.tolist()
    out = []
    for i, d in enumerate(detections):
        if isinstance(d, Detection):
            out.append(d.to_proto())
            continue
        row = list(d)
        if len(row) not in (5, 6):
            raise ValueError(f"detections[{i}]: a row is x, y, w, h, score[, depth]; got {len(row)} values")
        depth = row[5] if len(row) == 6 and row[5] == row[5] else None
        out.append(Detection.xywh(*(float(v) for v in row[:5]), depth=None if depth is None else float(depth)).to_proto())
    return out


@dataclass(frozen=True)
class Track:
    id: int
    box: Box
    #: Longitude of the box centre, radians in [-pi, pi); radians per frame.
    theta: float
    theta_velocity: float
    y_center: float
    aspect: float
    height: float
    y_center_velocity: float
    aspect_velocity: float
    height_velocity: float
    #: Filtered depth (metres), its velocity (per frame), the last observed.
    depth: Optional[float]
    depth_velocity: Optional[float]
    observed_depth: Optional[float]
    score: float
    class_id: Optional[int]
    #: ``tracked``, ``lost`` or ``removed``.
    state: str
    age: int
    hits: int
    #: Ground-plane position in the camera frame, metres.
    ground_x: Optional[float]
    ground_z: Optional[float]

    @staticmethod
    def from_proto(t: pb.TrackOut) -> "Track":
        opt = lambda name: getattr(t, name) if t.HasField(name) else None  # noqa: E731
        return Track(
            id=t.id,
            box=Box.from_proto(t.box),
            theta=t.theta,
            theta_velocity=t.theta_velocity,
            y_center=t.y_center,
            aspect=t.aspect,
            height=t.height,
            y_center_velocity=t.y_center_velocity,
            aspect_velocity=t.aspect_velocity,
            height_velocity=t.height_velocity,
            depth=opt("depth"),
            depth_velocity=opt("depth_velocity"),
            observed_depth=opt("observed_depth"),
            score=t.score,
            class_id=opt("class_id"),
            state=_STATE_NAMES.get(t.state, "unspecified"),
            age=t.age,
            hits=t.hits,
            ground_x=opt("ground_x"),
            ground_z=opt("ground_z"),
        )


@dataclass(frozen=True)
class Timings:
    tracker_us: int = 0
    server_us: int = 0
    preprocess_us: int = 0
    detector_queue_us: int = 0
    detector_us: int = 0
    detector_batch: int = 0
    detections: int = 0


@dataclass(frozen=True)
class FrameResult:
    """One frame's answer."""

    session_id: str
    frame_index: int
    tracks: List[Track]
    #: Ids that ended this frame (reported once).
    removed: List[int]
    timings: Timings
    #: The server answered a retry of its last frame from the tracker state.
    replayed: bool = False
    #: On the first answer after the session was restored from a checkpoint.
    resumed_from_frame: Optional[int] = None
    #: The server tracked this frame but its answer was lost with a broken
    #: connection, and it was not the session's last frame, so it cannot be
    #: replayed (keep one frame in flight where every answer matters).
    answer_lost: bool = False

    @staticmethod
    def from_proto(r: pb.TrackResponse) -> "FrameResult":
        t = r.timings
        return FrameResult(
            session_id=r.session_id,
            frame_index=r.frame_index,
            tracks=[Track.from_proto(x) for x in r.tracks],
            removed=list(r.removed),
            timings=Timings(
                t.tracker_us,
                t.server_us,
                t.preprocess_us,
                t.detector_queue_us,
                t.detector_us,
                t.detector_batch,
                t.detections,
            ),
            replayed=r.replayed,
            resumed_from_frame=r.resumed_from_frame if r.HasField("resumed_from_frame") else None,
        )

    def mot_rows(self) -> str:
        """The tracks as MOTChallenge rows ``frame,id,x,y,w,h,score,-1,-1,-1``,
        formatted as ``cylindtrack track`` writes them."""
        return "".join(
            f"{self.frame_index},{t.id},{t.box.x:.2f},{t.box.y:.2f},{t.box.w:.2f},{t.box.h:.2f},{t.score:.4f},-1,-1,-1\n"
            for t in self.tracks
        )


@dataclass(frozen=True)
class Session:
    session_id: str
    tenant: str
    width: int
    height: int
    fps: float
    preset: str
    settings: Dict[str, str]
    #: ``detections`` or ``images``.
    input: str
    #: The last frame tracked (for a stored session: the last checkpointed).
    last_frame: Optional[int]
    frames: int
    live_tracks: int
    created_unix: float
    idle_seconds: float
    resumed_from_frame: Optional[int]
    #: ``active`` (in memory on the replica that answered) or ``stored``.
    status: str

    @staticmethod
    def from_proto(s: pb.Session) -> "Session":
        return Session(
            session_id=s.session_id,
            tenant=s.tenant,
            width=s.width,
            height=s.height,
            fps=s.fps,
            preset=s.preset,
            settings=dict(s.settings),
            input=_INPUT_NAMES.get(s.input, "detections"),
            last_frame=s.last_frame if s.HasField("last_frame") else None,
            frames=s.frames,
            live_tracks=s.live_tracks,
            created_unix=s.created_unix,
            idle_seconds=s.idle_seconds,
            resumed_from_frame=s.resumed_from_frame if s.HasField("resumed_from_frame") else None,
            status=_SESSION_STATUS.get(s.status, "unspecified"),
        )


@dataclass(frozen=True)
class HistoryTrack:
    id: int
    state: str
    box: Box
    theta: float
    theta_velocity: float
    y_center: float
    aspect: float
    height: float
    depth: Optional[float]
    score: float


@dataclass(frozen=True)
class HistoryFrame:
    frame_index: int
    tracks: List[HistoryTrack] = field(default_factory=list)

    @staticmethod
    def from_proto(f) -> "HistoryFrame":
        return HistoryFrame(
            frame_index=f.frame_index,
            tracks=[
                HistoryTrack(
                    id=t.id,
                    state=_STATE_NAMES.get(t.state, "unspecified"),
                    box=Box.from_proto(t.box),
                    theta=t.theta,
                    theta_velocity=t.theta_velocity,
                    y_center=t.y_center,
                    aspect=t.aspect,
                    height=t.height,
                    depth=t.depth if t.HasField("depth") else None,
                    score=t.score,
                )
                for t in f.tracks
            ],
        )


def input_kind(name: str) -> int:
    try:
        return _INPUT_KINDS[name]
    except KeyError:
        raise ValueError(f"input must be 'detections' or 'images', got {name!r}") from None
