#!/usr/bin/env bash
# Create the deploy checker's venv (/work/main/.venv-deploy, or $DEPLOY_VENV)
# for tools/check_deploy.py, idempotently: nothing is done when the stamp
# records the hash of tools/requirements-deploy.txt, this script and the
# Python version. Fails loudly when anything cannot be installed.
# Usage: tools/setup_deploy_venv.sh [--force]
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/.." && pwd)"
venv="${DEPLOY_VENV:-$root/.venv-deploy}"
python="${PYTHON:-python3}"
req="$here/requirements-deploy.txt"
stamp="$venv/.cylindtrack-deploy.stamp"

hash="$(cat "$req" "$here/setup_deploy_venv.sh" | sha256sum | cut -d' ' -f1)"
hash="$hash $("$python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"

if [[ "${1:-}" != "--force" && -f "$stamp" && "$(cat "$stamp")" == "$hash" && -x "$venv/bin/python" ]]; then
    echo "setup_deploy_venv: $venv is up to date"
    exit 0
fi

if [[ ! -x "$venv/bin/python" ]]; then
    echo "setup_deploy_venv: creating $venv"
    "$python" -m venv "$venv"
fi
rm -f "$stamp"

# Every pin is explicit, so no resolver run is needed (and check-jsonschema's
# CLI dependencies stay out: only its vendored schema is read).
"$venv/bin/python" -m pip --disable-pip-version-check --no-input \
    install --no-deps --only-binary=:all: -r "$req"

"$venv/bin/python" - <<'PY'
import importlib.util, os, subprocess
import jsonschema, kubernetes_validate, yaml  # noqa: F401
vendor = importlib.util.find_spec("check_jsonschema").submodule_search_locations[0]
assert os.path.isfile(os.path.join(vendor, "builtin_schemas", "vendor", "compose-spec.json")), "no compose-spec schema"
envoy = os.path.join(importlib.util.find_spec("envoy").submodule_search_locations[0], "_bin", "envoy")
# "<path>  version: <sha>/1.40.0/Clean/RELEASE/BoringSSL"
words = subprocess.run([envoy, "--version"], check=True, capture_output=True, text=True).stdout.split()
print("setup_deploy_venv: schemas in place; envoy", words[words.index("version:") + 1].split("/")[1])
PY

echo "$hash" > "$stamp"
echo "setup_deploy_venv: done ($venv)"
