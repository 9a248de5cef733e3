#!/usr/bin/env python3
"""Time ``cylindtrack eval`` against TrackEval on one large sequence.

The benchmark's workload: one sequence of 1000 frames with 50 objects in every frame.
Ground truth is 50 targets moving at constant velocity; the tracker output is the
ground truth with box noise, 5 % misses, two false positives a frame and an identity
switch every few frames, so that every metric has matching work to do.

Both tools read the same MOTChallenge tree from disk and compute everything they
report (ours: HOTA, CLEAR, Identity and BCIC; TrackEval: HOTA, CLEAR, Identity).
Ours is timed as a whole process (``cylindtrack eval --json``, pinned to one core,
best of ``--repeats``); TrackEval as ``Evaluator.evaluate`` inside one Python process
(file reading included, interpreter start and imports excluded), best of
``--repeats``. The headline numbers are checked to agree before any time is printed.

Usage (after ``cargo build --release`` and ``tools/setup_eval_venv.sh``):

    .venv-eval/bin/python tools/eval_benchmark.py [--bin target/release/cylindtrack]
        [--frames 1000] [--objects 50] [--repeats 5]

Prints one JSON object with both timings and their ratio.
"""

import argparse
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import trackeval_parity  # noqa: E402


def make_tree(root, frames, objects, seed=1):
    rng = random.Random(seed)
    width, height = 3840, 1920
    targets = []
    for k in range(objects):
        h = rng.uniform(60, 200)
        targets.append(
            {
                "id": k + 1,
                "x": rng.uniform(0, width),
                "y": rng.uniform(0, height - h),
                "w": h * rng.uniform(0.35, 0.55),
                "h": h,
                "vx": rng.uniform(-4, 4),
                "vy": rng.uniform(-1, 1),
            }
        )
    label = [100 + k for k in range(objects)]
    gt_lines, tr_lines = [], []
    for f in range(1, frames + 1):
        if rng.random() < 0.3:
            a, b = rng.randrange(objects), rng.randrange(objects)
            label[a], label[b] = label[b], label[a]
        for k, t in enumerate(targets):
            t["x"] = (t["x"] + t["vx"]) % width
            t["y"] = min(max(t["y"] + t["vy"], 0), height - t["h"])
            x = t["x"] - t["w"] / 2
            gt_lines.append(f"{f},{t['id']},{x:.2f},{t['y']:.2f},{t['w']:.2f},{t['h']:.2f},1,1,1\n")
            if rng.random() < 0.05:
                continue
            tr_lines.append(
                f"{f},{label[k]},{x + rng.gauss(0, 3):.2f},{t['y'] + rng.gauss(0, 3):.2f},"
                f"{t['w'] + rng.gauss(0, 2):.2f},{t['h'] + rng.gauss(0, 2):.2f},0.9,-1,-1,-1\n"
            )
        for j in range(2):
            tr_lines.append(
                f"{f},{9000 + j},{rng.uniform(0, width - 80):.2f},{rng.uniform(0, height - 160):.2f},"
                f"80.00,160.00,0.4,-1,-1,-1\n"
            )
    seq = os.path.join(root, "gt", "bench")
    os.makedirs(os.path.join(seq, "gt"))
    with open(os.path.join(seq, "gt", "gt.txt"), "w") as fp:
        fp.writelines(gt_lines)
    with open(os.path.join(seq, "seqinfo.ini"), "w") as fp:
        fp.write(
            f"[Sequence]\nname=bench\nimDir=img1\nframeRate=30\nseqLength={frames}\n"
            f"imWidth={width}\nimHeight={height}\nimExt=.jpg\n"
        )
    tracks = os.path.join(root, "trackers", "bench-tracker")
    os.makedirs(tracks)
    with open(os.path.join(tracks, "bench.txt"), "w") as fp:
        fp.writelines(tr_lines)
    return os.path.join(root, "gt"), tracks, len(gt_lines), len(tr_lines)


def time_ours(binary, gt, tracks, repeats):
    """Best whole-process time, the metric computation's own time in that
    run (``--timings``), and the report."""
    cmd = [binary, "eval", "--gt", gt, "--tracks", tracks, "--json", "--timings"]
    if shutil.which("taskset"):
        cmd = ["taskset", "-c", "0"] + cmd
    best, out, metrics = float("inf"), None, None
    for _ in range(repeats):
        start = time.perf_counter()
        done = subprocess.run(cmd, check=True, capture_output=True, text=True)
        took = time.perf_counter() - start
        if took < best:
            best, out = took, done.stdout
            metrics = json.loads(done.stderr.strip().splitlines()[-1])["metrics_seconds"]
    return best, metrics, json.loads(out)


def time_trackeval_process(gt, tracks, repeats):
    """TrackEval as a whole process: interpreter, imports, reading, metrics."""
    here = os.path.dirname(os.path.abspath(__file__))
    code = (f"import sys; sys.path.insert(0, {here!r}); import trackeval_parity; "
            f"trackeval_parity.evaluate({gt!r}, {tracks!r}, None)")
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
        best = min(best, time.perf_counter() - start)
    return best


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bin", default=os.path.join(here, "..", "target", "release", "cylindtrack"))
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--objects", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as root:
        gt, tracks, n_gt, n_tr = make_tree(root, args.frames, args.objects)
        ours_s, ours_metrics_s, ours = time_ours(args.bin, gt, tracks, args.repeats)
        trackeval_process_s = time_trackeval_process(gt, tracks, max(1, min(args.repeats, 3)))
        ref_s, ref = float("inf"), None
        for _ in range(max(1, min(args.repeats, 3))):
            ref = trackeval_parity.evaluate(gt, tracks, None)
            ref_s = min(ref_s, ref["seconds"])
        theirs = ref["sequences"]["bench"]
        mean = lambda a: 100.0 * sum(a) / len(a)  # noqa: E731
        checks = {
            "HOTA": (ours["bench"]["HOTA"], mean(theirs["HOTA"]["HOTA"])),
            "MOTA": (ours["bench"]["MOTA"], 100.0 * theirs["CLEAR"]["MOTA"]),
            "IDF1": (ours["bench"]["IDF1"], 100.0 * theirs["Identity"]["IDF1"]),
            "IDSW": (ours["bench"]["IDSW"], theirs["CLEAR"]["IDSW"]),
        }
        for name, (a, b) in checks.items():
            if abs(a - b) > 1e-4:
                raise SystemExit(f"{name} differs: ours {a}, TrackEval {b}")
        print(
            json.dumps(
                {
                    "frames": args.frames,
                    "objects": args.objects,
                    "gt_rows": n_gt,
                    "tracker_rows": n_tr,
                    "cylindtrack_eval_seconds": round(ours_s, 4),
                    "cylindtrack_metrics_seconds": round(ours_metrics_s, 4),
                    "process_over_metrics": round(ours_s / ours_metrics_s, 2),
                    "trackeval_process_seconds": round(trackeval_process_s, 4),
                    "trackeval_evaluate_seconds": round(ref_s, 4),
                    "trackeval_over_cylindtrack": round(ref_s / ours_s, 1),
                    "headline": {k: v[0] for k, v in checks.items()},
                }
            )
        )


if __name__ == "__main__":
    main()
