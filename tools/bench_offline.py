#!/usr/bin/env python3
"""Time ``cylindtrack track`` as a whole process against its tracker's own steps.

For each scene size N (the synthetic benchmark scene, ``cylindtrack bench scene``,
1000 frames on a 3840x1920 panorama): the whole ``track`` process (reading the
detections, every step, writing the tracks; best of ``--repeats`` runs), the
tracker's steps alone on the same scene (``cylindtrack bench speed``, best of
three passes in one process), and the official ByteTrack (``tools/bytetrack_parity.py``,
the PyPI package patched to the official semantics) as a whole process on the same
file. The goal: ``track`` within 1.5x of its steps.

Each timed ``track`` run writes a new output (the previous one is deleted
first, untimed): replacing an existing file makes the file system delete the
old one inside ``track``'s rename, about 1 ms for a 1 MB file on ext4 here,
which is the old file's cost rather than this run's. Runs over the previous
output are timed too and reported beside them.

The machine's speed drifts (a shared VM): the process and the steps are timed in
``--rounds`` alternating rounds and each keeps its best. Three floors are timed the
same way, for reading the figures: a process that does nothing (``/bin/true``),
``cylindtrack --version`` (loading the binary, no work) and ``track`` on a file of
one row (everything but the rows' own work). A process takes at least that last
floor plus one pass of the steps, so the 1.5x goal needs the floor under half the
steps (``one_row_over_steps`` under 0.5). The steps' first pass in a fresh process
(``bench speed --repeats 1``, best over the rounds) is reported beside their best
warm pass, because the process runs one pass: a single first pass here took from
the warm time to more than twice it, with the same page faults. The fastest track
process's ``--timings`` split its time: reading the file, the tracker's steps,
finishing the output, and the whole inside ``main``.

With ``--baseline OLD``, an earlier build's ``track`` runs alternate with this
one's on the same scene, and the medians of both are reported: the figures for
a before-and-after comparison in one session.

Usage (after ``make build`` and ``tools/setup_venv.sh``):

    .venv/bin/python tools/bench_offline.py [--objects 20,100,500] [--repeats 5]

Prints one JSON object per scene size.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def best_process_seconds(cmd, repeats, remove=None):
    return best_process(cmd, repeats, remove)[0]


def best_process(cmd, repeats, remove=None):
    """The fastest of ``repeats`` runs: its seconds and its stderr. With
    ``remove``, that file is deleted (untimed) before each run."""
    best, stderr = float("inf"), b""
    for _ in range(repeats):
        if remove is not None and os.path.exists(remove):
            os.remove(remove)
        start = time.perf_counter()
        run = subprocess.run(cmd, check=True, capture_output=True)
        took = time.perf_counter() - start
        if took < best:
            best, stderr = took, run.stderr
    return best, stderr


def timings_in(stderr):
    """The JSON line ``track --timings`` prints, or None (a binary without
    the option)."""
    line = next((l for l in stderr.decode().splitlines() if l.startswith("{")), None)
    return None if line is None else json.loads(line)


def timings_of(stderr):
    """The JSON line ``track --timings`` prints, which must be there."""
    parts = timings_in(stderr)
    if parts is None:
        raise SystemExit(f"no --timings line in {stderr!r}")
    return parts


def alternated_medians(cmds, out, runs):
    """``runs`` rounds of each command in turn, each writing a new ``out``:
    per command, the median whole process and the median ``--timings``
    steps, in seconds (a binary without ``--timings`` gives no steps)."""
    took = {name: [] for name in cmds}
    steps = {name: [] for name in cmds}
    for _ in range(runs):
        for name, cmd in cmds.items():
            seconds, stderr = best_process(cmd, 1, remove=out)
            took[name].append(seconds)
            parts = timings_in(stderr)
            if parts is not None:
                steps[name].append(parts["tracking_seconds"])
    return {name: {"process_seconds": round(statistics.median(took[name]), 4),
                   "steps_seconds": round(statistics.median(steps[name]), 4) if steps[name] else None}
            for name in cmds}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--bin", default=os.path.join(HERE, "..", "target", "release", "cylindtrack"))
    p.add_argument("--objects", default="20,100,500")
    p.add_argument("--frames", type=int, default=1000)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds of process and steps")
    p.add_argument("--no-bytetrack", action="store_true", help="skip the official ByteTrack process")
    p.add_argument("--preset", default="cylindtrack", help="the preset both `track` and `bench speed` run")
    p.add_argument("--baseline", help="an earlier cylindtrack binary: its track runs alternate with --bin's "
                   "(--ab-runs each, a new output every run) and both medians are reported")
    p.add_argument("--ab-runs", type=int, default=50)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as work:
        for n in [int(x) for x in args.objects.split(",")]:
            scene = os.path.join(work, f"scene{n}.txt")
            out = os.path.join(work, f"tracks{n}.txt")
            subprocess.run([args.bin, "bench", "scene", "--objects", str(n), "--frames", str(args.frames), "--out", scene],
                           check=True, capture_output=True)
            def track_of(detections):
                return [args.bin, "track", "--preset", args.preset, "--detections", detections, "--width", "3840",
                        "--height", "1920", "--out", out, "--timings"]

            def steps_of(repeats):
                """`bench speed`'s answer and its steps over the scene, seconds."""
                speed = json.loads(subprocess.run(
                    [args.bin, "bench", "speed", "--preset", args.preset, "--objects", str(n), "--frames",
                     str(args.frames), "--repeats", str(repeats)], check=True, capture_output=True, text=True).stdout)
                return speed, speed["us_per_frame"] * args.frames / 1e6

            track_cmd = track_of(scene)
            one_row = os.path.join(work, "one_row.txt")
            with open(scene) as full, open(one_row, "w") as first:
                first.write(full.readline())
            one_row_cmd = track_of(one_row)
            track_s = steps_s = replacing_s = one_row_s = first_pass_s = float("inf")
            for _ in range(args.rounds):
                took, stderr = best_process(track_cmd, args.repeats, remove=out)
                if took < track_s:
                    track_s, parts = took, timings_of(stderr)
                replacing_s = min(replacing_s, best_process_seconds(track_cmd, args.repeats))
                speed, warm_s = steps_of(3)
                steps_s = min(steps_s, warm_s)
                first_pass_s = min(first_pass_s, steps_of(1)[1])
                one_row_s = min(one_row_s, best_process_seconds(one_row_cmd, args.repeats, remove=out))
            empty_s = best_process_seconds(["/bin/true"], 3 * args.repeats)
            start_s = best_process_seconds([args.bin, "--version"], 3 * args.repeats)
            row = {
                "preset": args.preset,
                "objects": n,
                "detections_per_frame": speed["detections_per_frame"],
                "track_process_seconds": round(track_s, 4),
                # The same run over the previous run's output: the file
                # system deletes the old file inside the replacing rename.
                "track_replacing_process_seconds": round(replacing_s, 4),
                "tracker_steps_seconds": round(steps_s, 4),
                "process_over_steps": round(track_s / steps_s, 2),
                "tracker_first_pass_seconds": round(first_pass_s, 4),
                "process_over_first_pass": round(track_s / first_pass_s, 2),
                "one_row_process_seconds": round(one_row_s, 4),
                "one_row_over_steps": round(one_row_s / steps_s, 2),
                "empty_process_seconds": round(empty_s, 4),
                "version_process_seconds": round(start_s, 4),
                # Where the fastest track process's time went (--timings); the
                # rest of track_process_seconds is before main and after it.
                "track_parts_seconds": {k.removesuffix("_seconds"): round(v, 4) for k, v in parts.items()},
            }
            if args.baseline:
                row["alternated_medians"] = alternated_medians(
                    {"baseline": [args.baseline] + track_cmd[1:], "bin": track_cmd}, out, args.ab_runs)
            if not args.no_bytetrack:
                ref_out = os.path.join(work, f"ref{n}.txt")
                row["bytetrack_process_seconds"] = round(best_process_seconds(
                    [sys.executable, os.path.join(HERE, "bytetrack_parity.py"), "--detections", scene, "--out", ref_out],
                    1), 3)
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
