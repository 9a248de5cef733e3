#!/usr/bin/env python3
"""Per-frame speed of ByteTrack implementations on the cylindtrack benchmark scene.

For each N (objects) the scene is written once with `cylindtrack bench scene`, then,
one tracker at a time, each in its own single-threaded process:

  cylindtrack   `cylindtrack bench speed --preset cylindtrack` (Rust, Tracker::step)
  cyl-bytetrack `cylindtrack bench speed --preset bytetrack`
  supervision   supervision==0.25.1 sv.ByteTrack.update_with_detections (numpy/scipy)
  trackforge    trackforge BYTETRACK.update (Rust core, Python bindings)
  bytetrack-ref bytetracker==0.3.2 patched to official ByteTrack (tools/bytetrack_parity.py)

Only the tracker update calls are timed (input objects are built beforehand); each
measurement is the best of --repeats passes over all frames, like `bench speed`.
All trackers use ByteTrack's settings: track_thresh 0.5, match_thresh 0.8,
track_buffer 30, det_thresh 0.6, 30 fps.

    bench_trackers.py [--objects 20,100,500,1000] [--frames 1000] [--json out.json]
"""

from __future__ import annotations

import os

import single_threaded  # noqa: F401  (before numpy & co.: one thread each)

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TOOLS = Path(__file__).resolve().parent

RUST_TRACKERS = {"cylindtrack": "cylindtrack", "cyl-bytetrack": "bytetrack"}
PY_TRACKERS = ("supervision", "trackforge", "bytetrack-ref")
ALL_TRACKERS = ("cylindtrack", "cyl-bytetrack", "supervision", "trackforge", "bytetrack-ref")
BASELINE = "cylindtrack"


# --------------------------------------------------------------------------- #
# worker side: one Python tracker on one scene
# --------------------------------------------------------------------------- #

def _read_frames(det_path: Path, frames: int):
    import numpy as np

    rows = {}
    with open(det_path) as f:
        for line in f:
            c = line.strip().split(",")
            if len(c) < 7:
                continue
            rows.setdefault(int(float(c[0])), []).append([float(v) for v in c[2:7]])
    last = max([frames, *rows.keys()])
    out = []
    for fr in range(1, last + 1):
        a = np.array(rows.get(fr, []), dtype=np.float64).reshape(-1, 5)
        out.append(a)  # columns x, y, w, h, score
    return out


def _make_supervision(frames):
    import numpy as np
    import supervision as sv

    try:
        import cv2

        cv2.setNumThreads(1)
    except Exception:  # noqa: BLE001 - cv2 only matters for thread settings
        pass
    inputs = []
    for a in frames:
        if len(a) == 0:
            inputs.append(sv.Detections.empty())
            continue
        xyxy = np.stack([a[:, 0], a[:, 1], a[:, 0] + a[:, 2], a[:, 1] + a[:, 3]], axis=1).astype(np.float32)
        inputs.append(sv.Detections(xyxy=xyxy, confidence=a[:, 4].astype(np.float32),
                                    class_id=np.zeros(len(a), dtype=int)))

    def new():
        t = sv.ByteTrack(track_activation_threshold=0.5, lost_track_buffer=30,
                         minimum_matching_threshold=0.8, frame_rate=30, minimum_consecutive_frames=1)
        return t.update_with_detections, len

    return inputs, new, sv.__version__


def _make_trackforge(frames):
    import importlib.metadata

    import trackforge

    inputs = [[([float(x), float(y), float(w), float(h)], float(s), 0) for x, y, w, h, s in a] for a in frames]

    def new():
        t = trackforge.BYTETRACK(track_thresh=0.5, track_buffer=30, match_thresh=0.8, det_thresh=0.6)
        return t.update, len

    return inputs, new, importlib.metadata.version("trackforge")


def _make_bytetrack_ref(frames):
    import importlib.metadata

    import numpy as np

    sys.path.insert(0, str(TOOLS))
    import bytetrack_parity as bp

    basetrack, byte_tracker = bp._import_bytetracker()
    inputs = []
    for a in frames:
        tlbr = np.stack([a[:, 0], a[:, 1], a[:, 0] + a[:, 2], a[:, 1] + a[:, 3]], axis=1).reshape(-1, 4)
        inputs.append(bp._Dets(tlbr, a[:, 4].copy()))

    def new():
        basetrack.BaseTrack._count = 0
        t = byte_tracker.BYTETracker(track_thresh=bp.TRACK_THRESH, track_buffer=bp.TRACK_BUFFER,
                                     match_thresh=bp.MATCH_THRESH, frame_rate=bp.FRAME_RATE)

        def step(d):
            t.update(d, None)
            return t

        def count(tr):
            return sum(1 for s in tr.tracked_stracks if s.is_activated)

        return step, count

    return inputs, new, "bytetracker " + importlib.metadata.version("bytetracker")


def worker(name: str, det: Path, frames: int, repeats: int, budget_s: float) -> dict:
    frame_arrays = _read_frames(det, frames)
    make = {"supervision": _make_supervision, "trackforge": _make_trackforge,
            "bytetrack-ref": _make_bytetrack_ref}[name]
    inputs, new, version = make(frame_arrays)
    perf = time.perf_counter_ns
    best = None
    started = time.monotonic()
    for _ in range(max(1, repeats)):
        step, count = new()
        total_ns, done, out = 0, 0, None
        for d in inputs:
            t0 = perf()
            out = step(d)
            total_ns += perf() - t0
            done += 1
            if time.monotonic() - started > budget_s:
                break
        tracks = count(out) if out is not None else 0
        run = {"frames_timed": done, "us_per_frame": total_ns / 1e3 / done, "tracks_last_frame": tracks,
               "complete": done == len(inputs)}
        if best is None or (run["complete"] and (not best["complete"] or run["us_per_frame"] < best["us_per_frame"])):
            best = run
        if time.monotonic() - started > budget_s:
            break
    best["version"] = version
    best["detections_per_frame"] = sum(len(a) for a in frame_arrays) / len(frame_arrays)
    return best


# --------------------------------------------------------------------------- #
# driver
# --------------------------------------------------------------------------- #

def _rust_speed(binary: Path, preset: str, objects: int, frames: int, seed: int, repeats: int, timeout: float):
    p = subprocess.run([str(binary), "bench", "speed", "--objects", str(objects), "--frames", str(frames),
                        "--seed", str(seed), "--preset", preset, "--repeats", str(repeats)],
                       capture_output=True, text=True, timeout=timeout, check=True)
    rep = json.loads(p.stdout.strip().splitlines()[-1])
    return {"us_per_frame": rep["us_per_frame"], "frames_timed": rep["frames"], "complete": True,
            "tracks_last_frame": rep.get("tracks_last_frame"), "detections_per_frame": rep.get("detections_per_frame"),
            "version": "cylindtrack --preset " + preset}


def _py_speed(name: str, det: Path, frames: int, repeats: int, budget_s: float):
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", name, "--det", str(det),
           "--frames", str(frames), "--repeats", str(repeats), "--budget-s", str(budget_s)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=budget_s * 2 + 120)
    if p.returncode != 0:
        return {"error": (p.stderr or p.stdout).strip().splitlines()[-1:] or ["failed"]}
    return json.loads(p.stdout.strip().splitlines()[-1])


def _fmt_us(r):
    if r is None:
        return "-"
    if "error" in r:
        return "error"
    s = f"{r['us_per_frame']:.1f}"
    return s if r.get("complete", True) else s + "*"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--objects", default="20,100,500,1000", help="comma-separated N")
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3, help="passes per tracker (best is kept)")
    ap.add_argument("--py-repeats", type=int, default=None, help="passes for Python trackers (default: --repeats)")
    ap.add_argument("--budget-s", type=float, default=150.0,
                    help="time budget per Python tracker and N; a pass cut short is reported with '*'")
    ap.add_argument("--trackers", default=",".join(ALL_TRACKERS))
    ap.add_argument("--bin", type=Path, default=ROOT / "target" / "release" / "cylindtrack")
    ap.add_argument("--json", type=Path, help="write the results as JSON here")
    ap.add_argument("--worker", choices=PY_TRACKERS, help=argparse.SUPPRESS)
    ap.add_argument("--det", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.worker:
        print(json.dumps(worker(args.worker, args.det, args.frames, args.repeats, args.budget_s)))
        return 0

    if not args.bin.exists():
        print(f"bench_trackers: missing {args.bin} (run `cargo build --release`)", file=sys.stderr)
        return 2
    trackers = [t for t in args.trackers.split(",") if t]
    unknown = set(trackers) - set(ALL_TRACKERS)
    if unknown:
        ap.error(f"unknown trackers {sorted(unknown)}; known: {', '.join(ALL_TRACKERS)}")
    ns = [int(v) for v in args.objects.split(",") if v]
    py_repeats = args.py_repeats or args.repeats
    results: dict[str, dict[str, dict]] = {}
    work = Path(tempfile.mkdtemp(prefix="bench_trackers."))
    load_before = os.getloadavg()
    for n in ns:
        det = work / f"scene_n{n}.txt"
        subprocess.run([str(args.bin), "bench", "scene", "--objects", str(n), "--frames", str(args.frames),
                        "--seed", str(args.seed), "--out", str(det)], check=True, capture_output=True)
        results[str(n)] = {}
        for name in trackers:
            t0 = time.monotonic()
            if name in RUST_TRACKERS:
                r = _rust_speed(args.bin, RUST_TRACKERS[name], n, args.frames, args.seed, args.repeats,
                                args.budget_s * 4)
            else:
                r = _py_speed(name, det, args.frames, py_repeats, args.budget_s)
            r["wall_s"] = round(time.monotonic() - t0, 2)
            results[str(n)][name] = r
            print(f"  N={n:<5} {name:<14} {_fmt_us(r):>10} us/frame  "
                  f"(tracks last frame {r.get('tracks_last_frame', '-')}, {r['wall_s']} s)", file=sys.stderr)
        det.unlink(missing_ok=True)
    load_after = os.getloadavg()

    # table
    print(f"\nus/frame (best of {args.repeats} Rust / {py_repeats} Python passes, {args.frames} frames, seed "
          f"{args.seed}; '*' = cut short by --budget-s; xN = time / cylindtrack preset)")
    head = f"{'N':>6} " + " ".join(f"{t:>14}" for t in trackers) + "  " + " ".join(
        f"{'x ' + t:>16}" for t in trackers if t != BASELINE)
    print(head)
    for n in ns:
        row = results[str(n)]
        base = row.get(BASELINE, {}).get("us_per_frame")
        cells = " ".join(f"{_fmt_us(row.get(t)):>14}" for t in trackers)
        ratios = []
        for t in trackers:
            if t == BASELINE:
                continue
            us = row.get(t, {}).get("us_per_frame")
            ratios.append(f"{us / base:>16.2f}" if us and base else f"{'-':>16}")
        print(f"{n:>6} {cells}  {' '.join(ratios)}")
    print(f"(load average before {load_before[0]:.2f}, after {load_after[0]:.2f}; {os.cpu_count()} CPUs)")

    if args.json:
        for n in ns:
            row = results[str(n)]
            base = row.get(BASELINE, {}).get("us_per_frame")
            for r in row.values():
                if base and r.get("us_per_frame"):
                    r["ratio_vs_cylindtrack"] = r["us_per_frame"] / base
        doc = {
            "scene": {"frames": args.frames, "seed": args.seed, "width": 3840, "height": 1920},
            "repeats": {"rust": args.repeats, "python": py_repeats}, "budget_s": args.budget_s,
            "baseline": BASELINE, "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                                              "platform": platform.platform(),
                                              "loadavg_before": load_before, "loadavg_after": load_after},
            "results": results,
        }
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
