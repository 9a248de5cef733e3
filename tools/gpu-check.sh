#!/usr/bin/env bash
# The detector on a GPU, start to finish in a few minutes, on a machine with
# an NVIDIA GPU (driver for CUDA 13) and access to PyPI:
#
#   bash tools/gpu-check.sh [OUT_DIR]
#
# 1. a venv with onnxruntime-gpu 1.31.1 and its CUDA 13 / cuDNN 9 wheels
#    (the [cuda,cudnn] extras), so nothing is installed system-wide;
# 2. the release binary;
# 3. `cylindtrack bench detector` with the CUDA provider (no CPU fallback:
#    a provider that does not register fails the run), then the same with
#    the CPU provider on the same machine, as the baseline;
# 4. the JSON reports and a summary under OUT_DIR (default $OUT, else
#    docs/results/gpu-check/).
#
# The 480x2048 stream figure (decode, detect, track through gRPC, one
# session) is the one to hold against the paper's 28.56 FPS end to end on an
# RTX 3090. The SSTC run streams models/sstc (state fed back frame by
# frame) beside its stateless twin (models/sstc-framewise), in alternating
# runs.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/.." && pwd)"
out="${1:-${OUT:-$root/docs/results/gpu-check}}"
mkdir -p "$out"
cd "$root"

nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$out/gpu.txt"

venv="$root/.venv-gpu"
if [[ ! -x "$venv/bin/python" ]]; then
    python3 -m venv "$venv"
fi
"$venv/bin/pip" install --quiet --disable-pip-version-check "onnxruntime-gpu[cuda,cudnn]==1.31.1"
site="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
export ORT_DYLIB_PATH="$site/onnxruntime/capi/libonnxruntime.so.1.31.1"
# The CUDA provider dlopens cudart, cublas, cufft, curand and cudnn by soname.
nvidia_libs="$(find "$site/nvidia" -type d -name lib 2>/dev/null | paste -sd: -)"
export LD_LIBRARY_PATH="${nvidia_libs}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"

cargo build --release --quiet
bin="$root/target/release/cylindtrack"
threads="$(nproc)"

echo "== CUDA provider"
"$bin" bench detector --provider cuda --threads "$threads" --batches 1,2,4,8,16,32 \
    --frames 256 --stream-frames 600 --json > "$out/cuda.json"
echo "== SSTC (stateful) on CUDA, beside its stateless twin"
"$bin" bench detector --provider cuda --threads "$threads" --batches 1,2,4,8,16 \
    --frames 256 --stream-frames 600 --model models/sstc/detector.onnx \
    --baseline-model models/sstc-framewise/detector.onnx --json > "$out/cuda_sstc.json"
echo "== CPU provider, same machine"
"$bin" bench detector --provider cpu --threads "$threads" --batches 1,4,16 \
    --frames 128 --stream-frames 200 --json > "$out/cpu.json"

"$venv/bin/python" - "$out" <<'PY'
import json, sys, os
out = sys.argv[1]
lines = []
for name in ("cuda", "cuda_sstc", "cpu"):
    r = json.load(open(os.path.join(out, name + ".json")))
    lines.append(f"{name}: provider {r['provider']}, {r['threads']} threads, input {r['input']}")
    for b in r["batches"]:
        lines.append(f"  batch {b['batch']:>3}: direct {b['direct_fps']:8.1f} fps, pool {b['pool_fps']:8.1f} fps, pool/direct {b['pool_over_direct']:.3f}, batch {b['batch_ms']:.2f} ms")
    for l in r["latency"]:
        lines.append(f"  latency max_batch {l['max_batch']}: p99 {l['p99_ms']:.2f} ms (bound {l['bound_ms']:.2f} ms)")
    if r.get("stream"):
        s = r["stream"]
        lines.append(f"  480x2048 JPEG stream through gRPC: {s['fps']:.1f} fps (paper: 28.56 FPS end to end, RTX 3090)")
    if r.get("stream_baseline"):
        lines.append(f"  stateless baseline stream: {r['stream_baseline']['fps']:.1f} fps; SSTC / baseline {r['stream_over_baseline']:.3f}")
text = "\n".join(lines)
open(os.path.join(out, "summary.txt"), "w").write(text + "\n")
print(text)
PY
