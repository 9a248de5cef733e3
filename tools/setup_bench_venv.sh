#!/usr/bin/env bash
# Create the venv of the Python peers that tools/bench_python_bindings.py
# runs beside the bindings (/work/main/.venv-bench, or $BENCH_VENV):
# boxmot's ByteTrack and OcSort without torch (tools/requirements-bench-python.txt
# says why), idempotently (tools/pinned_venv.sh).
# Usage: tools/setup_bench_venv.sh [--force]
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/.." && pwd)"
source "$here/pinned_venv.sh"

pinned_venv bench "${BENCH_VENV:-$root/.venv-bench}" "$here/requirements-bench-python.txt" "$here/setup_bench_venv.sh" "${1:-}" <<'PY'
import importlib.util
for module in ("boxmot", "numpy", "scipy", "lap", "cv2"):
    assert importlib.util.find_spec(module) is not None, f"{module} missing"
print("setup_bench_venv: boxmot and its numpy path installed")
PY
