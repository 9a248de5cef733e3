"""Swapping CylindTrack into a boxmot-style pipeline, without weights.

A detector that returns boxmot's `(N, 6)` rows `x1, y1, x2, y2, conf, cls`
per frame is stood in for by two people walking across an equirectangular
frame, one of them over the 360-degree seam. The only line that changes in
a boxmot pipeline is the tracker's construction: `width` is the panorama's
full width (360 degrees), which is what lets ids survive the seam.

    python examples/swap_in.py
"""

import numpy as np

import cylindtrack

WIDTH, HEIGHT = 2048, 480


def fake_detector(frame_index: int, image: np.ndarray) -> np.ndarray:
    """Stands in for YOLO & co.: boxmot's (N, 6) rows for this frame."""
    walker = 1900.0 + 6.0 * frame_index  # walks over the seam at x = 2048
    x1 = walker % WIDTH
    stander = 600.0
    return np.array([
        [x1, 150.0, x1 + 40.0, 250.0, 0.92, 0.0],
        [stander, 160.0, stander + 45.0, 270.0, 0.88, 0.0],
    ])


# tracker = boxmot.ByteTrack(...)                        # before
tracker = cylindtrack.BoxmotTracker(width=WIDTH, height=HEIGHT, fps=30)  # after

image = np.zeros((HEIGHT, WIDTH, 3), dtype=np.uint8)
ids_seen = set()
frames_tracked = 0
for frame_index in range(60):
    dets = fake_detector(frame_index, image)
    tracks = tracker.update(dets, image)  # (M, 8): x1, y1, x2, y2, id, conf, cls, det_ind
    ids_seen.update(int(i) for i in tracks[:, 4])
    frames_tracked += 1

if __name__ == "__main__":
    print(f"{frames_tracked} frames, ids {sorted(ids_seen)} (two people, one of them over the seam)")
