#!/usr/bin/env python3
"""Train, export and evaluate the SSTC depth branch on the reference detector.

SSTC (docs/sstc.md) refines the reference detector's depth with the paper's
Temporal Mixer and Spherical Geometry-aware Attention (SGA) on depth
queries. The recipe, end to end and reproducible (fixed seeds):

1. render simulator clips (`cylindtrack simulate --render`) for the train and
   held-out seeds (skipped for a scene already rendered);
2. run the shipped reference detector (models/reference/detector.onnx) with
   onnxruntime on every frame and keep its stride-8 backbone features: the
   backbone, box and score heads stay frozen, so every variant below sees
   the same features and detects the same boxes;
3. train four depth branches on clips of consecutive frames (torch, CPU):
   `base` (query tokens, FFN, depth head), `tm` (+ Temporal Mixer), `sga`
   (+ SGA) and `sstc` (+ both), plus `tm_offline`, the mixer with a centred
   (non-causal) kernel, to measure what causality costs;
4. graft each branch onto the reference graph: the exported model takes
   `images` and the mixer state, and returns the reference's `boxes` and
   `logits`, the branch's `depth` and the new mixer state (the stateful
   `detr` contract of docs/detector.md);
5. evaluate every exported file with onnxruntime on the held-out clips, frame
   after frame with the state carried, through the docs/detector.md pipeline:
   AP50, depth MAE, and the temporal jitter of the depth error along
   ground-truth tracks; write MOT detection files for the tracking table;
6. write `sstc` to OUT (detector.onnx + detector.toml) and a JSON summary.

Only needed to retrain the model; tests do not run it. Pins:
tools/requirements-train.txt. The command its figures came from is in
docs/sstc.md (the first build); models/sstc/ is now the detector trained
whole (tools/train_sstc_whole.py).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train_detector as td  # noqa: E402  (the reference recipe's data and scoring code)

GRID_H, GRID_W = td.GRID_H, td.GRID_W
Q = GRID_H * GRID_W
FEATURES = 64
# The frame's geometry (simulator ERP, 2048x480): equal angular resolution,
# so the vertical field of view is 360 * 480 / 2048 degrees about the horizon.
H_FOV = 2.0 * math.pi
V_FOV = 2.0 * math.pi * td.FRAME_H / td.FRAME_W
# SGA's feature scales: the model input at strides 8, 16 and 32.
SCALES = [(td.IN_H // s, td.IN_W // s) for s in (8, 16, 32)]
VARIANTS = ["base", "tm", "sga", "sstc", "tm_offline"]


# --------------------------------------------------------------------------
# geometry prior (deterministic: depends on the input size and field of view)


def fourier(theta: np.ndarray, phi: np.ndarray, channels: int) -> np.ndarray:
    """Sinusoidal features of spherical coordinates: for frequencies 1, 2, 4, ...
    sin/cos of longitude and of latitude (channels / 4 frequencies)."""
    freqs = 2.0 ** np.arange(channels // 4)
    parts = []
    for f in freqs:
        parts += [np.sin(f * theta), np.cos(f * theta), np.sin(f * phi), np.cos(f * phi)]
    return np.stack(parts, -1)


def geometry_tokens(channels: int) -> np.ndarray:
    """S_sep = Concat(S_w, S_h) over the scales: each scale's pixel-centre tokens
    averaged over height (one per column) and over width (one per row)."""
    s_w, s_h = [], []
    for h, w in SCALES:
        theta = ((np.arange(w) + 0.5) / w - 0.5) * H_FOV
        phi = (0.5 - (np.arange(h) + 0.5) / h) * V_FOV
        grid = fourier(theta[None, :].repeat(h, 0), phi[:, None].repeat(w, 1), channels)  # [h, w, C]
        s_w.append(grid.mean(0))
        s_h.append(grid.mean(1))
    return np.concatenate(s_w + s_h, 0).astype(np.float32)  # [N_sep, C]


# --------------------------------------------------------------------------
# the depth branch


def make_branch(variant: str, channels: int, heads: int, kernel: int):
    import torch
    import torch.nn as nn

    use_tm = variant in ("tm", "sstc", "tm_offline")
    use_sga = variant in ("sga", "sstc")
    causal = variant != "tm_offline"

    class Attention(nn.Module):
        """Multi-head attention of depth queries to the geometry context; the
        caller supplies the query projection, K/V and W^O are shared."""

        def __init__(self):
            super().__init__()
            self.heads = heads

        def forward(self, q, k, v):
            *lead, n, c = q.shape
            d = c // self.heads
            qh = q.reshape(*lead, n, self.heads, d).transpose(-2, -3)  # [..., H, n, d]
            kh = k.reshape(k.shape[0], self.heads, d).transpose(0, 1)  # [H, Ns, d]
            vh = v.reshape(v.shape[0], self.heads, d).transpose(0, 1)
            att = torch.softmax(qh @ kh.transpose(-1, -2) / math.sqrt(d), -1)
            return (att @ vh).transpose(-2, -3).reshape(*lead, n, c)

    class Branch(nn.Module):
        def __init__(self):
            super().__init__()
            c = channels
            self.use_tm, self.use_sga, self.causal, self.kernel = use_tm, use_sga, causal, kernel
            self.proj = nn.Linear(FEATURES, c)
            if use_tm:
                self.ln_tm = nn.LayerNorm(c)
                self.dw = nn.Parameter(torch.randn(c, kernel) * (1.0 / kernel))
                self.dw_bias = nn.Parameter(torch.zeros(c))
                self.pw = nn.Linear(c, c)
                self.rho = nn.Parameter(torch.zeros(()))  # the paper: initialised to 0
            if use_sga:
                self.register_buffer("s_sep", torch.from_numpy(geometry_tokens(c)))
                self.ln_ctx = nn.LayerNorm(c)
                self.kv = nn.Linear(c, 2 * c)
                self.ln_qw, self.q_w = nn.LayerNorm(c), nn.Linear(c, c)
                self.ln_qh, self.q_h = nn.LayerNorm(c), nn.Linear(c, c)
                self.w_o = nn.Linear(c, c)
                self.attn = Attention()
            self.ln_ff = nn.LayerNorm(c)
            self.ff = nn.Sequential(nn.Linear(c, 4 * c), nn.GELU(), nn.Linear(4 * c, c))
            self.head = nn.Linear(c, 1)
            with torch.no_grad():
                self.head.weight.mul_(0.1)
                self.head.bias.fill_(1.5)  # log depth ~ 4.5 m

        def mix(self, window):
            """M_t for the last frame of `window` [..., K, Q, C] (LN'd tokens)."""
            # depthwise over time: sum_k w[c, k] * Y[t - K + 1 + k, q, c]
            z = torch.einsum("...kqc,ck->...qc", window, self.dw) + self.dw_bias
            return self.pw(torch.nn.functional.gelu(z))

        def geometry_kv(self):
            """[K, V] = LN_ctx(S_sep) W^KV: computed per step in training; a
            constant of the exported graph (`freeze_geometry`)."""
            if getattr(self, "kv_cache", None) is not None:
                return self.kv_cache
            return self.kv(self.ln_ctx(self.s_sep))

        def freeze_geometry(self):
            """Bakes K/V into a buffer: they depend only on the input size and
            the field of view, so the exported graph holds them as constants
            (two [N_sep, C] initializers) and no frame recomputes them."""
            if self.use_sga:
                with torch.no_grad():
                    self.register_buffer("kv_cache", self.kv(self.ln_ctx(self.s_sep)).detach().clone())

        def refine(self, x):
            if self.use_sga:
                k, v = self.geometry_kv().chunk(2, -1)
                x = x + self.w_o(self.attn(self.q_w(self.ln_qw(x)), k, v))
                x = x + self.w_o(self.attn(self.q_h(self.ln_qh(x)), k, v))
            return x + self.ff(self.ln_ff(x))

        def tokens(self, feats):
            """[..., 64, GH, GW] backbone features -> [..., Q, C] depth queries."""
            f = feats.flatten(-2).transpose(-1, -2)  # row-major cells
            return self.proj(f)

        def clip_forward(self, feats):
            """Training form: feats [B, T, 64, GH, GW] -> log depth [B, T, Q]."""
            x = self.tokens(feats)  # [B, T, Q, C]
            if self.use_tm:
                y = self.ln_tm(x)
                k = self.kernel
                if self.causal:
                    padded = torch.nn.functional.pad(y, (0, 0, 0, 0, k - 1, 0))
                else:
                    padded = torch.nn.functional.pad(y, (0, 0, 0, 0, (k - 1) // 2, k // 2))
                windows = padded.unfold(1, k, 1)  # [B, T, Q, C, K]
                z = torch.einsum("btqck,ck->btqc", windows, self.dw) + self.dw_bias
                x = x + self.rho * self.pw(torch.nn.functional.gelu(z))
            return self.head(self.refine(x))[..., 0].clamp(-5.0, 5.0)

        def step(self, feats, state):
            """Streaming form: feats [B, 64, GH, GW], state [B, K-1, Q, C] (the
            LN'd tokens of the previous frames, zeros before the first) ->
            (log depth [B, Q], new state)."""
            x = self.tokens(feats)
            if self.use_tm:
                y = self.ln_tm(x)
                window = torch.cat([state, y[:, None]], 1)  # [B, K, Q, C]
                x = x + self.rho * self.mix(window)
                state = window[:, 1:]
            return self.head(self.refine(x))[..., 0].clamp(-5.0, 5.0), state

    return Branch()


# --------------------------------------------------------------------------
# data: backbone features of every frame, depth targets per cell


def feature_model(reference: Path, out: Path) -> str:
    """The reference graph with its backbone output as an extra output; returns
    the feature tensor's name (the input of the 6-channel head conv)."""
    import onnx

    m = onnx.load(str(reference))
    inits = {i.name: i for i in m.graph.initializer}
    head = [n for n in m.graph.node if n.op_type == "Conv" and n.input[1] in inits
            and inits[n.input[1]].dims[0] == 6]
    if len(head) != 1:
        sys.exit(f"{reference}: expected one 6-channel head conv, found {len(head)}")
    feat = head[0].input[0]
    m.graph.output.append(onnx.helper.make_tensor_value_info(feat, onnx.TensorProto.FLOAT, None))
    onnx.save(m, str(out))
    return feat


def scene_features(sess, feat_name: str, seq: Path, cache: Path) -> np.ndarray:
    """[T, 64, GH, GW] float32 backbone features of every frame (cached)."""
    if cache.exists():
        return np.load(cache)
    n = len(list((seq / "img1").glob("*.jpg")))
    feats = []
    for f0 in range(1, n + 1, 8):
        x = np.stack([td.resize_exact(td.load_frame(seq, f)) for f in range(f0, min(n, f0 + 7) + 1)])
        feats.append(sess.run([feat_name], {"images": x})[0])
    out = np.concatenate(feats, 0).astype(np.float32)
    np.save(cache, out)
    return out


def depth_targets(gt: dict[int, np.ndarray], n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per frame and cell: log-depth target and weight (the reference recipe's
    regression cells, unpadded, periodic)."""
    tgt = np.zeros((n, Q), np.float32)
    wgt = np.zeros((n, Q), np.float32)
    for f in range(1, n + 1):
        rows = gt.get(f)
        if rows is None or len(rows) == 0:
            continue
        t = td.gt_to_input(rows[:, :6], 0.0, False, False)
        _, _, _, reg, reg_w = td.build_targets(t, periodic=True)
        tgt[f - 1] = reg[:, 4]
        wgt[f - 1] = reg_w
    return tgt, wgt


# --------------------------------------------------------------------------
# training


def train_branch(args, variant: str, train_data) -> tuple:
    import torch

    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    net = make_branch(variant, args.channels, args.heads, args.kernel)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    t0 = time.time()
    losses = []
    for step in range(args.steps):
        p = step / args.steps
        lr = args.lr * (0.1 + 0.9 * p / 0.05) if p < 0.05 else args.lr * 0.5 * (1 + math.cos(math.pi * (p - 0.05) / 0.95))
        for g in opt.param_groups:
            g["lr"] = lr
        feats, tgts, wgts = [], [], []
        for _ in range(args.batch):
            f, t, w = train_data[int(rng.integers(len(train_data)))]
            s = int(rng.integers(0, len(f) - args.clip + 1))
            ww = w[s:s + args.clip]
            # the slots that regress a person somewhere in the clip, all frames
            slots = np.nonzero(ww.max(0) > 0)[0]
            if len(slots) > args.slots:
                slots = rng.choice(slots, args.slots, replace=False)
            pad = args.slots - len(slots)
            slots = np.concatenate([slots, np.zeros(pad, int)])
            mask = np.ones(args.slots, np.float32)
            mask[len(slots) - pad:] = 0.0
            fc = f[s:s + args.clip].reshape(args.clip, FEATURES, Q)[:, :, slots]  # [T, 64, S]
            feats.append(fc)
            tgts.append(t[s:s + args.clip][:, slots])
            wgts.append(ww[:, slots] * mask[None])
        # slots are independent (the mixer mixes one slot over time, SGA
        # attends to geometry only), so a [T, 64, S] gather is exact
        x = torch.from_numpy(np.stack(feats))[..., None]  # [B, T, 64, S, 1]
        tgt = torch.from_numpy(np.stack(tgts))
        wgt = torch.from_numpy(np.stack(wgts))
        pred = net.clip_forward(x)  # [B, T, S]
        loss = ((pred - tgt).abs() * wgt).sum() / wgt.sum().clamp(min=1.0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if (step + 1) % 200 == 0:
            rho = float(net.rho) if net.use_tm else float("nan")
            print(f"{variant} step {step + 1}/{args.steps} loss {np.mean(losses[-200:]):.4f} "
                  f"rho {rho:.3f} t {time.time() - t0:.0f}s", flush=True)
    return net.eval(), time.time() - t0, float(np.mean(losses[-200:]))


# --------------------------------------------------------------------------
# export: the branch grafted onto the reference graph


def export_branch(args, net, reference: Path, feat_name: str, path: Path) -> None:
    import onnx
    import torch

    k1 = args.kernel - 1
    stateful = net.use_tm
    net.freeze_geometry()

    class Step(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net

        def forward(self, features, mixer_state):
            ld, state = self.net.step(features, mixer_state)
            return torch.exp(ld)[..., None], state

    class Stateless(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net

        def forward(self, features):
            ld = self.net.head(self.net.refine(self.net.tokens(features)))[..., 0].clamp(-5.0, 5.0)
            return torch.exp(ld)[..., None]

    tmp = path.with_suffix(".branch.onnx")
    feats = torch.zeros(2, FEATURES, GRID_H, GRID_W)
    with torch.no_grad():
        if stateful:
            state = torch.zeros(2, k1, Q, args.channels)
            torch.onnx.export(Step().eval(), (feats, state), str(tmp), dynamo=False, opset_version=17,
                              input_names=["features", "mixer_state"], output_names=["depth", "mixer_state_out"],
                              dynamic_axes={"features": {0: "B"}, "mixer_state": {0: "B"},
                                            "depth": {0: "B"}, "mixer_state_out": {0: "B"}},
                              do_constant_folding=True)
        else:
            torch.onnx.export(Stateless().eval(), (feats,), str(tmp), dynamo=False, opset_version=17,
                              input_names=["features"], output_names=["depth"],
                              dynamic_axes={"features": {0: "B"}, "depth": {0: "B"}}, do_constant_folding=True)
    ref = onnx.load(str(reference))
    branch = onnx.load(str(tmp))
    tmp.unlink()
    # the reference's own depth output is renamed out of the way and dropped
    for n in ref.graph.node:
        n.output[:] = ["reference_depth" if o == "depth" else o for o in n.output]
    keep = [o for o in ref.graph.output if o.name != "depth"]
    del ref.graph.output[:]
    ref.graph.output.extend(keep)
    io = {"features": feat_name, "mixer_state": "mixer_state", "depth": "depth", "mixer_state_out": "mixer_state_out"}

    def rename(name: str) -> str:
        return io.get(name, f"sstc/{name}") if name else name

    for n in branch.graph.node:
        n.input[:] = [rename(i) for i in n.input]
        n.output[:] = [rename(o) for o in n.output]
        n.name = f"sstc/{n.name}"
    for i in branch.graph.initializer:
        i.name = rename(i.name)
    ref.graph.node.extend(branch.graph.node)
    ref.graph.initializer.extend(branch.graph.initializer)
    for o in branch.graph.output:
        ref.graph.output.append(o)
    for i in branch.graph.input:
        if i.name == "mixer_state":
            ref.graph.input.append(i)
    # drop the nodes nothing reads any more (the old depth head's tail)
    model = onnx.utils.Extractor(ref).extract_model(
        [i.name for i in ref.graph.input], [o.name for o in ref.graph.output])
    model.ir_version = 10
    del model.opset_import[:]
    model.opset_import.extend(ref.opset_import)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


# --------------------------------------------------------------------------
# evaluation: streaming, state carried frame to frame


def run_stream(sess, seq_frames: list[np.ndarray], state_shape, batch_scenes: int = 4):
    """Runs scenes (lists of preprocessed [3, H, W] frames) side by side, one
    frame of each per call, states stacked; -> per scene a list of outputs."""
    out = [[] for _ in seq_frames]
    names = [o.name for o in sess.get_outputs()]
    for g in range(0, len(seq_frames), batch_scenes):
        group = list(range(g, min(len(seq_frames), g + batch_scenes)))
        n = len(seq_frames[group[0]])
        state = np.zeros((len(group), *state_shape), np.float32) if state_shape else None
        for f in range(n):
            x = np.stack([seq_frames[s][f] for s in group])
            feeds = {"images": x}
            if state is not None:
                feeds["mixer_state"] = state
            r = dict(zip(names, sess.run(None, feeds)))
            if state is not None:
                state = r["mixer_state_out"]
            for j, s in enumerate(group):
                out[s].append((r["boxes"][j:j + 1], r["logits"][j:j + 1], r["depth"][j:j + 1]))
    return out


def match_frame(det: np.ndarray, gt: np.ndarray) -> dict[int, float]:
    """Greedy by score at periodic IoU >= 0.5: GT id -> depth error (det - gt)
    for the cared-for GT boxes a detection matched."""
    errors = {}
    if len(det) == 0 or len(gt) == 0:
        return errors
    iou = td.periodic_iou(det[:, :4], gt[:, :4])
    taken = np.zeros(len(gt), bool)
    for j in np.argsort(-det[:, 4], kind="stable"):
        row = np.where(taken, -1.0, iou[j])
        m = int(np.argmax(row))
        if row[m] >= 0.5:
            taken[m] = True
            if gt[m, 4] >= td.MIN_VIS:
                errors[int(gt[m, 6])] = float(det[j, 5] - gt[m, 5])
    return errors


def score_stream(eval_scenes, outputs_per_scene, det_dir: Path | None) -> dict:
    """AP50, depth MAE and depth jitter of per-frame (boxes, logits, depth)."""
    dets_all, gts_all, jitter = [], [], []
    for scene, outputs in zip(eval_scenes, outputs_per_scene):
        prev: dict[int, float] = {}
        rows = []
        for f, o in enumerate(outputs, start=1):
            det = td.detect(o, 0)[0]
            gt = scene["gt"].get(f, np.zeros((0, 7)))
            dets_all.append(det)
            gts_all.append(gt[:, :6] if len(gt) else np.zeros((0, 6)))
            errs = match_frame(det, gt)
            # the frame-to-frame change of the depth error of one person
            jitter += [abs(e - prev[i]) for i, e in errs.items() if i in prev]
            prev = errs
            # MOTChallenge det.txt with depth last (`cylindtrack track`'s 11 columns)
            rows += [f"{f},-1,{d[0]:.2f},{d[1]:.2f},{d[2]:.2f},{d[3]:.2f},{d[4]:.4f},-1,-1,-1,{d[5]:.3f}" for d in det]
        if det_dir is not None:
            (det_dir / f"{scene['name']}.txt").write_text("\n".join(rows) + "\n")
    res = td.score_detections(dets_all, gts_all)
    return {
        "ap50": res["ap50"],
        "depth_mae_m": res["depth_mae_m"],
        "depth_median_abs_rel": res["depth_median_abs_rel"],
        "depth_tp": res["depth_tp"],
        "jitter_m": round(float(np.mean(jitter)), 4) if jitter else None,
        "jitter_pairs": len(jitter),
    }


def evaluate_onnx(path: Path, eval_scenes, state_shape) -> list:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    return run_stream(sess, [s["frames"] for s in eval_scenes], state_shape)


def offline_outputs(net, eval_scenes) -> list:
    """The mixer over whole held-out sequences at once (the non-causal form
    cannot stream): the reference's boxes and logits with the branch's depth."""
    import torch

    out = []
    with torch.no_grad():
        for scene in eval_scenes:
            feats = torch.from_numpy(scene["features"])[None]  # [1, T, 64, GH, GW]
            depth = torch.exp(net.clip_forward(feats))[0].numpy()  # [T, Q]
            out.append([(b, l, depth[t][None, :, None]) for t, (b, l, _) in enumerate(scene["reference"])])
    return out


TOML_STREAM = """[stream]
reset_gap = {gap}
[[stream.state]]
input = "mixer_state"
output = "mixer_state_out"
shape = [{k1}, {q}, {c}]
initial = 0.0
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sim", type=Path, required=True, help="cylindtrack binary (simulate --render)")
    ap.add_argument("--data", type=Path, required=True, help="folder for renders, features and results")
    ap.add_argument("--reference", type=Path, default=Path("models/reference/detector.onnx"))
    ap.add_argument("--out", type=Path, required=True, help="where the exported depth-branch model goes")
    ap.add_argument("--train-seeds", default="100:106")
    ap.add_argument("--eval-seeds", default="920:924")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--channels", type=int, default=16, help="C of the depth queries")
    ap.add_argument("--heads", type=int, default=2)
    ap.add_argument("--kernel", type=int, default=3, help="temporal kernel of the mixer (frames)")
    ap.add_argument("--clip", type=int, default=8, help="frames per training clip")
    ap.add_argument("--slots", type=int, default=128, help="query slots sampled per clip")
    ap.add_argument("--batch", type=int, default=16, help="clips per step")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    args = ap.parse_args()

    td.limit_heap_fragmentation()
    import onnxruntime as ort
    import torch

    torch.set_num_threads(args.threads)
    args.data.mkdir(parents=True, exist_ok=True)
    args.out.mkdir(parents=True, exist_ok=True)
    train_seeds, eval_seeds = td.seed_list(args.train_seeds), td.seed_list(args.eval_seeds)
    if set(train_seeds) & set(eval_seeds):
        sys.exit("train and held-out seeds overlap")
    t0 = time.time()
    jobs = [(scen, seed) for seed in train_seeds + eval_seeds for scen in td.SCENARIOS]
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        list(pool.map(lambda j: td.render(args.sim, args.data, j[0], j[1], args.frames), jobs))
    print(f"rendered {len(jobs)} scenes in {time.time() - t0:.0f}s", flush=True)

    feat_path = args.data / "reference_features.onnx"
    feat_name = feature_model(args.reference, feat_path)
    so = ort.SessionOptions()
    so.intra_op_num_threads = args.threads
    fsess = ort.InferenceSession(str(feat_path), so, providers=["CPUExecutionProvider"])
    t1 = time.time()
    train_data = []
    for seed in train_seeds:
        for scen in td.SCENARIOS:
            seq = args.data / f"{scen}-{seed}"
            f = scene_features(fsess, feat_name, seq, args.data / f"{scen}-{seed}.features.npy")
            t, w = depth_targets(td.read_gt(seq), len(f))
            train_data.append((f, t, w))
    print(f"features of {sum(len(f) for f, _, _ in train_data)} training frames in {time.time() - t1:.0f}s",
          flush=True)
    eval_scenes = []
    for seed in eval_seeds:
        for scen in td.SCENARIOS:
            seq = args.data / f"{scen}-{seed}"
            n = len(list((seq / "img1").glob("*.jpg")))
            eval_scenes.append({"name": f"{scen}-{seed}", "scenario": scen, "gt": td.read_gt(seq, with_ids=True),
                                "frames": [td.resize_exact(td.load_frame(seq, f)) for f in range(1, n + 1)],
                                "features": scene_features(fsess, feat_name, seq,
                                                           args.data / f"{scen}-{seed}.features.npy")})

    summary = {"args": {k: str(v) for k, v in vars(args).items()}, "variants": {}}

    def dets_dir(name: str) -> Path:
        d = args.data / "dets" / name
        d.mkdir(parents=True, exist_ok=True)
        return d

    reference = evaluate_onnx(args.reference, eval_scenes, None)
    for scene, outputs in zip(eval_scenes, reference):
        scene["reference"] = outputs
    summary["variants"]["reference"] = score_stream(eval_scenes, reference, dets_dir("reference"))
    print("reference", summary["variants"]["reference"], flush=True)
    for variant in args.variants.split(","):
        net, took, loss = train_branch(args, variant, train_data)
        torch.save(net.state_dict(), args.data / f"{variant}.pt")
        extra = dict(train_s=round(took, 1), final_loss=round(loss, 4),
                     rho=round(float(net.rho), 4) if net.use_tm else None,
                     parameters=sum(p.numel() for p in net.parameters()))
        if not net.causal:
            r = score_stream(eval_scenes, offline_outputs(net, eval_scenes), dets_dir(variant))
        else:
            path = args.data / f"{variant}.onnx"
            export_branch(args, net, args.reference, feat_name, path)
            state = (args.kernel - 1, Q, args.channels) if net.use_tm else None
            streamed = evaluate_onnx(path, eval_scenes, state)
            # the exported streaming graph must compute what the clip form trained
            offline = offline_outputs(net, eval_scenes[:1])[0]
            extra["export_max_abs_depth_diff"] = float(max(
                np.abs(a[2] - b[2]).max() for a, b in zip(streamed[0], offline)))
            r = score_stream(eval_scenes, streamed, dets_dir(variant))
            if variant == "sstc":
                shutil.copy(path, args.out / "detector.onnx")
                toml = args.reference.with_suffix(".toml").read_text()
                toml += TOML_STREAM.format(gap=args.kernel, k1=args.kernel - 1, q=Q, c=args.channels)
                (args.out / "detector.toml").write_text(toml)
        r.update(extra)
        summary["variants"][variant] = r
        print(variant, r, flush=True)
    (args.data / "sstc_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
