#!/usr/bin/env python3
"""Speed of the cylindtrack Python bindings against Python trackers and TrackEval.

Three measurements, every peer in a process of its own (single-threaded), fed the
same detections:

 1. Per-frame time of one tracker update called from Python, for N people on a
    2048x480 equirectangular frame (a seeded numpy scene, written once per N:
    smooth motion round the full 360 degrees, over the seam, with score noise):

      cyl-gated       cylindtrack.Tracker(preset="gated").step((N, 5) float64)
      cyl-bytetrack   cylindtrack.Tracker(preset="bytetrack").step(...)
      supervision     supervision 0.25.1 sv.ByteTrack.update_with_detections
      trackforge      trackforge 0.4.0 BYTETRACK.update (as tools/bench_trackers.py)
      boxmot-bytetrack, boxmot-ocsort
                      boxmot 25.0.0 ByteTrack / OcSort .update((N, 6) ndarray, None),
                      from their own venv, with `import torch` answered by an
                      empty stub module (their numpy paths never touch torch; the
                      stub raises if anything is looked up on it)

    ByteTrack's settings for all: track_thresh 0.5, match_thresh 0.8, track_buffer
    30, 30 fps (cylindtrack: tau_high=0.5, tau_match=0.8, track_buffer=30; OcSort:
    det_thresh=0.5, iou_threshold=0.2, max_age=30, its other settings default).
    Inputs (arrays, sv.Detections, tuples) are built before timing; only the update
    call is timed, frame by frame. The trackers run in rounds, one at a time, in a
    rotating order (a fresh tracker every round), so background load hits all of
    them alike; reported is the median over all timed frames of all rounds.
 2. The binding's own cost: per-call time of Tracker.step from Python minus the
    Rust step's own time (Frame.step_seconds), median over frames; and the time to
    read Frame.ids and Frame.boxes afterwards (the Frame's arrays are built lazily).
 3. cylindtrack.evaluate(gt.txt, tracks.txt, 2048, 480) against TrackEval 1.3.0
    (HOTA, CLEAR, Identity on one MOTChallenge sequence, driven as
    tools/trackeval_parity.py does) on 1000 frames x 50 objects (ground truth and a
    perturbed tracker file with misses, false positives, id switches and fragments,
    written once): whole call including reading the files, best of --eval-repeats
    each (interleaved; `import trackeval` itself not counted), and a check that
    HOTA, MOTA and IDF1 agree to 1e-9 (cylindtrack's percentages / 100).

Setup (once):

    make python-bindings                # .venv: cylindtrack, supervision, trackforge, numpy
    tools/setup_eval_venv.sh            # .venv-eval: TrackEval
    tools/setup_bench_venv.sh           # .venv-bench: boxmot (tools/requirements-bench-python.txt)

`make bench-python` does all of it, then runs this with the defaults.

Run:

    .venv/bin/python tools/bench_python_bindings.py [--objects 20,100,500] [--frames 500]
        [--rounds 3] [--json OUT.json] [--markdown OUT.md]
        [--bench-python .venv-bench/bin/python] [--eval-python .venv-eval/bin/python]

A peer whose interpreter or package is missing is left out with the reason
recorded in the JSON and the tables.
"""

from __future__ import annotations

import os

import single_threaded  # noqa: F401  (before numpy & co.: one thread each)

import argparse
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TOOLS = Path(__file__).resolve().parent

WIDTH, HEIGHT, FPS = 2048, 480, 30.0
TRACK_THRESH, MATCH_THRESH, TRACK_BUFFER = 0.5, 0.8, 30

# tracker -> which interpreter runs it ("main": the one running this script)
TRACKERS = {
    "cyl-gated": "main",
    "cyl-bytetrack": "main",
    "supervision": "main",
    "trackforge": "main",
    "boxmot-bytetrack": "bench",
    "boxmot-ocsort": "bench",
}
BASELINES = ("cyl-bytetrack", "cyl-gated")
EVAL_FRAMES, EVAL_OBJECTS = 1000, 50
HOTA_TOL = 1e-9


# --------------------------------------------------------------------------- #
# the scene
# --------------------------------------------------------------------------- #

def make_scene(n: int, frames: int, seed: int, wrap: bool = True):
    """N people walking round a 2048x480 panorama.

    Returns (gt, dets): gt (frames, n, 4) float64 x, y, w, h of the true boxes,
    dets (frames, n, 5) float64 x, y, w, h, score: the boxes with 1-pixel
    jitter and noisy scores (about 15% under 0.5, for ByteTrack's second stage).
    With wrap, longitudes run freely round the 360 degrees, and a box near the
    seam has x < 0 or x + w > width (as cylindtrack takes it); without, every box
    stays inside the image (centres bounce off the borders).
    """
    import numpy as np

    rng = np.random.default_rng(seed)
    cx = rng.uniform(0, WIDTH, n)
    dist = rng.uniform(1.5, 12.0, n)              # metres
    vx = rng.normal(0, 2.0, n)                    # pixels / frame (about 0.2 rad/s)
    vd = rng.normal(0, 0.02, n)                   # metres / frame
    gt = np.empty((frames, n, 4))
    dets = np.empty((frames, n, 5))
    for f in range(frames):
        vx = 0.97 * vx + rng.normal(0, 0.15, n)
        vd = 0.97 * vd + rng.normal(0, 0.002, n)
        cx = cx + vx
        dist = dist + vd
        low, high = dist < 1.5, dist > 12.0
        dist = np.where(low, 3.0 - dist, np.where(high, 24.0 - dist, dist))
        vd = np.where(low | high, -vd, vd)
        h = np.clip(330.0 / dist, 30.0, 220.0)
        w = 0.41 * h
        if wrap:
            cx = np.mod(cx, WIDTH)
        else:
            lo, hi = w / 2, WIDTH - w / 2
            out_lo, out_hi = cx < lo, cx > hi
            cx = np.where(out_lo, 2 * lo - cx, np.where(out_hi, 2 * hi - cx, cx))
            vx = np.where(out_lo | out_hi, -vx, vx)
        top = HEIGHT / 2 - 0.55 * h               # the camera at chest height
        gt[f, :, 0] = cx - w / 2
        gt[f, :, 1] = top
        gt[f, :, 2] = w
        gt[f, :, 3] = h
        jit = rng.normal(0, 1.0, (n, 4))
        d = gt[f] + jit
        d[:, 2:] = np.maximum(d[:, 2:], 4.0)
        d[:, 1] = np.clip(d[:, 1], 0.0, HEIGHT - d[:, 3])
        if not wrap:
            d[:, 0] = np.clip(d[:, 0], 0.0, WIDTH - d[:, 2])
        dets[f, :, :4] = d
        dets[f, :, 4] = np.clip(rng.normal(0.75, 0.18, n), 0.02, 1.0)
    return gt, dets


def write_eval_files(work: Path, seed: int):
    """MOTChallenge gt and a perturbed tracker file for 1000 frames x 50 objects.

    Returns (gt_root, tracks_dir, gt_file, tracks_file, description)."""
    import numpy as np

    rng = np.random.default_rng(seed + 1000)
    gt, _ = make_scene(EVAL_OBJECTS, EVAL_FRAMES, seed + 1000, wrap=False)
    seq = "Bench-1"
    gt_root, tracks_dir = work / "gt", work / "trackers" / "bench"
    (gt_root / seq / "gt").mkdir(parents=True, exist_ok=True)
    tracks_dir.mkdir(parents=True, exist_ok=True)
    (gt_root / seq / "seqinfo.ini").write_text(
        f"[Sequence]\nname={seq}\nimDir=img1\nframeRate={int(FPS)}\nseqLength={EVAL_FRAMES}\n"
        f"imWidth={WIDTH}\nimHeight={HEIGHT}\nimExt=.jpg\n")
    gt_lines = []
    for f in range(EVAL_FRAMES):
        for i in range(EVAL_OBJECTS):
            x, y, w, h = gt[f, i]
            gt_lines.append(f"{f + 1},{i + 1},{x:.2f},{y:.2f},{w:.2f},{h:.2f},1,1,1")
    (gt_root / seq / "gt" / "gt.txt").write_text("\n".join(gt_lines) + "\n")

    # tracker ids: start as the gt ids; id switches swap two objects' ids from a
    # frame on, fragments give one object a fresh id from a frame on
    ids = np.tile(np.arange(1, EVAL_OBJECTS + 1), (EVAL_FRAMES, 1))
    next_id = EVAL_OBJECTS + 1
    switches, fragments = 12, 8
    for _ in range(switches):
        f0 = int(rng.integers(50, EVAL_FRAMES - 50))
        a, b = rng.choice(EVAL_OBJECTS, 2, replace=False)
        ids[f0:, [a, b]] = ids[f0:, [b, a]]
    for _ in range(fragments):
        f0 = int(rng.integers(50, EVAL_FRAMES - 50))
        a = int(rng.integers(EVAL_OBJECTS))
        ids[f0:, a] = next_id
        next_id += 1
    keep = rng.random((EVAL_FRAMES, EVAL_OBJECTS)) > 0.04       # 4% misses
    noise = rng.normal(0, 1.0, (EVAL_FRAMES, EVAL_OBJECTS, 4)) * np.array([1.0, 1.0, 1.0, 1.5])
    rows = []
    for f in range(EVAL_FRAMES):
        for i in range(EVAL_OBJECTS):
            if keep[f, i]:
                x, y, w, h = gt[f, i] + noise[f, i]
                rows.append((f + 1, int(ids[f, i]), x, y, max(w, 2.0), max(h, 2.0)))
    fps_started = 0
    for f in range(0, EVAL_FRAMES - 10, 7):                       # false tracks, 6 frames each
        w = float(rng.uniform(20, 80))
        x, y = float(rng.uniform(0, WIDTH - w)), float(rng.uniform(0, HEIGHT - 2.4 * w))
        for k in range(6):
            rows.append((f + 1 + k, next_id, x + 2 * k, y, w, 2.4 * w))
        next_id += 1
        fps_started += 1
    rows.sort(key=lambda r: (r[0], r[1]))
    text = "".join(f"{fr},{i},{x:.2f},{y:.2f},{w:.2f},{h:.2f},1,-1,-1,-1\n" for fr, i, x, y, w, h in rows)
    (tracks_dir / f"{seq}.txt").write_text(text)
    desc = (f"{EVAL_FRAMES} frames x {EVAL_OBJECTS} objects ({len(gt_lines)} gt rows); tracks: {len(rows)} rows, "
            f"box noise, 4% misses, {switches} id swaps, {fragments} fragments, {fps_started} false tracks")
    return gt_root, tracks_dir, gt_root / seq / "gt" / "gt.txt", tracks_dir / f"{seq}.txt", desc


# --------------------------------------------------------------------------- #
# worker side
# --------------------------------------------------------------------------- #

def _install_torch_stub():
    """boxmot imports torch at module level; its numpy update path never uses it.
    An empty module stands in; any attribute looked up on it raises, so a run
    that returns proves torch was not needed."""
    import importlib.util

    if "torch" in sys.modules or importlib.util.find_spec("torch") is not None:
        return False
    stub = types.ModuleType("torch")
    stub.__cylindtrack_stub__ = True
    stub.__path__ = []

    def __getattr__(name):
        if name.startswith("__"):
            raise AttributeError(name)
        raise RuntimeError(f"torch stub: boxmot used torch.{name}")

    stub.__getattr__ = __getattr__
    sys.modules["torch"] = stub
    return True


def _version(dist):
    import importlib.metadata

    return importlib.metadata.version(dist)


class _Peer:
    """new() -> step(inputs) callable; ids(out) -> sequence of track ids."""

    version = ""
    note = ""

    def inputs(self, dets):
        raise NotImplementedError


class _Cylindtrack(_Peer):
    def __init__(self, preset):
        import cylindtrack

        self.mod, self.preset = cylindtrack, preset
        self.version = "cylindtrack " + cylindtrack.__version__
        self.note = f'preset "{preset}"'

    def inputs(self, dets):
        import numpy as np

        return [np.ascontiguousarray(d, dtype=np.float64) for d in dets]

    def new(self):
        t = self.mod.Tracker(WIDTH, HEIGHT, fps=FPS, preset=self.preset, tau_high=TRACK_THRESH,
                             tau_match=MATCH_THRESH, track_buffer=TRACK_BUFFER)
        return t.step

    @staticmethod
    def ids(out):
        return out.ids


class _Supervision(_Peer):
    def __init__(self):
        import supervision as sv

        try:
            import cv2

            cv2.setNumThreads(1)
        except Exception:  # noqa: BLE001 - cv2 only matters for thread settings
            pass
        self.sv = sv
        self.version = "supervision " + sv.__version__

    def inputs(self, dets):
        import numpy as np

        sv, out = self.sv, []
        for a in dets:
            xyxy = np.stack([a[:, 0], a[:, 1], a[:, 0] + a[:, 2], a[:, 1] + a[:, 3]], axis=1).astype(np.float32)
            out.append(sv.Detections(xyxy=xyxy, confidence=a[:, 4].astype(np.float32),
                                     class_id=np.zeros(len(a), dtype=int)))
        return out

    def new(self):
        t = self.sv.ByteTrack(track_activation_threshold=TRACK_THRESH, lost_track_buffer=TRACK_BUFFER,
                              minimum_matching_threshold=MATCH_THRESH, frame_rate=int(FPS),
                              minimum_consecutive_frames=1)
        return t.update_with_detections

    @staticmethod
    def ids(out):
        return out.tracker_id


class _Trackforge(_Peer):
    def __init__(self):
        import trackforge

        self.tf = trackforge
        self.version = "trackforge " + _version("trackforge")

    def inputs(self, dets):
        return [[([float(x), float(y), float(w), float(h)], float(s), 0) for x, y, w, h, s in a] for a in dets]

    def new(self):
        t = self.tf.BYTETRACK(track_thresh=TRACK_THRESH, track_buffer=TRACK_BUFFER, match_thresh=MATCH_THRESH,
                              det_thresh=TRACK_THRESH + 0.1)
        return t.update

    @staticmethod
    def ids(out):
        return [t[0] for t in out]


class _Boxmot(_Peer):
    def __init__(self, kind):
        stubbed = _install_torch_stub()
        if kind == "bytetrack":
            from boxmot.trackers.box.bytetrack.tracker import ByteTrack as cls
        else:
            from boxmot.trackers.box.ocsort.tracker import OcSort as cls
        try:
            import cv2

            cv2.setNumThreads(1)
        except Exception:  # noqa: BLE001
            pass
        self.cls, self.kind = cls, kind
        self.version = "boxmot " + _version("boxmot")
        self.note = "torch: stub module" if stubbed else "torch: installed"

    def inputs(self, dets):
        import numpy as np

        out = []
        for a in dets:
            out.append(np.ascontiguousarray(np.stack(
                [a[:, 0], a[:, 1], a[:, 0] + a[:, 2], a[:, 1] + a[:, 3], a[:, 4], np.zeros(len(a))], axis=1)))
        return out

    def new(self):
        import contextlib
        import logging

        logging.disable(logging.INFO)   # boxmot logs its settings at construction
        with contextlib.redirect_stdout(sys.stderr):
            if self.kind == "bytetrack":
                t = self.cls(min_conf=0.1, track_thresh=TRACK_THRESH, match_thresh=MATCH_THRESH,
                             track_buffer=TRACK_BUFFER, frame_rate=int(FPS))
            else:
                t = self.cls(det_thresh=TRACK_THRESH, iou_threshold=1.0 - MATCH_THRESH, max_age=TRACK_BUFFER)

        def step(d):
            return t.update(d, None)

        return step

    @staticmethod
    def ids(out):
        return out[:, 4]


def _make_peer(name):
    return {
        "cyl-gated": lambda: _Cylindtrack("gated"),
        "cyl-bytetrack": lambda: _Cylindtrack("bytetrack"),
        "supervision": _Supervision,
        "trackforge": _Trackforge,
        "boxmot-bytetrack": lambda: _Boxmot("bytetrack"),
        "boxmot-ocsort": lambda: _Boxmot("ocsort"),
    }[name]()


def _run_pass(peer, inputs):
    perf = time.perf_counter_ns
    step = peer.new()
    ns, rust_s, read_ns, counts, seen = [], [], [], [], set()
    cyl = isinstance(peer, _Cylindtrack)
    for d in inputs:
        t0 = perf()
        out = step(d)
        t1 = perf()
        ns.append(t1 - t0)
        if cyl:
            rust_s.append(out.step_seconds)
            t2 = perf()
            ids = out.ids
            _ = out.boxes
            read_ns.append(perf() - t2)
        else:
            ids = peer.ids(out)
        ids = [] if ids is None else [int(i) for i in ids]
        counts.append(len(ids))
        seen.update(ids)
    res = {"ns": ns, "tracks_last_frame": counts[-1], "mean_tracks": sum(counts) / len(counts),
           "distinct_ids": len(seen)}
    if cyl:
        res["step_seconds"] = rust_s
        res["read_ns"] = read_ns
    return res


def _worker_eval_cyl(req):
    import cylindtrack

    t0 = time.perf_counter()
    m = cylindtrack.evaluate(req["gt_file"], req["tracks_file"], WIDTH, HEIGHT)
    dt = time.perf_counter() - t0
    seqs = [k for k in m if k != "COMBINED"]
    s = m[seqs[0]]
    return {"seconds": dt, "HOTA": s["HOTA"] / 100, "MOTA": s["MOTA"] / 100, "IDF1": s["IDF1"] / 100,
            "IDSW": s.get("IDSW"), "version": "cylindtrack " + cylindtrack.__version__}


def _worker_eval_trackeval(req):
    sys.path.insert(0, str(TOOLS))
    import contextlib

    with contextlib.redirect_stdout(sys.stderr):
        import trackeval  # noqa: F401  (imported before timing)
    import trackeval_parity

    t0 = time.perf_counter()
    r = trackeval_parity.evaluate(req["gt_root"], req["tracks_dir"], None)
    dt = time.perf_counter() - t0
    seq, = [k for k in r["sequences"] if k != "COMBINED_SEQ"]
    s = r["sequences"][seq]
    hota = s["HOTA"]["HOTA"]
    return {"seconds": dt, "evaluate_seconds": r["seconds"], "HOTA": sum(hota) / len(hota),
            "MOTA": s["CLEAR"]["MOTA"], "IDF1": s["Identity"]["IDF1"], "IDSW": s["CLEAR"]["IDSW"],
            "version": "trackeval " + r["trackeval"]}


def worker(name: str) -> int:
    """Answer one JSON request per stdin line with one JSON line; keep fd 1 for
    the answers only (libraries' printing goes to stderr)."""
    answers = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    peer, cache = None, {}

    def reply(obj):
        answers.write(json.dumps(obj) + "\n")
        answers.flush()

    for line in sys.stdin:
        req = json.loads(line)
        try:
            cmd = req["cmd"]
            if cmd == "quit":
                break
            if cmd == "hello":
                if name in TRACKERS:
                    peer = _make_peer(name)
                    reply({"version": peer.version, "note": peer.note, "python": platform.python_version()})
                else:
                    reply({"python": platform.python_version()})
            elif cmd == "run":
                import numpy as np

                if req["scene"] not in cache:
                    cache.clear()
                    cache[req["scene"]] = peer.inputs(list(np.load(req["scene"])))
                reply(_run_pass(peer, cache[req["scene"]]))
            elif cmd == "eval":
                reply(_worker_eval_cyl(req) if name == "eval-cylindtrack" else _worker_eval_trackeval(req))
            else:
                reply({"error": f"unknown command {cmd}"})
        except Exception as e:  # noqa: BLE001 - reported to the driver
            reply({"error": f"{type(e).__name__}: {e}"})
    return 0


# --------------------------------------------------------------------------- #
# driver side
# --------------------------------------------------------------------------- #

class Worker:
    def __init__(self, name, python):
        self.name = name
        self.p = subprocess.Popen([str(python), str(Path(__file__).resolve()), "--worker", name],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, bufsize=1)

    def ask(self, **req):
        self.p.stdin.write(json.dumps(req) + "\n")
        self.p.stdin.flush()
        line = self.p.stdout.readline()
        if not line:
            err = self.p.stderr.read().strip().splitlines()
            raise RuntimeError(err[-1] if err else f"worker {self.name} exited")
        return json.loads(line)

    def close(self):
        try:
            self.p.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
            self.p.stdin.flush()
            self.p.wait(timeout=30)
        except Exception:  # noqa: BLE001
            self.p.kill()


def _start(name, python, skipped):
    if not Path(python).exists():
        skipped[name] = f"no interpreter {python}"
        return None
    w = Worker(name, python)
    try:
        hello = w.ask(cmd="hello")
    except RuntimeError as e:
        skipped[name] = str(e)
        return None
    if "error" in hello:
        skipped[name] = hello["error"]
        w.close()
        return None
    w.hello = hello
    return w


def _cpu_model():
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _median_us(ns):
    return statistics.median(ns) / 1e3


def _fmt(v, digits=1):
    if v is None:
        return "-"
    if v >= 1000:
        return f"{v:,.0f}"
    return f"{v:.{digits}f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--objects", default="20,100,500", help="comma-separated N (default 20,100,500)")
    ap.add_argument("--frames", type=int, default=500, help="frames per scene (default 500)")
    ap.add_argument("--rounds", type=int, default=3, help="passes per tracker and N, interleaved (default 3)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--trackers", default=",".join(TRACKERS), help="which trackers (default all)")
    ap.add_argument("--bench-python", type=Path, default=ROOT / ".venv-bench" / "bin" / "python",
                    help="interpreter with boxmot (tools/requirements-bench-python.txt)")
    ap.add_argument("--eval-python", type=Path, default=None,
                    help="interpreter with trackeval (default .venv-eval/bin/python)")
    ap.add_argument("--eval-repeats", type=int, default=3)
    ap.add_argument("--no-eval", action="store_true", help="skip the evaluate/TrackEval comparison")
    ap.add_argument("--json", type=Path, help="write the results as JSON here")
    ap.add_argument("--markdown", type=Path, help="write the tables as markdown here")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.worker:
        return worker(args.worker)

    import numpy as np

    ns = [int(v) for v in args.objects.split(",") if v]
    names = [t for t in args.trackers.split(",") if t]
    unknown = set(names) - set(TRACKERS)
    if unknown:
        ap.error(f"unknown trackers {sorted(unknown)}; known: {', '.join(TRACKERS)}")
    pythons = {"main": Path(sys.executable), "bench": args.bench_python}
    eval_python = args.eval_python or ROOT / ".venv-eval" / "bin" / "python"

    skipped: dict[str, str] = {}
    workers = {}
    for name in names:
        w = _start(name, pythons[TRACKERS[name]], skipped)
        if w is not None:
            workers[name] = w
    for name, why in skipped.items():
        print(f"  left out {name}: {why}", file=sys.stderr)
    names = [n for n in names if n in workers]
    versions = {n: workers[n].hello["version"] for n in names}
    notes = {n: workers[n].hello["note"] for n in names if workers[n].hello.get("note")}

    work = Path(tempfile.mkdtemp(prefix="bench_python_bindings."))
    load_before = os.getloadavg()
    started = time.monotonic()
    raw: dict[str, dict[str, list]] = {}
    for n in ns:
        _, dets = make_scene(n, args.frames, args.seed + n)
        scene = work / f"scene_n{n}.npy"
        np.save(scene, dets)
        raw[str(n)] = {t: [] for t in names}
        for r in range(args.rounds):
            order = names[r % len(names):] + names[:r % len(names)] if names else []
            for t in order:
                res = workers[t].ask(cmd="run", scene=str(scene))
                if "error" in res:
                    skipped[t] = res["error"]
                    print(f"  N={n} {t}: {res['error']}", file=sys.stderr)
                    continue
                raw[str(n)][t].append(res)
                print(f"  N={n:<4} round {r + 1} {t:<17} {_median_us(res['ns']):>10.1f} us/frame  "
                      f"(tracks last frame {res['tracks_last_frame']}, ids {res['distinct_ids']})", file=sys.stderr)
        scene.unlink(missing_ok=True)
    bench_s = time.monotonic() - started

    # ---- aggregate: speed
    speed: dict[str, dict[str, dict]] = {}
    for n in ns:
        speed[str(n)] = {}
        for t in names:
            runs = raw[str(n)][t]
            if not runs:
                continue
            pooled = [v for run in runs for v in run["ns"]]
            speed[str(n)][t] = {
                "median_us": _median_us(pooled),
                "mean_us": sum(pooled) / len(pooled) / 1e3,
                "round_medians_us": [_median_us(run["ns"]) for run in runs],
                "frames_timed": len(pooled),
                "tracks_last_frame": runs[-1]["tracks_last_frame"],
                "mean_tracks": runs[-1]["mean_tracks"],
                "distinct_ids": runs[-1]["distinct_ids"],
            }
        for t, row in speed[str(n)].items():
            for b in BASELINES:
                if b in speed[str(n)]:
                    row[f"x_{b}"] = row["median_us"] / speed[str(n)][b]["median_us"]

    # ---- aggregate: binding cost
    binding: dict[str, dict[str, dict]] = {}
    for n in ns:
        binding[str(n)] = {}
        for t in ("cyl-gated", "cyl-bytetrack"):
            runs = raw[str(n)].get(t) or []
            if not runs:
                continue
            call = [v for run in runs for v in run["ns"]]
            rust = [s * 1e9 for run in runs for s in run["step_seconds"]]
            read = [v for run in runs for v in run["read_ns"]]
            binding[str(n)][t] = {
                "call_us": _median_us(call), "rust_step_us": _median_us(rust),
                "overhead_us": _median_us([c - s for c, s in zip(call, rust)]),
                "read_ids_boxes_us": _median_us(read),
            }

    # ---- evaluate vs TrackEval
    evaluation = None
    if not args.no_eval:
        ev_workers, ev_skipped = {}, {}
        for name, py in (("eval-cylindtrack", Path(sys.executable)), ("eval-trackeval", eval_python)):
            w = _start(name, py, ev_skipped)
            if w is not None:
                ev_workers[name] = w
        gt_root, tracks_dir, gt_file, tracks_file, desc = write_eval_files(work, args.seed)
        req = {"cmd": "eval", "gt_root": str(gt_root), "tracks_dir": str(tracks_dir), "gt_file": str(gt_file),
               "tracks_file": str(tracks_file)}
        runs = {k: [] for k in ev_workers}
        for _ in range(args.eval_repeats):
            for k, w in ev_workers.items():
                res = w.ask(**req)
                if "error" in res:
                    ev_skipped[k] = res["error"]
                    print(f"  {k}: {res['error']}", file=sys.stderr)
                else:
                    runs[k].append(res)
                    print(f"  {k:<17} {res['seconds'] * 1e3:10.1f} ms", file=sys.stderr)
        for w in ev_workers.values():
            w.close()
        evaluation = {"data": desc, "skipped": ev_skipped, "repeats": args.eval_repeats}
        for k, rs in runs.items():
            if rs:
                best = min(rs, key=lambda r: r["seconds"])
                evaluation[k] = {**best, "all_seconds": [r["seconds"] for r in rs]}
        c, te = evaluation.get("eval-cylindtrack"), evaluation.get("eval-trackeval")
        if c and te:
            evaluation["diff"] = {m: abs(c[m] - te[m]) for m in ("HOTA", "MOTA", "IDF1")}
            evaluation["agree"] = all(v <= HOTA_TOL for v in evaluation["diff"].values()) and c["IDSW"] == te["IDSW"]
            evaluation["speedup"] = te["seconds"] / c["seconds"]
    for w in workers.values():
        w.close()
    load_after = os.getloadavg()

    machine = {"cpu": _cpu_model(), "cpus": os.cpu_count(), "python": platform.python_version(),
               "platform": platform.platform(), "loadavg_before": load_before, "loadavg_after": load_after,
               "bench_seconds": round(bench_s, 1)}
    if "boxmot-bytetrack" in workers or "boxmot-ocsort" in workers:
        w = workers.get("boxmot-bytetrack") or workers.get("boxmot-ocsort")
        machine["bench_python"] = w.hello["python"]
    if evaluation and "eval-trackeval" in evaluation:
        versions["trackeval"] = evaluation["eval-trackeval"]["version"]
    doc = {"scene": {"width": WIDTH, "height": HEIGHT, "fps": FPS, "frames": args.frames, "seed": args.seed,
                     "rounds": args.rounds},
           "settings": {"track_thresh": TRACK_THRESH, "match_thresh": MATCH_THRESH, "track_buffer": TRACK_BUFFER},
           "versions": versions, "notes": notes, "skipped": skipped, "machine": machine,
           "speed": speed, "binding": binding, "evaluate": evaluation}

    md = render_markdown(doc, ns, names, argv)
    print(md)
    if args.json:
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {args.json}", file=sys.stderr)
    if args.markdown:
        args.markdown.write_text(md)
        print(f"wrote {args.markdown}", file=sys.stderr)
    return 0


def render_markdown(doc, ns, names, argv) -> str:
    cmd = " ".join([".venv/bin/python", "tools/bench_python_bindings.py", *(argv if argv is not None else sys.argv[1:])])
    m, sc = doc["machine"], doc["scene"]
    out = [
        "# The Python bindings against Python trackers and TrackEval",
        "",
        f"`{cmd}` ({m['cpu']}, {m['cpus']} CPUs, Python {m['python']}, every peer single-threaded in a "
        f"process of its own; load average {m['loadavg_before'][0]:.2f} before, {m['loadavg_after'][0]:.2f} after). "
        f"Scene: N people on a {sc['width']}x{sc['height']} equirectangular frame, {sc['frames']} frames, seed "
        f"{sc['seed']}, the same detections for every tracker; ByteTrack settings (track_thresh 0.5, match_thresh "
        f"0.8, track_buffer 30, 30 fps) for all. Times are medians over all frames of {sc['rounds']} interleaved "
        "rounds of one update call from Python, inputs built beforehand.",
        "",
        "## Per-frame update time (microseconds; x: times cyl-bytetrack / cyl-gated)",
        "",
        "| tracker | " + " | ".join(f"N={n}" for n in ns) + " | " + " | ".join(f"x N={n}" for n in ns) + " |",
        "|---|" + "---:|" * (2 * len(ns)),
    ]
    for t in names:
        cells, ratios = [], []
        for n in ns:
            r = doc["speed"].get(str(n), {}).get(t)
            cells.append(_fmt(r["median_us"]) if r else "-")
            if r and "x_cyl-bytetrack" in r and "x_cyl-gated" in r:
                ratios.append(f"{r['x_cyl-bytetrack']:.2f} / {r['x_cyl-gated']:.2f}")
            else:
                ratios.append("-")
        label = t + (f" ({doc['notes'][t]})" if t in doc["notes"] and t.startswith("boxmot") else "")
        out.append(f"| {label} | " + " | ".join(cells) + " | " + " | ".join(ratios) + " |")
    for t, why in doc["skipped"].items():
        out.append(f"| {t} | left out: {why} |" + " |" * (2 * len(ns) - 1))
    out += ["", "Tracks on the last frame / distinct ids over a pass (sanity: every tracker returns ids):", "",
            "| tracker | " + " | ".join(f"N={n}" for n in ns) + " |", "|---|" + "---:|" * len(ns)]
    for t in names:
        cells = []
        for n in ns:
            r = doc["speed"].get(str(n), {}).get(t)
            cells.append(f"{r['tracks_last_frame']} / {r['distinct_ids']}" if r else "-")
        out.append(f"| {t} | " + " | ".join(cells) + " |")

    if any(doc["binding"].get(str(n)) for n in ns):
        out += ["", "## The binding's own cost (microseconds per call, medians over frames)", "",
                "| preset | N | step() from Python | Rust step (step_seconds) | binding (difference) | "
                "reading .ids + .boxes |", "|---|---:|---:|---:|---:|---:|"]
        for n in ns:
            for t, b in doc["binding"].get(str(n), {}).items():
                out.append(f"| {t.removeprefix('cyl-')} | {n} | {b['call_us']:.2f} | {b['rust_step_us']:.2f} | "
                           f"{b['overhead_us']:.2f} | {b['read_ids_boxes_us']:.2f} |")

    ev = doc["evaluate"]
    if ev:
        out += ["", f"## evaluate against TrackEval ({ev['data']}; whole call with file reading, best of "
                    f"{ev['repeats']})", "",
                "| | seconds | HOTA | MOTA | IDF1 | IDSW |", "|---|---:|---:|---:|---:|---:|"]
        for k, label in (("eval-cylindtrack", "cylindtrack.evaluate"), ("eval-trackeval", "TrackEval 1.3.0")):
            r = ev.get(k)
            if r:
                out.append(f"| {label} | {r['seconds']:.4f} | {r['HOTA']:.12f} | {r['MOTA']:.12f} | "
                           f"{r['IDF1']:.12f} | {r['IDSW']} |")
            elif k in ev["skipped"]:
                out.append(f"| {label} | left out: {ev['skipped'][k]} | | | | |")
        if "diff" in ev:
            d = ev["diff"]
            out += ["", f"cylindtrack.evaluate is {ev['speedup']:.1f}x faster; largest difference "
                        f"HOTA {d['HOTA']:.1e}, MOTA {d['MOTA']:.1e}, IDF1 {d['IDF1']:.1e} (fractions): "
                        f"{'agree to 1e-9' if ev['agree'] else 'DO NOT agree to 1e-9'}."]
    out += ["", "Versions: " + ", ".join(sorted(set(doc["versions"].values()))) + f"; Python {m['python']}"
            + (f" (boxmot's venv: {m['bench_python']})" if "bench_python" in m else "") + "."]
    if any(t.startswith("boxmot") for t in names):
        out.append("boxmot runs from its own venv with `--no-deps` and only numpy, scipy, lapx, "
                   "opencv-python-headless and rich (tools/requirements-bench-python.txt); `import torch` is "
                   "answered by an empty stub module that raises on any use, and the numpy update path never "
                   "touches it. boxmot's ByteTrack uses det_thresh = track_thresh (0.5), the others 0.6.")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    sys.exit(main())
