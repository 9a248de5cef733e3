#!/usr/bin/env bash
# Fetch the ONNX Runtime shared library that `ort` (load-dynamic) opens at
# run time, from the official wheel on PyPI, and unpack it under .ort/.
#
#   tools/setup_ort.sh          CPU runtime: onnxruntime      -> .ort/cpu/
#   tools/setup_ort.sh gpu      CUDA/TensorRT: onnxruntime-gpu -> .ort/gpu/
#
# Idempotent: a stamp records the wheel it came from. The ort crate's
# download-binaries feature fetches from a CDN that these machines cannot
# reach; PyPI they can, and the wheel carries the same library.
# Prints the library's path on its last line.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/.." && pwd)"
version="1.31.1"
flavour="${1:-cpu}"
case "$flavour" in
    cpu) package="onnxruntime" ;;
    gpu) package="onnxruntime-gpu" ;;
    *) echo "setup_ort: unknown flavour '$flavour' (cpu or gpu)" >&2; exit 2 ;;
esac

dest="$root/.ort/$flavour"
lib="$dest/libonnxruntime.so.$version"
stamp="$dest/.stamp"
want="$package==$version"

if [[ -f "$stamp" && "$(cat "$stamp")" == "$want" && -f "$lib" ]]; then
    echo "setup_ort: $want is in place" >&2
    echo "$lib"
    exit 0
fi

python="${PYTHON:-python3}"
wheels="$root/.ort/wheels"
mkdir -p "$wheels" "$dest"
rm -f "$stamp"
echo "setup_ort: fetching $want from PyPI" >&2
"$python" -m pip download --disable-pip-version-check --no-input --quiet \
    --no-deps --only-binary=:all: -d "$wheels" "$want" >&2
wheel="$(ls "$wheels"/"${package//-/_}"-"$version"-*.whl | head -n1)"

# The runtime and its provider libraries (CUDA, TensorRT and the shared
# bridge load from the directory the runtime sits in).
"$python" - "$wheel" "$dest" <<'PY'
import sys, zipfile, os
wheel, dest = sys.argv[1], sys.argv[2]
with zipfile.ZipFile(wheel) as z:
    names = [n for n in z.namelist() if n.startswith("onnxruntime/capi/lib") and ".so" in n]
    for name in names:
        target = os.path.join(dest, name.rsplit("/", 1)[-1])
        with z.open(name) as src, open(target + ".part", "wb") as out:
            out.write(src.read())
        os.replace(target + ".part", target)
        print("setup_ort: unpacked", os.path.basename(target), file=sys.stderr)
PY
[[ -f "$lib" ]] || { echo "setup_ort: $wheel has no libonnxruntime.so.$version" >&2; exit 1; }
ln -sf "libonnxruntime.so.$version" "$dest/libonnxruntime.so"
echo "$want" > "$stamp"
echo "$lib"
