"""Plain, typed values in and out of the service (no protobuf in sight)."""

from __future__ import annotations

import numbers
from dataclasses import dataclass, field, fields
from typing import Any, Dict, List, Mapping, Optional, Sequence, Union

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


def _number(value: Any, where: str) -> float:
    # bool is an int to Python, never a coordinate to the service.
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{where}: a number, got {value!r}")
    return float(value)


def _fields_of(cls, value: Any, where: str, *, required: bool) -> Dict[str, float]:
    """``value`` (an instance of ``cls``, a mapping of its field names or a
    sequence in its field order) as checked floats by field name."""
    names = [f.name for f in fields(cls)]
    if isinstance(value, cls):
        return {n: _number(getattr(value, n), f"{where}.{n}") for n in names}
    if isinstance(value, Mapping):
        unknown = [k for k in value if k not in names]
        if unknown:
            raise ValueError(f"{where}: unknown field {unknown[0]!r} (the fields are {', '.join(names)})")
        missing = [n for n in names if n not in value]
        if required and missing:
            raise ValueError(f"{where}.{missing[0]}: missing (the fields are {', '.join(names)})")
        return {n: _number(value[n], f"{where}.{n}") for n in names if n in value}
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or not hasattr(value, "__iter__"):
        raise ValueError(f"{where}: a {cls.__name__}, a mapping or a tuple ({', '.join(names)}), got {value!r}")
    row = list(value)
    if len(row) != len(names):
        raise ValueError(f"{where}: a tuple is ({', '.join(names)}); got {len(row)} values")
    return {n: _number(v, f"{where}.{n}") for n, v in zip(names, row)}


@dataclass(frozen=True)
class Pose:
    """The robot's pose in the fleet's map frame (ROS REP 103): metres, and
    the yaw in radians counter-clockwise from the map's ``+x``."""

    x: float
    y: float
    yaw: float

    @staticmethod
    def of(value: "PoseLike", where: str = "pose") -> "Pose":
        """A `Pose`, a mapping ``{"x", "y", "yaw"}`` or a tuple ``(x, y, yaw)``."""
        return Pose(**_fields_of(Pose, value, where, required=True))

    def to_proto(self) -> pb.Pose:
        return pb.Pose(x=self.x, y=self.y, yaw=self.yaw)

    @staticmethod
    def from_proto(p: pb.Pose) -> "Pose":
        return Pose(p.x, p.y, p.yaw)

    @staticmethod
    def from_json(d: Optional[Mapping[str, Any]]) -> Optional["Pose"]:
        return None if d is None else Pose(float(d["x"]), float(d["y"]), float(d["yaw"]))


@dataclass(frozen=True)
class Mounting:
    """The camera on the robot: the yaw of the image centre (``theta = 0``)
    from the robot's forward axis, counter-clockwise, in radians, and its
    position in the body frame (``x`` forward, ``y`` left), metres."""

    yaw: float = 0.0
    x: float = 0.0
    y: float = 0.0

    @staticmethod
    def of(value: "MountingLike", where: str = "mounting") -> "Mounting":
        """A `Mounting`, a mapping with any of ``yaw, x, y`` (the rest 0) or
        a tuple ``(yaw, x, y)``."""
        return Mounting(**_fields_of(Mounting, value, where, required=False))

    def to_proto(self) -> pb.Mounting:
        return pb.Mounting(yaw=self.yaw, x=self.x, y=self.y)

    @staticmethod
    def from_proto(m: pb.Mounting) -> "Mounting":
        return Mounting(m.yaw, m.x, m.y)


PoseLike = Union[Pose, Mapping[str, float], Sequence[float]]
MountingLike = Union[Mounting, Mapping[str, float], Sequence[float]]


@dataclass(frozen=True)
class MapMotion:
    """A track in the fleet's map frame: position in metres, velocity in
    metres per **second** (not per frame)."""

    x: float
    y: float
    vx: float
    vy: float

    @staticmethod
    def from_proto(m) -> "MapMotion":
        return MapMotion(m.x, m.y, m.vx, m.vy)

    @staticmethod
    def from_json(d: Optional[Mapping[str, Any]]) -> Optional["MapMotion"]:
        return None if d is None else MapMotion(float(d["x"]), float(d["y"]), float(d["vx"]), float(d["vy"]))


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
    #: In the fleet's map frame (metres, metres per second): when the frame
    #: carried a pose and the track has depth.
    map: Optional[MapMotion] = None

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
            map=MapMotion.from_proto(t.map) if t.HasField("map") else None,
        )

    @staticmethod
    def from_json(t: Mapping[str, Any]) -> "Track":
        """A track of the JSON API (the HTTP frame answer, the event streams)."""
        b = t["box"]
        return Track(
            id=int(t["id"]),
            box=Box(float(b["x"]), float(b["y"]), float(b["w"]), float(b["h"])),
            theta=float(t["theta"]),
            theta_velocity=float(t["theta_velocity"]),
            y_center=float(t["y_center"]),
            aspect=float(t["aspect"]),
            height=float(t["height"]),
            y_center_velocity=float(t["y_center_velocity"]),
            aspect_velocity=float(t["aspect_velocity"]),
            height_velocity=float(t["height_velocity"]),
            depth=t.get("depth"),
            depth_velocity=t.get("depth_velocity"),
            observed_depth=t.get("observed_depth"),
            score=float(t["score"]),
            class_id=t.get("class_id"),
            state=t.get("state", "unspecified"),
            age=int(t["age"]),
            hits=int(t["hits"]),
            ground_x=t.get("ground_x"),
            ground_z=t.get("ground_z"),
            map=MapMotion.from_json(t.get("map")),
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

    @staticmethod
    def from_json(d: Optional[Mapping[str, Any]]) -> "Timings":
        d = d or {}
        return Timings(**{f.name: int(d.get(f.name, 0)) for f in fields(Timings)})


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
    #: The frame's pose, as sent (None when it carried none).
    pose: Optional[Pose] = None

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
            pose=Pose.from_proto(r.pose) if r.HasField("pose") else None,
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
    #: The camera on the robot, as opened (None: at the robot's origin,
    #: facing forward).
    mounting: Optional[Mounting] = None
    #: The robot's pose at the last frame, when it had one.
    pose: Optional[Pose] = None
    #: Frames per second over the last few seconds (0 for a stored session).
    frame_rate: float = 0.0
    #: Server time of the last frame, microseconds.
    latency_us: int = 0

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
            mounting=Mounting.from_proto(s.mounting) if s.HasField("mounting") else None,
            pose=Pose.from_proto(s.pose) if s.HasField("pose") else None,
            frame_rate=s.frame_rate,
            latency_us=s.latency_us,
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
    #: In the map frame (metres, metres per second), when the frame had a pose.
    map: Optional[MapMotion] = None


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
                    map=MapMotion.from_proto(t.map) if t.HasField("map") else None,
                )
                for t in f.tracks
            ],
        )


def input_kind(name: str) -> int:
    try:
        return _INPUT_KINDS[name]
    except KeyError:
        raise ValueError(f"input must be 'detections' or 'images', got {name!r}") from None
