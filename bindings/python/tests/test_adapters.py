"""The boxmot- and supervision-style adapters give the Tracker's tracks in
their callers' formats; the example pipeline runs."""

from __future__ import annotations

import runpy
from pathlib import Path

import numpy as np
import pytest

import cylindtrack
from test_tracker import info, read_detections, track_with_cli

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "swap_in.py"


def boxmot_rows(rows):
    """x, y, w, h, score, depth -> boxmot's x1, y1, x2, y2, conf, cls (+ depth)."""
    out = np.column_stack([rows[:, 0], rows[:, 1], rows[:, 0] + rows[:, 2], rows[:, 1] + rows[:, 3],
                           rows[:, 4], np.zeros(len(rows)), rows[:, 5]])
    return out


@pytest.mark.parametrize("scenario", ["seam", "crowd"])
def test_the_boxmot_adapter_gives_the_track_commands_rows(sequences, tmp_path, scenario):
    seq = sequences[scenario]
    width, height = info(seq)
    # boxmot's interface has no ego yaw: the reference is told none either.
    text = track_with_cli(seq, "gated", tmp_path, ego=False)
    expected = np.array([[float(v) for v in line.split(",")] for line in text.splitlines()])
    tracker = cylindtrack.BoxmotTracker(width, height)
    detections = read_detections(seq)
    got = []
    for f in range(1, max(detections) + 1):
        rows = detections.get(f, np.empty((0, 6)))
        out = tracker.update(boxmot_rows(rows))
        # det_ind names the row each track took: its score is that row's.
        taken = out[:, 7].astype(int)
        assert (taken >= 0).all() and (taken < len(rows)).all()
        np.testing.assert_array_equal(out[:, 5], rows[taken, 4])
        got.extend([f, *r[[4, 0, 1]], *(r[2:4] - r[0:2]), r[5]] for r in out)
    got = np.array(got)
    assert got.shape == (len(expected), 7) and len(got) > 100
    np.testing.assert_array_equal(got[:, :2], expected[:, :2])
    # The file has two decimals (four for the score); the boxes went
    # through x2 = x + w and back.
    np.testing.assert_allclose(got[:, 2:6], expected[:, 2:6], atol=0.005 + 1e-6)
    np.testing.assert_allclose(got[:, 6], expected[:, 6], atol=0.00005 + 1e-9)


def test_the_boxmot_adapter_takes_its_size_from_the_image():
    tracker = cylindtrack.BoxmotTracker()
    with pytest.raises(ValueError, match="width/height"):
        tracker.update(np.zeros((0, 6)))
    img = np.zeros((480, 2048, 3), dtype=np.uint8)
    out = tracker.update(np.array([[100, 100, 140, 200, 0.9, 0]]), img)
    assert out.shape == (1, 8) and tracker.tracker.width == 2048
    assert tracker.update(np.zeros((0, 6)), img).shape == (0, 8)
    with pytest.raises(ValueError, match="invalid dets"):
        tracker.update(np.zeros((3, 4)), img)


def test_the_supervision_adapter_sets_tracker_ids():
    sv = pytest.importorskip("supervision")
    tracker = cylindtrack.SupervisionTracker(2048, 480)
    detections = sv.Detections(
        xyxy=np.array([[100.0, 100.0, 140.0, 200.0], [900.0, 100.0, 950.0, 220.0], [5.0, 5.0, 9.0, 9.0]]),
        confidence=np.array([0.9, 0.8, 0.05]),
        class_id=np.array([0, 0, 1]),
    )
    out = tracker.update_with_detections(detections)
    assert len(out) == 2, "the weak detection takes no track"
    assert list(out.tracker_id) == [1, 2]
    np.testing.assert_array_equal(out.xyxy, detections.xyxy[:2])
    again = tracker.update_with_detections(detections)
    assert list(again.tracker_id) == [1, 2]


def test_the_supervision_adapter_takes_empty_frames_and_missing_columns_and_resets():
    sv = pytest.importorskip("supervision")
    tracker = cylindtrack.SupervisionTracker(2048, 480)
    assert len(tracker.update_with_detections(sv.Detections.empty())) == 0
    bare = sv.Detections(xyxy=np.array([[100.0, 100.0, 140.0, 200.0]]))  # no confidence, no class
    # As in ByteTrack, only the first frame's tracks are confirmed at once:
    # after an empty first frame a new track shows from its second match.
    assert len(tracker.update_with_detections(bare)) == 0
    out = tracker.update_with_detections(bare)
    assert list(out.tracker_id) == [1] and out.class_id is None
    tracker.reset()
    assert tracker.tracker.last_frame is None
    assert list(tracker.update_with_detections(bare).tracker_id) == [1], "ids start again after reset"


def test_the_boxmot_adapter_resets_to_new_ids():
    tracker = cylindtrack.BoxmotTracker(2048, 480)
    row = np.array([[100.0, 100.0, 140.0, 200.0, 0.9, 0.0]])
    other = np.array([[900.0, 100.0, 940.0, 200.0, 0.9, 0.0]])
    assert tracker.update(row)[0, 4] == 1
    # A person first seen after the first frame shows from the next match.
    assert tracker.update(np.vstack([row, other]))[:, 4].tolist() == [1]
    assert tracker.update(np.vstack([row, other]))[:, 4].tolist() == [1, 2]
    tracker.reset()
    assert tracker.update(other)[:, 4].tolist() == [1]


def test_the_example_pipeline_runs():
    globals_after = runpy.run_path(str(EXAMPLE), run_name="__main__")
    assert globals_after["frames_tracked"] == 60
    assert globals_after["ids_seen"] == {1, 2}
