#!/usr/bin/env python3
"""Tracking from each SSTC variant's detections (tools/train_sstc.py writes
them to DATA/dets/<variant>/<scene>.txt): every variant x preset is tracked
with `cylindtrack track` and scored with `cylindtrack eval` against the
simulator's ground truth, over all held-out scenes combined (HOTA, AssA,
IDF1, BCIC). Writes a JSON and a Markdown table.

    python3 tools/sstc_tracking.py --bin target/release/cylindtrack --data /tmp/sstcdata \\
        --out docs/results/sstc_tracking.json --markdown docs/results/sstc_tracking.md
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

PRESETS = ["bytetrack", "deptr", "cylindtrack", "gated"]
METRICS = ["HOTA", "AssA", "IDF1", "BCIC"]


def tree(data: Path, variant: str, work: Path) -> Path:
    """A MOTChallenge tree of the held-out scenes with this variant's det.txt."""
    root = work / variant
    if root.exists():
        shutil.rmtree(root)
    for det in sorted((data / "dets" / variant).glob("*.txt")):
        scene = data / det.stem
        seq = root / det.stem
        (seq / "det").mkdir(parents=True)
        shutil.copy(scene / "seqinfo.ini", seq / "seqinfo.ini")
        shutil.copy(scene / "ego.txt", seq / "ego.txt")
        (seq / "gt").symlink_to((scene / "gt").resolve())
        shutil.copy(det, seq / "det" / "det.txt")
    return root


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (default DATA/trees)")
    ap.add_argument("--variants", default="reference,base,tm,sga,sstc,tm_offline")
    ap.add_argument("--presets", default=",".join(PRESETS))
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--markdown", type=Path, required=True)
    args = ap.parse_args()
    work = args.work or args.data / "trees"
    results: dict[str, dict[str, dict]] = {}
    for variant in args.variants.split(","):
        if not (args.data / "dets" / variant).is_dir():
            print(f"no detections for {variant}, skipped", file=sys.stderr)
            continue
        root = tree(args.data, variant, work)
        for preset in args.presets.split(","):
            out = work / f"{variant}-{preset}-tracks"
            subprocess.run([str(args.bin), "track", "--detections", str(root), "--out", str(out), "--preset", preset],
                           check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            report = json.loads(subprocess.run([str(args.bin), "eval", "--gt", str(root), "--tracks", str(out), "--json"],
                                               check=True, capture_output=True, text=True).stdout)
            results.setdefault(variant, {})[preset] = {m: report["COMBINED"][m] for m in METRICS}
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    presets = args.presets.split(",")
    lines = ["| detections | " + " | ".join(f"{p} {m}" for p in presets for m in ("IDF1", "HOTA", "AssA", "BCIC")) + " |",
             "|---|" + "---|" * (4 * len(presets))]
    for variant, by_preset in results.items():
        cells = []
        for p in presets:
            r = by_preset[p]
            cells += [f"{r['IDF1']:.2f}", f"{r['HOTA']:.2f}", f"{r['AssA']:.2f}",
                      "-" if r["BCIC"] is None else f"{r['BCIC']:.1f}"]
        lines.append(f"| {variant} | " + " | ".join(cells) + " |")
    args.markdown.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
