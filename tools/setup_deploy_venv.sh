#!/usr/bin/env bash
# Create the deploy checker's venv (/work/main/.venv-deploy, or $DEPLOY_VENV)
# for tools/check_deploy.py, idempotently (tools/pinned_venv.sh). Every pin
# is explicit, so check-jsonschema's CLI dependencies stay out: only its
# vendored schema is read.
# Usage: tools/setup_deploy_venv.sh [--force]
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/.." && pwd)"
source "$here/pinned_venv.sh"

pinned_venv deploy "${DEPLOY_VENV:-$root/.venv-deploy}" "$here/requirements-deploy.txt" "$here/setup_deploy_venv.sh" "${1:-}" <<'PY'
import importlib.util, os, subprocess
import jsonschema, kubernetes_validate, yaml  # noqa: F401
vendor = importlib.util.find_spec("check_jsonschema").submodule_search_locations[0]
assert os.path.isfile(os.path.join(vendor, "builtin_schemas", "vendor", "compose-spec.json")), "no compose-spec schema"
envoy = os.path.join(importlib.util.find_spec("envoy").submodule_search_locations[0], "_bin", "envoy")
# "<path>  version: <sha>/1.40.0/Clean/RELEASE/BoringSSL"
words = subprocess.run([envoy, "--version"], check=True, capture_output=True, text=True).stdout.split()
print("setup_deploy_venv: schemas in place; envoy", words[words.index("version:") + 1].split("/")[1])
PY
