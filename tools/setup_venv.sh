#!/usr/bin/env bash
# Create /work/main/.venv (or $VENV) for the Python tools, idempotently.
# Skips everything when the stamp file records the hash of the requirement
# files and this script. Usage: tools/setup_venv.sh [--force]
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/.." && pwd)"
venv="${VENV:-$root/.venv}"
python="${PYTHON:-python3}"
stamp="$venv/.cylindtrack-tools.stamp"

req="$here/requirements.txt"
req_nodeps="$here/requirements-nodeps.txt"

hash="$(cat "$req" "$req_nodeps" "$here/setup_venv.sh" | sha256sum | cut -d' ' -f1)"
hash="$hash $("$python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"

if [[ "${1:-}" != "--force" && -f "$stamp" && "$(cat "$stamp")" == "$hash" && -x "$venv/bin/python" ]]; then
    echo "setup_venv: $venv is up to date"
    exit 0
fi

if [[ ! -x "$venv/bin/python" ]]; then
    echo "setup_venv: creating $venv"
    "$python" -m venv "$venv"
fi
rm -f "$stamp"

pip=("$venv/bin/python" -m pip --disable-pip-version-check --no-input)
export PIP_NO_CACHE_DIR="${PIP_NO_CACHE_DIR:-0}"
# Binary wheels only for the pinned set (fails loudly instead of compiling).
"${pip[@]}" install --only-binary=:all: -r "$req"
# bytetracker: pure-Python sdist, without its torch/lap/scipy pins.
"${pip[@]}" install --no-deps -r "$req_nodeps"
# The installed set must be consistent (bytetracker's pins are expected to be unmet).
"$venv/bin/python" - <<'PY'
import importlib, importlib.util
for m in ("numpy", "scipy", "lap", "supervision", "trackforge", "onnx", "onnxruntime", "PIL"):
    importlib.import_module(m)
# bytetracker imports torch at module level; tools/bytetrack_parity.py stubs it,
# so only check that it is installed here.
assert importlib.util.find_spec("bytetracker") is not None, "bytetracker missing"
print("setup_venv: imports ok")
PY

echo "$hash" > "$stamp"
echo "setup_venv: done ($venv)"
