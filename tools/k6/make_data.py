#!/usr/bin/env python3
"""Write the frames file for tools/k6/track_stream.js.

The file is one JSON object:

  {"width": W, "height": H, "fps": 30.0, "preset": "cylindtrack",
   "scene": "ghz", "detections": N,
   "frames": [{"frameIndex": 1, "detections": {"items": [...]}}, ...]}

`frames` are `Frame` messages in proto3 JSON form, written by the script as
`{"frame": <element>}`; the `open` message is the script's own (one session
id per VU and iteration), so, unlike tools/ghz/track-data.json, the file has
no session id and no template actions. The geometry is the script's default
for WIDTH/HEIGHT/FPS: the boxes were drawn for it.

Two scenes:

* `ghz` (default): tools/ghz/make_data.py's scene, reused from there:
  N objects at constant velocity, wrapping at the 360-degree seam and
  bouncing at the top and bottom, box noise, ~5 % of detections dropped.
* `loadgen`: exactly the boxes `cylindtrack loadgen --detections N` sends
  (src/client/loadgen.rs, `synthetic_boxes`): N boxes walking across the
  panorama at 1-3 px per frame, through the seam, each with a depth. With
  the same width/height as loadgen (its defaults are 2048x480) the server
  tracks bit-identical frames, which is what compare_loadgen.sh needs.

Only the standard library is needed. Usage:

  python3 tools/k6/make_data.py                          # writes tools/k6/frames.json
  python3 tools/k6/make_data.py --scene loadgen --width 2048 --height 480 --frames 200 --out /tmp/f.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "ghz"))
sys.dont_write_bytecode = True  # no __pycache__ left in tools/ghz/
import make_data as ghz_data  # noqa: E402  (tools/ghz/make_data.py)


def loadgen_scene(frames: int, detections: int, width: int, height: int):
    """src/client/loadgen.rs `synthetic_boxes`, operation for operation (the
    same f64 results: Python's float % is rem_euclid for a positive divisor)."""
    w, h = float(width), float(height)
    for f in range(1, frames + 1):
        items = []
        for k in range(detections):
            lane = float(k)
            xc = (lane * w / max(detections, 1) + (1.0 + lane % 3.0) * f) % w
            bh = 0.2 * h
            y = (lane * 37.0) % (h - bh)
            score = 0.6 + 0.39 * (math.sin(lane * 0.7 + f * 0.1) * 0.5 + 0.5)
            items.append(
                {
                    "box": {"x": xc - 0.2 * bh, "y": y, "w": 0.4 * bh, "h": bh},
                    "score": score,
                    "depth": 1.5 + 0.37 * lane,
                }
            )
        yield items


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", choices=["ghz", "loadgen"], default="ghz")
    p.add_argument("--frames", type=int, default=100, help="frames per stream (the script's FRAMES at most)")
    p.add_argument("--detections", type=int, default=20, help="objects (ghz: ~95 %% detected per frame; loadgen: exactly N)")
    p.add_argument("--width", type=int, default=3840)
    p.add_argument("--height", type=int, default=1920)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--preset", default="cylindtrack")
    p.add_argument("--seed", type=int, default=1, help="ghz scene only")
    p.add_argument("--depth", action="store_true", help="ghz scene only: a depth on every detection")
    p.add_argument("--out", default=str(HERE / "frames.json"))
    args = p.parse_args(argv)
    if args.frames < 1 or args.detections < 0:
        p.error("--frames must be >= 1 and --detections >= 0")
    if args.width < 1 or args.height < 1:
        p.error("--width and --height must be >= 1")
    if args.scene == "ghz":
        boxes = ghz_data.scene(args.frames, args.detections, args.width, args.height, args.seed, args.depth)
    else:
        boxes = loadgen_scene(args.frames, args.detections, args.width, args.height)
    frames = [
        {"frameIndex": index, "detections": {"items": items}} for index, items in enumerate(boxes, start=1)
    ]
    doc = {
        "width": args.width,
        "height": args.height,
        "fps": args.fps,
        "preset": args.preset,
        "scene": args.scene,
        "detections": args.detections,
        "frames": frames,
    }
    # One frame per line: readable and diffable.
    head = json.dumps({k: v for k, v in doc.items() if k != "frames"}, separators=(",", ":"))[:-1]
    body = ",\n".join(json.dumps(f, separators=(",", ":")) for f in frames)
    Path(args.out).write_text(head + ',"frames":[\n' + body + "\n]}\n")
    dets = sum(len(f["detections"]["items"]) for f in frames)
    print(
        f"wrote {args.out}: {args.frames} frames, {dets} detections, "
        f"scene {args.scene}, {args.width}x{args.height} at {args.fps} fps"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
