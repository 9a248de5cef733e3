"""evaluate() against `cylindtrack eval --json` (itself held to TrackEval by
the service's parity test): files, arrays and trees give the same dict."""

from __future__ import annotations

import json

import numpy as np
import pytest

import cylindtrack
from conftest import run_cli
from test_tracker import info, track_with_cli


def eval_json(*args):
    return json.loads(run_cli("eval", "--json", *args))


@pytest.mark.parametrize("scenario", ["seam", "crowd"])
def test_files_and_arrays_evaluate_as_the_eval_command(sequences, tmp_path, scenario):
    seq = sequences[scenario]
    track_with_cli(seq, "gated", tmp_path)
    tracks = tmp_path / f"{seq.name}-gated.txt"
    gt = seq / "gt" / "gt.txt"
    width, height = info(seq)
    size = ["--width", str(width), "--height", str(height)]
    expected = eval_json("--gt", str(gt), "--tracks", str(tracks), *size)
    name = tracks.stem
    assert set(expected) == {name, "COMBINED"}
    assert cylindtrack.evaluate(gt, tracks, width, height) == expected
    # Arrays: named by the caller, the numbers the same.
    from_arrays = cylindtrack.evaluate(
        np.loadtxt(gt, delimiter=",", ndmin=2), np.loadtxt(tracks, delimiter=",", ndmin=2), width, height,
        name=name,
    )
    assert from_arrays == expected
    swept = eval_json("--gt", str(gt), "--tracks", str(tracks), *size, "--bcic-sweep", "--wrap-aware",
                      "--bcic-delta", "30")
    assert cylindtrack.evaluate(str(gt), str(tracks), width, height, bcic_sweep=True, wrap_aware=True,
                                bcic_delta=30) == swept
    assert expected[name]["HOTA"] > 0 and "BCIC" in expected[name]


def test_a_tree_evaluates_as_the_eval_command(sequences, tmp_path):
    root = next(iter(sequences.values())).parent
    out = tmp_path / "tracks"
    run_cli("track", "--detections", str(root), "--out", str(out))
    expected = eval_json("--gt", str(root), "--tracks", str(out))
    assert len(expected) == len(sequences) + 1
    assert cylindtrack.evaluate(root, out) == expected
    with pytest.raises(ValueError, match="seqinfo.ini"):
        cylindtrack.evaluate(root, out, 2048, 480)


def test_bad_rows_are_refused_naming_the_array_and_row():
    gt = np.array([[1, 1, 10, 10, 20, 40, 1, 1, 1.0], [1, 2, 10, 10, -20, 40, 1, 1, 1.0]])
    tracks = np.array([[1, 1, 10, 10, 20, 40]])
    with pytest.raises(ValueError, match="gt:2: negative box size"):
        cylindtrack.evaluate(gt, tracks, 100, 100)
    with pytest.raises(ValueError, match="tracks:1: tracker rows have 6 to 11"):
        cylindtrack.evaluate(gt[:1], tracks[:, :5], 100, 100)
    with pytest.raises(ValueError, match="frame 1 has id 1 twice"):
        cylindtrack.evaluate(gt[:1], np.vstack([tracks, tracks]), 100, 100)
    with pytest.raises(ValueError, match="width/height"):
        cylindtrack.evaluate(gt[:1], tracks)
    with pytest.raises(ValueError, match="preproc"):
        cylindtrack.evaluate(gt[:1], tracks, 100, 100, preproc="mot99")
