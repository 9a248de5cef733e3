#!/usr/bin/env bash
# Builds and installs the Python bindings (bindings/python) into .venv the
# way a user does, `pip install ./bindings/python` (maturin from the venv,
# no build isolation: nothing is fetched), then runs their tests against the
# `cylindtrack` binary of this checkout.
#
#   tools/test_python_bindings.sh [pytest arguments]
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
bash tools/setup_venv.sh
python=.venv/bin/python
export PATH="$root/.venv/bin:$PATH"
"$python" -m pip --disable-pip-version-check --no-input install --no-build-isolation --no-deps \
    --force-reinstall ./bindings/python
# The reference the tests compare with: the debug build `make test` has
# just made, or whatever CYLINDTRACK_BIN names.
if [[ -z "${CYLINDTRACK_BIN:-}" ]]; then
    cargo build --bin cylindtrack
    export CYLINDTRACK_BIN="$root/target/debug/cylindtrack"
fi
# Run from outside the source tree so that the installed package, not
# bindings/python/python, is the one imported.
cd bindings/python/tests
exec "$root/$python" -m pytest -q -p no:cacheprovider "$@" .
