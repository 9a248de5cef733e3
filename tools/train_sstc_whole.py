#!/usr/bin/env python3
"""Train the whole SSTC detector, and its frame-wise twin, on clean and
degraded renders; export them as (stateful) `detr` models.

The recipe, end to end and reproducible (fixed seeds):

1. render the train scenes twice with `cylindtrack simulate --render`: clean,
   and through the degraded-sensor suite with every fault on (`--degrade
   all`, the scene's seed as the suite's seed);
2. build four detectors on one stride-8 backbone, all initialised from the
   shipped reference detector (models/reference/detector.onnx, whose
   convolutions carry their batch norm folded in) so that at step 0 each of
   them *is* the reference:
   - `base`: the backbone, a per-cell token (a linear map to C channels)
     refined by an FFN, and a head reading the backbone's features and the
     refined token; the frame-wise detector;
   - `tm`: + the causal Temporal Mixer, whose queries follow people (below);
   - `sga`: + Spherical Geometry-aware Attention; frame-wise too;
   - `sstc`: + both;
3. train every one of them whole (backbone, tokens, temporal parts, heads)
   by the same recipe: the same clips, augmentations, loss, steps and
   learning rates. A stateless variant sees a clip as T separate frames; a
   stateful one runs through it frame after frame from a zero state, exactly
   as it is served, with the loss on every frame;
4. export each to ONNX: `images` [B,3,160,640] (+ `mixer_state` for the
   stateful ones) -> `boxes`, `logits`, `depth` (+ `mixer_state_out`);
   stateful graphs are checked against the torch clip form, frame after
   frame;
5. write detector.onnx + detector.toml for each variant under OUT/<variant>
   and a JSON summary.

Queries that follow people. The Temporal Mixer (docs/method.md) mixes a
query's LN'd token with the same query's tokens at t-1 and t-2 through a
depthwise convolution over time (K = 3, causal), a GELU and a pointwise
layer, added back with a learnable `rho` that starts at 0. A query here is a
cell of the stride-8 grid, and a walking person, or a turning robot, moves
across cells. So before the mixer reads the previous frames' tokens, they
are carried to where their content is now: each cell of frame t attends
over the 5 cells of its row around it (periodic horizontally) in frame
t-1's tokens, by the scaled dot product of learned projections plus a
learned bias per offset, and that attention moves the stored tokens of t-1
and t-2 and the previous frame's detection map (the objectness after the
sigmoid). The moved map
seeds the mixer too (a learned per-channel weight), which is how a query
starts from the previous frame's detections and can keep a person whom the
camera stops showing for a few frames. The state a session carries is
[t-2 tokens, t-1 tokens, previous detection map], carried forward:
(2C + 1) x 20 x 80 floats.

Only needed to retrain the models; tests do not run it. Pins:
tools/requirements-train.txt. The command the shipped model came from is in
models/sstc/README.md.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train_detector as td  # noqa: E402  (targets, loss, decoding)
import degraded_detection as dd  # noqa: E402  (rendering a scene through the suite)
import train_sstc as ts  # noqa: E402  (the geometry prior)

GRID_H, GRID_W = td.GRID_H, td.GRID_W
FEATURES = 64
VARIANTS = {"base": (False, False), "tm": (True, False), "sga": (False, True), "sstc": (True, True)}
# The alignment window: columns -2..2 of the stride-8 grid, in the same row.
# A cell is 4.5 degrees of longitude; a person at 3 m walking across the
# view moves about 1 degree a frame at 30 fps, and the scenarios' robots turn
# less than 2 degrees a frame, so two columns cover a frame's motion. People
# walk on the ground plane at a nearly constant height in the image, so a
# frame moves them far less than a row (8 input pixels) vertically; leaving
# the rows out makes the window, and the state's motion, 3 times cheaper.
ALIGN_OFFSETS = [(0, dx) for dx in (-2, -1, 0, 1, 2)]


# --------------------------------------------------------------------------
# data


def delivered_frames(seq: Path) -> list[int]:
    """The frames the camera delivered (a dropped frame has no image)."""
    listing = seq / "degradations.txt"
    if not listing.exists():
        return list(range(1, len(list((seq / "img1").glob("*.jpg"))) + 1))
    return [int(line.split(",")[0]) for line in listing.read_text().splitlines()[1:] if line.split(",")[1] == "0"]


def load_scene(seq: Path) -> dict:
    gt = td.read_gt(seq)
    frames = delivered_frames(seq)
    images = np.stack([td.resize_u8(td.load_frame(seq, f)) for f in frames])
    return {"name": f"{seq.parent.name}/{seq.name}", "frames": frames, "images": images,
            "gt": [gt.get(f, np.zeros((0, 6))) for f in frames]}


# --------------------------------------------------------------------------
# the model


def make_detector(variant: str, channels: int, heads: int, kernel: int):
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    use_tm, use_sga = VARIANTS[variant]

    class WrapConv(nn.Module):
        """3x3 conv with its batch norm folded in (the reference's exported
        form, so that training starts from its exact weights), circular
        padding horizontally, zero vertically, ReLU."""

        def __init__(self, cin, cout, stride=1, dilation=1):
            super().__init__()
            self.p = dilation
            self.conv = nn.Conv2d(cin, cout, 3, stride, padding=(dilation, 0), dilation=dilation)

        def forward(self, x):
            p = self.p
            return F.relu(self.conv(torch.cat([x[..., -p:], x, x[..., :p]], dim=3)))

    class Res(nn.Module):
        def __init__(self, c, dilation):
            super().__init__()
            self.a = WrapConv(c, c, 1, dilation)

        def forward(self, x):
            return x + self.a(x)

    def attend(q, k, v):
        """Multi-head attention of [B, n, C] queries to [Ns, C] keys/values."""
        b, n, c = q.shape
        d = c // heads
        qh = q.reshape(b, n, heads, d).transpose(1, 2)
        kh = k.reshape(-1, heads, d).transpose(0, 1)
        vh = v.reshape(-1, heads, d).transpose(0, 1)
        att = torch.softmax(qh @ kh.transpose(-1, -2) / math.sqrt(d), -1)
        return (att @ vh).transpose(1, 2).reshape(b, n, c)

    def windows(z):
        """[B, C, H, W] -> [B, C, N, H*W]: for each alignment offset n, z at
        (i, j + dx_n), periodic in j (one im2col, whose backward is one
        col2im)."""
        b, c, h, w = z.shape
        zp = torch.cat([z[..., -2:], z, z[..., :2]], dim=3)
        return F.unfold(zp, (1, 5)).view(b, c, len(ALIGN_OFFSETS), h * w)

    class Detector(nn.Module):
        def __init__(self):
            super().__init__()
            c = channels
            self.use_tm, self.use_sga, self.channels = use_tm, use_sga, c
            self.backbone = nn.Sequential(
                WrapConv(3, 16, 2), WrapConv(16, 32, 2), WrapConv(32, FEATURES, 2),
                Res(FEATURES, 1), Res(FEATURES, 2), Res(FEATURES, 4), WrapConv(FEATURES, FEATURES, 1),
            )
            self.proj = nn.Linear(FEATURES, c)
            if use_tm:
                self.ln_tm = nn.LayerNorm(c)
                self.align_q = nn.Conv2d(c, c, 1)
                self.align_k = nn.Conv2d(c, c, 1)
                # staying put is the prior: the centre offset starts favoured
                self.align_bias = nn.Parameter(torch.tensor([2.0 if o == (0, 0) else 0.0 for o in ALIGN_OFFSETS]))
                self.dw = nn.Parameter(torch.randn(c, kernel) * (1.0 / kernel))
                self.dw_bias = nn.Parameter(torch.zeros(c))
                self.seed_w = nn.Parameter(torch.zeros(c))
                self.pw = nn.Linear(c, c)
                self.rho = nn.Parameter(torch.zeros(()))  # the paper: initialised to 0
            if use_sga:
                self.register_buffer("s_sep", torch.from_numpy(ts.geometry_tokens(c)))
                self.ln_ctx = nn.LayerNorm(c)
                self.kv = nn.Linear(c, 2 * c)
                self.ln_qw, self.q_w = nn.LayerNorm(c), nn.Linear(c, c)
                self.ln_qh, self.q_h = nn.LayerNorm(c), nn.Linear(c, c)
                self.w_o = nn.Linear(c, c)
            self.ln_ff = nn.LayerNorm(c)
            self.ff = nn.Sequential(nn.Linear(c, 4 * c), nn.GELU(), nn.Linear(4 * c, c))
            self.head = nn.Conv2d(FEATURES + c, 6, 1)

        @property
        def state_channels(self) -> int:
            return 2 * self.channels + 1 if self.use_tm else 0

        def load_reference(self, onnx_path: Path) -> None:
            """The reference's eight convolutions, in graph order; the head's
            weights on the new token channels start at zero."""
            import onnx
            from onnx import numpy_helper

            m = onnx.load(str(onnx_path))
            inits = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
            convs = [[inits[i] for i in n.input[1:]] for n in m.graph.node if n.op_type == "Conv"]
            mine = [mod.conv if isinstance(mod, WrapConv) else mod.a.conv for mod in self.backbone]
            assert len(convs) == len(mine) + 1, "the reference graph changed"
            with torch.no_grad():
                for conv, (w, b) in zip(mine, convs):
                    conv.weight.copy_(torch.from_numpy(w))
                    conv.bias.copy_(torch.from_numpy(b))
                w, b = convs[-1]
                self.head.weight.zero_()
                self.head.weight[:, :FEATURES].copy_(torch.from_numpy(w))
                self.head.bias.copy_(torch.from_numpy(b))

        def refine(self, x):
            if self.use_sga:
                k, v = self.kv(self.ln_ctx(self.s_sep)).chunk(2, -1)
                x = x + self.w_o(attend(self.q_w(self.ln_qw(x)), k, v))
                x = x + self.w_o(attend(self.q_h(self.ln_qh(x)), k, v))
            return x + self.ff(self.ln_ff(x))

        def step(self, feats, state):
            """One frame: backbone features [B, 64, H, W] and the state
            [B, 2C+1, H, W] (None for a stateless variant) -> (raw head
            [B, 6, H, W], new state)."""
            b, _, h, w = feats.shape
            c = self.channels
            x = self.proj(feats.flatten(2).transpose(1, 2))  # [B, Q, C], row-major cells
            new_state = None
            if self.use_tm:
                y = self.ln_tm(x)
                yg = y.transpose(1, 2).reshape(b, c, h, w)
                last = state[:, c:2 * c]
                q = self.align_q(yg)
                k = windows(self.align_k(last))  # [B, C, N, Q]
                logits = (q.flatten(2)[:, :, None] * k).sum(1) / math.sqrt(c)  # [B, N, Q]
                a = torch.softmax(logits + self.align_bias[None, :, None], 1)
                moved = (windows(state) * a[:, None]).sum(2).view(b, -1, h, w)  # [B, 2C+1, H, W]
                window = [moved[:, :c], moved[:, c:2 * c], yg][-self.dw.shape[1]:]
                z = sum(self.dw[None, :, i, None, None] * t for i, t in enumerate(window))
                z = z + self.dw_bias[None, :, None, None] + self.seed_w[None, :, None, None] * moved[:, 2 * c:]
                m = self.pw(F.gelu(z).flatten(2).transpose(1, 2))
                x = x + self.rho * m
            x = self.refine(x)
            raw = self.head(torch.cat([feats, x.transpose(1, 2).reshape(b, c, h, w)], 1))
            if self.use_tm:
                new_state = torch.cat([moved[:, c:2 * c], yg, torch.sigmoid(raw[:, 0:1])], 1)
            return raw, new_state

        def clip(self, images):
            """Training form: images [B, T, 3, H, W] -> raw [B, T, 6, h, w],
            frame after frame from a zero state."""
            bsz, t = images.shape[:2]
            feats = self.backbone(images.flatten(0, 1)).unflatten(0, (bsz, t))
            state = None
            if self.use_tm:
                state = feats.new_zeros(bsz, self.state_channels, *feats.shape[-2:])
            out = []
            for i in range(t):
                raw, state = self.step(feats[:, i], state)
                out.append(raw)
            return torch.stack(out, 1)

    return Detector()


def export_module(net):
    """The exported graph: the detr contract, with the state when stateful."""
    import torch
    import torch.nn as nn

    cell_x = torch.from_numpy(td.CELL_X.astype(np.float32)).view(1, -1)
    cell_y = torch.from_numpy(td.CELL_Y.astype(np.float32)).view(1, -1)

    def outputs(raw):
        r = raw.flatten(2).transpose(1, 2)
        off = 2.0 * torch.tanh(r[..., 1:3])
        wh = torch.exp(r[..., 3:5].clamp(-6.0, 6.0)) * td.STRIDE
        cx = (cell_x + off[..., 0]) * (td.STRIDE / td.IN_W)
        cy = (cell_y + off[..., 1]) * (td.STRIDE / td.IN_H)
        boxes = torch.stack([cx, cy, wh[..., 0] / td.IN_W, wh[..., 1] / td.IN_H], dim=-1)
        return boxes, r[..., 0:1], torch.exp(r[..., 5:6].clamp(-5.0, 5.0))

    class Stateful(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net

        def forward(self, images, mixer_state):
            raw, state = self.net.step(self.net.backbone(images), mixer_state)
            return (*outputs(raw), state)

    class Stateless(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net

        def forward(self, images):
            raw, _ = self.net.step(self.net.backbone(images), None)
            return outputs(raw)

    return (Stateful() if net.use_tm else Stateless()).eval()


def export(net, path: Path, opset: int) -> None:
    import onnx
    import torch

    module = export_module(net)
    q = GRID_H * GRID_W
    images = torch.zeros(2, 3, td.IN_H, td.IN_W)
    names_in, names_out = ["images"], ["boxes", "logits", "depth"]
    args = (images,)
    if net.use_tm:
        args = (images, torch.zeros(2, net.state_channels, GRID_H, GRID_W))
        names_in.append("mixer_state")
        names_out.append("mixer_state_out")
    tmp = path.with_suffix(".tmp.onnx")
    torch.onnx.export(module, args, str(tmp), dynamo=False, opset_version=opset, input_names=names_in,
                      output_names=names_out, dynamic_axes={n: {0: "batch"} for n in names_in + names_out},
                      do_constant_folding=True)
    m = onnx.load(str(tmp))
    tmp.unlink()
    m.ir_version = 10
    fixed = {"boxes": [q, 4], "logits": [q, 1], "depth": [q, 1],
             "mixer_state_out": [net.state_channels, GRID_H, GRID_W]}
    for o in m.graph.output:
        for d, v in zip(list(o.type.tensor_type.shape.dim)[1:], fixed[o.name]):
            d.Clear()
            d.dim_value = v
    m.producer_name = "cylindtrack tools/train_sstc_whole.py"
    onnx.checker.check_model(m)
    onnx.save(m, str(path))


STREAM_TOML = """[stream]
reset_gap = 3
[[stream.state]]
input = "mixer_state"
output = "mixer_state_out"
shape = [{channels}, {h}, {w}]
initial = 0.0
"""


def check_stream(net, path: Path, scene: dict, frames: int) -> float:
    """The exported graph, fed its own state frame after frame, against the
    torch clip form on the same frames: the largest output difference."""
    import onnxruntime as ort
    import torch

    images = scene["images"][:frames].astype(np.float32) / 255.0
    with torch.no_grad():
        raw = net.clip(torch.from_numpy(images)[None])[0]  # [T, 6, h, w]
    want = raw.flatten(2).transpose(1, 2).numpy()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    state = np.zeros((1, net.state_channels, GRID_H, GRID_W), np.float32) if net.use_tm else None
    worst = 0.0
    for t in range(frames):
        feeds = {"images": images[t:t + 1]}
        if state is not None:
            feeds["mixer_state"] = state
        r = dict(zip(names, sess.run(None, feeds)))
        state = r.get("mixer_state_out")
        worst = max(worst, float(np.abs(r["logits"][0, :, 0] - want[t, :, 0]).max()))
        worst = max(worst, float(np.abs(np.log(r["depth"][0, :, 0]) - np.clip(want[t, :, 5], -5, 5)).max()))
    return worst


# --------------------------------------------------------------------------
# training


def sample_clip(rng, scenes: list[dict], t: int):
    """A clip of T delivered frames of one scene, shifted round the panorama
    and maybe mirrored, the same way for every frame of the clip -> (images
    u8 [T, 3, H, W], targets per frame)."""
    scene = scenes[int(rng.integers(len(scenes)))]
    start = int(rng.integers(0, len(scene["frames"]) - t + 1))
    k = int(rng.integers(0, td.IN_W // 5))  # 5 input px = 16 frame px: exact
    flip = rng.random() < 0.5
    imgs = np.roll(scene["images"][start:start + t], 5 * k, axis=3)
    if flip:
        imgs = imgs[..., ::-1]
    targets = [td.build_targets(td.gt_to_input(scene["gt"][start + i], 16.0 * k, False, flip), periodic=True)
               for i in range(t)]
    return np.ascontiguousarray(imgs), targets


def train(args, variant: str, scenes: list[dict]):
    import torch

    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)  # every variant sees the same clips
    net = make_detector(variant, args.channels, args.heads, args.kernel)
    net.load_reference(args.reference)
    pretrained = {id(p) for p in list(net.backbone.parameters()) + [net.head.bias]}
    old = [p for p in net.parameters() if id(p) in pretrained]
    new = [p for p in net.parameters() if id(p) not in pretrained]
    opt = torch.optim.AdamW([{"params": old, "lr": args.lr_backbone, "base": args.lr_backbone},
                             {"params": new, "lr": args.lr, "base": args.lr}], weight_decay=1e-4)
    nparams = sum(p.numel() for p in net.parameters())
    print(f"{variant}: {nparams} parameters, state {net.state_channels} x {GRID_H} x {GRID_W}", flush=True)
    t0 = time.time()
    sums = np.zeros(4)
    net.train()
    for step in range(args.steps):
        p = step / args.steps
        scale = (0.1 + 0.9 * p / 0.05) if p < 0.05 else 0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * (p - 0.05) / 0.95))
        for g in opt.param_groups:
            g["lr"] = g["base"] * scale
        clips = [sample_clip(rng, scenes, args.clip) for _ in range(args.batch)]
        x = torch.from_numpy(np.stack([c[0] for c in clips])).float().mul_(1.0 / 255.0)
        cols = [torch.from_numpy(np.stack([np.stack([tg[j] for tg in c[1]]) for c in clips])).float()
                for j in range(5)]
        raw = net.clip(x)  # [B, T, 6, h, w]
        loss, l_obj, l_box, l_dep = td.detection_loss(raw.flatten(0, 1), *(c.flatten(0, 1) for c in cols),
                                                      args.box_weight, args.depth_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
        opt.step()
        sums += [loss.item(), l_obj.item(), l_box.item(), l_dep.item()]
        if (step + 1) % 50 == 0:
            m = sums / 50
            sums[:] = 0
            rho = f" rho {net.rho.item():.3f}" if net.use_tm else ""
            print(f"{variant} step {step + 1}/{args.steps} loss {m[0]:.4f} obj {m[1]:.4f} box {m[2]:.4f} "
                  f"depth {m[3]:.4f}{rho} t {time.time() - t0:.0f}s", flush=True)
    return net.eval(), nparams, time.time() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sim", type=Path, required=True, help="the cylindtrack binary (simulate --render)")
    ap.add_argument("--data", type=Path, required=True, help="folder for the renders (kept for a rerun)")
    ap.add_argument("--out", type=Path, required=True, help="writes OUT/<variant>/detector.onnx + .toml")
    ap.add_argument("--reference", type=Path, default=Path("models/reference/detector.onnx"))
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--train-seeds", default="100:106")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--conditions", default="clean,all", help="how each train scene is rendered")
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--batch", type=int, default=4, help="clips a step")
    ap.add_argument("--clip", type=int, default=6, help="frames a clip")
    ap.add_argument("--lr", type=float, default=2e-3, help="the new parts' learning rate")
    ap.add_argument("--lr-backbone", type=float, default=3e-4, help="the pretrained parts' learning rate")
    ap.add_argument("--channels", type=int, default=32)
    ap.add_argument("--heads", type=int, default=2)
    ap.add_argument("--kernel", type=int, default=3)
    ap.add_argument("--box-weight", type=float, default=1.0)
    ap.add_argument("--depth-weight", type=float, default=1.0)
    ap.add_argument("--opset", type=int, default=17)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2, help="simulator processes at once")
    args = ap.parse_args()

    td.limit_heap_fragmentation()
    import torch

    torch.set_num_threads(args.threads)
    started = time.time()
    jobs = [(s, seed, c) for c in args.conditions.split(",") for seed in td.seed_list(args.train_seeds)
            for s in td.SCENARIOS]
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        seqs = list(pool.map(lambda j: dd.render(args.sim, args.data, j[0], j[1], args.frames, j[2]), jobs))
    scenes = [load_scene(s) for s in seqs]
    print(f"{len(scenes)} scenes, {sum(len(s['frames']) for s in scenes)} frames in {time.time() - started:.0f}s",
          flush=True)
    summary = {"command": " ".join(sys.argv), "train_scenes": [s["name"] for s in scenes], "variants": {}}
    for variant in args.variants.split(","):
        net, nparams, seconds = train(args, variant, scenes)
        out = args.out / variant
        out.mkdir(parents=True, exist_ok=True)
        path = out / "detector.onnx"
        export(net, path, args.opset)
        toml = td.TOML.format(pad="0.0")  # the network pads circularly itself
        if net.use_tm:
            toml += STREAM_TOML.format(channels=net.state_channels, h=GRID_H, w=GRID_W)
        (out / "detector.toml").write_text(toml)
        torch.save(net.state_dict(), args.data / f"{variant}.pt")
        row = {"parameters": nparams, "train_s": round(seconds, 1), "onnx_bytes": path.stat().st_size,
               "state_floats": net.state_channels * GRID_H * GRID_W,
               "export_max_abs_diff": check_stream(net, path, scenes[0], 8)}
        if net.use_tm:
            row["rho"] = round(float(net.rho.item()), 4)
        summary["variants"][variant] = row
        print(json.dumps({variant: row}), flush=True)
        (args.data / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
