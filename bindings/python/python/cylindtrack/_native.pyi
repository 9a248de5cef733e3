from typing import Any, Dict, List, Optional, Sequence, Union

import numpy as np
import numpy.typing as npt

__version__: str
DEFAULT_PRESET: str
STATE_COLUMNS: List[str]

# (x, y, yaw) as any sequence of three numbers, or a dict with those keys.
PoseLike = Union[Sequence[float], Dict[str, float]]
# (yaw, x, y) as any sequence of three numbers, or a dict with any of those keys (0 when absent).
MountingLike = Union[Sequence[float], Dict[str, float]]

class Frame:
    """One frame's tracks, as arrays (one row per confirmed track)."""

    @property
    def frame(self) -> int: ...
    @property
    def step_seconds(self) -> float:
        """Time of the tracker's own step; the rest of the call is the binding's."""
    @property
    def ids(self) -> npt.NDArray[np.int64]: ...
    @property
    def boxes(self) -> npt.NDArray[np.float64]:
        """(M, 4) x, y, w, h of the posterior state, pixels."""
    @property
    def scores(self) -> npt.NDArray[np.float64]: ...
    @property
    def classes(self) -> npt.NDArray[np.int64]:
        """-1 where no detection of the track had a class (a class of -1 reads the same)."""
    @property
    def theta(self) -> npt.NDArray[np.float64]:
        """Longitude, radians in [-pi, pi)."""
    @property
    def depth(self) -> npt.NDArray[np.float64]:
        """Filtered depth; NaN for a track that never saw one."""
    @property
    def depth_velocity(self) -> npt.NDArray[np.float64]: ...
    @property
    def states(self) -> npt.NDArray[np.float64]:
        """(M, 8) cylindrical states, columns as STATE_COLUMNS."""
    @property
    def ages(self) -> npt.NDArray[np.int64]: ...
    @property
    def hits(self) -> npt.NDArray[np.int64]: ...
    @property
    def detection_index(self) -> npt.NDArray[np.int64]:
        """Row of the detection each track took this frame (the left-edge piece of a
        pair joined over the seam); -1 only past 65 535 rows."""
    @property
    def map(self) -> Optional[npt.NDArray[np.float64]]:
        """(M, 4) map x, y, vx, vy when the frame came with a pose, else None."""
    @property
    def removed(self) -> npt.NDArray[np.int64]: ...
    def to_mot(self) -> str:
        """The rows `cylindtrack track` writes for this frame."""
    def __len__(self) -> int: ...

class Tracker:
    """One stream's tracker over an equirectangular frame `width` x `height`."""

    def __init__(
        self,
        width: float,
        height: float,
        fps: float = 30.0,
        preset: str = "gated",
        mounting: Optional[MountingLike] = None,
        **settings: Any,
    ) -> None: ...
    def step(
        self,
        detections: Optional[npt.ArrayLike],
        ego_yaw: Optional[float] = None,
        pose: Optional[PoseLike] = None,
        frame: Optional[int] = None,
    ) -> Frame:
        """Tracks one frame of (N, 5|6|7) rows x, y, w, h, score[, depth[, class]]."""
    @property
    def width(self) -> float: ...
    @property
    def height(self) -> float: ...
    @property
    def fps(self) -> float: ...
    @property
    def preset(self) -> str: ...
    @property
    def last_frame(self) -> Optional[int]: ...
    @property
    def settings(self) -> Dict[str, Any]: ...
    def state_dict(self) -> Dict[str, Any]: ...
    @staticmethod
    def from_state_dict(state: Dict[str, Any]) -> "Tracker": ...

def presets() -> Dict[str, Dict[str, Any]]: ...
def settings() -> Dict[str, Dict[str, Any]]: ...
def evaluate_json(
    gt: Any,
    tracks: Any,
    width: Optional[float] = None,
    height: Optional[float] = None,
    length: Optional[int] = None,
    name: Optional[str] = None,
    bcic_delta: int = 15,
    bcic_sweep: bool = False,
    wrap_aware: bool = False,
    preproc: Optional[str] = None,
) -> str: ...
def _panic_for_test() -> None: ...
