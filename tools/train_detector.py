#!/usr/bin/env python3
"""Train, export and evaluate cylindtrack's small reference person detector.

The recipe, end to end and reproducible (fixed seeds):

1. render simulator scenes (`cylindtrack simulate --render`) for the train
   seeds and the held-out seeds into a data folder (skipped for a scene that
   is already there);
2. train a small dense CenterNet-like CNN on CPU (PyTorch) on sparse frames of
   the train scenes, with exact periodic augmentation (horizontal circular
   shifts and mirroring of the panorama) and a share of seam-padded inputs;
3. export it to ONNX (`detr` contract of docs/detector.md: `images`
   [B,3,160,640] -> `boxes` [B,Q,4], `logits` [B,Q,1], `depth` [B,Q,1]) with a
   symbolic batch dimension, and set the IR version onnxruntime accepts;
4. evaluate the ONNX file with onnxruntime (not torch) on the held-out scenes
   through the docs/detector.md pipeline, with and without seam padding:
   AP50 (VOC all-point, horizontally periodic IoU), recall at score >= 0.5,
   depth error on true positives, and CPU latency;
5. write the model TOML beside the ONNX file.

Only needed to retrain the model; tests do not run it. Pins:
tools/requirements-train.txt.

The command the shipped model came from (models/reference/README.md):

    nice -n 10 .venv-train/bin/python tools/train_detector.py \
        --sim /tmp/cylindtrack-sim --data /tmp/detdata --out models/reference \
        --train-seeds 100:112 --eval-seeds 900:904 --frames 120 \
        --train-step 4 --eval-step 6 --epochs 30 --batch 32 --max-train-s 1380
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SCENARIOS = ["seam", "crowd", "turning", "mixed"]
FRAME_W, FRAME_H = 2048, 480
IN_W, IN_H = 640, 160
STRIDE = 8
GRID_W, GRID_H = IN_W // STRIDE, IN_H // STRIDE
MIN_VIS = 0.3
SCORE_THRESHOLD = 0.1
NMS_IOU = 0.5
MAX_DET = 300
SEAM_PAD = 0.0625
SUPPRESSED_LOGIT = -30.0


# --------------------------------------------------------------------------
# data


def seed_list(spec: str) -> list[int]:
    """`100:112` (half open) or `100,101,105`."""
    if ":" in spec:
        a, b = spec.split(":")
        return list(range(int(a), int(b)))
    return [int(s) for s in spec.split(",") if s]


def render(sim: Path, data: Path, scenario: str, seed: int, frames: int) -> Path:
    seq = data / f"{scenario}-{seed}"
    done = seq / ".complete"
    if done.exists():
        return seq
    cmd = [str(sim), "simulate", "--scenario", scenario, "--seed", str(seed),
           "--frames", str(frames), "--render", "--out", str(data)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    done.write_text(" ".join(cmd) + "\n")
    return seq


def read_gt(seq: Path, with_ids: bool = False) -> dict[int, np.ndarray]:
    """frame -> rows (x, y, w, h, visibility, range_m[, id]) in frame pixels."""
    ranges: dict[tuple[int, int], float] = {}
    for line in (seq / "gt" / "range.txt").read_text().splitlines():
        if line.strip():
            f, i, r = line.split(",")[:3]
            ranges[(int(f), int(i))] = float(r)
    rows: dict[int, list[list[float]]] = {}
    for line in (seq / "gt" / "gt.txt").read_text().splitlines():
        if not line.strip():
            continue
        p = line.split(",")
        f, i = int(p[0]), int(p[1])
        x, y, w, h = map(float, p[2:6])
        vis = float(p[8])
        rows.setdefault(f, []).append([x, y, w, h, vis, ranges[(f, i)]] + ([float(i)] if with_ids else []))
    return {f: np.asarray(r, dtype=np.float64) for f, r in rows.items()}


def load_frame(seq: Path, f: int) -> np.ndarray:
    from PIL import Image

    with Image.open(seq / "img1" / f"{f:06d}.jpg") as im:
        return np.array(im.convert("RGB"), dtype=np.uint8)  # a writable copy


def seam_pad(img: np.ndarray, p: int) -> np.ndarray:
    """Step 1 of docs/detector.md: column j of the result is column (j - p) mod W."""
    if p == 0:
        return img
    return np.concatenate([img[:, -p:], img, img[:, :p]], axis=1)


def resize_exact(img: np.ndarray) -> np.ndarray:
    """Step 2 + 3 of docs/detector.md (stretch, scale 1/255): HWC u8 -> CHW f32,
    bilinear half-pixel, no antialias, computed in f64."""
    import torch
    import torch.nn.functional as F

    x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].to(torch.float64)
    if x.shape[2:] != (IN_H, IN_W):
        x = F.interpolate(x, size=(IN_H, IN_W), mode="bilinear", align_corners=False, antialias=False)
    return (x[0] * (1.0 / 255.0)).to(torch.float32).numpy()


def resize_u8(img: np.ndarray) -> np.ndarray:
    """The training copy: the same resampling, rounded to u8 to keep memory small."""
    import torch
    import torch.nn.functional as F

    x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].to(torch.float32)
    x = F.interpolate(x, size=(IN_H, IN_W), mode="bilinear", align_corners=False, antialias=False)
    return x[0].round().clamp(0, 255).to(torch.uint8).numpy()


def frames_of(seq: Path, gt: dict[int, np.ndarray], step: int, offset: int) -> list[int]:
    n = len(list((seq / "img1").glob("*.jpg")))
    return [f for f in range(1 + offset, n + 1, step)]


# --------------------------------------------------------------------------
# training targets
#
# A GT box in model-input pixels: (cx, cy, w, h, depth, care). For an
# unpadded (periodic) input cx is taken modulo IN_W and distances between
# cells and centres are horizontally periodic.


def gt_to_input(rows: np.ndarray, shift: float, padded: bool, flip: bool) -> np.ndarray:
    """Frame-pixel GT rows -> input-pixel targets, after a circular shift of the
    frame by `shift` frame pixels, then seam padding, then a mirror."""
    if len(rows) == 0:
        return np.zeros((0, 6))
    x, y, w, h, vis, rng = rows.T
    cx = np.mod(x + 0.5 * w + shift, FRAME_W)
    cy = y + 0.5 * h
    care = (vis >= MIN_VIS).astype(np.float64)
    sy = IN_H / FRAME_H
    if padded:
        p = round(SEAM_PAD * FRAME_W)
        sx = IN_W / (FRAME_W + 2 * p)
        out = []
        for k in (-1, 0, 1):
            c = (cx + k * FRAME_W + p) * sx
            keep = (c >= 0) & (c < IN_W)
            out.append(np.stack([c, cy * sy, w * sx, h * sy, rng, care], 1)[keep])
        t = np.concatenate(out, 0)
    else:
        sx = IN_W / FRAME_W
        t = np.stack([cx * sx, cy * sy, w * sx, h * sy, rng, care], 1)
    if flip:
        t[:, 0] = IN_W - t[:, 0]
        if not padded:
            t[:, 0] = np.mod(t[:, 0], IN_W)
    return t


CELL_X = (np.arange(GRID_W) + 0.5)[None, :].repeat(GRID_H, 0).reshape(-1)
CELL_Y = (np.arange(GRID_H) + 0.5)[:, None].repeat(GRID_W, 1).reshape(-1)


def build_targets(t: np.ndarray, periodic: bool):
    """-> heat [Q] (gaussian, 1 at positives), pos [Q], ignore [Q],
    reg [Q, 5] (dx, dy cells; log w, log h cells; log depth), reg_w [Q]."""
    q = GRID_H * GRID_W
    heat = np.zeros(q)
    pos = np.zeros(q)
    ignore = np.zeros(q)
    reg = np.zeros((q, 5))
    reg_w = np.zeros(q)
    if len(t) == 0:
        return heat, pos, ignore, reg, reg_w
    gx = t[:, 0] / STRIDE
    gy = t[:, 1] / STRIDE
    wc = np.maximum(t[:, 2] / STRIDE, 1e-3)
    hc = np.maximum(t[:, 3] / STRIDE, 1e-3)
    dx = gx[None, :] - CELL_X[:, None]  # [Q, N] centre minus cell centre
    if periodic:
        dx = (dx + GRID_W / 2) % GRID_W - GRID_W / 2
    dy = gy[None, :] - CELL_Y[:, None]
    sx = np.maximum(0.4, wc / 4.0)
    sy = np.maximum(0.4, hc / 6.0)
    g = np.exp(-0.5 * ((dx / sx) ** 2 + (dy / sy) ** 2))  # [Q, N]
    care = t[:, 5] > 0.5
    if care.any():
        heat = g[:, care].max(1)
    if (~care).any():
        ignore = (g[:, ~care].max(1) > 0.2).astype(np.float64)
    # positives: the cell holding each cared-for centre
    col = np.clip(np.floor(gx), 0, GRID_W - 1).astype(int)
    if periodic:
        col = np.mod(np.floor(gx), GRID_W).astype(int)
    row = np.clip(np.floor(gy), 0, GRID_H - 1).astype(int)
    cells = row * GRID_W + col
    pos[cells[care]] = 1.0
    heat[cells[care]] = 1.0
    ignore[pos > 0] = 0.0
    # regression: cells within 1.5 cells of a cared-for centre, nearest wins
    d = np.where(care[None, :], (dx / np.maximum(wc, 1.0)) ** 2 + (dy / np.maximum(hc, 1.0)) ** 2, np.inf)
    near = (np.abs(dx) <= 1.5) & (np.abs(dy) <= 1.5) & care[None, :]
    d = np.where(near, d, np.inf)
    best = d.argmin(1)
    has = np.isfinite(d[np.arange(q), best])
    # the centre cell of a GT always regresses that GT
    best[cells[care]] = np.nonzero(care)[0]
    has[cells[care]] = True
    idx = np.nonzero(has)[0]
    b = best[idx]
    reg[idx, 0] = dx[idx, b]
    reg[idx, 1] = dy[idx, b]
    reg[idx, 2] = np.log(wc[b])
    reg[idx, 3] = np.log(hc[b])
    reg[idx, 4] = np.log(np.maximum(t[b, 4], 0.05))
    reg_w[idx] = np.maximum(g[idx, b], 0.25)
    reg_w[cells[care]] = 1.0
    return heat, pos, ignore, reg, reg_w


# --------------------------------------------------------------------------
# model


def make_model(width: int = 64):
    import torch
    import torch.nn as nn

    class WrapConv(nn.Module):
        """3x3 conv, circular padding horizontally (the panorama wraps), zero
        padding vertically, + BN + ReLU."""

        def __init__(self, cin, cout, stride=1, dilation=1):
            super().__init__()
            self.p = dilation
            self.conv = nn.Conv2d(cin, cout, 3, stride, padding=(dilation, 0), dilation=dilation, bias=False)
            self.bn = nn.BatchNorm2d(cout)
            self.act = nn.ReLU(inplace=True)

        def forward(self, x):
            p = self.p
            x = torch.cat([x[..., -p:], x, x[..., :p]], dim=3)
            return self.act(self.bn(self.conv(x)))

    class Res(nn.Module):
        def __init__(self, c, dilation):
            super().__init__()
            self.a = WrapConv(c, c, 1, dilation)

        def forward(self, x):
            return x + self.a(x)

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            c = width
            self.backbone = nn.Sequential(
                WrapConv(3, 16, 2),         # 80 x 320
                WrapConv(16, 32, 2),        # 40 x 160
                WrapConv(32, c, 2),         # 20 x 80
                Res(c, 1),
                Res(c, 2),
                Res(c, 4),
                WrapConv(c, c, 1),
            )
            self.head = nn.Conv2d(c, 6, 1)
            with torch.no_grad():
                self.head.bias.zero_()
                self.head.bias[0] = -4.6  # objectness prior 0.01
                self.head.bias[5] = 1.5  # log depth ~ 4.5 m
                self.head.weight.mul_(0.1)

        def forward(self, x):
            return self.head(self.backbone(x))  # [B, 6, GH, GW] raw

    return Net()


def decode_raw(raw):
    """Raw head -> (obj logit [B,Q], centre offset cells [B,Q,2], log wh cells
    [B,Q,2], log depth [B,Q])."""
    import torch

    b = raw.shape[0]
    r = raw.flatten(2).transpose(1, 2)  # [B, Q, 6] row-major cells
    off = 2.0 * torch.tanh(r[..., 1:3])
    lwh = r[..., 3:5].clamp(-6.0, 6.0)
    ld = r[..., 5].clamp(-5.0, 5.0)
    return r[..., 0], off, lwh, ld, b


def export_wrapper(net, peak_filter: bool):
    """The exported graph: images -> boxes, logits, depth (detr contract)."""
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    cell_x = torch.from_numpy(CELL_X.astype(np.float32))
    cell_y = torch.from_numpy(CELL_Y.astype(np.float32))

    class Export(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net
            self.register_buffer("cx0", cell_x.view(1, -1))
            self.register_buffer("cy0", cell_y.view(1, -1))

        def forward(self, images):
            raw = self.net(images)
            obj = raw[:, 0:1]
            if peak_filter:
                # CenterNet peak extraction: a cell keeps its logit only when it
                # is the maximum of its 3x3 neighbourhood (periodic horizontally).
                padded = torch.cat([obj[..., -1:], obj, obj[..., :1]], dim=3)
                mx = F.max_pool2d(padded, kernel_size=3, stride=1, padding=(1, 0))
                obj = torch.where(obj >= mx, obj, torch.full_like(obj, SUPPRESSED_LOGIT))
            r = torch.cat([obj, raw[:, 1:]], dim=1).flatten(2).transpose(1, 2)
            off = 2.0 * torch.tanh(r[..., 1:3])
            wh = torch.exp(r[..., 3:5].clamp(-6.0, 6.0)) * STRIDE
            cx = (self.cx0 + off[..., 0]) * (STRIDE / IN_W)
            cy = (self.cy0 + off[..., 1]) * (STRIDE / IN_H)
            boxes = torch.stack([cx, cy, wh[..., 0] / IN_W, wh[..., 1] / IN_H], dim=-1)
            logits = r[..., 0:1]
            depth = torch.exp(r[..., 5:6].clamp(-5.0, 5.0))
            return boxes, logits, depth

    return Export().eval()


# --------------------------------------------------------------------------
# training


def detection_loss(raw, heat, pos, ign, reg, regw, box_weight: float, depth_weight: float):
    """The recipe's loss for raw head outputs [B, 6, GH, GW] against
    `build_targets` stacked over the batch: penalty-reduced focal loss on the
    objectness, L1 on centre offset, log size and log depth at the
    regression cells. -> (total, objectness, box, depth)."""
    import torch

    logit, off, lwh, ld, _ = decode_raw(raw)
    # penalty-reduced focal loss (CenterNet)
    p = torch.sigmoid(logit).clamp(1e-6, 1 - 1e-6)
    lp = torch.nn.functional.logsigmoid(logit)
    ln = torch.nn.functional.logsigmoid(-logit)
    npos = pos.sum().clamp(min=1.0)
    pos_loss = -(pos * (1 - p) ** 2 * lp).sum()
    neg_loss = -((1 - pos) * (1 - ign) * (1 - heat) ** 4 * p ** 2 * ln).sum()
    l_obj = (pos_loss + neg_loss) / npos
    wsum = regw.sum().clamp(min=1.0)
    l_box = ((off - reg[..., 0:2]).abs().sum(-1) * regw).sum() / wsum \
        + ((lwh - reg[..., 2:4]).abs().sum(-1) * regw).sum() / wsum
    l_dep = ((ld - reg[..., 4]).abs() * regw).sum() / wsum
    loss = l_obj + box_weight * l_box + depth_weight * l_dep
    return loss, l_obj, l_box, l_dep


def train(args, train_set):
    import torch

    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    plain, padded, gts, rolls = train_set
    n = len(plain)
    net = make_model(args.width)
    nparams = sum(p.numel() for p in net.parameters())
    print(f"model: {nparams} parameters", flush=True)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    steps_per_epoch = n // args.batch
    total = steps_per_epoch * args.epochs
    t0 = time.time()
    step = 0
    stopped_early = False

    def progress() -> float:
        # steps decide the schedule; the wall-clock budget only takes over
        # (and ends training early) on a machine too slow to finish in time
        p = step / total
        if args.max_train_s > 0:
            p = max(p, (time.time() - t0) / args.max_train_s)
        return p

    def lr_at(p: float) -> float:
        warm = 0.05
        if p < warm:
            return args.lr * (0.1 + 0.9 * p / warm)
        return args.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(1.0, (p - warm) / (1 - warm)))))

    for epoch in range(args.epochs):
        if progress() >= 1.0:
            stopped_early = True
            break
        net.train()
        order = rng.permutation(n)
        sums = np.zeros(4)
        done = 0
        for s in range(steps_per_epoch):
            pr = progress()
            if pr >= 1.0:
                stopped_early = True
                break
            for g in opt.param_groups:
                g["lr"] = lr_at(pr)
            idx = order[s * args.batch:(s + 1) * args.batch]
            imgs, heats, poss, igns, regs, regws = [], [], [], [], [], []
            for i in idx:
                use_pad = rng.random() < args.pad_fraction
                flip = rng.random() < 0.5
                if use_pad:
                    img = padded[i]
                    t = gt_to_input(gts[i], rolls[i], True, flip)
                else:
                    k = int(rng.integers(0, IN_W // 5))  # 5 input px = 16 frame px: exact
                    img = np.roll(plain[i], 5 * k, axis=2)
                    t = gt_to_input(gts[i], 16.0 * k, False, flip)
                if flip:
                    img = img[:, :, ::-1]
                imgs.append(np.ascontiguousarray(img))
                h, p, ig, r, rw = build_targets(t, periodic=not use_pad)
                heats.append(h); poss.append(p); igns.append(ig); regs.append(r); regws.append(rw)
            x = torch.from_numpy(np.stack(imgs)).float().mul_(1.0 / 255.0)
            heat = torch.from_numpy(np.stack(heats)).float()
            pos = torch.from_numpy(np.stack(poss)).float()
            ign = torch.from_numpy(np.stack(igns)).float()
            reg = torch.from_numpy(np.stack(regs)).float()
            regw = torch.from_numpy(np.stack(regws)).float()
            raw = net(x)
            loss, l_obj, l_box, l_dep = detection_loss(raw, heat, pos, ign, reg, regw, args.box_weight,
                                                       args.depth_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            done += 1
            sums += [loss.item(), l_obj.item(), l_box.item(), l_dep.item()]
        m = sums / max(done, 1)
        print(f"epoch {epoch + 1}/{args.epochs} loss {m[0]:.4f} obj {m[1]:.4f} box {m[2]:.4f} "
              f"depth {m[3]:.4f} lr {opt.param_groups[0]['lr']:.2e} t {time.time() - t0:.0f}s", flush=True)
    if stopped_early:
        print(f"time budget reached after {step}/{total} steps", flush=True)
    return net.eval(), nparams, time.time() - t0, step, total


# --------------------------------------------------------------------------
# export


def export(net, path: Path, peak_filter: bool, opset: int) -> None:
    import onnx
    import torch

    model = export_wrapper(net, peak_filter)
    dummy = torch.zeros(2, 3, IN_H, IN_W)
    tmp = path.with_suffix(".tmp.onnx")
    torch.onnx.export(
        model, (dummy,), str(tmp), dynamo=False, opset_version=opset,
        input_names=["images"], output_names=["boxes", "logits", "depth"],
        dynamic_axes={"images": {0: "batch"}, "boxes": {0: "batch"},
                      "logits": {0: "batch"}, "depth": {0: "batch"}},
        do_constant_folding=True,
    )
    m = onnx.load(str(tmp))
    tmp.unlink()
    m.ir_version = 10
    # the query count and channel sizes are fixed: say so in the graph outputs
    fixed = {"boxes": [GRID_H * GRID_W, 4], "logits": [GRID_H * GRID_W, 1], "depth": [GRID_H * GRID_W, 1]}
    for o in m.graph.output:
        dims = o.type.tensor_type.shape.dim
        for d, v in zip(list(dims)[1:], fixed[o.name]):
            d.Clear()
            d.dim_value = v
    m.producer_name = "cylindtrack tools/train_detector.py"
    onnx.checker.check_model(m)
    onnx.save(m, str(path))


def check_onnx(path: Path, images: np.ndarray) -> dict:
    """Symbolic batch: B=1 and B=4 run; row b of B=4 equals B=1 of image b."""
    import onnx
    import onnxruntime as ort

    m = onnx.load(str(path))
    dims = {}
    for v in list(m.graph.input) + list(m.graph.output):
        dims[v.name] = [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    four = sess.run(None, {"images": images[:4]})
    worst = 0.0
    for b in range(4):
        one = sess.run(None, {"images": images[b:b + 1]})
        for o4, o1 in zip(four, one):
            worst = max(worst, float(np.abs(o4[b] - o1[0]).max()))
    shapes = [list(o.shape) for o in four]
    return {"ir_version": m.ir_version, "opset": m.opset_import[0].version, "io": dims,
            "b4_shapes": shapes, "b1_vs_b4_max_abs_diff": worst}


def latency(path: Path, images: np.ndarray, reps: int) -> dict:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    out = {}
    for b in (1, 8):
        x = np.ascontiguousarray(np.repeat(images[:1], b, 0)) if len(images) < b else images[:b]
        for _ in range(3):
            sess.run(None, {"images": x})
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            sess.run(None, {"images": x})
            ts.append(time.perf_counter() - t)
        out[f"b{b}_ms_per_image_median"] = round(1000 * float(np.median(ts)) / b, 2)
    return out


# --------------------------------------------------------------------------
# evaluation: the docs/detector.md pipeline, then AP50


def planar_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """corners [N,4], [M,4] -> [N,M], no +1."""
    ix = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    iy = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = ix * iy
    aa = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    ab = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = aa[:, None] + ab[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def periodic_iou(a: np.ndarray, b: np.ndarray, width: float = FRAME_W) -> np.ndarray:
    """xywh [N,4], [M,4] frame pixels -> [N,M]; horizontal offset taken modulo W
    (boxes narrower than W/2, as people are)."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    ca = a[:, 0] + 0.5 * a[:, 2]
    cb = b[:, 0] + 0.5 * b[:, 2]
    d = (cb[None, :] - ca[:, None] + width / 2) % width - width / 2
    lo = np.maximum(-0.5 * a[:, None, 2], d - 0.5 * b[None, :, 2])
    hi = np.minimum(0.5 * a[:, None, 2], d + 0.5 * b[None, :, 2])
    ix = np.clip(hi - lo, 0, None)
    iy = np.clip(np.minimum(a[:, None, 1] + a[:, None, 3], b[None, :, 1] + b[None, :, 3])
                 - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = ix * iy
    union = (a[:, 2] * a[:, 3])[:, None] + (b[:, 2] * b[:, 3])[None, :] - inter
    return inter / (union + 1e-12)


def greedy_nms(scores: np.ndarray, iou: np.ndarray, thr: float) -> list[int]:
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    for i in order:
        if all(iou[i, k] <= thr for k in keep):
            keep.append(int(i))
    return keep


def detect(outputs, pad_px: int) -> list[np.ndarray]:
    """Steps 5-9 for a batch: -> per image rows (x, y, w, h, score, depth)."""
    boxes, logits, depth = outputs
    res = []
    wp = FRAME_W + 2 * pad_px
    sx, sy = IN_W / wp, IN_H / FRAME_H
    for b in range(boxes.shape[0]):
        score = 1.0 / (1.0 + np.exp(-logits[b, :, 0].astype(np.float64)))
        keep = np.nonzero(score >= SCORE_THRESHOLD)[0]
        bx = boxes[b, keep].astype(np.float64)
        cx, cy, bw, bh = bx[:, 0] * IN_W, bx[:, 1] * IN_H, bx[:, 2] * IN_W, bx[:, 3] * IN_H
        corners = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], 1)
        sc = score[keep]
        dp = depth[b, keep, 0].astype(np.float64)
        k = greedy_nms(sc, planar_iou(corners, corners), NMS_IOU)
        corners, sc, dp = corners[k], sc[k], dp[k]
        x1 = corners[:, 0] / sx - pad_px
        x2 = corners[:, 2] / sx - pad_px
        y1 = np.clip(corners[:, 1] / sy, 0, FRAME_H)
        y2 = np.clip(corners[:, 3] / sy, 0, FRAME_H)
        w, h = x2 - x1, y2 - y1
        ok = (w > 0) & (h > 0)
        x1, y1, w, h, sc, dp = x1[ok], y1[ok], w[ok], h[ok], sc[ok], dp[ok]
        c = x1 + w / 2
        x1 = x1 - np.floor(c / FRAME_W) * FRAME_W
        det = np.stack([x1, y1, w, h, sc, dp], 1) if len(x1) else np.zeros((0, 6))
        if pad_px > 0 and len(det):
            k = greedy_nms(det[:, 4], periodic_iou(det[:, :4], det[:, :4]), NMS_IOU)
            det = det[k]
        order = np.argsort(-det[:, 4], kind="stable")[:MAX_DET]
        res.append(det[order])
    return res


def voc_ap(rec: np.ndarray, prec: np.ndarray) -> float:
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[0.0], prec, [0.0]])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    i = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[i + 1] - mrec[i]) * mpre[i + 1]))


def score_detections(dets: list[np.ndarray], gts: list[np.ndarray]) -> dict:
    """VOC all-point AP at IoU 0.5 (periodic), GT with visibility < 0.3 ignored."""
    allp = []
    for img, d in enumerate(dets):
        for j in range(len(d)):
            allp.append((d[j, 4], img, j))
    allp.sort(key=lambda t: -t[0])
    npos = sum(int((g[:, 4] >= MIN_VIS).sum()) for g in gts if len(g))
    matched = [np.zeros(len(g), bool) for g in gts]
    ious = [periodic_iou(d[:, :4], g[:, :4]) if len(g) else np.zeros((len(d), 0)) for d, g in zip(dets, gts)]
    tp, fp, scores = [], [], []
    derr, drel = [], []
    for s, img, j in allp:
        g = gts[img]
        if len(g) == 0:
            tp.append(0); fp.append(1); scores.append(s)
            continue
        row = ious[img][j]
        m = int(np.argmax(row))
        if row[m] >= 0.5:
            if g[m, 4] < MIN_VIS:
                continue  # matches an ignored GT: neither TP nor FP
            if not matched[img][m]:
                matched[img][m] = True
                tp.append(1); fp.append(0); scores.append(s)
                e = abs(dets[img][j, 5] - g[m, 5])
                derr.append(e); drel.append(e / g[m, 5])
            else:
                tp.append(0); fp.append(1); scores.append(s)
        else:
            tp.append(0); fp.append(1); scores.append(s)
    tp_c = np.cumsum(tp)
    fp_c = np.cumsum(fp)
    rec = tp_c / max(npos, 1)
    prec = tp_c / np.maximum(tp_c + fp_c, 1e-12)
    scores = np.asarray(scores)
    hi = scores >= 0.5
    tp_a = np.asarray(tp)
    return {
        "ap50": round(voc_ap(rec, prec), 4),
        "recall_at_0.5": round(float(tp_a[hi].sum()) / max(npos, 1), 4),
        "precision_at_0.5": round(float(tp_a[hi].sum()) / max(int(hi.sum()), 1), 4),
        "recall_max": round(float(rec[-1]) if len(rec) else 0.0, 4),
        "positives": npos,
        "detections": len(allp),
        "depth_mae_m": round(float(np.mean(derr)), 4) if derr else None,
        "depth_median_abs_rel": round(float(np.median(drel)), 4) if drel else None,
        "depth_tp": len(derr),
    }


def evaluate(path: Path, eval_items, batch: int = 8) -> dict:
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    p = round(SEAM_PAD * FRAME_W)
    out = {}
    for name, pad_px in (("no_pad", 0), ("seam_pad", p)):
        dets_all, gts_all, per_scen = [], [], {}
        for i in range(0, len(eval_items), batch):
            chunk = eval_items[i:i + batch]
            x = np.stack([resize_exact(seam_pad(img, pad_px)) for _, img, _ in chunk])
            dets = detect(sess.run(None, {"images": x}), pad_px)
            for (scen, _, g), d in zip(chunk, dets):
                dets_all.append(d); gts_all.append(g)
                per_scen.setdefault(scen, ([], []))
                per_scen[scen][0].append(d); per_scen[scen][1].append(g)
        res = score_detections(dets_all, gts_all)
        res["per_scenario_ap50"] = {s: score_detections(*v)["ap50"] for s, v in per_scen.items()}
        out[name] = res
    return out


# --------------------------------------------------------------------------


TOML = """input = "images"
layout = "nchw"
width = 640
height = 160
colour = "rgb"
scale = 0.00392156862745098
mean = [0.0, 0.0, 0.0]
std = [1.0, 1.0, 1.0]
resize = "stretch"
classes = [0]
[decoder]
kind = "detr"
boxes = "boxes"
logits = "logits"
depth = "depth"
activation = "sigmoid"
score_threshold = 0.1
nms_iou = 0.5
max_detections = 300
[seam]
pad = {pad}
"""


def limit_heap_fragmentation() -> None:
    """glibc keeps freed multi-megabyte temporaries (one full-resolution float
    frame per resize) on the heap, where the small arrays kept between them
    pin it: loading grew to ~17 GB. A fixed 1 MiB mmap threshold returns them
    to the system. Numerics are unaffected."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").mallopt(-3, 1 << 20)  # M_MMAP_THRESHOLD
    except OSError:
        pass


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sim", type=Path, required=True, help="cylindtrack binary (simulate --render)")
    ap.add_argument("--data", type=Path, required=True, help="folder for the rendered scenes")
    ap.add_argument("--out", type=Path, default=Path("models/reference"), help="writes detector.onnx/.toml here")
    ap.add_argument("--train-seeds", default="100:112", help="a:b (half open) or a,b,c")
    ap.add_argument("--eval-seeds", default="900:904")
    ap.add_argument("--frames", type=int, default=120, help="frames simulated per scene")
    ap.add_argument("--train-step", type=int, default=4, help="use every n-th frame for training")
    ap.add_argument("--eval-step", type=int, default=6, help="use every n-th frame for evaluation")
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--width", type=int, default=64, help="channels at stride 8")
    ap.add_argument("--pad-fraction", type=float, default=0.5, help="share of seam-padded training inputs")
    ap.add_argument("--box-weight", type=float, default=1.0)
    ap.add_argument("--depth-weight", type=float, default=1.0)
    ap.add_argument("--peak-filter", choices=["on", "off", "best"], default="best",
                    help="3x3 peak extraction inside the graph; best: export both, ship the higher seam-pad AP50")
    ap.add_argument("--opset", type=int, default=17)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-train-s", type=float, default=1380.0,
                    help="wall-clock cap on training; the LR schedule follows whichever of steps/time is further")
    ap.add_argument("--seam-pad", default="auto",
                    help="[seam] pad written to the TOML; auto: 0.0 or 0.0625, whichever scored the higher AP50")
    ap.add_argument("--eval-only", action="store_true",
                    help="skip training: export and evaluate DATA/detector.pt from an earlier run")
    ap.add_argument("--jobs", type=int, default=2, help="simulator processes at once")
    ap.add_argument("--render-only", action="store_true", help="stop after rendering")
    ap.add_argument("--summary", type=Path, default=None, help="JSON summary path (default DATA/summary.json)")
    args = ap.parse_args()

    limit_heap_fragmentation()
    import torch

    torch.set_num_threads(args.threads)
    args.data.mkdir(parents=True, exist_ok=True)
    args.out.mkdir(parents=True, exist_ok=True)
    train_seeds, eval_seeds = seed_list(args.train_seeds), seed_list(args.eval_seeds)
    if set(train_seeds) & set(eval_seeds):
        sys.exit("train and held-out seeds overlap")

    t0 = time.time()
    from concurrent.futures import ThreadPoolExecutor

    jobs = [(scen, seed) for seed in train_seeds + eval_seeds for scen in SCENARIOS]
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        list(pool.map(lambda j: render(args.sim, args.data, j[0], j[1], args.frames), jobs))
    t_render = time.time() - t0
    print(f"rendered {len(jobs)} scenes in {t_render:.0f}s", flush=True)
    if args.render_only:
        return 0

    # training set in memory: u8 resized copies, plain and seam-padded
    t0 = time.time()
    rng = np.random.default_rng(args.seed)
    plain, padded, gts, rolls = [], [], [], []
    p = round(SEAM_PAD * FRAME_W)
    for seed in [] if args.eval_only else train_seeds:
        for scen in SCENARIOS:
            seq = args.data / f"{scen}-{seed}"
            gt = read_gt(seq)
            for f in frames_of(seq, gt, args.train_step, 0):
                img = load_frame(seq, f)
                rows = gt.get(f, np.zeros((0, 6)))
                roll = int(rng.integers(0, FRAME_W))
                plain.append(resize_u8(img))
                padded.append(resize_u8(seam_pad(np.roll(img, roll, axis=1), p)))
                gts.append(rows)
                rolls.append(float(roll))
    eval_items = []
    for seed in eval_seeds:
        for scen in SCENARIOS:
            seq = args.data / f"{scen}-{seed}"
            gt = read_gt(seq)
            for f in frames_of(seq, gt, args.eval_step, args.eval_step // 2):
                eval_items.append((scen, load_frame(seq, f), gt.get(f, np.zeros((0, 6)))))
    t_load = time.time() - t0
    print(f"loaded {len(plain)} training frames, {len(eval_items)} held-out frames in {t_load:.0f}s", flush=True)

    if args.eval_only:
        # re-export and re-evaluate the weights a previous run saved
        net = make_model(args.width)
        net.load_state_dict(torch.load(args.data / "detector.pt"))
        net.eval()
        nparams = sum(p.numel() for p in net.parameters())
        prev = json.loads((args.data / "train.json").read_text())
        t_train, steps, total_steps = prev["train_s"], prev["steps"], prev["planned_steps"]
    else:
        net, nparams, t_train, steps, total_steps = train(args, (plain, padded, gts, rolls))
        torch.save(net.state_dict(), args.data / "detector.pt")
        (args.data / "train.json").write_text(json.dumps(
            {"train_s": t_train, "steps": steps, "planned_steps": total_steps,
             "train_images": len(plain)}) + "\n")

    variants = {"on": [True], "off": [False], "best": [True, False]}[args.peak_filter]
    results = {}
    for pf in variants:
        path = args.data / f"detector-peak{'on' if pf else 'off'}.onnx"
        export(net, path, pf, args.opset)
        results[pf] = evaluate(path, eval_items)
        print(f"peak_filter={pf}: {json.dumps(results[pf])}", flush=True)
    chosen = max(variants, key=lambda pf: (results[pf]["seam_pad"]["ap50"], results[pf]["no_pad"]["ap50"]))
    src = args.data / f"detector-peak{'on' if chosen else 'off'}.onnx"
    dst = args.out / "detector.onnx"
    dst.write_bytes(src.read_bytes())
    # seam padding in the TOML: the measured better of off / 128 px (the
    # network pads circularly itself, so the seam is covered either way)
    ev = results[chosen]
    if args.seam_pad == "auto":
        pad = 0.0 if ev["no_pad"]["ap50"] > ev["seam_pad"]["ap50"] else SEAM_PAD
    else:
        pad = float(args.seam_pad)
    (args.out / "detector.toml").write_text(TOML.format(pad=pad))

    probe = np.stack([resize_exact(img) for _, img, _ in eval_items[:8]])
    summary = {
        "command": " ".join(sys.argv),
        "train_seeds": train_seeds, "eval_seeds": eval_seeds, "scenarios": SCENARIOS,
        "frames_per_scene": args.frames, "train_step": args.train_step, "eval_step": args.eval_step,
        "train_images": len(plain) if not args.eval_only else prev.get("train_images"), "eval_images": len(eval_items),
        "epochs": args.epochs, "batch": args.batch, "lr": args.lr, "pad_fraction": args.pad_fraction,
        "steps": steps, "planned_steps": total_steps,
        "parameters": nparams, "onnx_bytes": dst.stat().st_size,
        "render_s": round(t_render, 1), "load_s": round(t_load, 1), "train_s": round(t_train, 1),
        "peak_filter": chosen,
        "toml_seam_pad": pad,
        "eval": results[chosen],
        "eval_other_variants": {str(k): v for k, v in results.items() if k != chosen},
        "onnx_check": check_onnx(dst, probe),
        "latency_1_thread": latency(dst, probe, reps=30),
    }
    text = json.dumps(summary, indent=2)
    print(text)
    (args.summary or args.data / "summary.json").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
