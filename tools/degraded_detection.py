#!/usr/bin/env python3
"""The shipped detectors under the degraded-sensor suite (docs/sstc.md).

For every held-out scene and every condition (clean, each fault alone, all
of them), renders the scene through the faulty camera (`cylindtrack
simulate --render --degrade C`), runs each detector (by default the
frame-wise reference, models/reference; the frame-wise twin of the SSTC
detector, models/sstc-framewise; and the streaming SSTC detector,
models/sstc, its state carried from delivered frame to delivered frame;
`--model NAME=PATH` for others) with onnxruntime on CPU,
and scores every delivered frame against the scene's ground truth: AP50 at
periodic IoU 0.5, recall at score 0.5, depth MAE, and, for the frames
where someone is covered, the recall of the occluded people alone; then
tracks every scene from each detector's detections with `gated` and
`cylindtrack` and scores them (`cylindtrack eval`: IDF1, HOTA, BCIC).

A dropped frame is never delivered, so no detector is asked about it; it is
left out of the scores (a tracker feels it as a gap instead).

Preprocessing is docs/detector.md's (seam pad, bilinear half-pixel stretch
to 640x160, scale 1/255), done here in numpy so that the script needs only
numpy, pillow and onnxruntime (tools/requirements-train.txt pins them).

    python3 tools/degraded_detection.py --sim target/release/cylindtrack --data /tmp/degraded \\
        --seeds 920,921 --frames 60 --out docs/results/sstc_whole.json \\
        --markdown docs/results/sstc_whole.md
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train_detector as td  # noqa: E402  (the reference recipe's decoding and scoring)
import train_sstc as ts  # noqa: E402  (matching a frame's detections to GT ids)

PRESETS = ["gated", "cylindtrack"]
CONDITIONS = ["clean", "blur", "noise", "flicker", "jpeg", "occlusion", "drop", "all"]
MODELS = ["reference=models/reference/detector.onnx", "frame-wise twin=models/sstc-framewise/detector.onnx",
          "SSTC=models/sstc/detector.onnx"]


def render(sim: Path, data: Path, scenario: str, seed: int, frames: int, condition: str) -> Path:
    root = data / condition
    seq = root / f"{scenario}-{seed}"
    done = seq / ".complete"
    if done.exists():
        return seq
    cmd = [str(sim), "simulate", "--scenario", scenario, "--seed", str(seed), "--frames", str(frames),
           "--render", "--degrade", condition, "--degrade-seed", str(seed), "--out", str(root)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    done.write_text(" ".join(cmd) + "\n")
    return seq


def axis_weights(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear, half-pixel centres, no antialias (torch's align_corners=False)."""
    scale = n_in / n_out
    src = np.maximum((np.arange(n_out) + 0.5) * scale - 0.5, 0.0)
    i0 = np.minimum(np.floor(src).astype(np.int64), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    return i0, i1, src - i0


def preprocess(img: np.ndarray, pad_px: int) -> np.ndarray:
    x = td.seam_pad(img, pad_px).astype(np.float64)
    r0, r1, rw = axis_weights(x.shape[0], td.IN_H)
    c0, c1, cw = axis_weights(x.shape[1], td.IN_W)
    rows = x[r0] * (1 - rw)[:, None, None] + x[r1] * rw[:, None, None]
    out = rows[:, c0] * (1 - cw)[None, :, None] + rows[:, c1] * cw[None, :, None]
    return (out.transpose(2, 0, 1) / 255.0).astype(np.float32)


def delivered(seq: Path) -> tuple[list[int], dict[int, set[int]]]:
    """Frames delivered, and per frame the GT ids occluded (degradations.txt)."""
    listing = seq / "degradations.txt"
    if not listing.exists():
        n = len(list((seq / "img1").glob("*.jpg")))
        return list(range(1, n + 1)), {}
    frames, occluded = [], {}
    for line in listing.read_text().splitlines()[1:]:
        cells = line.split(",")
        f = int(cells[0])
        if cells[1] == "0":
            frames.append(f)
        if cells[6]:
            occluded[f] = {int(i) for i in cells[6].split(";")}
    return frames, occluded


def run_model(sess, seq: Path, frames: list[int]) -> list[np.ndarray]:
    """Every delivered frame in order; a stateful model (one whose inputs
    besides `images` are its state, docs/detector.md) starts from zeros and
    is fed its own state output, carried across a dropped frame."""
    names = [o.name for o in sess.get_outputs()]
    states = {i.name: np.zeros((1, *i.shape[1:]), np.float32) for i in sess.get_inputs() if i.name != "images"}
    dets = []
    for f in frames:
        feeds = {"images": preprocess(td.load_frame(seq, f), 0)[None], **states}
        r = dict(zip(names, sess.run(None, feeds)))
        states = {name: r[f"{name}_out"] for name in states}
        dets.append(td.detect((r["boxes"], r["logits"], r["depth"]), 0)[0])
    return dets


def depth_jitter(dets: list[np.ndarray], gts: list[np.ndarray]) -> list[float]:
    """Along each GT person, the change of the depth error between two
    consecutive delivered frames in which a detection matched them."""
    prev: dict[int, float] = {}
    out = []
    for d, g in zip(dets, gts):
        errs = ts.match_frame(d, g)
        out += [abs(e - prev[i]) for i, e in errs.items() if i in prev]
        prev = errs
    return out


def occluded_recall(dets, gts, frames, occluded) -> tuple[int, int]:
    """Occluded GT boxes (visibility ignored: the person is there) found by a
    detection of score >= 0.5 at periodic IoU >= 0.5."""
    found = total = 0
    for d, g, f in zip(dets, gts, frames):
        ids = occluded.get(f, set())
        if not ids or len(g) == 0:
            continue
        keep = d[d[:, 4] >= 0.5] if len(d) else d
        for row in g:
            if int(row[6]) not in ids:
                continue
            total += 1
            if len(keep) and td.periodic_iou(row[None, :4], keep[:, :4]).max() >= 0.5:
                found += 1
    return found, total


def det_rows(dets: list[np.ndarray], frames: list[int]) -> str:
    """MOTChallenge det.txt with depth last (`cylindtrack track`'s 11 columns);
    a dropped frame has no rows, so the tracker coasts through it."""
    rows = [f"{f},-1,{d[0]:.2f},{d[1]:.2f},{d[2]:.2f},{d[3]:.2f},{d[4]:.4f},-1,-1,-1,{d[5]:.3f}"
            for det, f in zip(dets, frames) for d in det]
    return "\n".join(rows) + "\n"


def tracking(sim: Path, work: Path, scenes: list[Path], dets_by_scene: dict[str, str]) -> dict:
    """Every scene tracked from these detections with each preset, scored
    over all scenes combined (`cylindtrack eval`)."""
    if work.exists():
        shutil.rmtree(work)
    root = work / "tree"
    for seq in scenes:
        out = root / seq.name
        (out / "det").mkdir(parents=True)
        shutil.copy(seq / "seqinfo.ini", out / "seqinfo.ini")
        shutil.copy(seq / "ego.txt", out / "ego.txt")
        (out / "gt").symlink_to((seq / "gt").resolve())
        (out / "det" / "det.txt").write_text(dets_by_scene[seq.name])
    scores = {}
    for preset in PRESETS:
        tracks = work / f"tracks-{preset}"
        subprocess.run([str(sim), "track", "--detections", str(root), "--out", str(tracks), "--preset", preset],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        report = json.loads(subprocess.run([str(sim), "eval", "--gt", str(root), "--tracks", str(tracks), "--json"],
                                           check=True, capture_output=True, text=True).stdout)
        scores[preset] = {m: report["COMBINED"][m] for m in ("IDF1", "HOTA", "BCIC")}
    return scores


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sim", type=Path, required=True, help="the cylindtrack binary")
    ap.add_argument("--data", type=Path, required=True, help="where the renders go (kept for a rerun)")
    ap.add_argument("--seeds", default="920,921", help="held-out seeds (the SSTC recipe's eval seeds)")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--conditions", default=",".join(CONDITIONS))
    ap.add_argument("--model", action="append", metavar="NAME=PATH",
                    help="a detector to score (repeat; default: the shipped reference, SSTC twin and SSTC)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--markdown", type=Path)
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime threads")
    ap.add_argument("--title", default="The shipped detectors under the degraded-sensor suite")
    args = ap.parse_args()

    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = args.threads
    models = dict(m.split("=", 1) for m in (args.model or MODELS))
    sessions = {name: ort.InferenceSession(path, so, providers=["CPUExecutionProvider"]) for name, path in models.items()}
    seeds = td.seed_list(args.seeds)
    rows = []
    started = time.time()
    for condition in args.conditions.split(","):
        scenes = [render(args.sim, args.data, s, seed, args.frames, condition) for s in td.SCENARIOS for seed in seeds]
        for name, sess in sessions.items():
            dets_all, gts_all, found, total, frames_scored, det_files, jitter = [], [], 0, 0, 0, {}, []
            for seq in scenes:
                frames, occluded = delivered(seq)
                gt = td.read_gt(seq, with_ids=True)
                gts = [gt.get(f, np.zeros((0, 7))) for f in frames]
                dets = run_model(sess, seq, frames)
                jitter += depth_jitter(dets, gts)
                dets_all += dets
                gts_all += [g[:, :6] if len(g) else np.zeros((0, 6)) for g in gts]
                det_files[seq.name] = det_rows(dets, frames)
                a, b = occluded_recall(dets, gts, frames, occluded)
                found, total = found + a, total + b
                frames_scored += len(frames)
            res = td.score_detections(dets_all, gts_all)
            work = args.data / "tracking" / condition / "".join(ch if ch.isalnum() else "-" for ch in name)
            tracked = tracking(args.sim, work, scenes, det_files)
            row = {
                "condition": condition,
                "model": name,
                "frames": frames_scored,
                "ap50": res["ap50"],
                "recall_at_0.5": res["recall_at_0.5"],
                "depth_mae_m": res["depth_mae_m"],
                "depth_jitter_m": round(float(np.mean(jitter)), 4) if jitter else None,
                "occluded_recall": round(found / total, 4) if total else None,
                "occluded_boxes": total,
                "tracking": tracked,
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
    summary = {
        "command": " ".join(sys.argv),
        "seeds": seeds,
        "scenarios": td.SCENARIOS,
        "frames_per_scene": args.frames,
        "seconds": round(time.time() - started, 1),
        "rows": rows,
    }
    args.out.write_text(json.dumps(summary, indent=2) + "\n")
    if args.markdown:
        lines = [
            f"# {args.title}",
            "",
            f"`python3 tools/degraded_detection.py --seeds {args.seeds} --frames {args.frames}` "
            f"({len(td.SCENARIOS)} scenarios x {len(seeds)} held-out seeds, every delivered frame; docs/sstc.md).",
            "",
            "| condition | detector | frames | AP50 | recall at 0.5 | depth MAE m | depth jitter m | "
            "occluded people found | gated IDF1 / HOTA / BCIC | cylindtrack IDF1 / HOTA / BCIC |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in rows:
            occ = "" if r["occluded_recall"] is None else f"{100 * r['occluded_recall']:.1f} % of {r['occluded_boxes']}"
            lines.append(
                f"| {r['condition']} | {r['model']} | {r['frames']} | {100 * r['ap50']:.1f} | "
                f"{100 * r['recall_at_0.5']:.1f} | {r['depth_mae_m']:.3f} | {r['depth_jitter_m']:.3f} | {occ} | "
                + " | ".join(f"{t['IDF1']:.2f} / {t['HOTA']:.2f} / {t['BCIC']:.1f}"
                             for t in (r["tracking"][p] for p in PRESETS))
                + " |"
            )
        args.markdown.write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
