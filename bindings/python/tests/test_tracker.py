"""The Tracker against `cylindtrack track`: the same rows, byte for byte, on
simulated sequences; the state round trip; the map frame."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

import cylindtrack
from conftest import run_cli


def read_detections(seq):
    """det.txt read with numpy, independently of the Rust reader: frame ->
    (N, 6) rows x, y, w, h, score, depth."""
    rows = np.loadtxt(seq / "det" / "det.txt", delimiter=",", ndmin=2)
    frames = {}
    for frame in np.unique(rows[:, 0]).astype(int):
        r = rows[rows[:, 0] == frame]
        depth = r[:, 10] if r.shape[1] == 11 else np.full(len(r), np.nan)
        frames[frame] = np.column_stack([r[:, 2:7], depth])
    return frames


def read_ego(seq):
    path = seq / "ego.txt"
    if not path.exists():
        return {}
    rows = np.loadtxt(path, delimiter=",", ndmin=2)
    return {int(f): float(y) for f, y in rows}


def info(seq):
    values = dict(
        line.split("=", 1) for line in (seq / "seqinfo.ini").read_text().splitlines() if "=" in line
    )
    return float(values["imWidth"]), float(values["imHeight"])


def track_in_python(seq, preset, dtype=np.float64, **settings):
    width, height = info(seq)
    detections = read_detections(seq)
    ego = read_ego(seq)
    tracker = cylindtrack.Tracker(width, height, fps=30.0, preset=preset, **settings)
    text = []
    frames = []
    for f in range(1, max(detections) + 1):
        dets = detections.get(f, np.empty((0, 6))).astype(dtype)
        frame = tracker.step(dets, ego_yaw=ego.get(f), frame=f)
        text.append(frame.to_mot())
        frames.append(frame)
    return "".join(text), frames


def track_with_cli(seq, preset, tmp_path, *extra, ego=True):
    out = tmp_path / f"{seq.name}-{preset}.txt"
    width, height = info(seq)
    args = ["track", "--detections", str(seq / "det" / "det.txt"), "--out", str(out)]
    args += ["--width", str(width), "--height", str(height), "--preset", preset]
    if ego and (seq / "ego.txt").exists():
        args += ["--ego", str(seq / "ego.txt")]
    run_cli(*args, *extra)
    return out.read_text()


@pytest.mark.parametrize("preset", ["gated", "bytetrack", "cylindtrack"])
@pytest.mark.parametrize("scenario", ["seam", "crowd", "turning"])
def test_rows_are_byte_identical_to_the_track_command(sequences, tmp_path, scenario, preset):
    seq = sequences[scenario]
    expected = track_with_cli(seq, preset, tmp_path)
    ours, frames = track_in_python(seq, preset)
    assert expected.count("\n") > 100, "the sequence has tracks to compare"
    assert ours == expected
    # The arrays themselves, read against the file with numpy: the same
    # ids and boxes to the file's two decimals.
    rows = np.loadtxt(tmp_path / f"{seq.name}-{preset}.txt", delimiter=",", ndmin=2)
    got = np.concatenate(
        [np.column_stack([np.full(len(f), f.frame), f.ids, f.boxes]) for f in frames if len(f)]
    )
    assert got.shape == (len(rows), 6)
    np.testing.assert_array_equal(got[:, :2], rows[:, :2])
    np.testing.assert_allclose(got[:, 2:], rows[:, 2:6], atol=0.005 + 1e-9)


def test_float32_detections_track_as_their_float64_values(sequences, tmp_path):
    seq = sequences["seam"]
    as32, _ = track_in_python(seq, "gated", dtype=np.float32)
    # The reference: the same float32 values widened, through the CLI.
    widened = tmp_path / "det32.txt"
    rows = np.loadtxt(seq / "det" / "det.txt", delimiter=",", ndmin=2)
    rows[:, 2:7] = rows[:, 2:7].astype(np.float32).astype(np.float64)
    rows[:, 10] = rows[:, 10].astype(np.float32).astype(np.float64)
    with widened.open("w") as f:
        for r in rows:
            f.write(",".join(repr(float(v)) for v in r) + "\n")
    width, height = info(seq)
    out = tmp_path / "out32.txt"
    run_cli("track", "--detections", str(widened), "--out", str(out), "--width", str(width),
            "--height", str(height), "--ego", str(seq / "ego.txt"))
    assert as32 == out.read_text()


def test_settings_are_the_commands_set_overrides(sequences, tmp_path):
    seq = sequences["crowd"]
    expected = track_with_cli(seq, "cylindtrack", tmp_path, "--set", "lambda_z=0.35", "--set", "overlap=sph",
                              "--set", "recovery_gate=2.5")
    ours, _ = track_in_python(seq, "cylindtrack", lambda_z=0.35, overlap="sph", recovery_gate=2.5)
    assert ours == expected
    plain, _ = track_in_python(seq, "cylindtrack")
    assert plain != ours, "the settings change the tracks"


def run_through(tracker, frames, start, stop):
    return [tracker.step(frames.get(f, np.empty((0, 6))), frame=f).to_mot() for f in range(start, stop)]


@pytest.mark.parametrize("how", ["state_dict", "pickle", "deepcopy"])
def test_a_restored_tracker_continues_exactly_like_an_uninterrupted_one(sequences, how):
    seq = sequences["seam"]
    width, height = info(seq)
    frames = read_detections(seq)
    last = max(frames) + 1
    whole = cylindtrack.Tracker(width, height)
    uninterrupted = run_through(whole, frames, 1, last)

    first = cylindtrack.Tracker(width, height)
    before = run_through(first, frames, 1, 70)
    if how == "state_dict":
        state = first.state_dict()
        assert state["format"] == 1 and "tracker" in state
        second = cylindtrack.Tracker.from_state_dict(state)
    elif how == "pickle":
        second = pickle.loads(pickle.dumps(first))
    else:
        second = copy.deepcopy(first)
    assert second.last_frame == 69
    after = run_through(second, frames, 70, last)
    assert before + after == uninterrupted
    # The copy is independent: the original goes on by itself too.
    assert run_through(first, frames, 70, last) == after


def all_arrays(frame):
    """Every array a Frame offers, for exact comparison."""
    out = {name: getattr(frame, name) for name in (
        "ids", "boxes", "scores", "classes", "theta", "depth", "depth_velocity", "states", "ages", "hits",
        "detection_index", "removed")}
    out["map"] = frame.map
    return out


def assert_same_frames(a, b):
    assert len(a) == len(b)
    for fa, fb in zip(a, b):
        assert fa.frame == fb.frame
        for (name, x), y in zip(all_arrays(fa).items(), all_arrays(fb).values()):
            if x is None or y is None:
                assert x is None and y is None, name
            else:
                np.testing.assert_array_equal(x, y, err_msg=f"frame {fa.frame}: {name}")


def robot_walk(frames, start, stop):
    """Poses of a robot turning and driving, with the seam walker's
    detections: what the camera and the map part of the state carry."""
    out = []
    for f in range(start, stop):
        dets = frames.get(f, np.empty((0, 6)))
        pose = (0.05 * f, -0.02 * f, 0.3 + 0.01 * f)
        out.append((dets, pose, f))
    return out


def test_a_restored_tracker_with_poses_and_a_mounting_continues_exactly(sequences):
    seq = sequences["seam"]
    width, height = info(seq)
    frames = read_detections(seq)
    last = max(frames) + 1
    make = lambda: cylindtrack.Tracker(width, height, mounting=(0.4, 0.2, -0.1))  # noqa: E731
    whole = make()
    uninterrupted = [whole.step(d, pose=p, frame=f) for d, p, f in robot_walk(frames, 1, last)]
    first = make()
    before = [first.step(d, pose=p, frame=f) for d, p, f in robot_walk(frames, 1, 70)]
    state = first.state_dict()
    assert state["camera"] is not None and state["mounting"] is not None
    second = cylindtrack.Tracker.from_state_dict(pickle.loads(pickle.dumps(state)))
    after = [second.step(d, pose=p, frame=f) for d, p, f in robot_walk(frames, 70, last)]
    assert sum(len(f) for f in after) > 0 and after[0].map is not None
    assert_same_frames(before + after, uninterrupted)


def test_the_turn_between_two_poses_is_the_ego_yaw(sequences):
    """Without ego_yaw, consecutive poses' yaw change is the camera's turn
    (the service's rule): the same tracks as a run told that turn."""
    seq = sequences["turning"]
    width, height = info(seq)
    frames = read_detections(seq)
    by_pose = cylindtrack.Tracker(width, height, preset="cylindtrack")
    told = cylindtrack.Tracker(width, height, preset="cylindtrack")
    yaw = 0.0
    turned = 0
    for f in range(1, max(frames) + 1):
        dets = frames.get(f, np.empty((0, 6)))
        step = 0.004 * np.sin(f / 9.0)
        previous, yaw = yaw, yaw + step
        a = by_pose.step(dets, pose=(1.0, 2.0, yaw), frame=f)
        b = told.step(dets, ego_yaw=None if f == 1 else -(yaw - previous), frame=f)
        turned += abs(step) > 1e-4
        assert a.to_mot() == b.to_mot(), f"frame {f}"
    assert turned > 50
    # A constant pose is no turn: the poses do change the tracks here.
    still = cylindtrack.Tracker(width, height, preset="cylindtrack")
    plain = "".join(still.step(frames.get(f, np.empty((0, 6))), frame=f).to_mot() for f in range(1, max(frames) + 1))
    assert plain != "".join(
        cylindtrack.Tracker(width, height, preset="cylindtrack").step(frames.get(f, np.empty((0, 6))), frame=f,
                                                                      ego_yaw=0.01).to_mot()
        for f in range(1, max(frames) + 1)
    )


def test_poses_and_mountings_take_sequences_and_dicts_and_refuse_unknown_keys():
    det = np.array([[1004.0, 190.0, 40.0, 100.0, 0.95, 4.0]])
    for pose in ((10.0, 5.0, 0.5), [10.0, 5.0, 0.5], np.array([10.0, 5.0, 0.5]), {"x": 10.0, "y": 5.0, "yaw": 0.5}):
        t = cylindtrack.Tracker(2048, 480, preset="cylindtrack")
        assert t.step(det, pose=pose).map is not None, pose
    with pytest.raises(ValueError, match=r'invalid pose: unknown key "yaw_rad"'):
        cylindtrack.Tracker(2048, 480).step(det, pose={"x": 1.0, "y": 2.0, "yaw_rad": 0.1})
    with pytest.raises(ValueError, match=r'invalid pose: has no "yaw"'):
        cylindtrack.Tracker(2048, 480).step(det, pose={"x": 1.0, "y": 2.0})
    with pytest.raises(ValueError, match=r'invalid mounting: unknown key "yaw_rad"'):
        cylindtrack.Tracker(2048, 480, mounting={"yaw_rad": 1.57})
    with pytest.raises(ValueError, match=r"invalid mounting.x: must be a number"):
        cylindtrack.Tracker(2048, 480, mounting=(0.0, "left", 0.0))
    # A dict mounting may leave keys out: the same as the tuple with zeros.
    a = cylindtrack.Tracker(2048, 480, mounting={"yaw": 0.3}).step(det, pose=(0.0, 0.0, 0.0)).map
    b = cylindtrack.Tracker(2048, 480, mounting=(0.3, 0.0, 0.0)).step(det, pose=(0.0, 0.0, 0.0)).map
    np.testing.assert_array_equal(a, b)


def test_a_damaged_state_is_refused_naming_what_is_wrong():
    tracker = cylindtrack.Tracker(2048, 480)
    tracker.step(np.array([[100.0, 100.0, 40.0, 100.0, 0.9]]))
    state = tracker.state_dict()
    state["tracker"]["fps"] = -3.0
    with pytest.raises(ValueError, match="fps"):
        cylindtrack.Tracker.from_state_dict(state)
    with pytest.raises(ValueError, match="state.format"):
        cylindtrack.Tracker.from_state_dict({"tracker": {}})


def test_poses_place_tracks_on_the_map_and_turn_the_tracker():
    # A robot at (10, 5) facing +y (yaw pi/2), camera facing forward: a
    # person dead ahead in the image (theta = 0) at 4 m is at (10, 9).
    width, height = 2048.0, 480.0
    tracker = cylindtrack.Tracker(width, height, preset="cylindtrack")
    x_centre = width / 2.0
    det = np.array([[x_centre - 20.0, 190.0, 40.0, 100.0, 0.95, 4.0]])
    frame = None
    for f in range(1, 6):
        frame = tracker.step(det, pose=(10.0, 5.0, np.pi / 2), frame=f)
    assert frame.map is not None and frame.map.shape == (1, 4)
    np.testing.assert_allclose(frame.map[0, :2], [10.0, 9.0], atol=0.05)
    assert tracker.step(det, frame=6).map is None, "no pose, no map"
    # The same with a dict pose and a mounting turned a quarter left: the
    # person ahead of the camera is then to the robot's left, at (6, 5).
    turned = cylindtrack.Tracker(width, height, preset="cylindtrack", mounting={"yaw": np.pi / 2})
    for f in range(1, 6):
        frame = turned.step(det, pose={"x": 10.0, "y": 5.0, "yaw": np.pi / 2}, frame=f)
    np.testing.assert_allclose(frame.map[0, :2], [6.0, 5.0], atol=0.05)


def test_the_frame_arrays_agree_with_each_other():
    tracker = cylindtrack.Tracker(2048, 480, preset="cylindtrack")
    det = np.array([
        [100.0, 100.0, 40.0, 100.0, 0.9, 3.0, 2.0],
        [900.0, 120.0, 50.0, 110.0, 0.8, np.nan, np.nan],
    ])
    frame = tracker.step(det)
    assert len(frame) == 2 and frame.frame == 1
    assert frame.ids.dtype == np.int64 and list(frame.ids) == [1, 2]
    assert frame.boxes.shape == (2, 4) and frame.states.shape == (2, len(cylindtrack.STATE_COLUMNS))
    assert list(cylindtrack.STATE_COLUMNS) == [
        "theta", "y_center", "aspect", "height", "theta_velocity", "y_center_velocity", "aspect_velocity",
        "height_velocity"]
    boxes = frame.boxes
    np.testing.assert_allclose(frame.states[:, 0], frame.theta)
    # The box is the state's: centre row, aspect w / h, height; the first
    # frame's velocities are zero; theta is the box centre's longitude.
    np.testing.assert_allclose(frame.states[:, 1], boxes[:, 1] + boxes[:, 3] / 2)
    np.testing.assert_allclose(frame.states[:, 2], boxes[:, 2] / boxes[:, 3])
    np.testing.assert_allclose(frame.states[:, 3], boxes[:, 3])
    np.testing.assert_array_equal(frame.states[:, 4:], 0.0)
    centre = boxes[:, 0] + boxes[:, 2] / 2
    np.testing.assert_allclose(frame.theta, (centre / 2048 - 0.5) * 2 * np.pi, atol=1e-12)
    assert list(frame.classes) == [2, -1]
    assert frame.depth[0] == pytest.approx(3.0) and np.isnan(frame.depth[1])
    assert list(frame.detection_index) == [0, 1]
    assert frame.removed.shape == (0,)
    assert tracker.step(None).frame == 2
    assert 0.0 < frame.step_seconds < 10.0


def test_presets_and_settings_describe_what_the_tracker_takes():
    presets = cylindtrack.presets()
    assert set(presets) == {"cylindtrack", "bytetrack", "deptr", "gated"}
    catalogue = cylindtrack.settings()
    assert set(catalogue) == set(presets["gated"])
    for name, entry in catalogue.items():
        if entry["kind"] == "number":
            low, high = entry["low"], entry["high"]
            ok = high if not entry["low_open"] else (low + high) / 2
            # tau_low <= tau_high is the one rule across settings.
            cross = {"tau_high": 1.0} if name == "tau_low" else {}
            cylindtrack.Tracker(2048, 480, preset="cylindtrack", **{name: ok}, **cross)
            with pytest.raises(ValueError, match=name):
                cylindtrack.Tracker(2048, 480, preset="cylindtrack", **{name: high * 2 + 1}, **cross)
        elif entry["kind"] == "choice":
            for word in entry["choices"]:
                cylindtrack.Tracker(2048, 480, **{name: word})
    tracker = cylindtrack.Tracker(2048, 480, preset="bytetrack", track_buffer=60)
    assert tracker.settings["track_buffer"] == 60
    assert tracker.settings["overlap"] == presets["bytetrack"]["overlap"]
