"""Bad input raises ValueError naming the field, in the tracker's own
words; a panic arrives as a RuntimeError; long steps let other threads run."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import cylindtrack


def tracker(**kw):
    return cylindtrack.Tracker(2048, 480, **kw)


GOOD = [100.0, 100.0, 40.0, 100.0, 0.9]


@pytest.mark.parametrize(
    "rows, message",
    [
        ([[100.0, 100.0, -4.0, 100.0, 0.9]], r"invalid detections\[0\]\.w: must be in"),
        ([GOOD, [100.0, 100.0, 40.0, -1.0, 0.9]], r"invalid detections\[1\]\.h: must be in"),
        ([[np.nan, 100.0, 40.0, 100.0, 0.9]], r"invalid detections\[0\]\.x: must be in"),
        ([[100.0, 100.0, 40.0, 100.0, 1.5]], r"invalid detections\[0\]\.score: must be in \[0, 1\]"),
        ([[100.0, 100.0, 40.0, 100.0, 0.9, -2.0]], r"invalid detections\[0\]\.depth: must be in"),
        ([[100.0, 100.0, 40.0, 100.0, 0.9, 3.0, 1.5]], r"invalid detections\[0\]\.class: must be a whole number"),
        ([[100.0, 100.0, 40.0, 100.0]], r"invalid detections: must have 5, 6 or 7 columns"),
        ([[1.0] * 8], r"invalid detections: must have 5, 6 or 7 columns"),
        ([1.0, 2.0, 3.0], r"invalid detections: must be a 2-D array"),
        ([["a", "b", "c", "d", "e"]], r"invalid detections: not an array of numbers"),
    ],
)
def test_bad_detections_name_the_field(rows, message):
    t = tracker()
    with pytest.raises(ValueError, match=message):
        t.step(rows)
    # Nothing was taken: the next good frame is frame 1.
    assert t.last_frame is None
    assert t.step(np.array([GOOD])).frame == 1


def test_the_messages_are_the_services():
    """The same refusal through the Rust tracker's own check, which the
    service's doors answer with: the binding adds no wording of its own."""
    t = tracker()
    with pytest.raises(ValueError) as caught:
        t.step([[100.0, 100.0, -4.0, 100.0, 0.9]])
    assert str(caught.value) == "invalid detections[0].w: must be in [0.001, 2048], got -4"


def test_shapes_without_rows_are_empty_only_when_they_have_no_rows():
    t = tracker()
    assert len(t.step([])) == 0
    assert len(t.step(np.empty((0, 5), dtype=np.int64))) == 0
    with pytest.raises(ValueError, match="invalid detections: must have 5, 6 or 7 columns"):
        t.step(np.zeros((5, 0), dtype=np.int64))
    with pytest.raises(ValueError, match="invalid detections: must be a 2-D array"):
        t.step(np.zeros((0, 5, 3), dtype=np.int64))


def test_evaluate_refuses_negative_counts_naming_them():
    gt = np.array([[1, 1, 10, 10, 20, 40, 1, 1, 1.0]])
    tracks = np.array([[1, 1, 10, 10, 20, 40]])
    with pytest.raises(ValueError, match="invalid length: must be >= 0"):
        cylindtrack.evaluate(gt, tracks, 100, 100, length=-1)
    with pytest.raises(ValueError, match="invalid bcic_delta: must be >= 0"):
        cylindtrack.evaluate(gt, tracks, 100, 100, bcic_delta=-1)


def test_frames_ego_yaw_and_poses_are_checked():
    t = tracker()
    t.step([GOOD], frame=5)
    with pytest.raises(ValueError, match="does not follow the last frame 5"):
        t.step([GOOD], frame=5)
    with pytest.raises(ValueError, match="invalid frame: must be a whole number in"):
        t.step([GOOD], frame=-1)
    with pytest.raises(ValueError, match="invalid frame: must be a whole number in"):
        t.step([GOOD], frame=2**63)
    with pytest.raises(ValueError, match="invalid frame: must be a whole number in"):
        t.step([GOOD], frame=6.5)
    with pytest.raises(ValueError, match="invalid ego_yaw"):
        t.step([GOOD], ego_yaw=float("inf"))
    with pytest.raises(ValueError, match="invalid pose"):
        t.step([GOOD], pose=(1.0, 2.0))
    with pytest.raises(ValueError, match="pose.x"):
        t.step([GOOD], pose=(float("nan"), 2.0, 0.0))
    assert t.step([GOOD]).frame == 6


def test_unknown_presets_settings_and_frames_are_refused():
    with pytest.raises(ValueError, match=r'unknown preset "fastest"; known: cylindtrack, bytetrack, deptr, gated'):
        tracker(preset="fastest")
    with pytest.raises(ValueError, match=r'unknown setting "lamda_z"; known: .*lambda_z'):
        tracker(lamda_z=0.3)
    with pytest.raises(ValueError, match="lambda_z must be in \\[0, 1\\]"):
        tracker(lambda_z=3.0)
    with pytest.raises(ValueError, match="overlap"):
        tracker(overlap="round")
    with pytest.raises(ValueError, match="fps"):
        cylindtrack.Tracker(2048, 480, fps=0.0)
    with pytest.raises(ValueError, match="width"):
        cylindtrack.Tracker(-5, 480)
    with pytest.raises(ValueError, match="mounting"):
        tracker(mounting=(float("nan"), 0.0, 0.0))


def test_a_panic_arrives_as_a_runtime_error():
    with pytest.raises(RuntimeError, match="internal error in cylindtrack"):
        cylindtrack._native._panic_for_test()
    # The interpreter goes on as before.
    assert tracker().step([GOOD]).frame == 1


def test_a_large_step_lets_other_threads_run():
    rng = np.random.default_rng(7)
    n = 2000
    rows = np.column_stack([
        rng.uniform(0, 2000, n), rng.uniform(0, 300, n), rng.uniform(10, 40, n),
        rng.uniform(20, 100, n), rng.uniform(0.6, 1.0, n),
    ])
    t = tracker(preset="bytetrack")
    ticks = []
    stop = threading.Event()

    def count():
        while not stop.is_set():
            ticks.append(time.perf_counter())
            time.sleep(0)

    during = []
    worker = threading.Thread(target=count)
    worker.start()
    try:
        for f in range(1, 6):
            begin = time.perf_counter()
            t.step(rows, frame=f)
            end = time.perf_counter()
            during.append(sum(1 for x in ticks if begin < x < end))
    finally:
        stop.set()
        worker.join()
    # With the interpreter held for the whole step, the other thread could
    # not have counted at all inside any step.
    assert sum(during) > 0, during
