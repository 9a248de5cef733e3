"""CylindTrack for Python: depth-aware cylindrical multi-object tracking for
360-degree (equirectangular) video, and its evaluator, running in Rust.

    import numpy as np, cylindtrack
    tracker = cylindtrack.Tracker(width=2048, height=480, fps=30)
    frame = tracker.step(np.array([[100, 200, 40, 100, 0.9, 3.5]]))  # x, y, w, h, score, depth
    frame.ids, frame.boxes, frame.theta, frame.depth

A frame's width is the panorama's full 360 degrees: a box whose `x` is
negative or whose `x + w` passes the width runs over the seam, and tracks
keep their id across it. See the README of bindings/python for the rest.
"""

from __future__ import annotations

import json as _json
import os as _os
from typing import Any, Dict, Optional, Union

import numpy as _np

from ._native import (  # noqa: F401  (re-exported)
    DEFAULT_PRESET,
    STATE_COLUMNS,
    Frame,
    Tracker,
    __version__,
    presets,
    settings,
)
from . import _native

__all__ = [
    "Tracker",
    "Frame",
    "BoxmotTracker",
    "SupervisionTracker",
    "evaluate",
    "presets",
    "settings",
    "STATE_COLUMNS",
    "DEFAULT_PRESET",
    "__version__",
]

PathOrArray = Union[str, "_os.PathLike[str]", _np.ndarray]


def evaluate(
    gt: PathOrArray,
    tracks: PathOrArray,
    width: Optional[float] = None,
    height: Optional[float] = None,
    *,
    length: Optional[int] = None,
    name: Optional[str] = None,
    bcic_delta: int = 15,
    bcic_sweep: bool = False,
    wrap_aware: bool = False,
    preproc: Optional[str] = None,
) -> Dict[str, Dict[str, Any]]:
    """HOTA, CLEAR, Identity and BCIC, exactly as `cylindtrack eval --json`.

    `gt` and `tracks` are MOTChallenge files, arrays of their rows
    (`frame, id, x, y, w, h, conf[, class, visibility]` for ground truth,
    `frame, id, x, y, w, h[, conf, ...]` for tracks), or a MOTChallenge tree
    (`<seq>/gt/gt.txt` with `seqinfo.ini`) and a directory of `<seq>.txt`.
    A sequence is named `name`, else after the tracks file (as `eval` names
    it), else "sequence". Returns one dict per sequence and `"COMBINED"`, keyed by TrackEval's
    names (`HOTA`, `DetA`, `AssA`, `MOTA`, `IDF1`, `IDSW`, ..., `BCIC`);
    ratios are percentages, `BCIC` is None without a crossing event.
    Bad rows raise ValueError naming the array (or file) and the row
    counted from 1, as a file's line.
    """
    text = _native.evaluate_json(
        gt,
        tracks,
        width,
        height,
        length,
        name,
        bcic_delta,
        bcic_sweep,
        wrap_aware,
        preproc,
    )
    return _json.loads(text)


class BoxmotTracker:
    """The interface of boxmot's trackers, over CylindTrack.

    `update(dets, img=None)` takes `(N, 6)` rows `x1, y1, x2, y2, conf, cls`
    (boxmot's detections; a seventh column is read as depth) and returns
    `(M, 8)` rows `x1, y1, x2, y2, id, conf, cls, det_ind`, where `det_ind`
    is the row of `dets` the track took (for a person the tracker joined
    from two pieces split at the seam, the piece at the left edge; -1 only
    in a frame of 65 535 rows or more). `cls` is -1 for a track whose
    detections had no class. `width` is the equirectangular
    frame's full width (360 degrees); when it is left out, the first `img`
    passed gives it. The image itself is not used.
    """

    def __init__(
        self,
        width: Optional[float] = None,
        height: Optional[float] = None,
        fps: float = 30.0,
        preset: str = DEFAULT_PRESET,
        **settings: Any,
    ) -> None:
        self._args = (fps, preset, settings)
        self.tracker: Optional[Tracker] = None
        if width is not None and height is not None:
            self.tracker = Tracker(width, height, fps, preset, **settings)

    def _tracker_for(self, img: Any) -> Tracker:
        if self.tracker is None:
            if img is None:
                raise ValueError("invalid width/height: give them to BoxmotTracker or pass img to update")
            fps, preset, settings = self._args
            self.tracker = Tracker(float(img.shape[1]), float(img.shape[0]), fps, preset, **settings)
        return self.tracker

    def update(self, dets: Any, img: Any = None, embs: Any = None) -> _np.ndarray:
        tracker = self._tracker_for(img)
        dets = _np.asarray(dets, dtype=_np.float64)
        if dets.size == 0:
            dets = dets.reshape(0, 6)
        if dets.ndim != 2 or dets.shape[1] not in (6, 7):
            raise ValueError(
                f"invalid dets: must be (N, 6) rows of x1, y1, x2, y2, conf, cls (a 7th: depth), got shape {dets.shape}"
            )
        rows = _np.empty((dets.shape[0], 7))
        rows[:, 0:2] = dets[:, 0:2]
        rows[:, 2:4] = dets[:, 2:4] - dets[:, 0:2]
        rows[:, 4] = dets[:, 4]
        rows[:, 5] = dets[:, 6] if dets.shape[1] == 7 else _np.nan
        rows[:, 6] = dets[:, 5]
        frame = tracker.step(rows)
        boxes = frame.boxes
        out = _np.empty((len(frame), 8))
        out[:, 0:2] = boxes[:, 0:2]
        out[:, 2:4] = boxes[:, 0:2] + boxes[:, 2:4]
        out[:, 4] = frame.ids
        out[:, 5] = frame.scores
        out[:, 6] = frame.classes
        out[:, 7] = frame.detection_index
        return out

    def reset(self) -> None:
        """Forgets every track; the next update starts new ids from 1."""
        if self.tracker is not None:
            fps, preset, settings = self._args
            self.tracker = Tracker(self.tracker.width, self.tracker.height, fps, preset, **settings)


class SupervisionTracker:
    """supervision's `ByteTrack.update_with_detections`, over CylindTrack.

    Takes an `sv.Detections` (`xyxy`, `confidence`, `class_id`; a
    `data["depth"]` array, when present, is the depth) and returns the
    detections that tracks took, in track order, with `tracker_id` set, as
    supervision's trackers do. `width` is the full 360-degree frame width.
    """

    def __init__(self, width: float, height: float, fps: float = 30.0, preset: str = DEFAULT_PRESET, **settings: Any):
        self.tracker = Tracker(width, height, fps, preset, **settings)

    def update_with_detections(self, detections: Any) -> Any:
        xyxy = _np.asarray(detections.xyxy, dtype=_np.float64).reshape(-1, 4)
        n = xyxy.shape[0]
        confidence = detections.confidence
        rows = _np.empty((n, 7))
        rows[:, 0:2] = xyxy[:, 0:2]
        rows[:, 2:4] = xyxy[:, 2:4] - xyxy[:, 0:2]
        rows[:, 4] = 1.0 if confidence is None else _np.asarray(confidence, dtype=_np.float64)
        depth = getattr(detections, "data", {}).get("depth")
        rows[:, 5] = _np.nan if depth is None else _np.asarray(depth, dtype=_np.float64)
        class_id = detections.class_id
        rows[:, 6] = _np.nan if class_id is None else _np.asarray(class_id, dtype=_np.float64)
        frame = self.tracker.step(rows)
        # A track names the row it took (for a box the tracker joined over
        # the seam, the piece at the left edge); none only past 65 535 rows.
        taken = frame.detection_index
        named = taken >= 0
        picked = detections[taken[named]]
        picked.tracker_id = frame.ids[named]
        return picked

    def reset(self) -> None:
        t = self.tracker
        self.tracker = Tracker(t.width, t.height, t.fps, t.preset, **t.settings)
