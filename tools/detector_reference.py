#!/usr/bin/env python3
"""Independent Python reference for the detector contract of docs/detector.md.

The Rust service (crates/cylindtrack-detector/) and this script implement the same pipeline
from the same page, separately, and the Rust tests compare their outputs:

  1. seam padding          seam_pad()
  2. resize                resize_bilinear(), stretch / letterbox()
  3. normalise             normalise()
  4. run                   onnxruntime, CPUExecutionProvider, one thread
  5. decode                decode_yolo(), decode_detr(), decode_boxes()
  6. NMS                   nms() with planar_iou()
  7. map back              map_back()
  8. seam merge            seam_merge() with hpv_iou() (docs/method.md §1)
  9. keep the best         keep_best()

Everything is plain numpy. Arithmetic is float64 where the page says f64 (the
resampling, the normalisation, the decoding, the geometry); the model's input
tensor is float32. Nothing here is shared with the Rust code: when the two
disagree, one of them misreads the page.

Subcommands:

  make-models --out DIR        small deterministic synthetic ONNX models,
                               each with its TOML beside it
  decode --model M.onnx [--config M.toml] [--batch-size K]
         [--dump-input X.npy] IMAGE...
                               run the pipeline, print JSON on stdout;
                               IMAGE is a PNG, or raw RGB8 as PATH.rgb:WxH
  selftest                     brute-force and property checks of this file

Output of `decode`:

  {"images": [{"path": P, "width": W, "height": H,
               "detections": [{"x": .., "y": .., "w": .., "h": ..,
                               "score": .., "class": int,
                               "depth": float or null}, ...]}, ...]}

Detections are in frame pixels (left, top, width, height), in the final
order of step 9 (score descending, ties in candidate order).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import tempfile
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

TAU = 2.0 * math.pi
HPV_EPS = 1e-12  # the epsilon of docs/method.md §1's periodic IoU


# ---------------------------------------------------------------------------
# Configuration (the TOML file of docs/detector.md)
# ---------------------------------------------------------------------------

_TOP_KEYS = {
    "input", "layout", "width", "height", "colour", "scale", "mean", "std",
    "resize", "letterbox_fill", "classes", "decoder", "seam",
}
_DECODER_KEYS = {
    "kind", "output", "boxes", "logits", "depth", "activation", "transposed",
    "score_threshold", "nms_iou", "max_detections",
}
_SEAM_KEYS = {"pad"}


class ConfigError(ValueError):
    pass


@dataclass
class DetectorConfig:
    input: str
    width: int
    height: int
    kind: str
    layout: str = "nchw"
    colour: str = "rgb"
    scale: float = 0.00392156862745098
    mean: tuple = (0.0, 0.0, 0.0)
    std: tuple = (1.0, 1.0, 1.0)
    resize: str = "stretch"
    letterbox_fill: int = 114
    classes: tuple = ()  # empty keeps every class (docs/detector.md)
    output: str = "output0"
    boxes: str = "boxes"
    logits: str = "logits"
    depth: str | None = None
    activation: str = "sigmoid"
    transposed: bool = False
    score_threshold: float = 0.1
    nms_iou: float | None = None
    max_detections: int = 300
    seam_pad: float = 0.0

    @staticmethod
    def from_toml(text: str) -> "DetectorConfig":
        doc = tomllib.loads(text)
        _no_unknown(doc, _TOP_KEYS, "top level")
        dec = doc.get("decoder")
        if not isinstance(dec, dict):
            raise ConfigError("missing [decoder] table")
        _no_unknown(dec, _DECODER_KEYS, "[decoder]")
        seam = doc.get("seam", {})
        if not isinstance(seam, dict):
            raise ConfigError("[seam] must be a table")
        _no_unknown(seam, _SEAM_KEYS, "[seam]")
        for key in ("input", "width", "height"):
            if key not in doc:
                raise ConfigError(f"missing required key `{key}`")
        if "kind" not in dec:
            raise ConfigError("missing required key `[decoder] kind`")

        kind = dec["kind"]
        if kind not in ("yolo", "detr", "boxes"):
            raise ConfigError(f"[decoder] kind must be yolo, detr or boxes, not {kind!r}")
        cfg = DetectorConfig(
            input=str(doc["input"]),
            width=_pos_int(doc["width"], "width"),
            height=_pos_int(doc["height"], "height"),
            kind=kind,
        )
        cfg.layout = _choice(doc.get("layout", cfg.layout), ("nchw", "nhwc"), "layout")
        cfg.colour = _choice(doc.get("colour", cfg.colour), ("rgb", "bgr"), "colour")
        cfg.scale = float(doc.get("scale", cfg.scale))
        cfg.mean = _triple(doc.get("mean", cfg.mean), "mean")
        cfg.std = _triple(doc.get("std", cfg.std), "std")
        if any(s == 0.0 for s in cfg.std):
            raise ConfigError("std must not contain 0")
        cfg.resize = _choice(doc.get("resize", cfg.resize), ("stretch", "letterbox"), "resize")
        fill = doc.get("letterbox_fill", cfg.letterbox_fill)
        if not isinstance(fill, int) or not 0 <= fill <= 255:
            raise ConfigError("letterbox_fill must be an integer in 0..=255")
        cfg.letterbox_fill = fill
        classes = doc.get("classes", list(cfg.classes))
        if not isinstance(classes, list) or not all(isinstance(c, int) and c >= 0 for c in classes):
            raise ConfigError("classes must be a list of non-negative integers")
        cfg.classes = tuple(sorted(set(classes)))

        cfg.output = str(dec.get("output", cfg.output))
        cfg.boxes = str(dec.get("boxes", cfg.boxes))
        cfg.logits = str(dec.get("logits", cfg.logits))
        cfg.depth = str(dec["depth"]) if "depth" in dec else None
        cfg.activation = _choice(dec.get("activation", cfg.activation), ("sigmoid", "softmax"),
                                 "[decoder] activation")
        transposed = dec.get("transposed", cfg.transposed)
        if not isinstance(transposed, bool):
            raise ConfigError("[decoder] transposed must be a boolean")
        cfg.transposed = transposed
        cfg.score_threshold = float(dec.get("score_threshold", cfg.score_threshold))
        if "nms_iou" in dec:
            cfg.nms_iou = float(dec["nms_iou"])
        else:
            cfg.nms_iou = 0.7 if kind == "yolo" else None
        cfg.max_detections = _pos_int(dec.get("max_detections", cfg.max_detections),
                                      "[decoder] max_detections", allow_zero=True)
        cfg.seam_pad = float(seam.get("pad", cfg.seam_pad))
        if not (cfg.seam_pad >= 0.0 and math.isfinite(cfg.seam_pad)):
            raise ConfigError("[seam] pad must be finite and >= 0")
        return cfg

    @property
    def keep_all_classes(self) -> bool:
        return len(self.classes) == 0


def _no_unknown(table: dict, allowed: set, where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"unknown key(s) at {where}: {', '.join(unknown)}")


def _pos_int(v, name: str, allow_zero: bool = False) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or v < (0 if allow_zero else 1):
        raise ConfigError(f"{name} must be a {'non-negative' if allow_zero else 'positive'} integer")
    return v


def _choice(v, options: tuple, name: str) -> str:
    if v not in options:
        raise ConfigError(f"{name} must be one of {', '.join(options)}, not {v!r}")
    return v


def _triple(v, name: str) -> tuple:
    if not isinstance(v, list | tuple) or len(v) != 3:
        raise ConfigError(f"{name} must be a list of 3 numbers")
    return tuple(float(x) for x in v)


def round_half_away(x: float) -> int:
    """Round to nearest, halves away from zero (Rust's f64::round), not Python's
    banker's rounding."""
    return int(math.copysign(math.floor(abs(x) + 0.5), x))


# ---------------------------------------------------------------------------
# Steps 1-3: preprocessing
# ---------------------------------------------------------------------------

@dataclass
class Transform:
    """What step 7 needs to map model-input pixels back to the frame."""
    frame_w: int
    frame_h: int
    p: int          # seam padding columns on each side
    sx: float
    sy: float
    ox: int
    oy: int


def seam_pad(img: np.ndarray, pad: float) -> tuple[np.ndarray, int]:
    """Step 1: wrap-pad p = round(pad W) columns on both sides. Column j of the
    result is column (j - p) mod W of the frame."""
    w = img.shape[1]
    p = round_half_away(pad * w) if pad > 0 else 0
    if p == 0:
        return img, 0
    cols = (np.arange(w + 2 * p) - p) % w
    return img[:, cols], p


def resize_bilinear(src: np.ndarray, tw: int, th: int) -> np.ndarray:
    """Step 2 resampling: half-pixel centres, no antialiasing, float64 from the
    u8 values, not rounded. `src` is (sh, sw, C); returns (th, tw, C) float64."""
    sh, sw = src.shape[:2]
    s = src.astype(np.float64)
    if (sw, sh) == (tw, th):
        return s.copy()

    def axis(t: int, n: int):
        u = (np.arange(t, dtype=np.float64) + 0.5) * n / t - 0.5
        u = np.clip(u, 0.0, n - 1)
        i0 = np.floor(u).astype(np.int64)
        i1 = np.minimum(i0 + 1, n - 1)
        return i0, i1, u - i0

    x0, x1, a = axis(tw, sw)
    y0, y1, b = axis(th, sh)
    a = a[None, :, None]
    b = b[:, None, None]
    r0 = s[y0]  # (th, sw, C)
    r1 = s[y1]
    top = (1.0 - a) * r0[:, x0] + a * r0[:, x1]
    bot = (1.0 - a) * r1[:, x0] + a * r1[:, x1]
    return (1.0 - b) * top + b * bot


def stretch(padded: np.ndarray, w: int, h: int) -> tuple[np.ndarray, float, float, int, int]:
    """Step 2, `stretch`: the whole padded image to w x h."""
    ph, pw = padded.shape[:2]
    return resize_bilinear(padded, w, h), w / pw, h / ph, 0, 0


def letterbox(padded: np.ndarray, w: int, h: int, fill: int) -> tuple[np.ndarray, float, float, int, int]:
    """Step 2, `letterbox`: keep the aspect ratio, centre, fill the rest."""
    ph, pw = padded.shape[:2]
    r = min(w / pw, h / ph)
    # At least one pixel each way (the page does not say; only extreme aspect
    # ratios reach it).
    nw = min(w, max(1, round_half_away(pw * r)))
    nh = min(h, max(1, round_half_away(ph * r)))
    ox = (w - nw) // 2
    oy = (h - nh) // 2
    canvas = np.full((h, w, padded.shape[2]), float(fill), dtype=np.float64)
    canvas[oy:oy + nh, ox:ox + nw] = resize_bilinear(padded, nw, nh)
    return canvas, r, r, ox, oy


def normalise(rgb: np.ndarray, cfg: DetectorConfig) -> np.ndarray:
    """Step 3: channels to the model's order, (v scale - mean) / std in f64,
    stored as f32, laid out as the model wants (without the batch axis)."""
    x = rgb[..., ::-1] if cfg.colour == "bgr" else rgb
    mean = np.asarray(cfg.mean, dtype=np.float64)
    std = np.asarray(cfg.std, dtype=np.float64)
    x = ((x * cfg.scale - mean) / std).astype(np.float32)
    if cfg.layout == "nchw":
        x = np.transpose(x, (2, 0, 1))
    return np.ascontiguousarray(x)


def preprocess(img: np.ndarray, cfg: DetectorConfig) -> tuple[np.ndarray, Transform]:
    """Steps 1-3 for one RGB8 frame (H, W, 3)."""
    fh, fw = img.shape[:2]
    padded, p = seam_pad(img, cfg.seam_pad)
    if cfg.resize == "stretch":
        resized, sx, sy, ox, oy = stretch(padded, cfg.width, cfg.height)
    else:
        resized, sx, sy, ox, oy = letterbox(padded, cfg.width, cfg.height, cfg.letterbox_fill)
    return normalise(resized, cfg), Transform(fw, fh, p, sx, sy, ox, oy)


# ---------------------------------------------------------------------------
# Step 5: decoders. Each returns candidates of one image as a dict of arrays:
# x1, y1, x2, y2, score (f64), cls (int64), depth (f64 or None), in candidate
# order, already filtered by class and by score_threshold.
# ---------------------------------------------------------------------------

def _kept_class_argmax(probs: np.ndarray, cfg: DetectorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Class = the kept class with the highest score (lowest index on ties);
    score = that score. probs is (N, C)."""
    n_cls = probs.shape[1]
    if cfg.keep_all_classes:
        kept = np.arange(n_cls)
    else:
        bad = [c for c in cfg.classes if c >= n_cls]
        if bad:
            raise ConfigError(f"classes {bad} out of range: the model has {n_cls} classes")
        kept = np.asarray(cfg.classes, dtype=np.int64)
    sub = probs[:, kept]
    # np.argmax returns the first maximum, and `kept` is ascending. A NaN row
    # gives a NaN score, which the threshold below drops.
    j = np.argmax(sub, axis=1)
    return kept[j].astype(np.int64), sub[np.arange(len(sub)), j]


def _centre_to_corners(cx, cy, bw, bh) -> dict:
    return {"x1": cx - bw / 2.0, "y1": cy - bh / 2.0, "x2": cx + bw / 2.0, "y2": cy + bh / 2.0}


def _threshold(c: dict, cfg: DetectorConfig, extra_keep: np.ndarray | None = None) -> dict:
    keep = c["score"] >= cfg.score_threshold  # NaN scores fail this
    if extra_keep is not None:
        keep &= extra_keep
    return {k: (v[keep] if v is not None else None) for k, v in c.items()}


def decode_yolo(out: np.ndarray, cfg: DetectorConfig) -> dict:
    """`out` is one image's output: (4+C, N), or (N, 4+C) when transposed."""
    o = np.asarray(out, dtype=np.float64)
    if o.ndim != 2:
        raise ValueError(f"yolo output must be [B, 4+C, N], got a rank-{o.ndim + 1} tensor")
    if cfg.transposed:
        o = o.T
    if o.shape[0] < 5:
        raise ValueError(f"yolo output has {o.shape[0]} rows, needs 4 + C with C >= 1")
    cls, score = _kept_class_argmax(o[4:].T, cfg)
    c = _centre_to_corners(o[0], o[1], o[2], o[3])
    c.update(score=score, cls=cls, depth=None)
    return _threshold(c, cfg)


def sigmoid(x: np.ndarray) -> np.ndarray:
    # Two branches so that neither overflows.
    out = np.empty_like(x)
    pos = x >= 0
    out[pos] = 1.0 / (1.0 + np.exp(-x[pos]))
    e = np.exp(x[~pos])
    out[~pos] = e / (1.0 + e)
    return out


def softmax(x: np.ndarray) -> np.ndarray:
    m = np.max(x, axis=-1, keepdims=True)
    e = np.exp(x - m)
    return e / np.sum(e, axis=-1, keepdims=True)


def decode_detr(boxes: np.ndarray, logits: np.ndarray, depth: np.ndarray | None,
                cfg: DetectorConfig) -> dict:
    """boxes (Q, 4) normalised cxcywh, logits (Q, C), depth (Q, 1) or None."""
    b = np.asarray(boxes, dtype=np.float64)
    lg = np.asarray(logits, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != 4:
        raise ValueError(f"detr boxes must be [B, Q, 4], got per-image shape {b.shape}")
    if lg.ndim != 2 or lg.shape[0] != b.shape[0]:
        raise ValueError(f"detr logits must be [B, Q, C], got per-image shape {lg.shape}")
    if cfg.activation == "sigmoid":
        probs = sigmoid(lg)
    else:
        if lg.shape[1] < 2:
            raise ValueError("softmax detr needs C >= 2 (the last class is no-object)")
        probs = softmax(lg)[:, :-1]
    cls, score = _kept_class_argmax(probs, cfg)
    w, h = cfg.width, cfg.height
    c = _centre_to_corners(b[:, 0] * w, b[:, 1] * h, b[:, 2] * w, b[:, 3] * h)
    d = None
    if depth is not None:
        d = np.asarray(depth, dtype=np.float64)
        if d.ndim != 2 or d.shape != (b.shape[0], 1):
            raise ValueError(f"detr depth must be [B, Q, 1], got per-image shape {d.shape}")
        d = d[:, 0]
    c.update(score=score, cls=cls, depth=d)
    return _threshold(c, cfg)


def decode_boxes(out: np.ndarray, cfg: DetectorConfig) -> dict:
    """`out` (N, 6|7): x1, y1, x2, y2, score, class[, depth] in input pixels."""
    o = np.asarray(out, dtype=np.float64)
    if o.ndim != 2 or o.shape[1] not in (6, 7):
        raise ValueError(f"boxes output must be [B, N, 6|7], got per-image shape {o.shape}")
    # round() half away from zero, as Rust's f64::round; NaN classes are dropped.
    raw = o[:, 5]
    finite = np.isfinite(raw)
    cls = np.where(finite, np.copysign(np.floor(np.abs(np.where(finite, raw, 0.0)) + 0.5), raw), -1)
    cls = cls.astype(np.int64)
    if cfg.keep_all_classes:
        keep = finite.copy()
    else:
        keep = finite & np.isin(cls, np.asarray(cfg.classes, dtype=np.int64))
    c = {"x1": o[:, 0], "y1": o[:, 1], "x2": o[:, 2], "y2": o[:, 3],
         "score": o[:, 4], "cls": cls, "depth": o[:, 6] if o.shape[1] == 7 else None}
    return _threshold(c, cfg, keep)


# ---------------------------------------------------------------------------
# Steps 6 and 8: greedy suppression, planar and periodic
# ---------------------------------------------------------------------------

def planar_iou(a: tuple, b: tuple) -> float:
    """IoU of corner boxes (x1, y1, x2, y2), continuous (no +1). A degenerate
    union gives 0."""
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    if iw <= 0.0 or ih <= 0.0:
        return 0.0
    inter = iw * ih
    area_a = max(a[2] - a[0], 0.0) * max(a[3] - a[1], 0.0)
    area_b = max(b[2] - b[0], 0.0) * max(b[3] - b[1], 0.0)
    union = area_a + area_b - inter
    return inter / union if union > 0.0 else 0.0


def wrap_angle(d: float) -> float:
    """docs/method.md §1: wrap(d) = ((d + pi) mod 2 pi) - pi, in [-pi, pi)."""
    return ((d + math.pi) % TAU) - math.pi


def circular_intersection(c1: float, l1: float, c2: float, l2: float) -> float:
    """Length of the intersection of the arcs [c - l/2, c + l/2] on a circle of
    circumference 2 pi. Both meeting sides count, capped at min(l1, l2)."""
    d = wrap_angle(c2 - c1)
    total = 0.0
    for k in (-1, 0, 1):  # arc 2 in the frame of arc 1, and its two neighbours
        c = d + k * TAU
        total += max(0.0, min(l1 / 2.0, c + l2 / 2.0) - max(-l1 / 2.0, c - l2 / 2.0))
    return min(total, l1, l2)


def hpv_iou(a: tuple, b: tuple, frame_w: float) -> float:
    """docs/method.md §1 `hpv` of two frame boxes (x, y, w, h): circular longitude
    intervals times pixel rows, eps 1e-12 in the union."""
    def record(bx):
        x, y, w, h = bx
        theta = TAU * ((x + w / 2.0) / frame_w - 0.5)
        return theta, TAU * w / frame_w, y, h

    ta, da, ya, ha = record(a)
    tb, db, yb, hb = record(b)
    lt = circular_intersection(ta, da, tb, db)
    ly = max(0.0, min(ya + ha, yb + hb) - max(ya, yb))
    inter = lt * ly
    return inter / (da * ha + db * hb - inter + HPV_EPS)


def greedy_suppress(scores: np.ndarray, classes: np.ndarray, overlap, threshold: float) -> np.ndarray:
    """Per class, in score order (descending; ties by index, stable), drop a
    candidate whose overlap with an already kept one of its class is greater
    than `threshold`. Returns the kept indices in their original order."""
    order = np.argsort(-scores, kind="stable")
    kept_by_class: dict[int, list[int]] = {}
    keep = np.zeros(len(scores), dtype=bool)
    for i in order:
        i = int(i)
        kept = kept_by_class.setdefault(int(classes[i]), [])
        if all(overlap(i, j) <= threshold for j in kept):
            kept.append(i)
            keep[i] = True
    return np.flatnonzero(keep)


def nms(c: dict, iou_threshold: float) -> dict:
    """Step 6 on model-input corners."""
    corners = np.stack([c["x1"], c["y1"], c["x2"], c["y2"]], axis=1)
    idx = greedy_suppress(c["score"], c["cls"],
                          lambda i, j: planar_iou(corners[i], corners[j]), iou_threshold)
    return {k: (v[idx] if v is not None else None) for k, v in c.items()}


# ---------------------------------------------------------------------------
# Step 7: back to the frame
# ---------------------------------------------------------------------------

def map_back(c: dict, t: Transform) -> list[dict]:
    """Input pixels -> frame pixels; rows clipped to [0, H]; empty boxes
    dropped; the box shifted by a multiple of W to put its centre in [0, W)."""
    dets = []
    W, H = float(t.frame_w), float(t.frame_h)
    for i in range(len(c["score"])):
        x1 = (c["x1"][i] - t.ox) / t.sx - t.p
        x2 = (c["x2"][i] - t.ox) / t.sx - t.p
        y1 = min(max((c["y1"][i] - t.oy) / t.sy, 0.0), H)
        y2 = min(max((c["y2"][i] - t.oy) / t.sy, 0.0), H)
        w, h = x2 - x1, y2 - y1
        if not (math.isfinite(x1) and math.isfinite(w) and w > 0.0 and h > 0.0):
            continue
        centre = x1 + w / 2.0
        x = x1 - math.floor(centre / W) * W
        # floor() can leave the centre a rounding error outside [0, W).
        if x + w / 2.0 >= W:
            x -= W
        elif x + w / 2.0 < 0.0:
            x += W
        dets.append({
            "x": x, "y": y1, "w": w, "h": h,
            "score": float(c["score"][i]), "class": int(c["cls"][i]),
            "depth": float(c["depth"][i]) if c["depth"] is not None else None,
        })
    return dets


def seam_merge(dets: list[dict], frame_w: int, threshold: float) -> list[dict]:
    """Step 8: greedy per-class suppression with hpv, in the order of step 7."""
    if not dets:
        return dets
    boxes = [(d["x"], d["y"], d["w"], d["h"]) for d in dets]
    scores = np.array([d["score"] for d in dets], dtype=np.float64)
    classes = np.array([d["class"] for d in dets], dtype=np.int64)
    idx = greedy_suppress(scores, classes,
                          lambda i, j: hpv_iou(boxes[i], boxes[j], frame_w), threshold)
    return [dets[i] for i in idx]


def keep_best(dets: list[dict], n: int) -> list[dict]:
    """Step 9: best n by score, stable."""
    return sorted(dets, key=lambda d: -d["score"])[:n]


def postprocess(c: dict, t: Transform, cfg: DetectorConfig) -> list[dict]:
    """Steps 6-9 for one image's candidates."""
    if cfg.nms_iou is not None:
        c = nms(c, cfg.nms_iou)
    dets = map_back(c, t)
    if t.p > 0:
        dets = seam_merge(dets, t.frame_w, cfg.nms_iou if cfg.nms_iou is not None else 0.7)
    return keep_best(dets, cfg.max_detections)


# ---------------------------------------------------------------------------
# Step 4 and the whole pipeline
# ---------------------------------------------------------------------------

class Detector:
    def __init__(self, model_path: str | os.PathLike, config_path: str | os.PathLike | None = None):
        import onnxruntime as ort

        model_path = Path(model_path)
        config_path = Path(config_path) if config_path else model_path.with_suffix(".toml")
        self.cfg = DetectorConfig.from_toml(config_path.read_text())
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(model_path), sess_options=opts,
                                            providers=["CPUExecutionProvider"])
        inputs = {i.name: i for i in self.session.get_inputs()}
        if self.cfg.input not in inputs:
            raise ConfigError(f"model has no input {self.cfg.input!r} (has {sorted(inputs)})")
        shape = inputs[self.cfg.input].shape
        if len(shape) != 4:
            raise ConfigError(f"input {self.cfg.input!r} must be rank 4, is {shape}")
        want = ([3, self.cfg.height, self.cfg.width] if self.cfg.layout == "nchw"
                else [self.cfg.height, self.cfg.width, 3])
        for got, exp in zip(shape[1:], want):
            if isinstance(got, int) and got != exp:
                raise ConfigError(f"input {self.cfg.input!r} has shape {shape}, the TOML says {want}")
        # A fixed batch dimension (an int) forces that batch size.
        self.fixed_batch = shape[0] if isinstance(shape[0], int) else None
        names = {o.name for o in self.session.get_outputs()}
        self.output_names = self._output_names()
        missing = [n for n in self.output_names if n not in names]
        if missing:
            raise ConfigError(f"model has no output(s) {missing} (has {sorted(names)})")

    def _output_names(self) -> list[str]:
        c = self.cfg
        if c.kind == "detr":
            return [c.boxes, c.logits] + ([c.depth] if c.depth is not None else [])
        return [c.output]

    def run(self, batch: np.ndarray) -> list[np.ndarray]:
        """Step 4: one forward pass; pads a short batch up to a fixed batch
        size by repeating its last image (the padding outputs are discarded)."""
        n = batch.shape[0]
        if self.fixed_batch is not None and n != self.fixed_batch:
            if n > self.fixed_batch:
                raise ValueError("batch larger than the model's fixed batch size")
            extra = np.repeat(batch[-1:], self.fixed_batch - n, axis=0)
            batch = np.concatenate([batch, extra], axis=0)
        outs = self.session.run(self.output_names, {self.cfg.input: batch})
        return [o[:n] for o in outs]

    def decode_outputs(self, outs: list[np.ndarray], k: int) -> dict:
        c = self.cfg
        if c.kind == "yolo":
            return decode_yolo(outs[0][k], c)
        if c.kind == "detr":
            depth = outs[2][k] if c.depth is not None else None
            return decode_detr(outs[0][k], outs[1][k], depth, c)
        return decode_boxes(outs[0][k], c)

    def detect(self, images: list[np.ndarray], batch_size: int | None = None,
               inputs_out: list | None = None) -> list[list[dict]]:
        """The whole pipeline over frames (H, W, 3) uint8, `batch_size` images
        per forward pass (None: all at once; the model's fixed size wins)."""
        if self.fixed_batch is not None:
            batch_size = self.fixed_batch
        elif batch_size is None:
            batch_size = max(1, len(images))
        results = []
        for start in range(0, len(images), batch_size):
            chunk = images[start:start + batch_size]
            pre = [preprocess(img, self.cfg) for img in chunk]
            batch = np.stack([x for x, _ in pre])
            if inputs_out is not None:
                inputs_out.append(batch)
            outs = self.run(batch)
            for k, (_, t) in enumerate(pre):
                results.append(postprocess(self.decode_outputs(outs, k), t, self.cfg))
        return results


# ---------------------------------------------------------------------------
# Images
# ---------------------------------------------------------------------------

_RAW_RE = re.compile(r"^(?P<path>.+\.rgb):(?P<w>\d+)x(?P<h>\d+)$")


def load_image(arg: str) -> tuple[str, np.ndarray]:
    """PNG (any mode, converted to RGB by Pillow) or raw RGB8 `PATH.rgb:WxH`.
    Returns (path, (H, W, 3) uint8)."""
    m = _RAW_RE.match(arg)
    if m:
        path, w, h = m["path"], int(m["w"]), int(m["h"])
        data = np.fromfile(path, dtype=np.uint8)
        if w <= 0 or h <= 0 or data.size != w * h * 3:
            raise ValueError(f"{path}: {data.size} bytes, expected {w}x{h}x3 = {w * h * 3}")
        return path, data.reshape(h, w, 3)
    from PIL import Image

    with Image.open(arg) as im:
        return arg, np.asarray(im.convert("RGB"), dtype=np.uint8)


# ---------------------------------------------------------------------------
# Synthetic models
# ---------------------------------------------------------------------------

IR_VERSION = 10
OPSET = 17


def _toml_list(v) -> str:
    return "[" + ", ".join(repr(x) for x in v) + "]"


def _toml_text(top: dict, decoder: dict, seam: dict | None) -> str:
    def fmt(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list | tuple):
            return _toml_list(v)
        return repr(v)

    lines = [f"{k} = {fmt(v)}" for k, v in top.items()]
    lines += ["", "[decoder]"] + [f"{k} = {fmt(v)}" for k, v in decoder.items()]
    if seam is not None:
        lines += ["", "[seam]"] + [f"{k} = {fmt(v)}" for k, v in seam.items()]
    return "\n".join(lines) + "\n"


class _Graph:
    """A tiny builder over onnx.helper: named nodes, float32 initialisers."""

    def __init__(self, name: str):
        from onnx import helper

        self.h = helper
        self.name = name
        self.nodes = []
        self.inits = []
        self.n = 0

    def const(self, value, dtype=np.float32) -> str:
        from onnx import numpy_helper

        self.n += 1
        name = f"c{self.n}"
        self.inits.append(numpy_helper.from_array(np.asarray(value, dtype=dtype), name))
        return name

    def op(self, op_type: str, inputs: list[str], n_out: int = 1, out: list[str] | None = None, **attrs):
        self.n += 1
        outs = out or [f"t{self.n}_{k}" for k in range(n_out)]
        self.nodes.append(self.h.make_node(op_type, inputs, outs, name=f"n{self.n}_{op_type}", **attrs))
        return outs[0] if len(outs) == 1 else outs

    def model(self, inp: tuple, outs: list[tuple]):
        import onnx
        from onnx import TensorProto

        h = self.h
        graph = h.make_graph(
            self.nodes, self.name,
            [h.make_tensor_value_info(inp[0], TensorProto.FLOAT, inp[1])],
            [h.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in outs],
            initializer=self.inits,
        )
        m = h.make_model(graph, producer_name="cylindtrack-detector-reference",
                         opset_imports=[h.make_opsetid("", OPSET)])
        m.ir_version = IR_VERSION
        onnx.checker.check_model(m, full_check=True)
        return m


def _head(g: _Graph, x: str, kernel: tuple, channels: int, rng: np.random.Generator,
          weight_std: float, bias) -> str:
    """AveragePool to a grid, minus the image's mean colour (so that the
    features are the local contrast, centred on 0), then a 1x1 Conv with fixed
    random weights."""
    pooled = g.op("AveragePool", [x], kernel_shape=list(kernel), strides=list(kernel))
    pooled = g.op("Sub", [pooled, g.op("GlobalAveragePool", [x])])
    wgt = g.const(rng.normal(0.0, weight_std, size=(channels, 3, 1, 1)))
    b = g.const(np.asarray(bias, dtype=np.float64) + rng.normal(0.0, 0.3, size=channels))
    return g.op("Conv", [pooled, wgt, b])


def _grid_xy(gh: int, gw: int) -> np.ndarray:
    """(1, 2, gh, gw): channel 0 the cell column, channel 1 the cell row."""
    gy, gx = np.meshgrid(np.arange(gh), np.arange(gw), indexing="ij")
    return np.stack([gx, gy])[None].astype(np.float32)


def build_yolo(transposed: bool, seed: int):
    """[B,3,64,96] -> 8x12 grid (stride 8), N = 96 anchors, C = 3 classes."""
    rng = np.random.default_rng(seed)
    h, w, stride, n_cls = 64, 96, 8, 3
    gh, gw = h // stride, w // stride
    g = _Graph("yolo_t" if transposed else "yolo")
    # bias: centre offsets 0, sizes small, class scores mostly low
    conv = _head(g, "images", (stride, stride), 4 + n_cls, rng, 8.0, [0, 0, 0, 0, -0.2, -0.4, -0.2])
    s = g.op("Sigmoid", [conv])
    xy, wh, cls = g.op("Split", [s, g.const([2, 2, n_cls], np.int64)], n_out=3, axis=1)
    xy = g.op("Mul", [g.op("Add", [xy, g.const(_grid_xy(gh, gw))]), g.const(float(stride))])
    wh = g.op("Mul", [wh, g.const(np.array([36.0, 44.0]).reshape(1, 2, 1, 1))])
    cat = g.op("Concat", [xy, wh, cls], axis=1)
    n = gh * gw
    if transposed:
        flat = g.op("Reshape", [cat, g.const([0, 4 + n_cls, n], np.int64)])
        g.op("Transpose", [flat], out=["output0"], perm=[0, 2, 1])
        out_shape = ["batch", n, 4 + n_cls]
    else:
        g.op("Reshape", [cat, g.const([0, 4 + n_cls, n], np.int64)], out=["output0"])
        out_shape = ["batch", 4 + n_cls, n]
    model = g.model(("images", ["batch", 3, h, w]), [("output0", out_shape)])
    top = {"input": "images", "layout": "nchw", "width": w, "height": h, "colour": "bgr",
           "scale": 1.0 / 255.0, "mean": [0.1, 0.2, 0.3], "std": [0.9, 1.1, 1.2],
           "resize": "letterbox", "letterbox_fill": 114, "classes": [0, 2]}
    dec = {"kind": "yolo", "output": "output0", "transposed": transposed,
           "score_threshold": 0.3, "nms_iou": 0.5, "max_detections": 40}
    return model, _toml_text(top, dec, None)


def build_detr(softmax_head: bool, seed: int):
    """[B,3,48,128] -> 8x8 grid, Q = 64 queries. sigmoid: C = 2 + depth;
    softmax: C = 3 (last = no object), no depth."""
    rng = np.random.default_rng(seed)
    h, w, gh, gw = 48, 128, 8, 8
    n_cls = 3 if softmax_head else 2
    has_depth = not softmax_head
    q = gh * gw
    ch = 4 + n_cls + (1 if has_depth else 0)
    g = _Graph("detr_softmax" if softmax_head else "detr")
    cls_bias = [0.3, 0.0, 1.0] if softmax_head else [-2.0, -2.3]
    conv = _head(g, "images", (h // gh, w // gw), ch, rng, 1.2,
                 [0, 0, 0, 0] + cls_bias + ([0.0] if has_depth else []))
    splits = [2, 2, n_cls] + ([1] if has_depth else [])
    parts = g.op("Split", [conv, g.const(splits, np.int64)], n_out=len(splits), axis=1)
    cxcy = g.op("Div", [g.op("Add", [g.op("Sigmoid", [parts[0]]), g.const(_grid_xy(gh, gw))]),
                        g.const(np.array([gw, gh], dtype=np.float64).reshape(1, 2, 1, 1))])
    # bw up to 0.25 of the input width, bh up to 0.6 of its height
    bwh = g.op("Mul", [g.op("Sigmoid", [parts[1]]), g.const(np.array([0.25, 0.6]).reshape(1, 2, 1, 1))])

    def to_bqk(t: str, k: int, name: str):
        flat = g.op("Reshape", [t, g.const([0, k, q], np.int64)])
        g.op("Transpose", [flat], out=[name], perm=[0, 2, 1])

    to_bqk(g.op("Concat", [cxcy, bwh], axis=1), 4, "boxes")
    to_bqk(parts[2], n_cls, "logits")
    outs = [("boxes", ["batch", q, 4]), ("logits", ["batch", q, n_cls])]
    if has_depth:
        depth = g.op("Add", [g.op("Mul", [g.op("Sigmoid", [parts[3]]), g.const(9.0)]), g.const(1.0)])
        to_bqk(depth, 1, "depth")
        outs.append(("depth", ["batch", q, 1]))
    model = g.model(("images", ["batch", 3, h, w]), outs)
    top = {"input": "images", "layout": "nchw", "width": w, "height": h, "colour": "rgb",
           "scale": 1.0 / 255.0, "mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225],
           "resize": "stretch", "classes": []}
    dec = {"kind": "detr", "boxes": "boxes", "logits": "logits"}
    if has_depth:
        dec["depth"] = "depth"
    dec["activation"] = "softmax" if softmax_head else "sigmoid"
    dec["score_threshold"] = 0.45 if softmax_head else 0.2
    if not softmax_head:
        dec["nms_iou"] = 0.6
    dec["max_detections"] = 100
    return model, _toml_text(top, dec, {"pad": 0.125})


def build_boxes(fixed_batch: bool, seed: int):
    """[B,3,64,64] -> 8x8 grid, N = 64 rows of x1,y1,x2,y2,score,class[,depth]."""
    rng = np.random.default_rng(seed)
    h = w = 64
    stride = 8
    gh, gw = h // stride, w // stride
    n = gh * gw
    has_depth = not fixed_batch
    cols = 7 if has_depth else 6
    g = _Graph("boxes_b1" if fixed_batch else "boxes")
    conv = _head(g, "images", (stride, stride), cols, rng, 3.0, [0, 0, 0, 0, -0.5, 0.0, 0.0][:cols])
    s = g.op("Sigmoid", [conv])
    splits = [2, 2, 1, 1] + ([1] if has_depth else [])
    parts = g.op("Split", [s, g.const(splits, np.int64)], n_out=len(splits), axis=1)
    centre = g.op("Mul", [g.op("Add", [parts[0], g.const(_grid_xy(gh, gw))]), g.const(float(stride))])
    half = g.op("Add", [g.op("Mul", [parts[1], g.const(14.0)]), g.const(2.0)])  # w, h in [4, 32]
    lo = g.op("Sub", [centre, half])
    hi = g.op("Add", [centre, half])
    cls = g.op("Round", [parts[3]])  # {0, 1} as float
    pieces = [lo, hi, parts[2], cls]
    if has_depth:
        pieces.append(g.op("Add", [g.op("Mul", [parts[4], g.const(9.0)]), g.const(1.0)]))
    cat = g.op("Concat", pieces, axis=1)
    flat = g.op("Reshape", [cat, g.const([0, cols, n], np.int64)])
    g.op("Transpose", [flat], out=["output0"], perm=[0, 2, 1])
    b = 1 if fixed_batch else "batch"
    model = g.model(("images", [b, 3, h, w]), [("output0", [b, n, cols])])
    top = {"input": "images", "layout": "nchw", "width": w, "height": h, "colour": "rgb",
           "scale": 1.0 / 255.0, "mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0],
           "resize": "stretch", "classes": [1]}
    dec = {"kind": "boxes", "output": "output0", "score_threshold": 0.25, "max_detections": 300}
    return model, _toml_text(top, dec, None)


def build_detr_stream():
    """A stateful `detr` model ([stream] contract) whose depth carries its
    history exactly: [B,3,32,64] + `state` [B,2,4] -> 4 fixed boxes, two of
    them confident; with x_t the mean of the frame's input tensor,
    depth[q] = 1 + x_t + 0.5 state[1,q] + 0.25 state[0,q] and the new state
    is (state[1], x_t). A frame fed another sequence's state, or a state
    advanced twice, shows in the depth."""
    h, w, q = 32, 64, 4
    g = _Graph("detr_stream")
    x = g.op("ReduceMean", ["images"], axes=[1, 2, 3], keepdims=0)  # [B]
    xq = g.op("Unsqueeze", [x, g.const([1, 2], np.int64)])  # [B,1,1]
    x_row = g.op("Add", [xq, g.const(np.zeros((1, 1, q)))])  # [B,1,Q]
    older = g.op("Slice", ["state", g.const([0], np.int64), g.const([1], np.int64), g.const([1], np.int64)])
    newer = g.op("Slice", ["state", g.const([1], np.int64), g.const([2], np.int64), g.const([1], np.int64)])
    depth = g.op("Add", [g.op("Add", [x_row, g.const(1.0)]),
                         g.op("Add", [g.op("Mul", [newer, g.const(0.5)]), g.op("Mul", [older, g.const(0.25)])])])
    g.op("Transpose", [depth], out=["depth"], perm=[0, 2, 1])
    g.op("Concat", [newer, x_row], out=["state_out"], axis=1)
    zero = g.op("Mul", [xq, g.const(0.0)])  # [B,1,1], for the batch dimension
    boxes = np.array([[[0.125 + 0.25 * k, 0.5, 0.1, 0.5] for k in range(q)]])
    g.op("Add", [g.const(boxes), zero], out=["boxes"])
    g.op("Add", [g.const(np.array([[[5.0], [-10.0], [5.0], [-10.0]]])), zero], out=["logits"])
    import onnx
    from onnx import TensorProto

    hh = g.h
    graph = hh.make_graph(
        g.nodes, g.name,
        [hh.make_tensor_value_info("images", TensorProto.FLOAT, ["batch", 3, h, w]),
         hh.make_tensor_value_info("state", TensorProto.FLOAT, ["batch", 2, q])],
        [hh.make_tensor_value_info("boxes", TensorProto.FLOAT, ["batch", q, 4]),
         hh.make_tensor_value_info("logits", TensorProto.FLOAT, ["batch", q, 1]),
         hh.make_tensor_value_info("depth", TensorProto.FLOAT, ["batch", q, 1]),
         hh.make_tensor_value_info("state_out", TensorProto.FLOAT, ["batch", 2, q])],
        initializer=g.inits,
    )
    model = hh.make_model(graph, producer_name="cylindtrack-detector-reference",
                          opset_imports=[hh.make_opsetid("", OPSET)])
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model, full_check=True)
    top = {"input": "images", "layout": "nchw", "width": w, "height": h, "colour": "rgb",
           "scale": 1.0 / 255.0, "mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0],
           "resize": "stretch", "classes": []}
    dec = {"kind": "detr", "boxes": "boxes", "logits": "logits", "depth": "depth",
           "activation": "sigmoid", "score_threshold": 0.5, "max_detections": 10}
    text = _toml_text(top, dec, None)
    text += "\n[stream]\nreset_gap = 2\n\n[[stream.state]]\ninput = \"state\"\noutput = \"state_out\"\n" \
            "shape = [2, 4]\ninitial = 0.5\n"
    return model, text


MODELS = {
    "yolo": lambda: build_yolo(False, 1),
    "yolo_t": lambda: build_yolo(True, 1),      # same weights as yolo
    "detr": lambda: build_detr(False, 2),
    "detr_softmax": lambda: build_detr(True, 3),
    "boxes": lambda: build_boxes(False, 4),
    "boxes_b1": lambda: build_boxes(True, 5),
}


def make_models(out: Path) -> list[Path]:
    import onnx

    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, build in MODELS.items():
        model, toml_text = build()
        onnx.save_model(model, out / f"{name}.onnx")
        (out / f"{name}.toml").write_text(toml_text)
        DetectorConfig.from_toml(toml_text)  # the TOML we write must parse
        written.append(out / f"{name}.onnx")
    # The stateful model is for the service's own stream tests; this
    # reference's pipeline does not feed state, so it is not in MODELS.
    model, toml_text = build_detr_stream()
    onnx.save_model(model, out / "detr_stream.onnx")
    (out / "detr_stream.toml").write_text(toml_text)
    written.append(out / "detr_stream.onnx")
    return written


# ---------------------------------------------------------------------------
# Self-test
# ---------------------------------------------------------------------------

def synthetic_image(w: int, h: int, seed: int, n_blobs: int = 12) -> np.ndarray:
    """Smooth random colour blobs on a gradient; horizontally periodic (an ERP
    frame: blobs wrap over the seam)."""
    rng = np.random.default_rng(seed)
    xs = np.arange(w, dtype=np.float64)[None, :]
    ys = np.arange(h, dtype=np.float64)[:, None]
    img = np.empty((h, w, 3))
    img[:] = rng.uniform(40, 200, size=3)
    img += (ys / h * rng.uniform(-60, 60))[..., None]
    for _ in range(n_blobs):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        sx, sy = rng.uniform(0.02, 0.12) * w, rng.uniform(0.05, 0.3) * h
        dx = (xs - cx + w / 2) % w - w / 2  # periodic distance
        weight = np.exp(-0.5 * ((dx / sx) ** 2 + ((ys - cy) / sy) ** 2))
        img += weight[..., None] * rng.uniform(-150, 150, size=3)
    img += rng.normal(0, 4, size=img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _dense_hpv(a: tuple, b: tuple, W: float, n: int = 400_000) -> float:
    """hpv by sampling the circle densely (mid-points of n columns)."""
    x = (np.arange(n) + 0.5) * W / n
    cov_a = ((x - a[0]) % W) < a[2]
    cov_b = ((x - b[0]) % W) < b[2]
    lt = np.count_nonzero(cov_a & cov_b) * TAU / n
    ly = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    da, db = TAU * a[2] / W, TAU * b[2] / W
    inter = lt * ly
    return inter / (da * a[3] + db * b[3] - inter + HPV_EPS)


def _naive_resize(src: np.ndarray, tw: int, th: int) -> np.ndarray:
    """Loop transcription of docs/detector.md step 2, to check the vectorised one."""
    sh, sw = src.shape[:2]
    out = np.zeros((th, tw, src.shape[2]))
    for Y in range(th):
        v = min(max((Y + 0.5) * sh / th - 0.5, 0.0), sh - 1)
        y0 = math.floor(v)
        y1 = min(y0 + 1, sh - 1)
        bb = v - y0
        for X in range(tw):
            u = min(max((X + 0.5) * sw / tw - 0.5, 0.0), sw - 1)
            x0 = math.floor(u)
            x1 = min(x0 + 1, sw - 1)
            aa = u - x0
            s = src.astype(np.float64)
            out[Y, X] = (1 - bb) * ((1 - aa) * s[y0, x0] + aa * s[y0, x1]) + \
                bb * ((1 - aa) * s[y1, x0] + aa * s[y1, x1])
    return out


class _Checks:
    def __init__(self):
        self.failed = 0
        self.passed = 0

    def __call__(self, ok: bool, what: str):
        if ok:
            self.passed += 1
            print(f"  ok    {what}")
        else:
            self.failed += 1
            print(f"  FAIL  {what}")


def selftest(keep_dir: Path | None = None) -> int:
    import time

    check = _Checks()

    print("hpv_iou vs dense sampling (W = 1000):")
    W = 1000.0
    pairs = [
        ((100, 10, 80, 50), (130, 20, 80, 50)),      # away from the seam
        ((-30, 0, 60, 40), (960, 5, 70, 40)),        # both over the seam
        ((980, 0, 50, 40), (0, 0, 40, 40)),          # one wraps, one starts at 0
        ((0, 0, 700, 40), (600, 0, 700, 40)),        # wide: meet on both sides
        ((0, 0, 1000, 40), (300, 10, 200, 20)),      # full circle vs small
        ((0, 0, 1000, 40), (250, 0, 1000, 40)),      # two full circles
        ((100, 0, 50, 40), (600, 0, 50, 40)),        # disjoint
        ((100, 0, 50, 40), (100, 50, 50, 40)),       # vertically disjoint
        ((400, 0, 900, 40), (-450, 3, 950, 30)),     # wide, shifted by -W
    ]
    rng = np.random.default_rng(7)
    for _ in range(12):
        pairs.append(tuple((float(rng.uniform(-1000, 2000)), float(rng.uniform(0, 50)),
                            float(rng.uniform(1, 1000)), float(rng.uniform(1, 50))) for _ in range(2)))
    for a, b in pairs:
        got, ref = hpv_iou(a, b, W), _dense_hpv(a, b, W)
        check(abs(got - ref) <= 2e-4, f"hpv{a}, {b}: {got:.6f} vs dense {ref:.6f}")
        check(abs(hpv_iou(b, a, W) - got) <= 1e-12, "  symmetric")
    a, b = (100.0, 10.0, 80.0, 50.0), (130.0, 20.0, 80.0, 50.0)
    pa = (a[0], a[1], a[0] + a[2], a[1] + a[3])
    pb = (b[0], b[1], b[0] + b[2], b[1] + b[3])
    check(abs(hpv_iou(a, b, W) - planar_iou(pa, pb)) <= 1e-9, "hpv = planar IoU away from the seam")
    check(abs(hpv_iou(a, a, W) - 1.0) <= 1e-9, "hpv of a box with itself is 1")

    print("bilinear resize:")
    src = synthetic_image(37, 23, 3)
    for tw, th in ((16, 9), (50, 31), (37, 23), (5, 40), (1, 1)):
        check(np.allclose(resize_bilinear(src, tw, th), _naive_resize(src, tw, th), rtol=0, atol=1e-9),
              f"vectorised = loop, 37x23 -> {tw}x{th}")
    check(np.array_equal(resize_bilinear(src, 37, 23), src.astype(np.float64)), "same size copies")
    try:
        import cv2

        for tw, th in ((16, 9), (90, 40)):
            ref = cv2.resize(src.astype(np.float32), (tw, th), interpolation=cv2.INTER_LINEAR)
            check(np.allclose(resize_bilinear(src, tw, th), ref, atol=1e-3),
                  f"matches OpenCV INTER_LINEAR (float32) 37x23 -> {tw}x{th}")
    except ImportError:
        print("  (OpenCV not installed: skipped the cross-check)")
    big = synthetic_image(2560, 480, 4, n_blobs=4)
    t0 = time.perf_counter()
    resize_bilinear(big, 640, 160)
    dt = time.perf_counter() - t0
    check(dt < 1.0, f"2560x480 -> 640x160 in {dt * 1000:.0f} ms")

    print("seam padding / letterbox:")
    img = synthetic_image(10, 4, 5)
    padded, p = seam_pad(img, 0.25)
    check(p == 3 and padded.shape[1] == 16, "p = round(0.25 * 10) = 3 (half away from zero)")
    check(np.array_equal(padded[:, 0], img[:, 7]) and np.array_equal(padded[:, 15], img[:, 2]),
          "column j is frame column (j - p) mod W")
    canvas, sx, sy, ox, oy = letterbox(synthetic_image(200, 100, 6), 96, 64, 114)
    check((sx, ox, oy) == (0.48, 0, 8) and np.all(canvas[:8] == 114) and np.all(canvas[56:] == 114),
          "letterbox 200x100 -> 96x64: r = 0.48, ox = 0, oy = 8, fill rows")

    print("config defaults:")
    base = 'input = "images"\nwidth = 64\nheight = 32\n[decoder]\nkind = "%s"\n'
    y, dt_, bx = (DetectorConfig.from_toml(base % k) for k in ("yolo", "detr", "boxes"))
    check(y.nms_iou == 0.7 and dt_.nms_iou is None and bx.nms_iou is None,
          "nms_iou: 0.7 for yolo, none for detr and boxes")
    check(y.classes == (0,) and y.output == "output0" and dt_.depth is None and y.max_detections == 300
          and y.score_threshold == 0.1 and y.seam_pad == 0.0 and y.letterbox_fill == 114,
          "classes [0], output0, no depth, 300, 0.1, pad 0, fill 114")
    try:
        DetectorConfig.from_toml(base % "yolo" + "nms = 0.5\n")
        check(False, "unknown keys are rejected")
    except ConfigError:
        check(True, "unknown keys are rejected")

    print("decoders, map back, seam merge:")
    cfg = DetectorConfig.from_toml(base % "boxes" + "score_threshold = 0.5\n" + "[seam]\n")
    cfg.classes = (1, 3)
    rows = np.array([[0, 0, 4, 4, 0.9, 0.5, 0],    # class 0.5 -> 1 (half away from zero)
                     [0, 0, 4, 4, 0.9, 2.5, 0],    # -> 3
                     [0, 0, 4, 4, 0.9, 1.49, 0],   # -> 1
                     [0, 0, 4, 4, 0.9, 0.49, 0],   # -> 0, not kept
                     [0, 0, 4, 4, 0.5, 1.0, 0],    # score == threshold: kept
                     [0, 0, 4, 4, 0.49, 1.0, 0],   # below: dropped
                     [0, 0, 4, 4, np.nan, 1.0, 0]])
    c = decode_boxes(rows, cfg)
    check(c["cls"].tolist() == [1, 3, 1, 1] and c["score"].tolist() == [0.9, 0.9, 0.9, 0.5],
          "boxes: class rounding, class filter, score >= threshold, NaN dropped")
    cfg.classes = (0, 2)
    probs = np.array([[0.5, 0.9, 0.5], [0.2, 0.1, 0.3], [0.4, 0.4, 0.4]])
    cls_, sc = _kept_class_argmax(probs, cfg)
    check(cls_.tolist() == [0, 2, 0] and sc.tolist() == [0.5, 0.3, 0.4],
          "best kept class, lowest index on ties, unkept class ignored")
    # a frame of W = 100, p = 10, stretch 120 -> 60 (sx = 0.5): a box centred
    # in the right margin comes back at the left edge of the frame.
    t = Transform(frame_w=100, frame_h=50, p=10, sx=0.5, sy=0.5, ox=0, oy=0)
    one = {"x1": np.array([54.0]), "y1": np.array([-2.0]), "x2": np.array([60.0]),
           "y2": np.array([30.0]), "score": np.array([0.8]), "cls": np.array([0]), "depth": None}
    m = map_back(one, t)
    check(len(m) == 1 and m[0]["x"] == -2.0 and m[0]["w"] == 12.0 and m[0]["y"] == 0.0
          and m[0]["h"] == 50.0, "map back: shift by -W, rows clipped to [0, H]")
    twins = [{"x": -2.0, "y": 0.0, "w": 12.0, "h": 40.0, "score": 0.8, "class": 0, "depth": None},
             {"x": 0.0, "y": 0.0, "w": 11.0, "h": 40.0, "score": 0.9, "class": 0, "depth": None},
             {"x": 95.0, "y": 0.0, "w": 10.0, "h": 40.0, "score": 0.7, "class": 1, "depth": None},
             {"x": 95.5, "y": 0.0, "w": 10.0, "h": 40.0, "score": 0.7, "class": 1, "depth": None},
             {"x": 50.0, "y": 0.0, "w": 10.0, "h": 40.0, "score": 0.95, "class": 0, "depth": None}]
    merged = seam_merge(twins, 100, 0.7)
    check([d["score"] for d in merged] == [0.9, 0.7, 0.95] and merged[1]["x"] == 95.0,
          "seam merge: twins over the seam merged, ties keep the earlier, order kept")
    check([d["score"] for d in keep_best(merged, 2)] == [0.95, 0.9], "keep best 2")

    print("pipeline on the synthetic models:")
    with tempfile.TemporaryDirectory() as tmp:
        root = keep_dir or Path(tmp)
        make_models(root / "models")
        sizes = [(200, 100), (512, 128), (2048, 480), (360, 180)]
        images = [synthetic_image(w, h, 10 + i) for i, (w, h) in enumerate(sizes)]
        for name in MODELS:
            det = Detector(root / "models" / f"{name}.onnx")
            cfg = det.cfg
            t0 = time.perf_counter()
            batched = det.detect(images)
            dt = time.perf_counter() - t0
            single = [det.detect([img])[0] for img in images]
            pairs2 = det.detect(images, batch_size=2)
            counts = [len(d) for d in batched]
            n_max = {"yolo": 96, "detr": 64, "boxes": 64}[cfg.kind]
            check(all(0 < c < n_max for c in counts),
                  f"{name}: detections per image {counts} (of {n_max} candidates), {dt * 1000:.0f} ms")
            check(_same(batched, single, 1e-6) and _same(batched, pairs2, 1e-6),
                  f"{name}: batch of 4 = one by one = pairs (1e-6)")
            inside = True
            for img, dets in zip(images, batched):
                H, Wf = img.shape[:2]
                for d in dets:
                    cx = d["x"] + d["w"] / 2
                    inside &= 0 <= d["y"] and d["y"] + d["h"] <= H + 1e-9 and 0 <= cx < Wf
                    inside &= d["w"] > 0 and d["h"] > 0 and 0 <= d["score"] <= 1
            check(inside, f"{name}: boxes within rows [0, H], centres in [0, W), scores in [0, 1]")
            if cfg.resize == "letterbox":
                # the content rectangle of the input maps back onto the frame
                ok = True
                for img in images:
                    H, Wf = img.shape[:2]
                    _, t = preprocess(img, cfg)
                    nw = round_half_away((Wf + 2 * t.p) * t.sx)
                    nh = round_half_away(H * t.sy)
                    rect = {"x1": np.array([float(t.ox)]), "y1": np.array([float(t.oy)]),
                            "x2": np.array([float(t.ox + nw)]), "y2": np.array([float(t.oy + nh)]),
                            "score": np.array([1.0]), "cls": np.array([0]), "depth": None}
                    back = map_back(rect, t)[0]
                    tol = 0.5 / t.sx + 1e-9
                    ok &= abs(back["x"]) <= tol and abs(back["w"] - Wf) <= tol
                    ok &= back["y"] == 0.0 and abs(back["h"] - H) <= 0.5 / t.sy + 1e-9
                check(ok, f"{name}: letterbox content rectangle maps back onto the frame (to half a pixel)")
            stages = _stage_counts(det, images)
            print(f"        {name}: candidates {stages[0]}, after NMS {stages[1]}, after map back "
                  f"{stages[2]}, after seam merge {stages[3]}, final {stages[4]} (summed over images)")
            if name in ("yolo", "detr"):
                what = {"yolo": "NMS", "detr": "seam merge"}[name]
                step = {"yolo": 1, "detr": 3}[name]
                check(stages[step] < stages[step - 1], f"{name}: {what} removes some candidates")
            if name == "yolo":
                check(stages[2] < stages[1], "yolo: map back drops boxes left in the letterbox fill")
                check(stages[4] < stages[3], "yolo: max_detections cuts some images")
            ordered = all(a["score"] >= b["score"] for dets in batched for a, b in zip(dets, dets[1:]))
            check(ordered and all(c <= cfg.max_detections for c in counts),
                  f"{name}: score order, at most max_detections = {cfg.max_detections}")
            kept = set(cfg.classes)
            check(all(not kept or d["class"] in kept for dets in batched for d in dets),
                  f"{name}: only classes {sorted(kept) or 'all'}")
            has_depth = name in ("detr", "boxes")
            check(all((d["depth"] is not None) == has_depth for dets in batched for d in dets),
                  f"{name}: depth {'present' if has_depth else 'null'}")
            if cfg.seam_pad > 0:
                over = sum(1 for img, dets in zip(images, batched) for d in dets
                           if d["x"] < 0 or d["x"] + d["w"] > img.shape[1])
                print(f"        {name}: {over} detections cross the seam")
        # different images give different detections
        det = Detector(root / "models" / "yolo.onnx")
        a = det.detect([synthetic_image(200, 100, 1)])[0]
        b = det.detect([synthetic_image(200, 100, 2)])[0]
        check(not _same([a], [b], 1e-6), "yolo: different images give different detections")
        # yolo and yolo_t are the same network laid out differently
        t = Detector(root / "models" / "yolo_t.onnx").detect(images)
        check(_same(t, det.detect(images), 0.0), "yolo_t (transposed) = yolo exactly")

    print(f"selftest: {check.passed} passed, {check.failed} failed")
    return 1 if check.failed else 0


def _stage_counts(det: Detector, images: list[np.ndarray]) -> list[int]:
    """Candidates left after steps 5, 6, 7, 8 and 9, summed over the images."""
    cfg = det.cfg
    counts = [0] * 5
    for img in images:
        x, t = preprocess(img, cfg)
        c = det.decode_outputs(det.run(x[None]), 0)
        counts[0] += len(c["score"])
        if cfg.nms_iou is not None:
            c = nms(c, cfg.nms_iou)
        counts[1] += len(c["score"])
        d = map_back(c, t)
        counts[2] += len(d)
        if t.p > 0:
            d = seam_merge(d, t.frame_w, cfg.nms_iou if cfg.nms_iou is not None else 0.7)
        counts[3] += len(d)
        counts[4] += len(keep_best(d, cfg.max_detections))
    return counts


def _same(a: list[list[dict]], b: list[list[dict]], tol: float) -> bool:
    if len(a) != len(b):
        return False
    for da, db in zip(a, b):
        if len(da) != len(db):
            return False
        for x, y in zip(da, db):
            if x["class"] != y["class"] or (x["depth"] is None) != (y["depth"] is None):
                return False
            keys = ["x", "y", "w", "h", "score"] + (["depth"] if x["depth"] is not None else [])
            if any(abs(x[k] - y[k]) > tol for k in keys):
                return False
    return True


# ---------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    mk = sub.add_parser("make-models", help="write the synthetic test models and TOMLs")
    mk.add_argument("--out", required=True, type=Path)
    de = sub.add_parser("decode", help="run the pipeline, print JSON")
    de.add_argument("--model", required=True, type=Path)
    de.add_argument("--config", type=Path, help="default: the model path with .toml")
    de.add_argument("--batch-size", type=int, default=None,
                    help="images per forward pass (default: all; a fixed batch dim wins)")
    de.add_argument("--dump-input", type=Path,
                    help="save the preprocessed float32 input tensor (all images) as .npy")
    de.add_argument("images", nargs="+", help="PNG, or raw RGB8 as PATH.rgb:WxH")
    st = sub.add_parser("selftest", help="run the reference's own checks")
    st.add_argument("--keep", type=Path, help="write models into this folder instead of a temp one")
    args = ap.parse_args(argv)

    if args.cmd == "make-models":
        for p in make_models(args.out):
            print(p)
        return 0
    if args.cmd == "selftest":
        return selftest(args.keep)

    if args.batch_size is not None and args.batch_size < 1:
        ap.error("--batch-size must be >= 1")
    det = Detector(args.model, args.config)
    loaded = [load_image(a) for a in args.images]
    inputs = [] if args.dump_input else None
    results = det.detect([img for _, img in loaded], args.batch_size, inputs)
    if args.dump_input:
        np.save(args.dump_input, np.concatenate(inputs, axis=0))
    doc = {"images": [
        {"path": path, "width": int(img.shape[1]), "height": int(img.shape[0]), "detections": dets}
        for (path, img), dets in zip(loaded, results)
    ]}
    json.dump(doc, sys.stdout, allow_nan=False)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
